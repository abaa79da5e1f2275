//! Sequences through the session and the worker: several images dropped at once become a
//! sequence run on the worker (through `scene::pipeline`'s alignment), with its progress
//! (stage, pairs done/total, ETA) shown while it runs and a cancel that stops it; the result
//! opens as a sequence whose first pair fills the pair views. A `reconstruct` output folder
//! opens the same way, with its kept pairs.

mod seq_common;

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use d2viz::app::dialogs::Dialogs;
use d2viz::app::runner::CancelToken;
use d2viz::app::shell::Session;
use d2viz::app::state::AppState;
use d2viz::app::worker::{EngineInfo, Loader, Network, Worker};
use d2viz::engine::{BackendChoice, RunOptions};
use d2viz::error::{Error, Result};
use d2viz::prediction::Prediction;
use d2viz::scene::pairs::{PairPrediction, PairSet};
use d2viz::scene::pipeline::{Control, Progress, ReconstructOptions, Reconstruction, Stage, align_sequence, planned_pairs};
use d2viz::scene::synthetic::Imperfections;
use seq_common::FRAMES;

/// A network whose "inference" is the synthetic scene's predictions; after the first pair it
/// waits for the test's go (when a gate is set) so the test sees the run in flight.
struct SeqNet {
    gate: Option<Arc<Mutex<Receiver<()>>>>,
}

impl Network for SeqNet {
    fn info(&self) -> EngineInfo {
        EngineInfo { spec: String::new(), backend: BackendChoice::Auto, family: "synthetic".into(), description: "synthetic".into(), choice_note: None, warnings: Vec::new() }
    }

    fn patch_size(&self) -> usize {
        16
    }

    fn run_pair(&self, _: &Path, _: &Path, _: &RunOptions) -> Result<Prediction> {
        Err(Error::invalid("pairs are not run in this test"))
    }

    fn reconstruct(&self, paths: &[PathBuf], opts: &ReconstructOptions, ctl: &Control<'_>) -> Result<(Reconstruction, Vec<PairPrediction>)> {
        assert_eq!(paths.len(), FRAMES);
        let (pairs, graph_pairs) = planned_pairs(&opts.graph, paths.len(), opts.still)?;
        let syn = seq_common::synthetic();
        let mut kept = Vec::new();
        for (k, p) in pairs.iter().enumerate() {
            if ctl.cancel.is_some_and(|c| c.load(Ordering::SeqCst)) {
                return Err(Error::Cancelled);
            }
            kept.extend(syn.predict_pairs(&[*p], &Imperfections::none()));
            (ctl.progress)(&Progress { stage: Stage::Pairs, done: k + 1, total: pairs.len(), eta_s: Some(2.0 * (pairs.len() - k - 1) as f64) });
            if let Some(g) = &self.gate
                && k == 0
            {
                g.lock().unwrap().recv_timeout(Duration::from_secs(60)).expect("the test lets the run go on");
            }
        }
        let mut opts = opts.clone();
        opts.align.optim.niter = 100;
        let set = PairSet::new(syn.frames(), kept.clone())?;
        Ok((align_sequence(set, graph_pairs, &opts, ctl)?, kept))
    }
}

struct SeqLoader(Option<Arc<Mutex<Receiver<()>>>>);

impl Loader for SeqLoader {
    fn load(&mut self, _: &str, _: BackendChoice, _: &CancelToken) -> Result<Box<dyn Network>> {
        Ok(Box::new(SeqNet { gate: self.0.clone() }))
    }
}

fn session(gate: Option<Receiver<()>>) -> Session {
    let worker = Worker::with_loader(SeqLoader(gate.map(|g| Arc::new(Mutex::new(g)))), || {});
    let dialogs = Dialogs::with_opener(Box::new(|_: &d2viz::app::dialogs::DialogRequest| Err("no dialogs in this test".to_string())), Arc::new(|| {}), false);
    let mut s = Session::with_parts(&Default::default(), None, worker, dialogs);
    s.model = Some("synthetic".into());
    s
}

/// Poll until `done` holds (panics after a minute).
fn poll_until(session: &mut Session, state: &mut AppState, what: &str, done: impl Fn(&Session, &AppState) -> bool) {
    let t = Instant::now();
    while !done(session, state) {
        assert!(t.elapsed() < Duration::from_secs(60), "waited a minute for {what}; messages: {:?}", session.messages.iter().collect::<Vec<_>>());
        session.poll(state);
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn frames() -> Vec<PathBuf> {
    (0..FRAMES).map(|k| PathBuf::from(format!("frame_{k:04}.png"))).collect()
}

#[test]
fn dropped_images_run_as_a_sequence_with_progress_and_cancel() {
    let (go, gate): (Sender<()>, _) = channel();
    let mut s = session(Some(gate));
    let mut st = AppState::default();
    s.open_files(frames());
    poll_until(&mut s, &mut st, "the pairs' progress", |s, _| s.progress.as_ref().is_some_and(|p| p.stage.contains("pairs 1/")));
    let p = s.progress.clone().unwrap();
    assert!(p.stage.starts_with("sequence: pairs 1/") && p.stage.contains("ETA"), "{}", p.stage);
    assert!(p.fraction > 0.0 && p.fraction < 1.0);
    assert!(st.doc.sequence().is_none());
    s.cancel(&mut st);
    go.send(()).unwrap();
    poll_until(&mut s, &mut st, "the cancel", |s, _| !s.worker.pending());
    s.poll(&mut st);
    assert!(s.messages.notes().any(|n| n == "run cancelled"), "{:?}", s.messages.iter().collect::<Vec<_>>());
    assert!(st.doc.sequence().is_none(), "a cancelled run shows nothing");

    // Again, to the end: the sequence opens, its first pair in the pair views.
    s.run();
    go.send(()).unwrap();
    poll_until(&mut s, &mut st, "the sequence", |_, st| st.doc.sequence().is_some());
    assert!(!s.messages.has_errors(), "{:?}", s.messages.iter().collect::<Vec<_>>());
    let seq = st.doc.sequence().unwrap();
    let (planned, _) = planned_pairs(&Default::default(), FRAMES, false).unwrap();
    assert_eq!((seq.data.num_frames(), seq.data.pairs.len()), (FRAMES, planned.len()));
    assert_eq!(seq.data.paths.as_deref(), Some(&frames()[..]));
    // The alignment ran on exact predictions: its depth is the truth's up to scale (0.3 % seen;
    // 2 % leaves room for the optimiser, far below a depth map of the wrong frame or scale).
    let err = seq_common::synthetic().errors(&seq.data.scene);
    assert!(err.depth_absrel < 0.02, "{err}");
    let first = seq.data.pairs[0].i;
    st.wait_pair();
    let scene = st.doc.scene().expect("the first pair is on show");
    assert_eq!(scene.rgb[0], seq_common::synthetic().rgb[first]);
}

#[test]
fn a_reconstruct_folder_opens_with_its_kept_pairs() {
    let tmp = tempfile::Builder::new().prefix("d2viz-seq-open-").tempdir().unwrap();
    let dir = tmp.path();
    let data = seq_common::sequence();
    std::fs::create_dir_all(dir.join("pairs")).unwrap();
    let mut kept = Vec::new();
    for (k, p) in data.pairs.iter().enumerate().take(3) {
        let rel = format!("pairs/{:04}_{:04}.safetensors", p.i, p.j);
        data.pair_prediction(k).unwrap().save_indexed(&dir.join(&rel), None, None, Some((p.i, p.j))).unwrap();
        kept.push(rel);
    }
    d2viz::scene::export::write_scene(dir, &data.scene, &Default::default(), &kept).unwrap();

    let mut s = session(None);
    let mut st = AppState::default();
    s.open_files(vec![dir.to_path_buf()]);
    poll_until(&mut s, &mut st, "the opened scene", |_, st| st.doc.sequence().is_some());
    let seq = st.doc.sequence().unwrap();
    assert_eq!(seq.data.pairs.len(), 3);
    assert!(seq.data.pairs.iter().all(|p| matches!(p.source, d2viz::app::sequence::PairSource::File(_))));
    assert_eq!(seq.data.scene.frames.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), data.scene.frames.iter().map(|f| f.name.as_str()).collect::<Vec<_>>());
    st.select_pair_blocking(2);
    let scene = st.doc.scene().unwrap();
    let want = data.pair_prediction(2).unwrap();
    assert_eq!(scene.pred.pts3d2.data, want.pts3d2.data, "the kept file's pointmaps");
    assert_eq!(scene.rgb[1], data.scene.frames[data.pairs[2].j].rgb);

    // A folder without a scene and without images is no sequence; the error names it.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = d2viz::app::sequence::SequenceData::open_dir(&empty).err().unwrap().to_string();
    assert!(e.contains("empty") && e.contains("scene.safetensors"), "{e}");
}

/// A network that also runs preprocessed pairs, with a one-layer attention over the 4×3 tokens.
struct AttnNet;

impl Network for AttnNet {
    fn info(&self) -> EngineInfo {
        SeqNet { gate: None }.info()
    }

    fn patch_size(&self) -> usize {
        16
    }

    fn run_pair(&self, _: &Path, _: &Path, _: &RunOptions) -> Result<Prediction> {
        Err(Error::invalid("pairs are not run from files in this test"))
    }

    fn run_inputs(&self, view1: d2viz::prediction::ViewInput, view2: d2viz::prediction::ViewInput, opts: &RunOptions) -> Result<Prediction> {
        use d2viz::prediction::{CrossAttention, CrossAttnLayer};
        use d2viz::tensor::HostTensor;
        assert!(opts.keep_attention, "the attention is what was asked for");
        let tokens = (seq_common::W / 16) * (seq_common::H / 16);
        let t = || HostTensor::new(vec![tokens, 2], (0..tokens * 2).map(|v| v as f32 * 0.1).collect()).unwrap();
        let (w, h) = (seq_common::W, seq_common::H);
        let pts = HostTensor::new(vec![1, h, w, 3], vec![1.0; w * h * 3]).unwrap();
        let conf = HostTensor::new(vec![1, h, w], vec![5.0; w * h]).unwrap();
        Ok(Prediction {
            view1,
            view2,
            pts3d1: pts.clone(),
            conf1: conf.clone(),
            pts3d2: pts,
            conf2: conf,
            dyn_logit1: None,
            dyn_logit2: None,
            attention: Some(CrossAttention { heads: 1, layers: vec![CrossAttnLayer { q1: t(), k2: t(), q2: t(), k1: t() }] }),
            attn_rows: Default::default(),
        })
    }
}

struct AttnLoader;

impl Loader for AttnLoader {
    fn load(&mut self, _: &str, _: BackendChoice, _: &CancelToken) -> Result<Box<dyn Network>> {
        Ok(Box::new(AttnNet))
    }
}

#[test]
fn a_pair_without_attention_is_run_again_on_demand() {
    let worker = Worker::with_loader(AttnLoader, || {});
    let dialogs = Dialogs::with_opener(Box::new(|_: &d2viz::app::dialogs::DialogRequest| Err("no dialogs in this test".to_string())), Arc::new(|| {}), false);
    let mut s = Session::with_parts(&Default::default(), None, worker, dialogs);
    let mut st = seq_common::state(0);
    st.select_pair_blocking(2);
    assert_eq!(d2viz::app::query::num_layers(&st.doc.scene().unwrap().pred), 0, "a run keeps no q/k");
    s.pair_attention(&st);
    assert!(s.messages.has_errors(), "no checkpoint chosen: an error, no job");
    s.messages.clear();
    s.model = Some("synthetic".into());
    s.pair_attention(&st);
    poll_until(&mut s, &mut st, "the pair's attention", |_, st| st.doc.scene().is_some_and(|sc| d2viz::app::query::num_layers(&sc.pred) == 1));
    let data = st.doc.sequence().unwrap().data.clone();
    let scene = st.doc.scene().unwrap().clone();
    assert_eq!(scene.rgb[0], data.scene.frames[data.pairs[2].i].rgb, "the network saw the pair's frames");
    // Away and back: the pair keeps its attention.
    st.select_pair_blocking(0);
    assert_eq!(d2viz::app::query::num_layers(&st.doc.scene().unwrap().pred), 0);
    st.select_pair_blocking(2);
    assert!(std::sync::Arc::ptr_eq(st.doc.scene().unwrap(), &scene));
}

/// In the whole window: a sequence gets the sequence views in its tiles, and the step keys and
/// the playback move one frame per step however many tiles show the sequence.
#[test]
fn the_window_arranges_a_sequence_and_steps_once_per_frame() {
    use d2viz::app::shell::{D2vizApp, sequence_tiles};
    let mut st = seq_common::state(0);
    st.settings.dynamic = false;
    let mut h = egui_kittest::Harness::builder().with_size(egui::vec2(1200.0, 800.0)).build_ui_state(|ui, app: &mut D2vizApp| app.frame(ui), D2vizApp::from_parts(st, session(None)));
    h.run_steps(2);
    assert_eq!(h.state().tiles, sequence_tiles());
    let frame = |h: &egui_kittest::Harness<'_, D2vizApp>| h.state().state.doc.sequence().unwrap().frame;
    h.key_press(egui::Key::ArrowRight);
    h.run_steps(1);
    assert_eq!(frame(&h), 1, "one step for the key, not one per tile");
    h.key_press(egui::Key::Space);
    h.run_steps(1);
    let start = frame(&h);
    h.run_steps(2);
    assert_eq!(frame(&h), start + 2, "4 fps at 0.25 s per step");
    // Back on a pair: the tiles showing sequence views get the pair views again.
    let pair = h.state().state.doc.scene().unwrap().clone();
    h.state_mut().state.set_scene(pair);
    h.run_steps(1);
    assert!(h.state().tiles.iter().all(|t| !t.sequence), "{:?}", h.state().tiles);
}
