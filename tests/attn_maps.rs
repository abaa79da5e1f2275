//! What the attention knows (issue 18): received-attention maps, ZeroCo's soft-argmax attention
//! flow and Easi3R's dynamic score, each against a direct computation written out here — plain
//! loops over the kept q/k of the random-weight model_T (full rows, softmax in f64) — and the
//! `infer` / `attn-stats` flags that write and score them.

mod common;
mod compare_common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use d2viz::compare::attn_flow::{FlowOptions, Grid, attention_flow, flow_scores};
use d2viz::compare::received::{mean_map, received, received_scores};
use d2viz::engine::{BackendChoice, Engine, RunOptions};
use d2viz::prediction::{CrossAttention, CrossAttnLayer, Direction, SafetensorsFile};
use d2viz::scene::easi3r::{PairMaps, adaptive_threshold, dynamic_masks, dynamic_scores, multiotsu, upsample_bilinear};
use d2viz::tensor::HostTensor;

const IMAGES: [&str; 3] = ["tests/fixtures/public/images/land_640x480.png", "tests/fixtures/public/images/land_517x389.png", "tests/fixtures/public/images/port_480x640.png"];
/// model_T at 224: 14 × 14 tokens of 16 pixels per view.
const GRID: Grid = Grid { rows: 14, cols: 14, patch: 16 };

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn engine() -> &'static Engine {
    static E: OnceLock<Engine> = OnceLock::new();
    E.get_or_init(|| Engine::load(repo(common::MODEL_T).to_str().unwrap(), BackendChoice::Cpu).unwrap())
}

/// The kept q/k of model_T on images `i`, `j` at 224.
fn run(i: usize, j: usize) -> CrossAttention {
    let opts = RunOptions { size: Some(224), keep_attention: true, progress: None, cancel: None };
    engine().run_pair(&repo(IMAGES[i]), &repo(IMAGES[j]), &opts).unwrap().attention.unwrap()
}

fn fixture() -> &'static CrossAttention {
    static A: OnceLock<CrossAttention> = OnceLock::new();
    A.get_or_init(|| run(0, 1))
}

fn qk(att: &CrossAttention, dir: Direction, layer: usize) -> (&HostTensor, &HostTensor) {
    let l = &att.layers[layer];
    match dir {
        Direction::OneToTwo => (&l.q1, &l.k2),
        Direction::TwoToOne => (&l.q2, &l.k1),
    }
}

fn other(dir: Direction) -> Direction {
    match dir {
        Direction::OneToTwo => Direction::TwoToOne,
        Direction::TwoToOne => Direction::OneToTwo,
    }
}

/// `q·k / √d` of one query over every key, in f64, by a plain loop.
fn logits(att: &CrossAttention, dir: Direction, layer: usize, head: usize, query: usize) -> Vec<f64> {
    let (q, k) = qk(att, dir, layer);
    let c = q.shape[1];
    let d = c / att.heads;
    (0..k.shape[0])
        .map(|j| {
            let mut dot = 0f64;
            for p in head * d..(head + 1) * d {
                dot += q.data[query * c + p] as f64 * k.data[j * c + p] as f64;
            }
            dot / (d as f64).sqrt()
        })
        .collect()
}

fn softmax(v: &[f64], beta: f64) -> Vec<f64> {
    let m = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = v.iter().map(|x| ((x - m) / beta).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|x| x / s).collect()
}

/// `|a − b| ≤ tol · max(1, |b|)`, with the worst element named.
fn assert_close(what: &str, got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let (mut worst, mut at) = (0f64, 0);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let e = (g as f64 - w).abs() / w.abs().max(1.0);
        if e > worst {
            (worst, at) = (e, i);
        }
    }
    assert!(worst <= tol, "{what}: element {at} is {} against {} (error {worst:e} > {tol:e})", got[at], want[at]);
}

#[test]
fn received_maps_are_the_mean_of_the_softmax_rows_over_all_queries() {
    let att = fixture();
    for dir in [Direction::OneToTwo, Direction::TwoToOne] {
        let got = received(att, dir, None).unwrap();
        let (layers, heads, nq, nk) = (att.num_layers(), att.heads, att.num_queries(dir), att.num_keys(dir));
        assert_eq!(got.shape, [layers, heads, nk]);
        let mut want = Vec::new();
        for l in 0..layers {
            for h in 0..heads {
                let mut acc = vec![0f64; nk];
                for q in 0..nq {
                    acc.iter_mut().zip(softmax(&logits(att, dir, l, h, q), 1.0)).for_each(|(a, p)| *a += p / nq as f64);
                }
                want.extend(acc);
            }
        }
        // Values are about 1/196; f32 scores differ from f64 ones by ~1e-7 relative: 1e-5 of a
        // map's total (one) is far above that and far below any real difference.
        assert_close(&format!("received {}", dir.tag()), &got.data, &want, 1e-5);
        // Each map is a mean of distributions: it sums to one.
        for map in got.data.chunks(nk) {
            assert!((map.iter().map(|&v| v as f64).sum::<f64>() - 1.0).abs() < 1e-5);
        }
        // The head mean of layer 2 and the overall mean, as the view overlays them.
        let head_mean: Vec<f64> = (0..nk).map(|k| (0..heads).map(|h| want[(heads + h) * nk + k]).sum::<f64>() / heads as f64).collect();
        assert_close("head mean", &mean_map(&got, Some(1), None).unwrap(), &head_mean, 1e-5);
        let all: Vec<f64> = (0..nk).map(|k| (0..layers * heads).map(|c| want[c * nk + k]).sum::<f64>() / (layers * heads) as f64).collect();
        assert_close("overall mean", &mean_map(&got, None, None).unwrap(), &all, 1e-5);
        assert!(mean_map(&got, Some(layers), None).unwrap_err().to_string().contains("layer 4 out of range"));
        // Easi3R's variant, before the softmax.
        let scores = received_scores(att, dir).unwrap();
        let mut want = Vec::new();
        for l in 0..layers {
            for h in 0..heads {
                let mut acc = vec![0f64; nk];
                for q in 0..nq {
                    acc.iter_mut().zip(logits(att, dir, l, h, q)).for_each(|(a, s)| *a += s / nq as f64);
                }
                want.extend(acc);
            }
        }
        assert_close(&format!("received scores {}", dir.tag()), &scores.data, &want, 1e-5);
    }
}

/// ZeroCo's flow by plain loops: head-mean scores per layer, sink column, reciprocity, layer
/// mean, soft-argmax over key centres.
fn reference_flow(att: &CrossAttention, dir: Direction, opts: &FlowOptions) -> Vec<f64> {
    let (layers, heads) = (att.num_layers(), att.heads);
    let (nq, nk) = (att.num_queries(dir), att.num_keys(dir));
    let map = |d: Direction, l: usize| -> Vec<Vec<f64>> {
        let n = att.num_queries(d);
        let mut m: Vec<Vec<f64>> = (0..n).map(|q| {
            let mut row = vec![0f64; att.num_keys(d)];
            for h in 0..heads {
                row.iter_mut().zip(logits(att, d, l, h, q)).for_each(|(a, s)| *a += s / heads as f64);
            }
            row
        }).collect();
        if opts.sink {
            let min = m.iter().flatten().copied().fold(f64::INFINITY, f64::min);
            m.iter_mut().for_each(|row| row[0] = min);
        }
        m
    };
    let centre = |t: usize| [(t % GRID.cols * 16) as f64 + 7.5, (t / GRID.cols * 16) as f64 + 7.5];
    let soft_argmax = |row: &[f64], q: usize| {
        let w = softmax(row, opts.beta as f64);
        let (x, y) = w.iter().enumerate().fold((0.0, 0.0), |(x, y), (k, w)| (x + w * centre(k)[0], y + w * centre(k)[1]));
        [x - centre(q)[0], y - centre(q)[1]]
    };
    let mut per_layer = Vec::new();
    let mut mean = vec![vec![0f64; nk]; nq];
    for l in 0..layers {
        let mut a = map(dir, l);
        if opts.reciprocity {
            let b = map(other(dir), l);
            for q in 0..nq {
                for k in 0..nk {
                    a[q][k] = (a[q][k] + b[k][q]) / 2.0;
                }
            }
        }
        for q in 0..nq {
            per_layer.extend(soft_argmax(&a[q], q));
            mean[q].iter_mut().zip(&a[q]).for_each(|(m, v)| *m += v / layers as f64);
        }
    }
    for (q, row) in mean.iter().enumerate() {
        per_layer.extend(soft_argmax(row, q));
    }
    per_layer
}

#[test]
fn attention_flow_is_the_soft_argmax_of_the_head_and_layer_means() {
    let att = fixture();
    for (beta, reciprocity, sink) in [(1e-4, false, false), (1e-4, true, true), (0.3, false, true), (0.3, true, false)] {
        let opts = FlowOptions { beta, reciprocity, sink };
        for dir in [Direction::OneToTwo, Direction::TwoToOne] {
            let got = attention_flow(att, dir, GRID, GRID, &opts, None).unwrap();
            assert_eq!(got.shape, [att.num_layers() + 1, 14, 14, 2]);
            // Pixels of a 224-pixel image: f32 carries them to ~1e-5 relative.
            assert_close(&format!("flow {} {opts:?}", dir.tag()), &got.data, &reference_flow(att, dir, &opts), 1e-5);
        }
    }
    // The options change the flow (else the cases above would not test them).
    let plain = attention_flow(att, Direction::OneToTwo, GRID, GRID, &FlowOptions { beta: 0.3, ..Default::default() }, None).unwrap();
    for o in [FlowOptions { beta: 0.3, reciprocity: true, sink: false }, FlowOptions { beta: 0.3, reciprocity: false, sink: true }] {
        let f = attention_flow(att, Direction::OneToTwo, GRID, GRID, &o, None).unwrap();
        assert!(f.data.iter().zip(&plain.data).any(|(a, b)| (a - b).abs() > 0.1), "{o:?} changed nothing");
    }
    let e = attention_flow(att, Direction::OneToTwo, Grid { rows: 7, cols: 14, patch: 16 }, GRID, &FlowOptions::default(), None).unwrap_err().to_string();
    assert!(e.contains("196 queries") && e.contains("7×14"), "{e}");
    let e = attention_flow(att, Direction::OneToTwo, GRID, GRID, &FlowOptions { beta: 0.0, ..Default::default() }, None).unwrap_err().to_string();
    assert!(e.contains("β"), "{e}");
}

#[test]
fn attention_aimed_at_the_true_cell_flows_to_it_and_scores_well() {
    // compare_common's closed-form attention on the synthetic sphere pair: layer 2's heads both
    // aim at the cell of the true correspondence, layer 3's first head at the mirrored column.
    let (_, flows) = compare_common::truth();
    let att = compare_common::attention(&compare_common::AIMS_A, flows);
    let grid = Grid { rows: compare_common::GRID.0, cols: compare_common::GRID.1, patch: compare_common::PATCH };
    let flow = attention_flow(&att, Direction::OneToTwo, grid, grid, &FlowOptions::default(), None).unwrap();
    let f12 = &flows[0];
    let samples: Vec<(usize, [f32; 2])> = (0..grid.tokens())
        .filter_map(|t| {
            let (x, y) = (t % grid.cols * 16 + 8, t / grid.cols * 16 + 8);
            let f = *f12.get(x, y);
            let inside = d2viz::dynamic::map::inside(256, 192, x as f32 + f[0], y as f32 + f[1]);
            (f[0].is_finite() && f[1].is_finite() && inside).then_some((t, f))
        })
        .collect();
    assert!(samples.len() > 100, "{}", samples.len());
    let s = flow_scores(&flow, &samples).unwrap();
    assert_eq!(s.len(), 4, "three layers and the mean");
    // Aimed at the true cell: the flow ends at its centre, within half a cell diagonal (8√2)
    // of the true target, plus the half-pixel between the query's centre and the flow's pixel.
    assert!(s[1].aepe <= 8.0 * 2f64.sqrt() + 0.71, "{:?}", s[1]);
    assert!(s[2].aepe > 2.0 * s[1].aepe, "a mirrored head spoils layer 3: {:?} vs {:?}", s[2], s[1]);
    for x in &s {
        assert!(x.pck[0] <= x.pck[1] && x.pck[1] <= x.pck[2] && x.pck[2] <= 1.0, "{x:?}");
    }
}

fn d2viz(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_d2viz")).args(args).output().unwrap()
}

fn ok(args: &[&str]) {
    let o = d2viz(args);
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

fn fails_with(args: &[&str], needle: &str) {
    let o = d2viz(args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains(needle), "{args:?}: expected `{needle}` in: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn with<'a>(base: &[&'a str], extra: &[&'a str]) -> Vec<&'a str> {
    [base, extra].concat()
}

#[test]
fn infer_writes_received_maps_and_attention_flow_that_agree_with_its_rows() {
    let tmp = tempfile::Builder::new().prefix("d2viz-attn-maps-").tempdir().unwrap();
    let out = tmp.path().join("out.safetensors");
    let (t, a, b) = (repo(common::MODEL_T), repo(IMAGES[0]), repo(IMAGES[1]));
    let base = ["infer", "--model", s(&t), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--out", s(&out)];
    ok(&with(&base, &["--attn-queries1", "all", "--attn-queries2", "all", "--attn-received", "--attn-flow", "--beta", "0.5"]));
    let f = SafetensorsFile::open(&out).unwrap();
    for (key, shape) in [("attn.1to2.received", vec![4, 4, 196]), ("attn.2to1.received", vec![4, 4, 196]), ("attn.1to2.flow", vec![5, 14, 14, 2])] {
        assert_eq!(f.shape(key), Some(shape), "{key}");
    }
    // The received maps are the mean of the rows the same file holds for every query.
    for dir in ["1to2", "2to1"] {
        let rows = f.f32(&format!("attn.{dir}.rows")).unwrap();
        let want: Vec<f64> = rows.data.chunks(196 * 196).flat_map(|lh| (0..196).map(move |k| (0..196).map(|q| lh[q * 196 + k] as f64).sum::<f64>() / 196.0)).collect();
        assert_close(&format!("received {dir} vs rows"), &f.f32(&format!("attn.{dir}.received")).unwrap().data, &want, 1e-5);
    }
    // The flow from the rows: ln(row) is the score up to a per-row constant, which the softmax
    // over the keys cancels, so the head mean of ln(rows) gives the same soft-argmax.
    let rows = f.f32("attn.1to2.rows").unwrap();
    let centre = |t: usize| [(t % 14 * 16) as f64 + 7.5, (t / 14 * 16) as f64 + 7.5];
    let mut want = vec![0f64; 5 * 196 * 2];
    let mut mean = vec![vec![0f64; 196]; 196];
    for l in 0..=4 {
        for q in 0..196 {
            let a: Vec<f64> = if l < 4 {
                (0..196).map(|k| (0..4).map(|h| (rows.data[((l * 4 + h) * 196 + q) * 196 + k] as f64).ln()).sum::<f64>() / 4.0).collect()
            } else {
                mean[q].clone()
            };
            if l < 4 {
                mean[q].iter_mut().zip(&a).for_each(|(m, v)| *m += v / 4.0);
            }
            let w = softmax(&a, 0.5);
            for c in 0..2 {
                want[(l * 196 + q) * 2 + c] = w.iter().enumerate().map(|(k, w)| w * centre(k)[c]).sum::<f64>() - centre(q)[c];
            }
        }
    }
    // ln of f32 probabilities carries ~1e-7 absolute error into the scores; over β = 0.5 and
    // centres up to 224 pixels apart that is a few 1e-5 pixels.
    let got = f.f32("attn.1to2.flow").unwrap();
    let worst = got.data.iter().zip(&want).map(|(&g, &w)| (g as f64 - w).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-4, "flow vs rows: {worst}");
    fails_with(&with(&base, &["--attn-flow", "--beta", "0"]), "--beta");
    fails_with(&with(&base, &["--beta", "0.1"]), "--attn-flow");
    fails_with(&with(&base, &["--sink"]), "--attn-flow");
}

#[test]
fn attn_stats_scores_the_attention_flow_per_layer() {
    let tmp = tempfile::Builder::new().prefix("d2viz-attn-flow-stats-").tempdir().unwrap();
    let gt = repo("assets/synthetic/sphere_a/gt.safetensors");
    let (a, b) = (repo("assets/synthetic/sphere_a/image1.png"), repo("assets/synthetic/sphere_a/image2.png"));
    let t = repo(common::MODEL_T);
    let out = tmp.path().join("flow.json");
    let base = ["attn-stats", "--model", s(&t), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--gt", s(&gt), "--queries", "40", "--out", s(&out)];
    ok(&with(&base, &["--flow", "--sink"]));
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for d in j["directions"].as_array().unwrap() {
        let f = &d["flow"];
        assert_eq!((f["queries"].as_u64(), f["sink"].as_bool(), f["reciprocity"].as_bool()), (Some(40), Some(true), Some(false)), "{f}");
        let aepe = f["aepe"].as_array().unwrap();
        assert_eq!(aepe.len(), 5, "four layers and the mean");
        assert!(aepe.iter().all(|v| v.as_f64().unwrap() >= 0.0));
        for k in ["pck_1", "pck_3", "pck_5"] {
            for v in f[k].as_array().unwrap() {
                // A count out of 40 queries.
                let n = v.as_f64().unwrap() * 40.0;
                assert!((n - n.round()).abs() < 1e-6 && (0.0..=40.0).contains(&n), "{k}: {v}");
            }
        }
        let best = f["best_layer"].as_u64().unwrap() as usize;
        let min = aepe[..4].iter().map(|v| v.as_f64().unwrap()).fold(f64::INFINITY, f64::min);
        assert_eq!(aepe[best - 1].as_f64().unwrap(), min);
        // The pointmap flow of this pass is flow_21; 1to2's needs the swapped pass.
        assert_eq!(f["pointmap_epe"].is_f64(), d["direction"] == "2to1", "{f}");
    }
    let pred = tmp.path().join("p.safetensors");
    fails_with(&["attn-stats", "--pred", s(&pred), "--gt", s(&gt), "--flow", "--out", s(&out)], "--model");
}

// ---- Easi3R ----

/// Easi3R's score by direct loops over the pairs' q/k (the module doc's steps, in order).
fn reference_scores(frames: usize, pairs: &[(usize, usize, &CrossAttention)], grid: (usize, usize)) -> Vec<Vec<f64>> {
    let n = grid.0 * grid.1;
    // Per frame and branch: the pair maps [channel][token].
    let mut maps: [Vec<Vec<Vec<Vec<f64>>>>; 2] = [vec![Vec::new(); frames], vec![Vec::new(); frames]];
    for &(i, j, att) in pairs {
        for (b, dir, frame) in [(0, Direction::OneToTwo, j), (1, Direction::TwoToOne, i)] {
            let mut m = Vec::new();
            for l in 0..att.num_layers() {
                for h in 0..att.heads {
                    let mut acc = vec![0f64; n];
                    let nq = att.num_queries(dir);
                    for q in 0..nq {
                        acc.iter_mut().zip(logits(att, dir, l, h, q)).for_each(|(a, s)| *a += s / nq as f64);
                    }
                    acc[0] = (acc[1] + acc[grid.1]) / 2.0;
                    m.push(acc);
                }
            }
            maps[b][frame].push(m);
        }
    }
    let c = maps[0][0][0].len();
    // [branch][mu, sigma][frame][channel][token]
    let stats = |b: usize| {
        let (mut mu, mut sd) = (Vec::new(), Vec::new());
        for frame in &maps[b] {
            let k = frame.len() as f64;
            let m: Vec<Vec<f64>> = (0..c).map(|ch| (0..n).map(|t| frame.iter().map(|p| p[ch][t]).sum::<f64>() / k).collect()).collect();
            let s: Vec<Vec<f64>> = (0..c).map(|ch| (0..n).map(|t| (frame.iter().map(|p| (p[ch][t] - m[ch][t]).powi(2)).sum::<f64>() / (k - 1.0)).sqrt()).collect()).collect();
            mu.push(m);
            sd.push(s);
        }
        (mu, sd)
    };
    let fuse = |x: &Vec<Vec<Vec<f64>>>| -> Vec<Vec<f64>> {
        let lo = x.iter().flatten().flatten().copied().fold(f64::INFINITY, f64::min);
        let hi = x.iter().flatten().flatten().copied().fold(f64::NEG_INFINITY, f64::max);
        let y: Vec<Vec<f64>> = x.iter().map(|fr| (0..n).map(|t| fr.iter().map(|ch| (ch[t] - lo) / (hi - lo + 1e-6)).sum::<f64>() / c as f64).collect()).collect();
        let lo = y.iter().flatten().copied().fold(f64::INFINITY, f64::min);
        let hi = y.iter().flatten().copied().fold(f64::NEG_INFINITY, f64::max);
        y.iter().map(|fr| fr.iter().map(|v| (v - lo) / (hi - lo + 1e-6)).collect()).collect()
    };
    let (mr, sr) = stats(0);
    let (ms, ss) = stats(1);
    let (mr, sr, ms, ss) = (fuse(&mr), fuse(&sr), fuse(&ms), fuse(&ss));
    (0..frames)
        .map(|f| {
            let s: Vec<f64> = (0..n).map(|t| (1.0 - mr[f][t]) * sr[f][t] * ms[f][t] * (1.0 - ss[f][t])).collect();
            let lo = s.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            s.iter().map(|v| (v - lo) / (hi - lo + 1e-6)).collect()
        })
        .collect()
}

#[test]
fn easi3r_score_and_masks_of_model_t_on_three_frames_match_a_direct_computation() {
    // Every ordered pair of three frames: each frame is twice view 1 and twice view 2.
    let order = [(0, 1), (1, 0), (0, 2), (2, 0), (1, 2), (2, 1)];
    let atts: Vec<CrossAttention> = order.iter().map(|&(i, j)| run(i, j)).collect();
    let pairs: Vec<PairMaps> = order.iter().zip(&atts).map(|(&(i, j), a)| PairMaps::from_attention(i, j, a).unwrap()).collect();
    let got = dynamic_scores(3, (14, 14), &pairs).unwrap();
    let with: Vec<(usize, usize, &CrossAttention)> = order.iter().zip(&atts).map(|(&(i, j), a)| (i, j, a)).collect();
    let want = reference_scores(3, &with, (14, 14));
    for (f, (g, w)) in got.score.iter().zip(&want).enumerate() {
        // Scores in [0, 1] after four min-max normalisations of f64 sums of f32 scores.
        assert_close(&format!("score of frame {f}"), g, w, 1e-5);
    }
    // The masks: the reference score upsampled here by torch's bilinear rule, cut at the
    // module's threshold (checked against a direct multi-Otsu below).
    let (masks, cut) = dynamic_masks(&got, 224, 224).unwrap();
    let up = |m: &[f64], x: usize, y: usize| {
        let src = |d: usize| ((d as f64 + 0.5) * 14.0 / 224.0 - 0.5).max(0.0);
        let (sx, sy) = (src(x), src(y));
        let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(13), (y0 + 1).min(13));
        let (lx, ly) = (sx - x0 as f64, sy - y0 as f64);
        let v = |r: usize, c: usize| m[r * 14 + c];
        (v(y0, x0) * (1.0 - lx) + v(y0, x1) * lx) * (1.0 - ly) + (v(y1, x0) * (1.0 - lx) + v(y1, x1) * lx) * ly
    };
    let mut dynamic = 0;
    for f in 0..3 {
        for y in 0..224 {
            for x in 0..224 {
                let v = up(&want[f], x, y);
                // Pixels within the score's tolerance of the cut may fall either way.
                if (v - cut as f64).abs() > 1e-5 {
                    assert_eq!(*masks[f].get(x, y), v > cut as f64, "frame {f} pixel ({x}, {y}): {v} vs cut {cut}");
                }
                dynamic += *masks[f].get(x, y) as usize;
            }
        }
    }
    assert!(dynamic > 0 && dynamic < 3 * 224 * 224, "{dynamic} dynamic pixels");
    // Two pairs per frame and side are needed for the spread.
    let e = dynamic_scores(3, (14, 14), &pairs[..4]).unwrap_err().to_string();
    assert!(e.contains("frame 1 is view 2") && e.contains("in 1 pair(s)") && e.contains("at least 2"), "{e}");
}

/// Between-class variance of a split of the histogram, summed directly over the bins.
fn between_class(hist: &[f64], cuts: &[usize]) -> f64 {
    let total: f64 = hist.iter().sum();
    let mut bounds = vec![0];
    bounds.extend(cuts.iter().map(|c| c + 1));
    bounds.push(hist.len());
    let mean: f64 = hist.iter().enumerate().map(|(i, h)| i as f64 * h).sum::<f64>() / total;
    bounds
        .windows(2)
        .map(|w| {
            let p: f64 = hist[w[0]..w[1]].iter().sum::<f64>() / total;
            let m: f64 = if p > 0.0 { (w[0]..w[1]).map(|i| i as f64 * hist[i]).sum::<f64>() / total / p } else { mean };
            p * (m - mean).powi(2)
        })
        .sum()
}

#[test]
fn multiotsu_maximises_the_between_class_variance_and_the_adaptive_cut_separates_clusters() {
    // Three clusters (low, middle, high) of unequal sizes with a deterministic spread.
    let mut values = Vec::new();
    for (centre, count) in [(0.1f32, 3000), (0.45, 1500), (0.9, 500)] {
        values.extend((0..count).map(|i| centre + 0.05 * (((i * 7919) % 1000) as f32 / 1000.0 - 0.5)));
    }
    let (lo, hi) = (values.iter().copied().fold(f32::INFINITY, f32::min), values.iter().copied().fold(f32::NEG_INFINITY, f32::max));
    let width = (hi - lo) as f64 / 256.0;
    let mut hist = vec![0f64; 256];
    for &v in &values {
        hist[(((v - lo) as f64 / width) as usize).min(255)] += 1.0;
    }
    let centre = |b: usize| lo as f64 + (b as f64 + 0.5) * width;
    for classes in [2, 3] {
        let got = multiotsu(&values, classes).unwrap();
        // Brute force over every split.
        let mut best = (f64::NEG_INFINITY, vec![]);
        if classes == 2 {
            for a in 0..255 {
                let v = between_class(&hist, &[a]);
                if v > best.0 {
                    best = (v, vec![a]);
                }
            }
        } else {
            for a in 0..254 {
                for b in a + 1..255 {
                    let v = between_class(&hist, &[a, b]);
                    if v > best.0 {
                        best = (v, vec![a, b]);
                    }
                }
            }
        }
        let want: Vec<f64> = best.1.iter().map(|&b| centre(b)).collect();
        assert_close(&format!("{classes} classes"), &got, &want, 1e-6);
    }
    // Three clusters: the adaptive cut (a pixel is dynamic above it) keeps the high one only.
    let cut = adaptive_threshold(&values).unwrap();
    assert_eq!(values.iter().filter(|&&v| v > cut).count(), 500, "cut {cut}");
    assert!(adaptive_threshold(&[0.5; 10]).is_none(), "a constant has no cut");
}

// ---- the test generator: attention that carries a moving object ----

/// q/k of one branch whose mean score over the queries is `target[t]` on key token `t`
/// (d = 2 per head, two layers of two heads with different gains): every query is
/// `(√2·g, ±e)` with the signs in pairs, every key `(target[t], z_t)`, so single rows differ
/// while their mean is exact.
fn branch(target: &[f64], queries: usize, seed: usize) -> (HostTensor, HostTensor) {
    assert!(queries.is_multiple_of(2), "the signs pair up");
    let heads = 2;
    let gains = [1.0, 0.7];
    let mut q = Vec::new();
    for t in 0..queries {
        for g in gains.iter().take(heads) {
            let sign = if t % 2 == 0 { 1.0 } else { -1.0 };
            q.extend([(2f64.sqrt() * g) as f32, (sign * 0.8 * (1.0 + (t / 2 % 3) as f64)) as f32]);
        }
    }
    let mut k = Vec::new();
    for (t, &v) in target.iter().enumerate() {
        for h in 0..heads {
            k.extend([v as f32, (((t * 31 + seed * 17 + h * 5) % 13) as f64 / 13.0) as f32]);
        }
    }
    (HostTensor::new(vec![queries, heads * 2], q).unwrap(), HostTensor::new(vec![target.len(), heads * 2], k).unwrap())
}

#[test]
fn easi3r_masks_find_the_moving_sphere_of_a_synthetic_sequence() {
    use d2viz::scene::synthetic::{SceneSpec, generate};
    let (w, h, p) = (256usize, 192usize, 16usize);
    let (rows, cols) = (h / p, w / p);
    let scene = generate(&SceneSpec::moving(6, w, h));
    let frames = scene.dynamic.len();
    // Per frame and token: the fraction of its pixels that see the sphere.
    let coverage: Vec<Vec<f64>> = scene
        .dynamic
        .iter()
        .map(|m| (0..rows * cols).map(|t| {
            let (r, c) = (t / cols, t % cols);
            (0..p * p).filter(|i| *m.get(c * p + i % p, r * p + i / p)).count() as f64 / (p * p) as f64
        }).collect())
        .collect();
    assert!(coverage.iter().all(|c| c.iter().filter(|&&v| v > 0.0).count() >= 9), "the sphere is in every frame");
    let noise = |t: usize, s: usize| (((t * 7 + s * 13) % 11) as f64 / 11.0 - 0.5) * 0.04;
    // The pattern Easi3R's score looks for: the reference branch attends less to a moving
    // region, by an amount that changes from pair to pair; the source branch attends to it more
    // and steadily, while its attention on the static background varies from pair to pair.
    let mut pairs = Vec::new();
    let mut atts = Vec::new();
    for i in 0..frames {
        for j in 0..frames {
            if i == j {
                continue;
            }
            let swing = 0.5 + ((i * 5 + j * 3) % 7) as f64 / 7.0;
            let reference: Vec<f64> = (0..rows * cols).map(|t| 1.0 - coverage[j][t] * swing + noise(t, i * frames + j)).collect();
            let source: Vec<f64> = (0..rows * cols).map(|t| 0.2 + coverage[i][t] + (1.0 - coverage[i][t]) * 2.0 * noise(t, j * frames + i)).collect();
            let (q1, k2) = branch(&reference, rows * cols, i * frames + j);
            let (q2, k1) = branch(&source, rows * cols, j * frames + i);
            let layer = CrossAttnLayer { q1, k2, q2, k1 };
            atts.push(CrossAttention { heads: 2, layers: vec![layer.clone(), layer] });
            pairs.push((i, j));
        }
    }
    let maps: Vec<PairMaps> = pairs.iter().zip(&atts).map(|(&(i, j), a)| PairMaps::from_attention(i, j, a).unwrap()).collect();
    let scores = dynamic_scores(frames, (rows, cols), &maps).unwrap();
    let (masks, _) = dynamic_masks(&scores, w, h).unwrap();
    for (f, (m, truth)) in masks.iter().zip(&scene.dynamic).enumerate() {
        let iou = m.iou(truth).unwrap();
        eprintln!("frame {f}: IoU {iou:.3}, {} vs {} pixels", m.count(), truth.count());
        assert!(iou >= 0.8, "frame {f}: IoU {iou:.3}");
    }
    // Easi3R's k-means refinement on encoder-like features: a token's feature mixes an
    // "object" and a "background" direction by its coverage, plus a per-token texture.
    let features: Vec<HostTensor> = coverage
        .iter()
        .map(|cov| {
            let data = cov.iter().enumerate().flat_map(|(t, &c)| [c as f32, (1.0 - c) as f32, 0.05 * ((t * 7 % 5) as f32), 0.05 * ((t * 3 % 7) as f32)]).collect();
            HostTensor::new(vec![rows * cols, 4], data).unwrap()
        })
        .collect();
    let (refined, labels) = d2viz::scene::easi3r::refine_kmeans(&scores, &features, 16, 42).unwrap();
    assert!(labels.iter().flatten().all(|&l| l < 16));
    // Each token's refined score: its cluster's mean score, min-max normalised per frame.
    let k = 16;
    let (mut sum, mut count) = (vec![0f64; k], vec![0f64; k]);
    for (f, frame) in labels.iter().enumerate() {
        for (t, &l) in frame.iter().enumerate() {
            sum[l] += scores.score[f][t] as f64;
            count[l] += 1.0;
        }
    }
    for (f, frame) in labels.iter().enumerate() {
        let means: Vec<f64> = frame.iter().map(|&l| sum[l] / count[l]).collect();
        let (lo, hi) = (means.iter().copied().fold(f64::INFINITY, f64::min), means.iter().copied().fold(f64::NEG_INFINITY, f64::max));
        let want: Vec<f64> = means.iter().map(|m| (m - lo) / (hi - lo + 1e-6)).collect();
        assert_close(&format!("refined score of frame {f}"), &refined.score[f], &want, 1e-6);
    }
    // Clusters follow the features: no cluster holds both a token fully on the sphere and one
    // fully off it.
    for l in 0..k {
        let covs: Vec<f64> = labels.iter().zip(&coverage).flat_map(|(fr, cov)| fr.iter().zip(cov).filter(|(x, _)| **x == l).map(|(_, &c)| c)).collect();
        assert!(!(covs.contains(&1.0) && covs.contains(&0.0)), "cluster {l} mixes object and background");
    }
    let (masks, _) = dynamic_masks(&refined, w, h).unwrap();
    for (f, (m, truth)) in masks.iter().zip(&scene.dynamic).enumerate() {
        let iou = m.iou(truth).unwrap();
        eprintln!("refined, frame {f}: IoU {iou:.3}");
        assert!(iou >= 0.8, "refined, frame {f}: IoU {iou:.3}");
    }
    let e = d2viz::scene::easi3r::refine_kmeans(&scores, &features[..2], 16, 42).unwrap_err().to_string();
    assert!(e.contains("2 feature maps for 6 frames"), "{e}");
}

#[test]
fn mask_iou_is_per_frame_and_over_all_pixels_together() {
    use d2viz::dynamic::map::Mask;
    use d2viz::scene::easi3r::{agreement, mask_iou};
    let m = |set: &[usize]| Mask::from_fn(4, 2, |x, y| set.contains(&(y * 4 + x)));
    // Frame 0: 1 shared of 3; frame 1: 2 of 2; frame 2: both empty.
    let a = [m(&[0, 1]), m(&[5, 6]), m(&[])];
    let b = [m(&[1, 2]), m(&[5, 6]), m(&[])];
    let r = mask_iou(&a, &b).unwrap();
    assert_eq!(r.frames, [1.0 / 3.0, 1.0, 1.0]);
    assert_eq!(r.all, 3.0 / 5.0, "3 shared of 5 set anywhere");
    assert!(mask_iou(&a, &b[..2]).unwrap_err().to_string().contains("3 frames against 2"));
    let e = mask_iou(&a[..1], &[Mask::filled(3, 2, false)]).unwrap_err().to_string();
    assert!(e.contains("frame 0") && e.contains("4×2 and 3×2"), "{e}");
    let g = agreement(&a, Some(&b), None).unwrap();
    assert_eq!((g.attn_flow, g.attn_truth, g.flow_truth), (Some(r), None, None));
}

#[test]
fn upsampling_is_torch_bilinear_without_aligned_corners() {
    // A ramp over the columns comes out as the source coordinate (x + ½)·in/out − ½, clamped
    // to the first and last cell; a constant stays constant.
    let (rows, cols, w, h) = (3, 4, 64, 24);
    let ramp: Vec<f32> = (0..rows * cols).map(|t| (t % cols) as f32).collect();
    let up = upsample_bilinear(&ramp, (rows, cols), w, h).unwrap();
    for y in 0..h {
        for x in 0..w {
            let want = ((x as f32 + 0.5) * cols as f32 / w as f32 - 0.5).clamp(0.0, (cols - 1) as f32);
            assert!((up[y * w + x] - want).abs() < 1e-6, "({x}, {y}): {} vs {want}", up[y * w + x]);
        }
    }
    assert!(upsample_bilinear(&[0.25; 12], (rows, cols), w, h).unwrap().iter().all(|&v| (v - 0.25).abs() < 1e-7));
    assert!(upsample_bilinear(&[0.0; 5], (rows, cols), w, h).unwrap_err().to_string().contains("5 values"));
}

#[test]
fn reconstruct_writes_easi3r_masks_and_scores_when_asked() {
    let tmp = tempfile::Builder::new().prefix("d2viz-attn-dynamic-").tempdir().unwrap();
    let out = tmp.path().join("out");
    let t = repo(common::MODEL_T);
    let imgs: Vec<PathBuf> = IMAGES.iter().map(|p| repo(p)).collect();
    let base = ["reconstruct", "--model", s(&t), s(&imgs[0]), s(&imgs[1]), s(&imgs[2]), "--size", "224", "--backend", "cpu", "--niter", "5", "--out", s(&out)];
    ok(&with(&base, &["--attn-dynamic"]));
    let names: Vec<String> = d2viz::scene::export::read_scene(&out.join("scene.safetensors")).unwrap().frames.iter().map(|f| f.name.clone()).collect();
    for n in &names {
        assert!(out.join(format!("dyn_attn/{n}.png")).is_file(), "{n}");
    }
    let manifest = std::fs::read_to_string(out.join(d2viz::scene::export::MANIFEST)).unwrap();
    assert!(manifest.contains("dyn_attn/"), "{manifest}");
    let f = SafetensorsFile::open(&out.join("scene.safetensors")).unwrap();
    assert_eq!(f.shape("dyn_attn"), Some(vec![3, 224, 224]));
    assert_eq!(f.shape("dyn_attn.threshold"), Some(vec![1]));
    // The scores are those of the same six pairs run one by one, exactly: the pipeline's
    // encode-once path computes the same attention.
    let order = [(0, 1), (1, 0), (0, 2), (2, 0), (1, 2), (2, 1)];
    let pairs: Vec<PairMaps> = order.iter().map(|&(i, j)| PairMaps::from_attention(i, j, &run(i, j)).unwrap()).collect();
    let want = dynamic_scores(3, (14, 14), &pairs).unwrap();
    let got = f.f32("dyn_attn.score").unwrap();
    assert_eq!(got.shape, [3, 14, 14]);
    assert_eq!(got.data, want.score.concat());
    let (masks, cut) = dynamic_masks(&want, 224, 224).unwrap();
    assert_eq!(f.f32("dyn_attn.threshold").unwrap().data, [cut]);
    assert_eq!(f.f32("dyn_attn").unwrap().data, masks.iter().flat_map(|m| m.data.iter().map(|&b| b as u8 as f32)).collect::<Vec<_>>());
    // The scene file keeps everything else.
    assert!(f.shape("cam2world").is_some() && f.shape("depth").is_some());
    // With Easi3R's k-means refinement (64 clusters, seed 42 in reconstruct) on the frames'
    // encoder tokens.
    let out_k = tmp.path().join("kmeans");
    let base_k = ["reconstruct", "--model", s(&t), s(&imgs[0]), s(&imgs[1]), s(&imgs[2]), "--size", "224", "--backend", "cpu", "--niter", "5", "--out", s(&out_k)];
    ok(&with(&base_k, &["--attn-dynamic", "--attn-kmeans"]));
    let features: Vec<HostTensor> = imgs.iter().map(|p| engine().encode(&[&d2viz::preprocess::load_image(p, 224).unwrap().tensor()], None).unwrap().remove(0)).collect();
    let (refined, _) = d2viz::scene::easi3r::refine_kmeans(&want, &features, 64, 42).unwrap();
    let got = SafetensorsFile::open(&out_k.join("scene.safetensors")).unwrap().f32("dyn_attn.score").unwrap();
    assert_eq!(got.data, refined.score.concat());
    assert_ne!(got.data, want.score.concat(), "the refinement changed nothing");
    fails_with(&with(&base_k, &["--attn-kmeans"]), "--attn-dynamic");

    // The scene folder opens with them, and with true masks from its `dyn_gt/` (at twice the
    // frames' size: brought down as `infer` prepares images, nearest, so exactly the left half).
    let dyn_dir = out.join("dyn_gt");
    std::fs::create_dir_all(&dyn_dir).unwrap();
    let left = |w: usize| d2viz::dynamic::map::Mask::from_fn(w, w, |x, _| x < w / 2);
    for f in 0..3 {
        d2viz::dynamic::formats::write_mask_png(&dyn_dir.join(format!("{f:04}.png")), &left(448)).unwrap();
    }
    let data = d2viz::scene::sequence_data::SequenceData::open_dir(&out).unwrap();
    let attn = data.attn_dynamic.as_ref().expect("Easi3R's masks read back");
    assert_eq!((attn.grid, &attn.score, &attn.masks, attn.threshold), ((14, 14), &want.score, &masks, cut));
    assert_eq!(data.truth_dynamic.as_deref(), Some(&[left(224), left(224), left(224)][..]));
    let agree = data.mask_agreement.as_ref().unwrap();
    let flow = data.scene.dynamic.as_ref().expect("the pointmap-flow masks");
    let iou = |a: &d2viz::dynamic::map::Mask, b: &d2viz::dynamic::map::Mask| {
        let (i, u) = a.data.iter().zip(&b.data).fold((0, 0), |(i, u), (&x, &y)| (i + (x && y) as usize, u + (x || y) as usize));
        if u == 0 { 1.0 } else { i as f64 / u as f64 }
    };
    for f in 0..3 {
        assert_eq!(agree.attn_flow.as_ref().unwrap().frames[f], iou(&masks[f], &flow[f]));
        assert_eq!(agree.attn_truth.as_ref().unwrap().frames[f], iou(&masks[f], &left(224)));
        assert_eq!(agree.flow_truth.as_ref().unwrap().frames[f], iou(&flow[f], &left(224)));
    }
    // `snapshot --scene --view attn-masks` draws them (a frame's two tiles: not one colour).
    let snap = tmp.path().join("snap");
    ok(&["snapshot", "--scene", s(&out), "--view", "attn-masks", "--render-size", "480x300", "--out", s(&snap)]);
    let png = image::open(snap.join("attn-masks.png")).unwrap().to_rgb8();
    assert_eq!(png.dimensions(), (480, 300));
    let c = d2viz::app::view_attn_masks::ATTN_COLOR;
    let attn_drawn = png.pixels().any(|p| (0..3).all(|k| (p.0[k] as i32 - [c.r(), c.g(), c.b()][k] as i32).abs() <= 12));
    assert!(masks.iter().any(|m| m.count() > 0), "Easi3R found something dynamic");
    assert!(attn_drawn, "Easi3R's masks are not drawn");
    std::fs::remove_file(dyn_dir.join("0002.png")).unwrap();
    let e = d2viz::scene::sequence_data::SequenceData::open_dir(&out).err().unwrap().to_string();
    assert!(e.contains("2 mask PNGs for 3 frames"), "{e}");

    // The app's sequence run with the option computes the same scores (and none without it).
    use d2viz::app::controller::{Controller, Job, Outcome};
    let w = Controller::spawn(|| {});
    let model = d2viz::pair::ModelKey { spec: t.display().to_string(), backend: BackendChoice::Cpu, size: Some(224) };
    for on in [true, false] {
        w.submit(Job::Sequence { model: model.clone(), images: imgs.clone(), graph: d2viz::scene::SceneGraph::Complete, attn_dynamic: on });
        let Outcome::Sequence(d) = w.recv().unwrap().outcome else { panic!("expected a sequence") };
        match (on, &d.attn_dynamic) {
            (true, Some(a)) => assert_eq!((&a.score, a.threshold), (&want.score, cut)),
            (false, None) => {}
            (_, a) => panic!("with the option {on}: Easi3R masks {}", a.is_some()),
        }
        assert_eq!(d.mask_agreement.is_some(), on);
    }
    // Two frames cannot have them: the run says so and goes on.
    w.submit(Job::Sequence { model, images: imgs[..2].to_vec(), graph: d2viz::scene::SceneGraph::Complete, attn_dynamic: true });
    let Outcome::Sequence(d) = w.recv().unwrap().outcome else { panic!("expected a sequence") };
    assert!(d.attn_dynamic.is_none() && d.notes.iter().any(|n| n.starts_with("no Easi3R masks") && n.contains("at least 2")), "{:?}", d.notes);
    // Two frames: each is in one pair per side, refused before the network runs.
    let two = ["reconstruct", "--model", s(&t), s(&imgs[0]), s(&imgs[1]), "--size", "224", "--backend", "cpu", "--attn-dynamic", "--out", s(&out)];
    fails_with(&two, "--attn-dynamic");
    fails_with(&two, "at least 2");
}
