//! File dialogs that never freeze the UI: rfd's `AsyncFileDialog` future is kept and polled
//! once per frame (its waker asks for a repaint), one dialog at a time.
//!
//! A missing dialog service is reported, not silent: on Linux rfd talks to
//! xdg-desktop-portal over the D-Bus session bus and falls back to `zenity`; without either it
//! returns "nothing picked" at once, exactly as a cancel does. So before opening, the app checks
//! that a session bus or `zenity` is there ([`missing_dialog_service`]), and a dialog that comes
//! back empty within [`INSTANT_CLOSE`] while `zenity` is absent is reported as a portal that did
//! not answer (no person cancels that fast).

use std::future::Future;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll, Wake, Waker};
use std::time::{Duration, Instant};


/// What the picked paths are for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Purpose {
    /// Images, checkpoints, predictions, ground truth: sorted by [`super::sniff`].
    Open,
    /// A hub checkpoint folder.
    ModelFolder,
    /// A synthetic pair's `gt.safetensors`.
    GroundTruth,
    /// Compare mode's model B.
    ModelB,
    Export(ExportKind),
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Pick {
    Files,
    File,
    Folder,
    /// Save under a suggested file name.
    Save(String),
}

#[derive(Clone, Debug)]
pub struct DialogRequest {
    pub purpose: Purpose,
    pub title: String,
    pub pick: Pick,
    /// (name, extensions).
    pub filters: Vec<(String, Vec<String>)>,
    pub directory: Option<PathBuf>,
}

impl DialogRequest {
    pub fn new(purpose: Purpose, title: &str, pick: Pick) -> Self {
        Self { purpose, title: title.into(), pick, filters: Vec::new(), directory: None }
    }

    pub fn filter(mut self, name: &str, exts: &[&str]) -> Self {
        self.filters.push((name.into(), exts.iter().map(|e| e.to_string()).collect()));
        self
    }

    pub fn directory(mut self, dir: Option<&Path>) -> Self {
        self.directory = dir.map(Path::to_path_buf);
        self
    }
}

/// A dialog on its way: the paths picked, or `None` (cancelled or no dialog service).
pub type DialogFuture = Pin<Box<dyn Future<Output = Option<Vec<PathBuf>>> + Send>>;

/// Opens a dialog, or says why it cannot.
pub type Opener = Box<dyn Fn(&DialogRequest) -> Result<DialogFuture, String> + Send>;

/// A dialog that returns nothing faster than this, with no `zenity` to fall back on, did not
/// reach a person.
pub const INSTANT_CLOSE: Duration = Duration::from_millis(300);

/// What a finished dialog gave.
#[derive(Debug, PartialEq)]
pub enum Finished {
    Picked(Purpose, Vec<PathBuf>),
    /// Nothing picked (cancel): nothing to do.
    Nothing,
    /// No dialog could be shown: the reason.
    Unavailable(String),
}

pub struct Dialogs {
    opener: Opener,
    open: Option<(Purpose, Instant, DialogFuture)>,
    waker: Waker,
    /// Whether `zenity` (rfd's fallback) is installed; decides what an instant close means.
    zenity: bool,
}

struct RepaintWaker(Arc<dyn Fn() + Send + Sync>);

impl Wake for RepaintWaker {
    fn wake(self: Arc<Self>) {
        (self.0)();
    }
}

impl Dialogs {
    /// rfd's dialogs; `repaint` wakes the UI when one is done.
    pub fn new(repaint: Arc<dyn Fn() + Send + Sync>) -> Self {
        let zenity = on_path("zenity", std::env::var_os("PATH").as_deref());
        Self::with_opener(Box::new(rfd_open), repaint, zenity)
    }

    /// Dialogs from `opener` (tests give one they control).
    pub fn with_opener(opener: Opener, repaint: Arc<dyn Fn() + Send + Sync>, zenity: bool) -> Self {
        Self { opener, open: None, waker: Waker::from(Arc::new(RepaintWaker(repaint))), zenity }
    }

    pub fn is_open(&self) -> bool {
        self.open.is_some()
    }

    /// Open a dialog unless one is open already; `Err` says why none could be shown.
    pub fn request(&mut self, req: DialogRequest) -> Result<(), String> {
        if self.open.is_some() {
            return Ok(());
        }
        let fut = (self.opener)(&req)?;
        self.open = Some((req.purpose, Instant::now(), fut));
        Ok(())
    }

    /// Poll the open dialog (each frame); `Some` once it is done.
    pub fn poll(&mut self) -> Option<Finished> {
        let (purpose, opened, fut) = self.open.as_mut()?;
        let Poll::Ready(result) = fut.as_mut().poll(&mut Context::from_waker(&self.waker)) else { return None };
        let (purpose, elapsed) = (*purpose, opened.elapsed());
        self.open = None;
        Some(match result {
            Some(paths) if !paths.is_empty() => Finished::Picked(purpose, paths),
            _ if elapsed < INSTANT_CLOSE && !self.zenity => Finished::Unavailable(
                "the file dialog closed at once: is xdg-desktop-portal running? (zenity, the fallback, is not installed) — drop files on the window or pass them on the command line".into(),
            ),
            _ => Finished::Nothing,
        })
    }
}

/// Whether `name` is an executable file in one of `path`'s folders.
pub fn on_path(name: &str, path: Option<&std::ffi::OsStr>) -> bool {
    path.is_some_and(|p| std::env::split_paths(p).any(|d| d.join(name).is_file()))
}

/// Why no dialog can open, from the environment: no D-Bus session bus (the portal's way in)
/// and no `zenity`. `None` when one of them is there.
pub fn missing_dialog_service(bus_address: Option<&std::ffi::OsStr>, runtime_dir: Option<&std::ffi::OsStr>, path: Option<&std::ffi::OsStr>) -> Option<String> {
    if cfg!(not(target_os = "linux")) {
        return None;
    }
    // libdbus finds the session bus through the address, or at $XDG_RUNTIME_DIR/bus.
    let bus = bus_address.is_some_and(|a| !a.is_empty()) || runtime_dir.is_some_and(|d| Path::new(d).join("bus").exists());
    if bus || on_path("zenity", path) {
        return None;
    }
    Some("no file dialog available: no D-Bus session bus for xdg-desktop-portal and no zenity — drop files on the window or pass them on the command line".into())
}

fn rfd_open(req: &DialogRequest) -> Result<DialogFuture, String> {
    let env = |k: &str| std::env::var_os(k);
    if let Some(why) = missing_dialog_service(env("DBUS_SESSION_BUS_ADDRESS").as_deref(), env("XDG_RUNTIME_DIR").as_deref(), env("PATH").as_deref()) {
        return Err(why);
    }
    let mut d = rfd::AsyncFileDialog::new().set_title(&req.title);
    for (name, exts) in &req.filters {
        d = d.add_filter(name, exts);
    }
    if let Some(dir) = &req.directory {
        d = d.set_directory(dir);
    }
    let path = |h: rfd::FileHandle| h.path().to_path_buf();
    Ok(match &req.pick {
        Pick::Files => Box::pin(async move { d.pick_files().await.map(|v| v.into_iter().map(path).collect()) }),
        Pick::File => Box::pin(async move { d.pick_file().await.map(|h| vec![path(h)]) }),
        Pick::Folder => Box::pin(async move { d.pick_folder().await.map(|h| vec![path(h)]) }),
        Pick::Save(name) => {
            let d = d.set_file_name(name);
            Box::pin(async move { d.save_file().await.map(|h| vec![path(h)]) })
        }
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportKind {
    Ply,
    Glb,
    MapsSafetensors,
    MapsPng,
    ViewsPng,
    /// The attention figure at the size the compare section sets.
    FigurePng,
    /// A sequence's outputs as `reconstruct` writes them (trajectory, intrinsics, COLMAP, GLB/PLY, …).
    SequenceOutputs,
    /// The 4D scene view at every frame of the timeline, `frame_0000.png`, … (for ffmpeg).
    SequencePngs,
}

impl ExportKind {
    /// Whether it exports the open sequence (not the selected pair).
    pub fn of_sequence(self) -> bool {
        matches!(self, ExportKind::SequenceOutputs | ExportKind::SequencePngs)
    }
}
