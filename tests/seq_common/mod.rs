//! A small synthetic sequence for the sequence tests: five 64×48 frames of the synthetic room
//! with a sphere moving through it (`d2viz::scene::synthetic`), its exact cameras and depth as
//! the aligned scene, and exact pair predictions of a sliding-window graph.

#![allow(dead_code)]

use std::sync::{Arc, OnceLock};

use d2viz::scene::sequence_data::SequenceData;
use d2viz::dynamic::ScalarMap;
use d2viz::scene::synthetic::{Imperfections, SceneSpec, SyntheticScene, generate};
use d2viz::scene::{AlignedScene, SceneGraph};

pub const W: usize = 64;
pub const H: usize = 48;
pub const FRAMES: usize = 5;

pub fn synthetic() -> &'static SyntheticScene {
    static S: OnceLock<SyntheticScene> = OnceLock::new();
    S.get_or_init(|| generate(&SceneSpec::moving(FRAMES, W, H)))
}

/// The graph's pairs: sliding window of 2, both orders.
pub fn graph_pairs() -> Vec<(usize, usize)> {
    SceneGraph::SlidingWindow { size: 2, cyclic: false }.pairs(FRAMES).unwrap()
}

/// Confidence that varies over the image (so percentiles mean something): 1 + (x + 2y) mod 10.
pub fn confidence(f: usize) -> ScalarMap {
    ScalarMap { width: W, height: H, data: (0..W * H).map(|p| 1.0 + ((p % W + 2 * (p / W) + f) % 10) as f32).collect() }
}

/// The truth as an aligned scene.
pub fn aligned() -> AlignedScene {
    let s = synthetic();
    AlignedScene {
        frames: s.frames(),
        cam_to_world: s.cam_to_world.clone(),
        focal: vec![s.spec.focal; FRAMES],
        pp: vec![[W as f64 / 2.0, H as f64 / 2.0]; FRAMES],
        depth: s.depth.clone(),
        conf: (0..FRAMES).map(confidence).collect(),
        dynamic: Some(s.dynamic.clone()),
    }
}

/// The sequence with its pairs kept as pointmaps (as a run in the app keeps them).
pub fn sequence() -> Arc<SequenceData> {
    let pairs = synthetic().predict_pairs(&graph_pairs(), &Imperfections::none());
    Arc::new(SequenceData::new(aligned(), SequenceData::pairs_of(pairs), "synthetic".into()).unwrap())
}

/// An app state showing the sequence at `frame`, its first pair built.
pub fn state(frame: usize) -> d2viz::app::state::AppState {
    let mut st = d2viz::app::state::AppState::default();
    st.set_sequence(sequence());
    st.wait_pair();
    st.doc.sequence_mut().unwrap().set_frame(frame);
    st
}
