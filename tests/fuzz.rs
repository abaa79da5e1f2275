//! A short fuzzing pass over every file reader (see `d2viz::fuzz`): no input may panic or make
//! the reader hold more heap than its bound for the input's length.
//!
//! `cargo test --test fuzz` runs each target for a few seconds. The long run, whose figures
//! the README reports: `D2VIZ_FUZZ_EXECS=1000000 cargo test --release --test fuzz -- --nocapture
//! --test-threads 1` (`D2VIZ_FUZZ_SEED` picks another random sequence). Failing inputs are
//! written to `target/tmp/fuzz-crashes/` (`d2viz::fuzz::execute` runs one again).

use std::path::Path;
use std::time::Duration;

use d2viz::fuzz::{self, FailureKind, Options};

#[global_allocator]
static ALLOC: fuzz::CountingAlloc = fuzz::CountingAlloc;

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().and_then(|v| v.parse().ok())
}

fn fuzz_target(name: &str) {
    assert!(fuzz::is_counting(), "the counting allocator is this binary's allocator");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let targets = fuzz::targets(root);
    let target = targets.iter().find(|t| t.name == name).expect("target");
    assert!(!target.seeds.is_empty(), "{name}: no seeds");
    let long = env_u64("D2VIZ_FUZZ_EXECS");
    let opts = Options {
        execs: long.unwrap_or(u64::MAX),
        seed: env_u64("D2VIZ_FUZZ_SEED").unwrap_or(1),
        // the short pass: a few seconds per target in a debug build
        time_limit: if long.is_some() { None } else { Some(Duration::from_secs(3)) },
        crash_dir: Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-crashes"),
        // the slowest reader takes milliseconds on these inputs
        hang: Duration::from_secs(20),
    };
    let report = fuzz::run(target, &opts);
    eprintln!("{report}");
    for f in &report.failures {
        let what = match &f.kind {
            FailureKind::Panic(msg) => format!("panicked: {msg}"),
            FailureKind::Memory { peak, bound } => format!("held {peak} bytes of heap, bound {bound}"),
        };
        eprintln!("  {name}: a {}-byte input {what} (saved as {:?})", f.len, f.saved);
    }
    assert!(report.failures.is_empty(), "{name}: {} failing inputs (see above)", report.failures.len());
    // the pass did reach past the seeds
    assert!(report.execs > target.seeds.len() as u64 && report.outcomes >= 2, "{report}");
}

#[test]
fn pth() {
    fuzz_target("pth");
}

#[test]
fn pickle() {
    fuzz_target("pickle");
}

#[test]
fn hub() {
    fuzz_target("hub");
}

#[test]
fn image() {
    fuzz_target("image");
}

#[test]
fn prediction() {
    fuzz_target("prediction");
}

#[test]
fn sintel() {
    fuzz_target("sintel");
}
