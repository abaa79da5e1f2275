//! A small mutational fuzzer for the file readers, on stable Rust with no extra toolchain.
//!
//! How it works: each [`Target`] is a reader (`.pth`, a pickle inside a torch archive,
//! safetensors + `config.json`, images through preprocessing, prediction files, the Sintel
//! formats) with a seed corpus built from the repository's small fixtures and from files our
//! own writers produce. Every execution takes a corpus input, applies a few stacked mutations
//! ([`mutate`]), and runs the reader under [`alloc::measure`] and `catch_unwind`. A panic, or
//! a heap peak above the target's bound (a linear function of the input's length), is a
//! failure: its input is written to the crash folder and reported. There is no coverage
//! instrumentation on stable; instead an input joins the corpus when it makes the reader
//! answer something new — an error message not seen before (digits blanked) or a success —
//! which steers the mutations past the first checks of each format.
//!
//! Run: `cargo test --test fuzz` runs a short pass of every target;
//! `D2VIZ_FUZZ_EXECS=1000000 cargo test --release --test fuzz -- --nocapture --test-threads 1`
//! the long one (figures in the README).

pub mod alloc;
mod mutate;
mod targets;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub use alloc::{CountingAlloc, is_counting, measure};
pub use mutate::Rng;
pub use targets::targets;

/// One reader under test.
pub struct Target {
    pub name: &'static str,
    /// The seed corpus.
    pub seeds: Vec<Vec<u8>>,
    /// Tokens the mutations insert (opcodes, keys, chunk names).
    pub dict: Vec<Vec<u8>>,
    /// Longest input tried.
    pub max_len: usize,
    /// Heap bytes a reader may hold at once for an input of `len` bytes: `per_byte · len + base`.
    pub per_byte: usize,
    pub base: usize,
    /// The reader: `Ok(())` or its error message.
    pub run: fn(&[u8]) -> Result<(), String>,
}

impl Target {
    pub fn bound(&self, len: usize) -> usize {
        self.per_byte.saturating_mul(len).saturating_add(self.base)
    }
}

#[derive(Clone, Debug)]
pub struct Options {
    pub execs: u64,
    pub seed: u64,
    /// Stop early after this long (the short pass in `cargo test`).
    pub time_limit: Option<Duration>,
    /// Where failing inputs are written.
    pub crash_dir: PathBuf,
    /// An execution running longer than this is a hang: its input is saved and the process
    /// aborts (a stuck reader cannot be stopped from outside).
    pub hang: Duration,
}

#[derive(Clone, Debug)]
pub enum FailureKind {
    Panic(String),
    /// Heap peak above the target's bound.
    Memory { peak: usize, bound: usize },
}

#[derive(Clone, Debug)]
pub struct Failure {
    pub kind: FailureKind,
    pub len: usize,
    /// The input, saved here.
    pub saved: Option<PathBuf>,
}

#[derive(Clone, Debug)]
pub struct Report {
    pub target: &'static str,
    pub execs: u64,
    pub elapsed: Duration,
    pub corpus: usize,
    /// Distinct answers seen (error messages with digits blanked, and success).
    pub outcomes: usize,
    pub successes: u64,
    /// Largest heap peak over the bound at that input's length.
    pub worst_bound_use: f64,
    pub slowest: Duration,
    pub failures: Vec<Failure>,
}

impl Report {
    pub fn execs_per_s(&self) -> f64 {
        self.execs as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: {} execs in {:.1} s ({:.0}/s), corpus {}, {} distinct answers, {} loads, heap peak ≤ {:.0}% of bound, slowest {:.1} ms, {} failures",
            self.target,
            self.execs,
            self.elapsed.as_secs_f64(),
            self.execs_per_s(),
            self.corpus,
            self.outcomes,
            self.successes,
            100.0 * self.worst_bound_use,
            self.slowest.as_secs_f64() * 1e3,
            self.failures.len()
        )
    }
}

/// Most inputs kept in a corpus (the oldest seeds always stay).
const MAX_CORPUS: usize = 2048;
/// Failures kept per run (the first ones; later ones are counted in `execs` only).
const MAX_FAILURES: usize = 16;
/// An allocation past this aborts the process: a runaway input must not take the machine.
const HARD_CAP: usize = 4 << 30;

/// The answer's signature: error text with digits blanked, so "needs 12 bytes" and "needs 13
/// bytes" count as one.
fn signature(r: &Result<(), String>) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    match r {
        Ok(()) => 0u8.hash(&mut h),
        Err(e) => e.chars().filter(|c| !c.is_ascii_digit()).take(200).for_each(|c| c.hash(&mut h)),
    }
    h.finish()
}

thread_local! {
    static FUZZING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    static PANIC_AT: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// A panic hook that stays quiet on fuzzing threads (recording where it panicked) and defers to
/// the previous hook elsewhere. Installed once per process.
fn install_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if FUZZING.with(std::cell::Cell::get) {
                let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
                PANIC_AT.with(|p| *p.borrow_mut() = Some(at));
            } else {
                previous(info);
            }
        }));
    });
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    let text = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "non-string panic".into());
    let at = PANIC_AT.with(|p| p.borrow_mut().take()).unwrap_or_default();
    format!("{text}{at}")
}

/// One execution: the reader's answer, its heap peak and its time; `Err` is a panic message.
pub fn execute(target: &Target, input: &[u8]) -> (Result<Result<(), String>, String>, usize, Duration) {
    install_hook();
    FUZZING.with(|f| f.set(true));
    let start = Instant::now();
    let (answer, peak) =
        measure(HARD_CAP, || std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (target.run)(input))));
    let took = start.elapsed();
    FUZZING.with(|f| f.set(false));
    (answer.map_err(|p| panic_message(&*p)), peak, took)
}

/// Fuzz one target.
pub fn run(target: &Target, opts: &Options) -> Report {
    let mut rng = Rng::new(opts.seed ^ target.name.bytes().fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64)));
    let mut corpus: Vec<Vec<u8>> = target.seeds.iter().map(|s| s[..s.len().min(target.max_len)].to_vec()).collect();
    if corpus.is_empty() {
        corpus.push(Vec::new());
    }
    let seeds = corpus.len();
    let mut seen = HashSet::new();
    let mut report = Report {
        target: target.name,
        execs: 0,
        elapsed: Duration::ZERO,
        corpus: 0,
        outcomes: 0,
        successes: 0,
        worst_bound_use: 0.0,
        slowest: Duration::ZERO,
        failures: Vec::new(),
    };
    let start = Instant::now();
    let current: Arc<Mutex<Option<(Instant, Arc<Vec<u8>>)>>> = Arc::default();
    let done = Arc::new(AtomicBool::new(false));
    let watchdog = watchdog(target.name, opts, current.clone(), done.clone());
    // the seeds themselves first, then mutations
    let mut seed_queue: Vec<Vec<u8>> = corpus.clone();
    while report.execs < opts.execs {
        if opts.time_limit.is_some_and(|t| start.elapsed() > t) {
            break;
        }
        let input = match seed_queue.pop() {
            Some(s) => s,
            None => {
                let a = &corpus[rng.below(corpus.len())];
                let b = &corpus[rng.below(corpus.len())];
                mutate::mutate(&mut rng, a, b, &target.dict, target.max_len)
            }
        };
        let input = Arc::new(input);
        if let Ok(mut c) = current.lock() {
            *c = Some((Instant::now(), input.clone()));
        }
        let (answer, peak, took) = execute(target, &input);
        if let Ok(mut c) = current.lock() {
            *c = None;
        }
        let input = Arc::try_unwrap(input).unwrap_or_else(|a| a.to_vec());
        report.execs += 1;
        report.slowest = report.slowest.max(took);
        let bound = target.bound(input.len());
        report.worst_bound_use = report.worst_bound_use.max(peak as f64 / bound as f64);
        let failure = match &answer {
            Err(msg) => Some(FailureKind::Panic(msg.clone())),
            Ok(_) if peak > bound => Some(FailureKind::Memory { peak, bound }),
            Ok(_) => None,
        };
        if let Some(kind) = failure {
            if report.failures.len() < MAX_FAILURES {
                let saved = save(&opts.crash_dir, target.name, report.failures.len(), &input);
                report.failures.push(Failure { kind, len: input.len(), saved });
            }
            continue;
        }
        let answer = answer.unwrap_or(Ok(()));
        report.successes += answer.is_ok() as u64;
        if seen.insert(signature(&answer)) {
            if corpus.len() >= MAX_CORPUS {
                let evict = seeds + rng.below(corpus.len() - seeds);
                corpus.swap_remove(evict);
            }
            corpus.push(input);
        }
    }
    done.store(true, Ordering::SeqCst);
    let _ = watchdog.join();
    report.elapsed = start.elapsed();
    report.corpus = corpus.len();
    report.outcomes = seen.len();
    report
}

/// Watches the running execution; one that runs past `opts.hang` is saved and ends the process.
fn watchdog(
    name: &'static str,
    opts: &Options,
    current: Arc<Mutex<Option<(Instant, Arc<Vec<u8>>)>>>,
    done: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    let (hang, dir) = (opts.hang, opts.crash_dir.clone());
    std::thread::spawn(move || {
        while !done.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(100).min(hang));
            let stuck = current.lock().ok().and_then(|c| c.as_ref().filter(|(t, _)| t.elapsed() > hang).map(|(_, i)| i.clone()));
            if let Some(input) = stuck {
                let saved = save(&dir, name, 999, &input);
                eprintln!("{name}: a {}-byte input ran for more than {hang:?} (saved as {saved:?}); aborting", input.len());
                std::process::abort();
            }
        }
    })
}

fn save(dir: &Path, target: &str, n: usize, input: &[u8]) -> Option<PathBuf> {
    std::fs::create_dir_all(dir).ok()?;
    let path = dir.join(format!("{target}-{}-{n}.bin", std::process::id()));
    std::fs::write(&path, input).ok()?;
    Some(path)
}
