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
# What the attention knows (screenshots/attention/): received maps and attention flow on the synthetic
# pair, the intervention (B = A's checkpoint with the sphere's tokens of image 2 masked), Easi3R's
# masks of a 4-frame sequence of both synthetic pairs with their SDAP masks as truth (dyn_gt/).
S=assets/synthetic
A=screenshots/attention
env -u DISPLAY -u WAYLAND_DISPLAY "${run[@]}" snapshot --model "$MODEL" $S/sphere_a/image1.png $S/sphere_a/image2.png \
    --view received --render-size 480x230 --backend cpu --single-order --out $A
env -u DISPLAY -u WAYLAND_DISPLAY "${run[@]}" snapshot --model "$MODEL" $S/sphere_a/image1.png $S/sphere_a/image2.png \
    --gt $S/sphere_a/gt.safetensors --view attn-flow --render-size 560x260 --backend cpu --out $A
env -u DISPLAY -u WAYLAND_DISPLAY "${run[@]}" snapshot --model "$MODEL" $S/sphere_a/image1.png $S/sphere_a/image2.png \
    --gt $S/sphere_a/gt.safetensors --mask-box 2:64,104,291,329 --view compare --render-size 640x280 --backend cpu --out $A
mv $A/compare.png $A/intervention.png && rm -f $A/compare.json
tmp=$(mktemp -d)
"${run[@]}" reconstruct --model "$MODEL" $S/sphere_a/image1.png $S/sphere_a/image2.png $S/sphere_b/image1.png \
    $S/sphere_b/image2.png --attn-dynamic --backend cpu --niter 50 --out "$tmp/seq"
mkdir -p "$tmp/seq/dyn_gt"
for p in a b; do "${run[@]}" sdap --gt $S/sphere_$p/gt.safetensors --out "$tmp/sdap_$p"; done
cp "$tmp/sdap_a/dynamic_mask_1.png" "$tmp/seq/dyn_gt/0000.png"; cp "$tmp/sdap_a/dynamic_mask_2.png" "$tmp/seq/dyn_gt/0001.png"
cp "$tmp/sdap_b/dynamic_mask_1.png" "$tmp/seq/dyn_gt/0002.png"; cp "$tmp/sdap_b/dynamic_mask_2.png" "$tmp/seq/dyn_gt/0003.png"
env -u DISPLAY -u WAYLAND_DISPLAY "${run[@]}" snapshot --scene "$tmp/seq" --view attn-masks --render-size 560x300 --out $A
rm -rf "$tmp"
# Lossless re-encoding keeps the tracked tree under its 48 MiB (tests/repo_size.rs): pip install pyoxipng.
python3 -c 'import glob, oxipng; [oxipng.optimize(p, level=6, strip=oxipng.StripChunks.safe()) for p in glob.glob("screenshots/attention/*.png")]'
ls -l screenshots/*.png screenshots/synthetic/*.png screenshots/attention/*.png
