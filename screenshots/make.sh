#!/usr/bin/env bash
# Regenerates the README screenshots (screenshots/<view>.png) with the headless snapshot mode.
# MODEL defaults to the fixture checkpoint (random weights); point it at a real D²USt3R or
# DUSt3R checkpoint for meaningful pictures, e.g. MODEL=path/to/checkpoint.pth screenshots/make.sh
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${MODEL:-tests/fixtures/public/model_T.pth}
IMG1=${IMG1:-tests/fixtures/public/images/land_640x480.png}
IMG2=${IMG2:-tests/fixtures/public/images/land_517x389.png}
cargo run --release --quiet -- snapshot --model "$MODEL" "$IMG1" "$IMG2" \
    --out screenshots --query 200,150 --layer mean --head mean \
    --camera 30,20,2.2 --render-size 1280x800 --backend cpu
ls -l screenshots/*.png
