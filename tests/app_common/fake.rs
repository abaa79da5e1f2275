//! A scripted network for the worker-protocol tests: loads and runs record what they were asked
//! and can be held until the test releases them, so the tests drive the protocol step by step
//! (condition variables, no sleeps).

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use d2viz::app::controller::CancelToken;
use d2viz::app::controller::{EngineInfo, Loader, Network};
use d2viz::engine::{BackendChoice, RunOptions};
use d2viz::error::{Error, Result};
use d2viz::prediction::{Prediction, ViewInput};
use d2viz::tensor::HostTensor;

/// The fake engine's backend note and loader warning (the panel must show both).
pub const CHOICE_NOTE: &str = "auto: no hardware GPU adapter (test); using the cpu backend";
pub const WARNING: &str = "data.pkl: unknown global `argparse.Namespace` kept as an inert placeholder (test)";

#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// A load began (spec, backend).
    Load(String, BackendChoice),
    /// A run began with these images, in the order the network sees them.
    Run([PathBuf; 2]),
}

#[derive(Default)]
struct State {
    /// The backend note the networks report instead of [`CHOICE_NOTE`].
    choice_note: Option<String>,
    events: Vec<Event>,
    hold_loads: bool,
    hold_runs: bool,
    load_permits: usize,
    run_permits: usize,
}

/// What the test holds, releases and watches.
#[derive(Clone, Default)]
pub struct Script {
    state: Arc<(Mutex<State>, Condvar)>,
}

const PATIENCE: Duration = Duration::from_secs(60);

impl Script {
    fn with<R>(&self, f: impl FnOnce(&mut State) -> R) -> R {
        let r = f(&mut self.state.0.lock().unwrap());
        self.state.1.notify_all();
        r
    }

    pub fn hold_loads(&self, on: bool) {
        self.with(|s| s.hold_loads = on);
    }

    pub fn hold_runs(&self, on: bool) {
        self.with(|s| s.hold_runs = on);
    }

    /// Let one held load finish.
    pub fn release_load(&self) {
        self.with(|s| s.load_permits += 1);
    }

    pub fn release_run(&self) {
        self.with(|s| s.run_permits += 1);
    }

    /// Networks loaded from now on report `note` as how `auto` chose their backend.
    pub fn set_choice_note(&self, note: &str) {
        self.with(|s| s.choice_note = Some(note.into()));
    }

    pub fn events(&self) -> Vec<Event> {
        self.with(|s| s.events.clone())
    }

    /// Block until `n` events have happened (panics after a minute).
    pub fn wait_events(&self, n: usize) -> Vec<Event> {
        let (m, cv) = &*self.state;
        let (s, timeout) = cv.wait_timeout_while(m.lock().unwrap(), PATIENCE, |s| s.events.len() < n).unwrap();
        assert!(!timeout.timed_out(), "waited for {n} events, saw {:?}", s.events);
        s.events.clone()
    }

    fn record_and_pass(&self, e: Event, load: bool) {
        let (m, cv) = &*self.state;
        let mut s = m.lock().unwrap();
        s.events.push(e);
        cv.notify_all();
        let held = |s: &State| if load { s.hold_loads && s.load_permits == 0 } else { s.hold_runs && s.run_permits == 0 };
        let (mut s, timeout) = cv.wait_timeout_while(s, PATIENCE, |s| held(s)).unwrap();
        assert!(!timeout.timed_out(), "a held {} was never released", if load { "load" } else { "run" });
        let held_now = if load { s.hold_loads } else { s.hold_runs };
        if held_now {
            if load { s.load_permits -= 1 } else { s.run_permits -= 1 }
        }
    }
}

/// Loads fail for specs containing "bad"; everything else loads a [`FakeNet`].
pub struct FakeLoader(pub Script);

impl Loader for FakeLoader {
    fn load(&mut self, spec: &str, backend: BackendChoice, _cancel: &CancelToken) -> Result<Box<dyn Network>> {
        self.0.record_and_pass(Event::Load(spec.to_string(), backend), true);
        if spec.contains("bad") {
            return Err(Error::file(spec, "not a checkpoint (test)"));
        }
        Ok(Box::new(FakeNet { script: self.0.clone(), spec: spec.to_string(), backend }))
    }
}

pub struct FakeNet {
    script: Script,
    spec: String,
    backend: BackendChoice,
}

std::thread_local! {
    /// The spec of the fake network whose pool the current thread runs a job for.
    static ON_POOL: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// The spec of the fake network whose pool runs the current job (None: no fake network's).
pub fn on_pool() -> Option<String> {
    ON_POOL.with(|p| p.borrow().clone())
}

impl Network for FakeNet {
    fn info(&self) -> EngineInfo {
        EngineInfo {
            spec: String::new(),
            backend: BackendChoice::Auto,
            family: "fake-16".into(),
            description: format!("fake {:?} backend", self.backend),
            choice_note: Some(self.script.with(|s| s.choice_note.clone()).unwrap_or_else(|| CHOICE_NOTE.into())),
            warnings: vec![WARNING.into()],
        }
    }

    fn patch_size(&self) -> usize {
        16
    }

    /// A "pool" that runs each job on the caller's thread, marked with the network's spec.
    fn pool(self: Arc<Self>) -> Option<d2viz::app::controller::SharedPool> {
        Some(Arc::new(move |f: &mut (dyn FnMut() + Send)| {
            let before = ON_POOL.with(|p| p.replace(Some(self.spec.clone())));
            f();
            ON_POOL.with(|p| *p.borrow_mut() = before);
        }))
    }

    /// Model B's run on A's preprocessed views, recorded as a run on `view1`, `view2`.
    fn run_inputs(&self, _view1: ViewInput, _view2: ViewInput, opts: &RunOptions) -> Result<Prediction> {
        self.run_pair(Path::new("view1"), Path::new("view2"), opts)
    }

    fn run_pair(&self, img1: &Path, img2: &Path, opts: &RunOptions) -> Result<Prediction> {
        self.script.record_and_pass(Event::Run([img1.to_path_buf(), img2.to_path_buf()]), false);
        if opts.cancel.as_ref().is_some_and(|c| c.load(Ordering::SeqCst)) {
            return Err(Error::Cancelled);
        }
        Ok(tiny_prediction())
    }
}

/// A 32×32 pair: view 1 a tilted plane, view 2 the same plane shifted, confidence 5.
pub fn tiny_prediction() -> Prediction {
    let (w, h) = (32, 32);
    let pts = |dx: f32| {
        let mut v = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let (u, t) = (x as f32 / w as f32 - 0.5 + dx, y as f32 / h as f32 - 0.5);
                v.extend([u, t, 2.0 + 0.3 * u]);
            }
        }
        HostTensor::new(vec![1, h, w, 3], v).unwrap()
    };
    let img = || ViewInput { img: HostTensor::new(vec![1, 3, h, w], vec![0.0; 3 * w * h]).unwrap() };
    let conf = || HostTensor::new(vec![1, h, w], vec![5.0; w * h]).unwrap();
    Prediction {
        view1: img(),
        view2: img(),
        pts3d1: pts(0.0),
        conf1: conf(),
        pts3d2: pts(0.1),
        conf2: conf(),
        dyn_logit1: None,
        dyn_logit2: None,
        attention: None,
        attn_rows: Default::default(),
    }
}
