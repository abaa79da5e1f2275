//! The controller's network lane protocol and its derived lane, driven step by step: a scripted
//! network whose loads and runs the tests hold and release (`app_common::fake`), replies
//! received in order, no sleeps. Also what a file is, from its header alone.

mod app_common;

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use app_common::fake::{Event, FakeLoader, Script, on_pool};
use d2viz::app::controller::{CancelToken, DerivedLane, Slot};
use d2viz::sniff::{FileKind, classify, safetensors_names};
use d2viz::app::controller::{Controller, EventKind, Job, Outcome, Reply};
use d2viz::pair::ModelKey;
use d2viz::engine::BackendChoice;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// The public fixture T_A (stored packed) as a plain prediction file.
fn fixture_t_a() -> PathBuf {
    let packed = repo("tests/fixtures/public/fixture_T_A.d2fx");
    d2viz::parity::unpacked(&packed, &Path::new(env!("CARGO_TARGET_TMPDIR")).join("fixtures")).expect("fixture_T_A")
}

fn key(spec: &str, backend: BackendChoice) -> ModelKey {
    ModelKey { spec: spec.into(), backend, size: None }
}

fn run(spec: &str, backend: BackendChoice, pair: &str) -> Job {
    Job::Run { model: key(spec, backend), images: [PathBuf::from(format!("{pair}/a.png")), PathBuf::from(format!("{pair}/b.png"))] }
}

fn recv(w: &Controller) -> Reply {
    w.recv().expect("the worker ended")
}

fn outcome_name(o: &Outcome) -> String {
    match o {
        Outcome::Scene(..) => "scene".into(),
        Outcome::Sorted(_) => "sorted".into(),
        Outcome::Exported(_) => "exported".into(),
        Outcome::Sequence(_) => "sequence".into(),
        Outcome::PairScene { .. } => "pair scene".into(),
        Outcome::Reverse { .. } => "reverse".into(),
        Outcome::Intervention { .. } => "intervention".into(),
        Outcome::Failed { what, error } => format!("failed: {what}: {error}"),
        Outcome::Cancelled => "cancelled".into(),
        Outcome::Superseded => "superseded".into(),
    }
}

fn fake() -> (Controller, Script) {
    let script = Script::default();
    (Controller::with_loader(FakeLoader(script.clone()), || {}), script)
}

/// Before: after a failed load the queued run used the previous engine while the panel named
/// the failed checkpoint. Now the failed load clears the engine, says so, and the run stops.
#[test]
fn a_failed_load_clears_the_engine_and_no_run_uses_the_old_one() {
    let (w, script) = fake();
    let id = w.submit(run("good.pth", BackendChoice::Cpu, "p"));
    let r = recv(&w);
    assert_eq!((r.job, outcome_name(&r.outcome)), (id, "scene".to_string()));
    let e = w.engine().expect("loaded");
    assert_eq!((e.spec.as_str(), e.backend), ("good.pth", BackendChoice::Cpu));
    if let Outcome::Scene(s, _) = &r.outcome {
        let inputs = s.info.inputs.as_ref().unwrap();
        assert_eq!(inputs.model, key("good.pth", BackendChoice::Cpu), "the result names the key it was made with");
    }

    let id = w.submit(run("bad.pth", BackendChoice::Cpu, "p"));
    let r = recv(&w);
    assert_eq!(r.job, id);
    let Outcome::Failed { what, error } = &r.outcome else { panic!("expected a failure, got {}", outcome_name(&r.outcome)) };
    assert!(what.contains("bad.pth") && error.contains("no checkpoint is loaded"), "{what}: {error}");
    assert_eq!(w.engine(), None, "the old engine is gone");
    assert_eq!(w.network_runs(), 1, "the run after the failed load did not run on the old engine");
    assert_eq!(script.events().iter().filter(|e| matches!(e, Event::Run(_))).count(), 1);
}

/// Before: choosing another backend did nothing until another model was opened.
#[test]
fn a_run_loads_what_its_key_names() {
    let (w, script) = fake();
    w.submit(run("good.pth", BackendChoice::Cpu, "p"));
    assert_eq!(outcome_name(&recv(&w).outcome), "scene");
    // Another size is a run option: same engine.
    w.submit(Job::Run { model: ModelKey { size: Some(224), ..key("good.pth", BackendChoice::Cpu) }, images: [PathBuf::from("q/a.png"), PathBuf::from("q/b.png")] });
    assert_eq!(outcome_name(&recv(&w).outcome), "scene");
    assert_eq!(w.loads(), 1);
    w.submit(run("good.pth", BackendChoice::Gpu, "p"));
    assert_eq!(outcome_name(&recv(&w).outcome), "scene");
    assert_eq!(w.loads(), 2);
    assert_eq!(w.engine().unwrap().backend, BackendChoice::Gpu);
    let loads: Vec<Event> = script.events().into_iter().filter(|e| matches!(e, Event::Load(..))).collect();
    assert_eq!(loads, [Event::Load("good.pth".into(), BackendChoice::Cpu), Event::Load("good.pth".into(), BackendChoice::Gpu)]);
}

/// Before: a cancel pressed during a load was erased when the run began.
#[test]
fn a_cancel_during_a_load_is_honoured() {
    let (w, script) = fake();
    script.hold_loads(true);
    let id = w.submit(run("good.pth", BackendChoice::Cpu, "p"));
    script.wait_events(1);
    let progress = match w.next_event().map(|e| e.kind) {
        Some(EventKind::Progress(p)) => p.stage,
        _ => "no progress event".into(),
    };
    assert!(progress.contains("loading good.pth"), "{progress}");
    w.cancel();
    script.release_load();
    let r = recv(&w);
    assert_eq!((r.job, outcome_name(&r.outcome)), (id, "cancelled".to_string()));
    assert_eq!(w.network_runs(), 0, "the run never started");
    assert!(w.engine().is_some(), "the load itself finished: the engine is kept for the next run");
    assert!(!w.pending());
}

/// Before: runs queued without coalescing. Now one slot: a new job replaces the waiting one and
/// cancels the running one; the same job again joins the one already there.
#[test]
fn one_slot_latest_wins_and_the_same_run_coalesces() {
    let (w, script) = fake();
    script.hold_runs(true);
    let a = w.submit(run("good.pth", BackendChoice::Cpu, "a"));
    script.wait_events(2); // load, run a
    let b = w.submit(run("good.pth", BackendChoice::Cpu, "b"));
    let c = w.submit(run("good.pth", BackendChoice::Cpu, "c"));
    assert_eq!(w.submit(run("good.pth", BackendChoice::Cpu, "c")), c, "the waiting job again: coalesced");
    // b was replaced by c before it started; a was cancelled when b came.
    let r = recv(&w);
    assert_eq!((r.job, outcome_name(&r.outcome)), (b, "superseded".to_string()));
    script.release_run();
    let r = recv(&w);
    assert_eq!((r.job, outcome_name(&r.outcome)), (a, "cancelled".to_string()));
    script.wait_events(3); // run c
    assert_eq!(w.submit(run("good.pth", BackendChoice::Cpu, "c")), c, "the running job again: coalesced");
    script.release_run();
    let r = recv(&w);
    assert_eq!((r.job, outcome_name(&r.outcome)), (c, "scene".to_string()));
    assert_eq!(w.network_runs(), 2, "a and c, never b");
    let runs: Vec<Event> = script.events().into_iter().filter(|e| matches!(e, Event::Run(_))).collect();
    assert_eq!(runs, [Event::Run([PathBuf::from("a/a.png"), PathBuf::from("a/b.png")]), Event::Run([PathBuf::from("c/a.png"), PathBuf::from("c/b.png")])]);
    assert!(w.try_event().is_none(), "one outcome per job, nothing after it");
}

/// The reverse run swaps the images and loads the key's engine when another is loaded.
#[test]
fn the_reverse_run_swaps_the_images_with_the_forward_key() {
    let (w, script) = fake();
    w.submit(run("other.pth", BackendChoice::Cpu, "x"));
    assert_eq!(outcome_name(&recv(&w).outcome), "scene");
    let pair = d2viz::pair::DocId::fresh();
    let id = w.submit(Job::Reverse { model: key("good.pth", BackendChoice::Cpu), images: [PathBuf::from("p/a.png"), PathBuf::from("p/b.png")], scene: pair });
    let r = recv(&w);
    assert_eq!(r.job, id);
    assert!(matches!(r.outcome, Outcome::Reverse { scene, .. } if scene == pair), "{}", outcome_name(&r.outcome));
    assert_eq!(script.events().last(), Some(&Event::Run([PathBuf::from("p/b.png"), PathBuf::from("p/a.png")])));
    assert_eq!(w.engine().unwrap().spec, "good.pth");
}

/// The real engine: bad files are one-line errors naming the file, and the worker goes on.
#[test]
fn garbage_files_are_errors_and_the_worker_goes_on() {
    let tmp = tempfile::Builder::new().prefix("d2viz-app-worker-").tempdir().unwrap();
    let junk = tmp.path().join("junk.safetensors");
    std::fs::write(&junk, b"definitely not a safetensors file").unwrap();
    assert!(classify(&junk).is_err());

    let w = Controller::spawn(|| {});
    w.submit(Job::OpenPrediction(junk.clone()));
    let Outcome::Failed { what, error } = recv(&w).outcome else { panic!("expected an error") };
    assert!(what.contains("junk.safetensors") && !error.is_empty(), "{what}: {error}");

    w.submit(Job::Run { model: key(&junk.display().to_string(), BackendChoice::Cpu), images: [tmp.path().join("a.png"), tmp.path().join("b.png")] });
    let Outcome::Failed { what, .. } = recv(&w).outcome else { panic!("expected an error") };
    assert!(what.contains("junk.safetensors"), "{what}");
    assert_eq!(w.engine(), None);

    // Still usable: a real prediction file opens.
    let fixture = fixture_t_a();
    w.submit(Job::OpenPrediction(fixture));
    let Outcome::Scene(s, _) = recv(&w).outcome else { panic!("expected a scene") };
    assert_eq!(s.sizes, [(512, 384), (512, 384)]);
    // The fixture has attention rows for 32 query tokens: the query snaps to one of them.
    let rows = &s.pred.attn_rows[&d2viz::prediction::Direction::OneToTwo];
    let t = d2viz::pair::query::available_token(&s, d2viz::prediction::Direction::OneToTwo, 0).unwrap();
    assert!(rows.query_idx.contains(&t));
}

/// A reader that counts the bytes taken from it.
struct Counting<R> {
    inner: R,
    read: Arc<AtomicUsize>,
}

impl<R: Read> Read for Counting<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.read.fetch_add(n, Ordering::SeqCst);
        Ok(n)
    }
}

fn header(tensors: &[(&str, &[usize])]) -> Vec<u8> {
    let mut off = 0;
    let entries: Vec<String> = tensors
        .iter()
        .map(|(name, shape)| {
            let n = shape.iter().product::<usize>() * 4;
            let e = format!("\"{name}\":{{\"dtype\":\"F32\",\"shape\":{shape:?},\"data_offsets\":[{off},{}]}}", off + n);
            off += n;
            e
        })
        .collect();
    let json = format!("{{\"__metadata__\":{{\"format\":\"pt\"}},{}}}", entries.join(","));
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend(json.as_bytes());
    out
}

/// Before: telling a prediction from a checkpoint read and parsed the whole file (a ViT-L
/// `model.safetensors` is 2.3 GB, read twice on the UI thread). Now only the header is read:
/// files whose data is cut off are still told apart, and a reader sees no byte past the header.
#[test]
fn files_are_told_apart_from_their_header_alone() {
    let tmp = tempfile::Builder::new().prefix("d2viz-app-sniff-").tempdir().unwrap();
    let cases = [
        ("pred.safetensors", header(&[("pred1.pts3d", &[1, 384, 512, 3]), ("pred1.conf", &[1, 384, 512])]), FileKind::Prediction),
        ("gt.safetensors", header(&[("gt.depth1", &[192, 256]), ("gt.depth2", &[192, 256])]), FileKind::GroundTruth),
        ("model.safetensors", header(&[("enc_blocks.0.attn.qkv.weight", &[3072, 1024])]), FileKind::Checkpoint),
    ];
    for (name, bytes, want) in &cases {
        // The header and 16 bytes of data where megabytes should follow.
        let p = tmp.path().join(name);
        let mut data = bytes.clone();
        data.extend([0u8; 16]);
        std::fs::write(&p, &data).unwrap();
        assert_eq!(classify(&p).unwrap(), *want, "{name}");

        let read = Arc::new(AtomicUsize::new(0));
        let names = safetensors_names(Counting { inner: std::io::Cursor::new(data), read: read.clone() }, &p).unwrap();
        assert!(!names.iter().any(|n| n == "__metadata__"));
        assert_eq!(read.load(Ordering::SeqCst), bytes.len(), "{name}: read exactly the header");
    }
    assert_eq!(classify(&fixture_t_a()).unwrap(), FileKind::Prediction);
    assert_eq!(classify(&repo("assets/synthetic/sphere_a/gt.safetensors")).unwrap(), FileKind::GroundTruth);
    assert_eq!(classify(&repo("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth")).unwrap(), FileKind::Checkpoint);
    assert_eq!(classify(&repo("assets/synthetic/sphere_a/image1.png")).unwrap(), FileKind::Image);

    // A header that claims 1 TB is refused before anything is allocated for it.
    let huge = tmp.path().join("huge.safetensors");
    std::fs::write(&huge, (1u64 << 40).to_le_bytes()).unwrap();
    let e = classify(&huge).unwrap_err().to_string();
    assert!(e.contains("huge.safetensors") && e.contains("header claims"), "{e}");
    let cut = tmp.path().join("cut.safetensors");
    std::fs::write(&cut, &cases[0].1[..20]).unwrap();
    let e = classify(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.safetensors") && e.contains("cut off"), "{e}");
    let e = classify(&tmp.path().join("notes.txt")).unwrap_err().to_string();
    assert!(e.contains("notes.txt") && e.contains("not an image, checkpoint or prediction"), "{e}");
}

/// One slot of the runner: a burst of jobs runs the first (already running, then cancelled
/// through its token) and the last; the ones between never start. Another slot is untouched.
#[test]
fn the_runner_keeps_one_job_per_slot_and_the_latest_wins() {
    let lane = DerivedLane::default();
    let (gate_tx, gate_rx) = std::sync::mpsc::channel::<()>();
    let (started_tx, started_rx) = std::sync::mpsc::channel::<&'static str>();
    let (done_tx, done_rx) = std::sync::mpsc::channel::<(&'static str, bool)>();
    let slot = Slot::new("test");
    {
        let (s, d) = (started_tx.clone(), done_tx.clone());
        lane.submit(slot, CancelToken::new(), move |c| {
            s.send("first").unwrap();
            gate_rx.recv().unwrap();
            d.send(("first", c.is_cancelled())).unwrap();
        });
    }
    assert_eq!(started_rx.recv().unwrap(), "first");
    for name in ["second", "third", "last"] {
        let (s, d) = (started_tx.clone(), done_tx.clone());
        lane.submit(slot, CancelToken::new(), move |c| {
            s.send(name).unwrap();
            d.send((name, c.is_cancelled())).unwrap();
        });
    }
    let d = done_tx.clone();
    lane.submit(Slot::new("other"), CancelToken::new(), move |c| d.send(("other", c.is_cancelled())).unwrap());
    gate_tx.send(()).unwrap();
    let done: Vec<_> = (0..3).map(|_| done_rx.recv().unwrap()).collect();
    assert_eq!(done, [("first", true), ("last", false), ("other", false)]);
    assert_eq!(lane.started(), 3);
    drop(started_tx);
    assert_eq!(started_rx.try_iter().collect::<Vec<_>>(), ["last"], "second and third never started");
}

/// Before: `MatchJobs` started an OS thread per new key on every frame, so dragging the
/// confidence slider ran dozens of k-d tree builds at once. Now thirty frames of a drag queue
/// one computation, for the threshold the slider ends on.
#[test]
fn thirty_slider_frames_make_one_correspondence_computation() {
    let mut st = d2viz::app::state::AppState::with_scene(app_common::small_scene(), Default::default());
    st.refresh_matches_blocking();
    let before = st.lane.started();
    st.lane.pause();
    for frame in 0..30 {
        st.settings.conf_threshold = 1.5 + frame as f32 * 0.05;
        st.refresh_matches();
    }
    st.lane.resume();
    st.settle();
    assert_eq!(st.lane.started() - before, 1);
    let set = st.matches.value().unwrap();
    assert_eq!(set.key.threshold, 1.5 + 29.0 * 0.05);
    assert_eq!(Some(&set.key), st.matches.key());
}

/// `--threads N` caps the app's derived work too: every job of the derived lane — a state
/// memo's (correspondences, analyses, attention maps and statistics all request through
/// `Memo::request`), the session's (sorting files, exports) — runs inside a pool of N workers,
/// threaded or inline: the loaded engine's once there is one, else the lane's own. The pool is one thread larger than
/// rayon's global one, so work that ran on the global pool (or outside any pool) would see
/// another count or no worker index.
#[test]
fn the_derived_lane_runs_its_jobs_on_the_pool_of_threads() {
    let threads = rayon::current_num_threads() + 1;
    let probe = || (rayon::current_num_threads(), rayon::current_thread_index().is_some());
    for lane in [DerivedLane::with_threads(Some(threads)), DerivedLane::inline(Some(threads))] {
        // A state memo's job, on the path the analysis and the attention statistics take.
        let mut memo = d2viz::app::lane::Memo::new("probe");
        memo.request(&lane, 0, move |_| Some(probe()));
        lane.wait_idle();
        for a in lane.arrived() {
            assert!(memo.offer(a).is_none(), "the probe's arrival is the memo's");
        }
        assert_eq!(**memo.value().expect("the probe ran"), (threads, true), "inline: {}", lane.is_inline());
    }
    // The controller made with `--threads`: before an engine is loaded its lane's own pool of
    // N; once one is, the engine's pool (the same N cores for both lanes, not N more).
    let cpu = d2viz::backend::cpu::CpuOptions { threads: Some(threads), ..Default::default() };
    let ctl = Controller::with_cpu(cpu, || {});
    let derive_probe = |ctl: &Controller| {
        let seen = Arc::new(std::sync::Mutex::new(None));
        let s = seen.clone();
        let job = ctl.derive("probe", move |_| {
            let on_lane_pool = std::thread::current().name().is_some_and(|n| n.starts_with("d2viz-derived"));
            *s.lock().unwrap() = Some((probe(), on_lane_pool));
            Outcome::Exported(Ok(String::new()))
        });
        let r = recv(ctl);
        assert_eq!((r.job, outcome_name(&r.outcome)), (job, "exported".to_string()));
        seen.lock().unwrap().take().expect("the probe ran")
    };
    assert_eq!(derive_probe(&ctl), ((threads, true), true), "no engine: the lane's own pool");
    let sphere = repo("assets/synthetic/sphere_a");
    let model = ModelKey { spec: repo("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth").display().to_string(), backend: BackendChoice::Cpu, size: Some(224) };
    ctl.submit(Job::Run { model, images: [sphere.join("image1.png"), sphere.join("image2.png")] });
    assert_eq!(outcome_name(&recv(&ctl).outcome), "scene");
    assert_eq!(derive_probe(&ctl), ((threads, true), false), "an engine loaded: its pool of --threads");
}

/// Model B with an engine of its own runs on that engine's `--threads` pool; while it runs the
/// derived lane runs there too (A's pool is idle then), and on A's again once B is done: the
/// two lanes never keep two pools busy.
#[test]
fn the_derived_lane_runs_on_model_bs_pool_while_b_runs() {
    let (ctl, script) = fake();
    let derive_on = |ctl: &Controller| {
        let seen = Arc::new(std::sync::Mutex::new(None));
        let s = seen.clone();
        let job = ctl.derive("probe", move |_| {
            *s.lock().unwrap() = Some(on_pool());
            Outcome::Exported(Ok(String::new()))
        });
        let r = recv(ctl);
        assert_eq!((r.job, outcome_name(&r.outcome)), (job, "exported".to_string()));
        seen.lock().unwrap().take().expect("the probe ran")
    };
    script.hold_runs(true);
    let images = [PathBuf::from("p/a.png"), PathBuf::from("p/b.png")];
    let id = ctl.submit(Job::Compare { model: key("a.pth", BackendChoice::Cpu), model_b: key("b.pth", BackendChoice::Cpu), images: images.clone(), reverse_b: false });
    assert_eq!(script.wait_events(2)[1], Event::Run(images.clone()), "A runs first");
    assert_eq!(derive_on(&ctl).as_deref(), Some("a.pth"), "while A runs: A's pool");
    script.release_run();
    let events = script.wait_events(4);
    assert_eq!(events[2..], [Event::Load("b.pth".into(), BackendChoice::Cpu), Event::Run([PathBuf::from("view1"), PathBuf::from("view2")])], "then B, on A's inputs");
    assert_eq!(derive_on(&ctl).as_deref(), Some("b.pth"), "while B runs: B's pool");
    script.release_run();
    let r = recv(&ctl);
    assert_eq!((r.job, outcome_name(&r.outcome)), (id, "scene".to_string()));
    assert_eq!(derive_on(&ctl).as_deref(), Some("a.pth"), "B done: A's pool again");
}

/// A state memo's value comes out of the controller as an event on its one channel
/// (`EventKind::Derived`, job `DERIVED`), not through a handle of its own; a value that arrives
/// after its memo asked for another key is stale and dropped (the slider moved while it was on
/// its way), the newer one is taken; another memo's value is handed back untouched.
#[test]
fn derived_values_arrive_as_controller_events_and_stale_ones_are_dropped() {
    use d2viz::app::lane::Memo;
    let ctl = Controller::with_cpu(Default::default(), || {});
    let derived = |ctl: &Controller| match ctl.next_event() {
        Some(d2viz::app::controller::Event { job, kind: EventKind::Derived(a) }) => {
            assert_eq!(job, d2viz::app::controller::DERIVED);
            a
        }
        _ => panic!("expected a derived value"),
    };
    let mut memo = Memo::new("square");
    memo.request(ctl.lane(), 3, |_: &CancelToken| Some(9));
    let stale = derived(&ctl);
    assert!(ctl.lane().arrived().is_empty(), "a lane the controller owns keeps nothing itself");
    memo.request(ctl.lane(), 4, |_: &CancelToken| Some(16));
    assert!(memo.offer(stale).is_none(), "its own slot's arrival");
    assert_eq!(memo.value(), None, "the value for 3 came after 4 was asked for");
    assert_eq!(memo.pending_key(), Some(&4));
    assert!(memo.offer(derived(&ctl)).is_none());
    assert_eq!((memo.key(), memo.value().map(|v| **v)), (Some(&4), Some(16)));
    assert!(!memo.busy());

    let mut other: Memo<i32, i32> = Memo::new("other");
    memo.request(ctl.lane(), 5, |_: &CancelToken| Some(25));
    let handed_back = other.offer(derived(&ctl)).expect("not the other memo's");
    assert_eq!(other.value(), None);
    assert!(memo.offer(handed_back).is_none());
    assert_eq!(memo.value().map(|v| **v), Some(25));
}
