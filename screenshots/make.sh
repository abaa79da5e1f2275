#!/usr/bin/env bash
# Regenerates the README screenshots (screenshots/<view>.png) with the headless snapshot mode:
# no window or display is needed. MODEL defaults to the bundled random-weight checkpoint, so the
# geometry and attention are noise; point MODEL at a real D²USt3R/DUSt3R checkpoint for
# meaningful pictures. The dynamic-scene views (screenshots/synthetic/) show the bundled synthetic pair
# with its ground truth, its SDAP targets standing in for the network, so they need no checkpoint;
# screenshots/synthetic/app.png is the whole window on it (`snapshot --view app`).
# BIN=path/to/d2viz uses an existing binary instead of `cargo run --release`.
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${MODEL:-assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth}
IMG1=${IMG1:-assets/pairs/static_motorcycle/a.png}
IMG2=${IMG2:-assets/pairs/static_motorcycle/b.png}
if [ -n "${BIN:-}" ]; then run=("$BIN"); else run=(cargo run --release --quiet --); fi
env -u DISPLAY -u WAYLAND_DISPLAY "${run[@]}" snapshot --model "$MODEL" "$IMG1" "$IMG2" \
    --out screenshots --query 200,150 --layer mean --head mean \
    --camera 30,20,2.2 --render-size 1280x800 --backend cpu --view 3d,pair,attention,maps,correspondences
env -u DISPLAY -u WAYLAND_DISPLAY "${run[@]}" snapshot --gt assets/synthetic/sphere_a/gt.safetensors \
    --out screenshots/synthetic --view dynamic,flow,3d --color dynamic --query 90,100 \
    --camera 30,20,2.2 --render-size 1280x800
env -u DISPLAY -u WAYLAND_DISPLAY "${run[@]}" snapshot --view app --gt assets/synthetic/sphere_a/gt.safetensors \
    --out screenshots/synthetic --query 90,100 --render-size 1280x720
rm -f screenshots/synthetic/layout.json
ls -l screenshots/*.png screenshots/synthetic/*.png
