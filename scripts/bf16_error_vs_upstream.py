#!/usr/bin/env python3
"""The bf16 error of d2viz against upstream DUSt3R's f32 run, beside upstream's own autocast error,
at the real size: DUSt3R_ViTLarge_BaseDecoder_512_dpt with the random weights of
time_vs_upstream.py (seed 0) on one 512-wide pair of images. It only calls upstream's code (a
checkout given by --dust3r) and the d2viz binary; nothing of upstream is copied here.

Upstream's weights go to WORK/random512.pth (a training-checkpoint dict: `model` and `args.model`),
upstream's f32 and torch.autocast('cpu', bfloat16) outputs to WORK/upstream.npz (reused by later
runs, so a d2viz change is measured in the time of one d2viz run). Per output (pts3d and conf of
both views): relative L2 and mean |delta| of autocast and of each d2viz run against upstream f32,
and d2viz's ratio to autocast (the target: <= 1.0).

  python3 scripts/bf16_error_vs_upstream.py --dust3r ../dust3r --d2viz target/release/d2viz \
      --work /tmp/bf16err assets/pairs/static_leuven/a.jpg assets/pairs/static_leuven/b.jpg
"""

import argparse
import json
import os
import subprocess
import sys

import numpy as np

OUTPUTS = (("pred1", "pts3d", "pred1.pts3d"), ("pred1", "conf", "pred1.conf"),
           ("pred2", "pts3d_in_other_view", "pred2.pts3d_in_other_view"), ("pred2", "conf", "pred2.conf"))

# The constructor string of the released checkpoint (what `args.model` holds in it).
CTOR = ("AsymmetricCroCo3DStereo(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
        "head_type='dpt', output_mode='pts3d', depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), "
        "enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12)")


def upstream(args, ckpt, cache):
    import torch
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from time_vs_upstream import upstream_model

    torch.set_num_threads(args.threads)
    model = upstream_model(args.dust3r)
    torch.save({"model": model.state_dict(), "args": argparse.Namespace(model=CTOR)}, ckpt)
    from dust3r.utils.image import load_images

    imgs = load_images(args.images, size=512, verbose=False)
    views = [dict(img=v["img"], true_shape=torch.from_numpy(v["true_shape"]), idx=[i], instance=[str(i)]) for i, v in enumerate(imgs)]
    out = {}
    for name, bf16 in (("f32", False), ("autocast", True)):
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            p1, p2 = model(*views)
        for view, key, full in OUTPUTS:
            out[f"{name}/{full}"] = {"pred1": p1, "pred2": p2}[view][key].float().numpy()
    np.savez(cache, **out)


def read_safetensors(path):
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
        data = f.read()
    kinds = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "U8": np.uint8, "I32": np.int32}
    return {k: np.frombuffer(data[v["data_offsets"][0]:v["data_offsets"][1]], kinds[v["dtype"]]).reshape(v["shape"])
            for k, v in header.items() if k != "__metadata__"}


def errors(ours, ref):
    d = ours.astype(np.float64) - ref.astype(np.float64)
    return float(np.sqrt((d * d).sum() / (ref.astype(np.float64) ** 2).sum())), float(np.abs(d).mean())


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dust3r", required=True, help="a naver/dust3r checkout (with its croco submodule)")
    p.add_argument("--d2viz", required=True, help="the d2viz binary (a release build)")
    p.add_argument("--work", required=True, help="folder for the checkpoint (~2.3 GB), upstream's outputs and d2viz's")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", default="f32,bf16", help="d2viz precisions to run, comma-separated")
    p.add_argument("images", nargs=2)
    args = p.parse_args()
    os.makedirs(args.work, exist_ok=True)
    ckpt, cache = os.path.join(args.work, "random512.pth"), os.path.join(args.work, "upstream.npz")
    if not os.path.exists(cache):
        upstream(args, ckpt, cache)
    ref = np.load(cache)
    rows = {"upstream autocast": {full: errors(ref[f"autocast/{full}"], ref[f"f32/{full}"]) for _, _, full in OUTPUTS}}
    for precision in args.runs.split(","):
        out = os.path.join(args.work, f"d2viz-{precision}.safetensors")
        subprocess.run([args.d2viz, "infer", "--model", ckpt, "--backend", "cpu", "--threads", str(args.threads),
                        "--precision", precision, *args.images, "--out", out], check=True, capture_output=True)
        got = read_safetensors(out)
        rows[f"d2viz {precision}"] = {full: errors(got[full].reshape(ref[f"f32/{full}"].shape), ref[f"f32/{full}"]) for _, _, full in OUTPUTS}
    auto = rows["upstream autocast"]
    for name, errs in rows.items():
        for full, (rel, mean) in errs.items():
            ratio = "" if name == "upstream autocast" else f"  x autocast {rel / auto[full][0]:.2f} / {mean / auto[full][1]:.2f}"
            print(f"{name:<18} {full:<27} rel_l2 {rel:.3e}  mean_abs {mean:.3e}{ratio}")


if __name__ == "__main__":
    main()
