//! Sequences through the session and the worker: several images dropped at once become a
//! sequence run on the worker (through `scene::pipeline`'s alignment), with its progress
//! (stage, pairs done/total, ETA) shown while it runs and a cancel that stops it; the result
//! opens as a sequence whose first pair fills the pair views. The views fill in while it runs:
//! the frames first, then each pair as it is inferred (pickable while others are pending, which
//! the pair picker marks), the 4D scene with the alignment; a cancel keeps what arrived. A
//! `reconstruct` output folder opens the same way, with its kept pairs.

mod seq_common;

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use d2viz::app::dialogs::Dialogs;
use d2viz::app::controller::CancelToken;
use d2viz::app::session::Session;
use d2viz::app::state::AppState;
use d2viz::app::controller::{EngineInfo, Loader, Network, Controller};
use d2viz::engine::{BackendChoice, RunOptions};
use d2viz::error::{Error, Result};
use d2viz::prediction::Prediction;
use d2viz::scene::pairs::PairSet;
use d2viz::scene::pipeline::{Control, Partial, Progress, ReconstructOptions, Reconstruction, Stage, align_sequence, planned_pairs};
use d2viz::scene::synthetic::Imperfections;
use d2viz::scene::sequence_data::PairStatus;
use seq_common::FRAMES;

/// A network whose "inference" is the synthetic scene's predictions, published as they come
/// (the frames, then each pair); after each pair up to `after` it waits for the test's go (when
/// a gate is set) so the test sees the run in flight.
struct SeqNet {
    gate: Option<Arc<Mutex<Receiver<()>>>>,
    after: usize,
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

    fn reconstruct(&self, paths: &[PathBuf], opts: &ReconstructOptions, ctl: &Control<'_>) -> Result<Reconstruction> {
        assert_eq!(paths.len(), FRAMES);
        let (pairs, graph_pairs) = planned_pairs(&opts.graph, paths.len(), opts.still)?;
        let syn = seq_common::synthetic();
        ctl.publish(Partial::Frames(&syn.frames()));
        let mut kept = Vec::new();
        for (k, p) in pairs.iter().enumerate() {
            if ctl.cancel.is_some_and(|c| c.load(Ordering::SeqCst)) {
                return Err(Error::Cancelled);
            }
            kept.extend(syn.predict_pairs(&[*p], &Imperfections::none()));
            ctl.publish(Partial::Pair(kept.last().unwrap()));
            (ctl.progress)(&Progress { stage: Stage::Pairs, done: k + 1, total: pairs.len(), eta_s: Some(2.0 * (pairs.len() - k - 1) as f64) });
            if let Some(g) = &self.gate
                && k <= self.after
            {
                g.lock().unwrap().recv_timeout(Duration::from_secs(60)).expect("the test lets the run go on");
            }
        }
        let mut opts = opts.clone();
        opts.align.optim.niter = 100;
        let set = PairSet::new(syn.frames(), kept)?;
        align_sequence(set, graph_pairs, &opts, ctl)
    }
}

struct SeqLoader(Option<Arc<Mutex<Receiver<()>>>>, usize);

impl Loader for SeqLoader {
    fn load(&mut self, _: &str, _: BackendChoice, _: &CancelToken) -> Result<Box<dyn Network>> {
        Ok(Box::new(SeqNet { gate: self.0.clone(), after: self.1 }))
    }
}

fn session(gate: Option<Receiver<()>>) -> Session {
    session_gated(gate, 0)
}

/// A session whose runs wait after each pair up to `after` for the test's go.
fn session_gated(gate: Option<Receiver<()>>, after: usize) -> Session {
    let worker = Controller::with_loader(SeqLoader(gate.map(|g| Arc::new(Mutex::new(g))), after), || {});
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
    // What arrived is on show already: the frames and the first pair, not aligned.
    poll_until(&mut s, &mut st, "the partial sequence", |_, st| st.doc.sequence().is_some_and(|q| q.data.pairs.len() == 1));
    let partial_id = st.doc.sequence().unwrap().data.id;
    assert!(!st.doc.sequence().unwrap().data.aligned());
    s.cancel(&mut st);
    go.send(()).unwrap();
    poll_until(&mut s, &mut st, "the cancel", |s, _| !s.ctl.pending());
    s.poll(&mut st);
    let (planned, _) = planned_pairs(&Default::default(), FRAMES, false).unwrap();
    let note = format!("run cancelled: kept what arrived, {FRAMES} frames and 1 of {} pairs (not aligned; run again to align)", planned.len());
    assert!(s.messages.notes().any(|n| *n == note), "{:?}", s.messages.iter().collect::<Vec<_>>());
    let seq = st.doc.sequence().expect("a cancel keeps what arrived");
    assert_eq!((seq.data.num_frames(), seq.data.pairs.len()), (FRAMES, 1));
    assert!(seq.data.pending.as_ref().is_some_and(|p| p.stopped && p.pairs.len() == planned.len() - 1));
    assert_eq!(seq.data.pair_status(planned[1].0, planned[1].1), Some(PairStatus::NotRun));
    st.wait_pair();
    assert!(st.doc.scene().is_some(), "the pair that arrived stays pickable");

    // Again, to the end: a new run replaces the partial sequence, its first pair in the pair views.
    s.run();
    go.send(()).unwrap();
    poll_until(&mut s, &mut st, "the sequence", |_, st| st.doc.sequence().is_some_and(|q| q.data.aligned()));
    assert!(!s.messages.has_errors(), "{:?}", s.messages.iter().collect::<Vec<_>>());
    let seq = st.doc.sequence().unwrap();
    assert_ne!(seq.data.id, partial_id, "the new run's sequence, not the cancelled one's");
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

/// While the run waits after some pairs: the sequence is open with its frames (timeline
/// and frame view work, the maps say "not aligned yet", the 4D view waits for the alignment),
/// a done pair can be picked in the pair picker while the pending ones are marked and cannot be;
/// then the result fills in the same document, the user's pair still selected.
#[test]
fn the_views_fill_in_while_the_sequence_runs() {
    use d2viz::app::headless::{Canvas, harness};
    use egui_kittest::kittest::Queryable;
    let (go, gate): (Sender<()>, _) = channel();
    let (planned, _) = planned_pairs(&Default::default(), FRAMES, false).unwrap();
    // The run holds after each pair up to the first one's reverse: `done` pairs, then the rest.
    let r = planned.iter().position(|&(i, j)| (j, i) == planned[0]).unwrap();
    let done = r + 1;
    assert!(done + 2 <= planned.len());
    let mut s = session_gated(Some(gate), r);
    let mut st = AppState::default();
    st.settings.dynamic = false;
    s.open_files(frames());
    poll_until(&mut s, &mut st, "the first pair", |_, st| st.doc.sequence().is_some_and(|q| q.data.pairs.len() == 1));
    st.wait_pair();
    assert!(st.doc.scene().is_some_and(|p| p.reverse.is_none()), "the first pair on show, its reverse still to come");
    for _ in 0..r {
        go.send(()).unwrap();
    }
    poll_until(&mut s, &mut st, "the pairs up to the reverse", |_, st| st.doc.sequence().is_some_and(|q| q.data.pairs.len() == done));
    st.wait_pair();
    assert!(st.doc.scene().is_some_and(|p| p.reverse.is_some()), "built again with its reverse once it arrived");
    assert!(s.ctl.pending(), "the run is still in flight");
    let data = st.doc.sequence().unwrap().data.clone();
    let syn = seq_common::synthetic();
    assert_eq!(data.num_frames(), FRAMES);
    assert!(data.scene.frames.iter().zip(&syn.rgb).all(|(f, rgb)| f.rgb[..] == rgb[..]), "the frames' images");
    assert!(!data.aligned());
    assert_eq!(data.pair_status(planned[done].0, planned[done].1), Some(PairStatus::Running));
    assert_eq!(data.pair_status(planned[done + 1].0, planned[done + 1].1), Some(PairStatus::Waiting));
    assert_eq!(data.pending.as_ref().unwrap().pairs, planned[done..]);
    assert_eq!(st.doc.sequence().unwrap().selected, Some(0), "the first pair to arrive is on show");

    // The whole window on the partial sequence: the sequence views in the tiles, the side panel
    // saying where the run is, the mask strip waiting for the alignment.
    {
        use d2viz::app::shell::{D2vizApp, sequence_tiles};
        let mut st = AppState::default();
        st.set_sequence(data.clone());
        let mut w = egui_kittest::Harness::builder().with_size(egui::vec2(1200.0, 800.0)).build_ui_state(|ui, app: &mut D2vizApp| app.frame(ui), D2vizApp::from_parts(st, session(None)));
        w.run_steps(2);
        assert_eq!(w.state().tiles, sequence_tiles());
        w.get_by_label(&format!("running: {} pairs to go, then the alignment", planned.len() - done));
        w.state_mut().tiles[1] = d2viz::app::view_masks::VIEW;
        w.run_steps(1);
        w.get_by_label_contains("Not aligned yet: the dynamic masks");
    }

    // The 4D view waits for the alignment; the frame view shows the image, the maps wait.
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_4d::VIEW }, [480, 300]);
    h.run_steps(1);
    h.get_by_label_contains(&format!("Not aligned yet: {done} of"));
    // The frame view (its quadrants: image, depth / confidence, mask): the image has its values,
    // the maps none (they are drawn as "not aligned yet").
    h.state_mut().view = d2viz::app::view_frame::VIEW;
    h.run_steps(1);
    h.hover_at(egui::pos2(124.0, 87.0));
    h.run_steps(1);
    let text = h.state_mut().state.hover_text.take().expect("the image's value under the cursor");
    assert!(text.starts_with("frame 0 (") && text.contains(" rgb "), "{text}");
    h.hover_at(egui::pos2(124.0 + 232.0, 87.0));
    h.run_steps(1);
    assert_eq!(h.state().state.hover_text, None, "no depth before the alignment");

    // Nothing to export of the sequence before it is aligned: one clear line.
    let e = d2viz::app::export_menu::job(&h.state().state, d2viz::app::dialogs::ExportKind::SequenceOutputs, PathBuf::from("out")).err().expect("refused");
    assert!(e.contains("not aligned yet"), "{e}");

    // The pair picker: a pending pair is marked and cannot be picked; a done one can.
    h.state_mut().view = d2viz::app::view_pairs::VIEW;
    h.run_steps(1);
    let view = egui::Rect::from_min_max(egui::pos2(8.0, 8.0), egui::pos2(472.0, 292.0));
    let at = |(i, j): (usize, usize)| d2viz::app::view_pairs::cell_rect(view, FRAMES, i, j).center();
    let click = |h: &mut egui_kittest::Harness<'_, Canvas>, p: egui::Pos2| {
        h.hover_at(p);
        h.drag_at(p);
        h.run_steps(1);
        h.drop_at(p);
        h.run_steps(1);
    };
    // Drawn so: a done pair in its time colour, the running one and a waiting one in greys.
    let img = h.render().unwrap();
    let px = |ij| {
        let p = at(ij);
        let c = img.get_pixel(p.x as u32, p.y as u32).0;
        [c[0], c[1], c[2]]
    };
    let grey = |c: [u8; 3]| c[0] == c[1] && c[1] == c[2];
    assert!(!grey(px(planned[0])), "{:?}", px(planned[0]));
    assert!(grey(px(planned[done])) && grey(px(planned[done + 1])) && px(planned[done]) != px(planned[done + 1]), "{:?} {:?}", px(planned[done]), px(planned[done + 1]));
    click(&mut h, at(planned[done]));
    assert_eq!(h.state().state.hover_text.as_deref(), Some(format!("pair ({}, {}): running now", planned[done].0, planned[done].1).as_str()));
    assert_eq!(h.state().state.doc.sequence().unwrap().selected, Some(0), "a pending pair is not picked");
    click(&mut h, at(planned[done + 1]));
    assert!(h.state().state.hover_text.as_deref().is_some_and(|t| t.ends_with("waiting for its turn")));
    click(&mut h, at(planned[1]));
    assert_eq!(h.state().state.doc.sequence().unwrap().selected, Some(1));
    h.state_mut().state.wait_pair();
    let (i, j) = planned[1];
    let scene = h.state().state.doc.scene().expect("the done pair is on show in the pair views").clone();
    assert_eq!([&scene.rgb[0], &scene.rgb[1]], [&syn.rgb[i], &syn.rgb[j]]);
    let pred = syn.predict_pairs(&[(i, j)], &Imperfections::none()).remove(0);
    assert_eq!(scene.point(1, 10, 20), pred.points.pts2.data[20 * seq_common::W + 10]);

    // The run goes on to the end: the same document, aligned, with every pair, pair (i, j) still on show.
    go.send(()).unwrap();
    poll_until(&mut s, &mut h.state_mut().state, "the aligned sequence", |_, st| st.doc.sequence().is_some_and(|q| q.data.aligned()));
    let seq = h.state().state.doc.sequence().unwrap();
    assert_eq!((seq.data.id, seq.data.pairs.len(), seq.selected), (data.id, planned.len(), Some(1)));
    assert!(s.messages.notes().all(|n| !n.contains("cancelled")));
    h.state_mut().view = d2viz::app::view_4d::VIEW;
    h.run_steps(1);
    assert!(h.query_by_label_contains("Not aligned").is_none(), "the 4D scene is drawn");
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
    assert!(seq.data.pairs.iter().all(|p| matches!(p.source, d2viz::scene::sequence_data::PairSource::File(_))));
    assert_eq!(seq.data.scene.frames.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), data.scene.frames.iter().map(|f| f.name.as_str()).collect::<Vec<_>>());
    st.select_pair_blocking(2);
    let scene = st.doc.scene().unwrap();
    let want = data.pair_prediction(2).unwrap();
    assert_eq!(scene.pred.pts3d2.data, want.pts3d2.data, "the kept file's pointmaps");
    assert_eq!(scene.rgb[1][..], data.scene.frames[data.pairs[2].j].rgb[..]);

    // A folder without a scene and without images is no sequence; the error names it.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = d2viz::scene::sequence_data::SequenceData::open_dir(&empty).err().unwrap().to_string();
    assert!(e.contains("empty") && e.contains("scene.safetensors"), "{e}");
}

/// A network that also runs preprocessed pairs, with a one-layer attention over the 4×3 tokens.
struct AttnNet;

impl Network for AttnNet {
    fn info(&self) -> EngineInfo {
        SeqNet { gate: None, after: 0 }.info()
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
    let worker = Controller::with_loader(AttnLoader, || {});
    let dialogs = Dialogs::with_opener(Box::new(|_: &d2viz::app::dialogs::DialogRequest| Err("no dialogs in this test".to_string())), Arc::new(|| {}), false);
    let mut s = Session::with_parts(&Default::default(), None, worker, dialogs);
    let mut st = seq_common::state(0);
    st.select_pair_blocking(2);
    assert_eq!(d2viz::pair::query::num_layers(&st.doc.scene().unwrap().pred), 0, "a run keeps no q/k");
    s.pair_attention(&st);
    assert!(s.messages.has_errors(), "no checkpoint chosen: an error, no job");
    s.messages.clear();
    s.model = Some("synthetic".into());
    s.pair_attention(&st);
    poll_until(&mut s, &mut st, "the pair's attention", |_, st| st.doc.scene().is_some_and(|sc| d2viz::pair::query::num_layers(&sc.pred) == 1));
    let data = st.doc.sequence().unwrap().data.clone();
    let scene = st.doc.scene().unwrap().clone();
    assert_eq!(scene.rgb[0][..], data.scene.frames[data.pairs[2].i].rgb[..], "the network saw the pair's frames");
    // Away and back: the pair keeps its attention.
    st.select_pair_blocking(0);
    assert_eq!(d2viz::pair::query::num_layers(&st.doc.scene().unwrap().pred), 0);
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
