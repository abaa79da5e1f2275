//! `d2viz bench --align`: the global alignment timed on the synthetic scene (`synthetic`): frames
//! at 512×384 (the network's resolution), complete graph, upstream's schedule. Prints the
//! initialisation time, iterations per second and the total, then `align_total_s=<seconds>`.

use std::fmt::Write as _;
use std::time::Instant;

use super::align::{AlignOptions, Aligner};
use super::graph::SceneGraph;
use super::optimize::OptimOptions;
use super::synthetic::{Imperfections, SceneSpec, generate};
use crate::error::{Error, Result};

pub fn bench_align(views: usize, width: usize, height: usize, niter: usize) -> Result<String> {
    if views < 2 || niter == 0 || width == 0 || height == 0 {
        return Err(Error::invalid("--views must be at least 2, --niter at least 1 and the size positive"));
    }
    let mut out = String::new();
    let t = Instant::now();
    let truth = generate(&SceneSpec::still(views, width, height));
    let pairs = truth.predict(&SceneGraph::Complete.pairs(views)?, &Imperfections::default());
    let _ = writeln!(
        out,
        "synthetic scene: {views} frames of {width}×{height}, complete graph ({} pairs), {} threads (made in {:.2} s)",
        pairs.pairs.len(),
        rayon::current_num_threads(),
        t.elapsed().as_secs_f64()
    );
    let opts = AlignOptions { optim: OptimOptions { niter, ..Default::default() }, ..Default::default() };
    let t = Instant::now();
    let mut al = Aligner::new(&pairs, None, &opts)?;
    let init_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let losses = al.run(|_| {}, None)?;
    let iter_s = t.elapsed().as_secs_f64();
    let errors = truth.errors(&al.scene());
    let _ = writeln!(out, "init (spanning tree, Umeyama, PnP): {init_s:.3} s");
    let _ = writeln!(out, "{niter} iterations: {iter_s:.3} s ({:.1} it/s, {:.1} ms each)", niter as f64 / iter_s, 1e3 * iter_s / niter as f64);
    let _ = writeln!(out, "loss {:.6} → {:.6}; {errors}", losses[0], al.loss());
    let _ = writeln!(out, "total (init + iterations): {:.3} s", init_s + iter_s);
    let _ = writeln!(out, "align_total_s={:.3}", init_s + iter_s);
    Ok(out)
}
