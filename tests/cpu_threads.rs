//! The CPU backend's threads: results do not depend on the thread count (every output element
//! is computed by one thread in a fixed order), `threads` is honoured, and the per-op profile
//! `bench` prints covers every stage with a thread balance within the pool's size.

mod common;

use d2viz::backend::cpu::CpuOptions;
use d2viz::engine::{BackendChoice, Engine};
use d2viz::model::ForwardOptions;
use d2viz::prediction::SafetensorsFile;

fn engine(threads: usize) -> Engine {
    let opts = CpuOptions { threads: Some(threads), ..Default::default() };
    Engine::load_with(common::repo(common::MODEL_L).to_str().expect("path"), BackendChoice::Cpu, &opts).expect("load")
}

#[test]
fn one_and_three_threads_give_the_same_bits_and_a_profile_per_stage() {
    let f = SafetensorsFile::open(&common::unpacked("public/fixture_L_A")).expect("fixture");
    let (img1, img2) = (f.f32("view1.img").expect("img"), f.f32("view2.img").expect("img"));
    let opts = ForwardOptions { time_stages: true, ..Default::default() };
    let mut raws = Vec::new();
    for threads in [1, 3] {
        let e = engine(threads);
        assert!(e.description().contains(&format!("{threads} threads")), "{}", e.description());
        let cpu = e.cpu_backend().expect("cpu backend");
        cpu.set_profiling(true);
        let out = e.forward(&img1, &img2, &opts).expect("forward");
        let stages = cpu.take_profile();
        cpu.set_profiling(false);
        assert_eq!(stages.len(), out.stage_seconds.len(), "one profiled stage per timed stage");
        for (ops, (name, secs)) in stages.iter().zip(&out.stage_seconds) {
            let wall: f64 = ops.iter().map(|o| o.seconds).sum();
            assert!(wall > 0.0 && wall <= secs * 1.01 + 1e-3, "{name}: ops took {wall} s of the stage's {secs} s");
            for o in ops {
                // Busy thread-seconds cannot exceed the pool's threads × the op's wall time.
                assert!(o.busy_seconds > 0.0 && o.busy_seconds <= o.seconds * threads as f64 * 1.05 + 1e-4, "{name} {}: busy {} s in {} s", o.op, o.busy_seconds, o.seconds);
            }
        }
        let encoder = &stages[0];
        for op in ["linear", "attention", "layer_norm", "rope2d"] {
            let o = encoder.iter().find(|o| o.op == op).unwrap_or_else(|| panic!("encoder profile lacks {op}"));
            assert!(o.calls > 0 && (op != "linear" || o.flops > 0.0));
        }
        raws.push((out.raw1.data, out.raw2.data));
    }
    let (a, b) = (&raws[0], &raws[1]);
    assert!(a.0.iter().zip(&b.0).chain(a.1.iter().zip(&b.1)).all(|(x, y)| x.to_bits() == y.to_bits()), "1 and 3 threads differ");
}

#[test]
fn zero_threads_is_a_clear_error() {
    let opts = CpuOptions { threads: Some(0), ..Default::default() };
    let err = Engine::load_with(common::repo(common::MODEL_L).to_str().expect("path"), BackendChoice::Cpu, &opts).err().expect("an error");
    assert!(err.to_string().contains("threads"), "{err}");
}
