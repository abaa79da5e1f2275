#!/usr/bin/env python3
"""Times d2viz against upstream DUSt3R (naver/dust3r, PyTorch) alternately in one run, so that
both see the same machine load. It only calls upstream's code (a checkout given by --dust3r) and
the d2viz binary; nothing of upstream is copied here.

  pair:     one 512x384 pair of DUSt3R_ViTLarge_BaseDecoder_512_dpt with random weights, upstream
            f32 and torch.autocast('cpu', bfloat16) against `d2viz bench --pairs 1` in f32 and
            `--precision bf16` (--avx2: also f32 on the AVX2 kernels), --rounds rounds; medians
            and ratios of wall time and of process CPU time (less disturbed by other work on a
            shared machine).
  sequence: upstream's demo path on IMG... (load_images, make_pairs, inference with batch_size 1,
            PointCloudOptimizer with init 'mst', --niter cosine iterations at lr 0.01) against
            `d2viz bench --reconstruct` in f32 and bf16, --rounds times (--no-upstream: d2viz only);
            wall and process CPU time, as for pairs.

  python3 scripts/time_vs_upstream.py --dust3r ../dust3r --d2viz target/release/d2viz pair
  python3 scripts/time_vs_upstream.py --dust3r ../dust3r --d2viz target/release/d2viz \
      sequence --scene-graph swin-1-noncyclic IMG1 IMG2 IMG3 IMG4
"""

import argparse
import math
import re
import statistics
import subprocess
import sys
import time


def upstream_model(dust3r):
    sys.path.insert(0, dust3r)
    import torch
    from dust3r.model import AsymmetricCroCo3DStereo

    torch.manual_seed(0)
    model = AsymmetricCroCo3DStereo(
        pos_embed="RoPE100", patch_embed_cls="ManyAR_PatchEmbed", img_size=(512, 512), head_type="dpt",
        output_mode="pts3d", depth_mode=("exp", -math.inf, math.inf), conf_mode=("exp", 1, math.inf),
        enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12,
    )
    return model.eval()


def d2viz_seconds(cmd, key):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return float(re.findall(rf"^{key}=([0-9.]+)$", out, re.M)[-1]), out


def d2viz_pair(cmd):
    """Wall and process CPU seconds of `d2viz bench`'s one timed pair."""
    wall, out = d2viz_seconds(cmd, "median_s_per_pair")
    return wall, float(re.search(r"^process CPU time ([0-9.]+) s", out, re.M).group(1))


def report(rows, base):
    """Medians and ratios; a row holds (wall, cpu) pairs or wall times."""
    for what, pick in (("wall", lambda r: r[0] if isinstance(r, tuple) else r), ("CPU", lambda r: r[1] if isinstance(r, tuple) else None)):
        cols = {k: [pick(r) for r in v] for k, v in rows.items()}
        if any(t is None for v in cols.values() for t in v):
            continue
        for name, times in cols.items():
            m = statistics.median(times)
            ratio = f"x {base} {m / statistics.median(cols[base]):.3f}" if name != base else ""
            print(f"{what:<5} {name:<24} median {m:8.3f} s  runs {' '.join(f'{t:.3f}' for t in times)}  {ratio}")


def pair(args):
    import torch

    torch.set_num_threads(args.threads)
    model = upstream_model(args.dust3r)
    g = torch.Generator().manual_seed(1)
    views = [dict(img=torch.rand(1, 3, 384, 512, generator=g) * 2 - 1, true_shape=torch.tensor([[384, 512]]),
                  idx=[i], instance=[str(i)]) for i in range(2)]

    def run(bf16):
        t, c = time.perf_counter(), time.process_time()
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            model(*views)
        return time.perf_counter() - t, time.process_time() - c

    run(False), run(True)  # warm-up
    rows = {k: [] for k in ("upstream f32", "upstream autocast bf16", "d2viz f32", "d2viz bf16")}
    if args.avx2:
        rows["d2viz f32 avx2"] = []
    base = [args.d2viz, "bench", "--arch", "dust3r-512-dpt", "--backend", "cpu", "--pairs", "1", "--threads", str(args.threads)]
    for r in range(args.rounds):
        rows["upstream f32"].append(run(False))
        rows["d2viz f32"].append(d2viz_pair(base))
        rows["upstream autocast bf16"].append(run(True))
        rows["d2viz bf16"].append(d2viz_pair(base + ["--precision", "bf16"]))
        if args.avx2:
            rows["d2viz f32 avx2"].append(d2viz_pair(base + ["--cpu-kernels", "avx2"]))
        print(f"round {r + 1} (wall s / CPU s): " + ", ".join(f"{k} {v[-1][0]:.3f} / {v[-1][1]:.2f}" for k, v in rows.items()), flush=True)
    report({k: rows[k] for k in rows if "f32" in k}, "upstream f32")
    report({k: rows[k] for k in ("upstream autocast bf16", "d2viz bf16")}, "upstream autocast bf16")


def sequence(args):
    import torch

    torch.set_num_threads(args.threads)

    def run():
        from dust3r.cloud_opt import GlobalAlignerMode, global_aligner
        from dust3r.image_pairs import make_pairs
        from dust3r.inference import inference
        from dust3r.utils.image import load_images

        t, c = time.perf_counter(), time.process_time()
        imgs = load_images(args.images, size=512, verbose=False)
        pairs = make_pairs(imgs, scene_graph=args.scene_graph, prefilter=None, symmetrize=True)
        with torch.no_grad():
            output = inference(pairs, model, "cpu", batch_size=1, verbose=False)
        scene = global_aligner(output, device="cpu", mode=GlobalAlignerMode.PointCloudOptimizer, verbose=False)
        scene.compute_global_alignment(init="mst", niter=args.niter, schedule="cosine", lr=0.01)
        return (time.perf_counter() - t, time.process_time() - c), len(pairs)

    cmd = [args.d2viz, "bench", "--reconstruct", "--backend", "cpu", "--threads", str(args.threads),
           "--scene-graph", args.scene_graph, "--niter", str(args.niter), *args.images]
    rows = {"upstream demo path": [], "d2viz f32": [], "d2viz bf16": []}
    if args.no_upstream:
        del rows["upstream demo path"]
    else:
        model = upstream_model(args.dust3r)
    for r in range(args.rounds):
        n = "?"
        if not args.no_upstream:
            t, n = run()
            rows["upstream demo path"].append(t)
        outs = []
        for name, extra in (("d2viz f32", []), ("d2viz bf16", ["--precision", "bf16"])):
            t, out = d2viz_seconds(cmd + extra, "total_s")
            rows[name].append((t, float(re.search(r"^total_cpu_s=([0-9.]+)$", out, re.M).group(1))))
            outs.append(out)
        print(f"round {r + 1} ({len(args.images)} frames, {n} pairs; wall s / CPU s): " + ", ".join(f"{k} {v[-1][0]:.3f} / {v[-1][1]:.2f}" for k, v in rows.items()), flush=True)
    print("d2viz's last runs:\n" + "\n".join(outs))
    report(rows, "upstream demo path" if not args.no_upstream else "d2viz f32")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dust3r", required=True, help="a naver/dust3r checkout (with its croco submodule)")
    p.add_argument("--d2viz", required=True, help="the d2viz binary (a release build)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    sub = p.add_subparsers(dest="mode", required=True)
    sub.add_parser("pair").add_argument("--avx2", action="store_true", help="also d2viz f32 forced to its AVX2 kernels")
    s = sub.add_parser("sequence")
    s.add_argument("--scene-graph", default="swin-1-noncyclic")
    s.add_argument("--niter", type=int, default=300)
    s.add_argument("--no-upstream", action="store_true", help="time d2viz only (a sequence too long for upstream here)")
    s.add_argument("images", nargs="+")
    args = p.parse_args()
    print(f"torch {__import__('torch').__version__}, {args.threads} threads, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    pair(args) if args.mode == "pair" else sequence(args)


if __name__ == "__main__":
    main()
