//! The whole window as a new user sees it (issue 20), drawn headless as eframe would give it the
//! window: at 1280×720 and 1920×1080, on a pair and on a sequence, with the note `auto` writes on
//! a machine without a hardware GPU, a long checkpoint path and a long message. The layout the
//! frame records (what `snapshot --view app` writes as layout.json) keeps the side panel within
//! its cap and every tile at its minimum size, and the long texts inside their areas; goldens of
//! the whole window. Then the side panel's edge drags (never past the cap), the panel hides and
//! comes back, its width survives a restart (egui's memory, which eframe persists), the window
//! opens at a size that fits the monitor, and with nothing open the first screen offers the ways
//! to start.

mod app_common;
mod seq_common;

use std::sync::Arc;

use app_common::fake::{FakeLoader, Script};
use d2viz::app::dialogs::Dialogs;
use d2viz::app::shell::{app_harness, settle};
use d2viz::app::layout::{Bounds, Layout, MIN_TILE, SIDE_DEFAULT, SIDE_MAX, Size, Tile, initial_window_size};
use d2viz::pair::{RunInfo, PairModel};
use d2viz::app::session::Session;
use d2viz::app::shell::D2vizApp;
use d2viz::app::state::{AppState, Settings};
use d2viz::app::controller::Controller;
use egui::{Pos2, pos2, vec2};
use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;

/// What `auto` says where the only adapters are software ones (lavapipe), as on CI.
const CPU_ONLY_NOTE: &str = "auto: gpu: no hardware GPU adapter found (adapters seen: llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu); llvmpipe (LLVM 15.0.6, 256 bits) (Gl, Cpu)); using the cpu backend";
const LONG_CHECKPOINT: &str = "checkpoints/d2ust3r/experiments/2026-12-finetune-dynamic-scenes-long-run/D2USt3R_ViTLarge_BaseDecoder_512_dpt_finetuned_on_dynamic_scenes_epoch_0042_best_val_absrel.pth";
const LONG_MESSAGE: &str = "model B: checkpoints/monst3r/MonST3R_PO-TA-S-W_ViTLarge_BaseDecoder_512_dpt.pth: data.pkl: unknown global `torch._utils._rebuild_parameter_with_state` kept as an inert placeholder; the weights loaded, but re-save the checkpoint with torch.save(model.state_dict()) to silence this";
/// The render adapter as the panel names it, fixed so that the goldens do not depend on the LLVM version.
const ADAPTER: &str = "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan)";

const SMALL: [u32; 2] = [1280, 720];
const LARGE: [u32; 2] = [1920, 1080];

fn no_dialogs() -> Dialogs {
    Dialogs::with_opener(Box::new(|_: &d2viz::app::dialogs::DialogRequest| Err("no file dialogs in this test".to_string())), Arc::new(|| {}), false)
}

/// A session on the scripted network (its backend note the CPU-only one) and an empty state.
fn empty_app() -> D2vizApp {
    let script = Script::default();
    script.set_choice_note(CPU_ONLY_NOTE);
    let worker = Controller::with_loader(FakeLoader(script), || {});
    let session = Session::with_parts(&Default::default(), Some(ADAPTER.into()), worker, no_dialogs());
    // The analysis off: these tests are about the window, not the dynamic views.
    let state = AppState { settings: Settings { dynamic: false, ..Settings::default() }, ..AppState::default() };
    D2vizApp::from_parts(state, session)
}

/// The window after a run of the long-named checkpoint (loaded by the worker, so the panel shows
/// its note), showing the pair it made — or, with `sequence`, the
/// five-frame synthetic sequence — with a long error in the message bar.
fn app(sequence: bool) -> D2vizApp {
    let mut app = empty_app();
    let (state, session) = (&mut app.state, &mut app.session);
    session.set_model(LONG_CHECKPOINT.into());
    session.set_images("pair/land.png".into(), "pair/port.png".into());
    session.ctl.wait_idle();
    session.poll(state);
    assert_eq!(session.engine.as_ref().map(|e| e.choice_note.as_deref()), Some(Some(CPU_ONLY_NOTE)));
    // The scripted network's result stays on show: its flat black pair keeps the goldens small
    // (the tracked tree has a size budget; the views' own goldens check what they draw).
    // Its timings vary from run to run: the same result without them.
    let ran = state.doc.scene().unwrap().clone();
    assert_eq!(ran.info.source, LONG_CHECKPOINT);
    let info = RunInfo { timings: Vec::new(), ..ran.info.clone() };
    state.set_scene(Arc::new(PairModel::new((*ran.pred).clone(), info, ran.patch).unwrap()));
    if sequence {
        state.set_sequence(seq_common::sequence());
        state.wait_pair();
    }
    session.messages.error(LONG_MESSAGE);
    app
}

fn window(app: D2vizApp, size: [u32; 2]) -> Harness<'static, D2vizApp> {
    let mut h = app_harness(app, size, true);
    settle(&mut h).unwrap();
    h
}

/// The rules of issue 20's item 1, read from the layout.
fn check_layout(l: &Layout, size: [u32; 2], tiles: &[&str]) {
    let (w, h) = (size[0] as f32, size[1] as f32);
    assert_eq!(l.window, Size { w, h });
    let side = l.side_panel.expect("the side panel is shown");
    assert!(side.w <= SIDE_MAX * w, "side panel {side:?} wider than {SIDE_MAX} of {w}");
    // Untouched, it keeps its default width: the text in it does not widen it.
    assert!((side.w - SIDE_DEFAULT * w).abs() <= 2.0, "side panel {side:?}, default {}", SIDE_DEFAULT * w);
    assert_eq!(l.tiles.iter().map(|t| t.name.as_str()).collect::<Vec<_>>(), tiles);
    for t in &l.tiles {
        let b = t.bounds;
        assert!(b.w >= MIN_TILE.x && b.h >= MIN_TILE.y, "tile {t:?} under {MIN_TILE:?}");
        assert!(b.x >= side.x + side.w - 0.5 && b.x + b.w <= w + 0.5 && b.y >= 0.0 && b.y + b.h <= h + 0.5, "tile {t:?} outside the area right of the panel {side:?}");
    }
}

/// The long texts stay inside their areas: the note wrapped within the side panel, the message
/// within the window.
fn check_texts(h: &Harness<'static, D2vizApp>) {
    let l = &h.state().layout;
    let side = l.side_panel.unwrap();
    let note = h.get_by_label(CPU_ONLY_NOTE).rect();
    assert!(note.max.x <= side.x + side.w, "the note {note:?} leaves the panel {side:?}");
    assert!(note.height() > 30.0, "the note {note:?} is wrapped onto several lines");
    let msg = h.get_by_label(LONG_MESSAGE).rect();
    assert!(msg.max.x <= l.window.w && msg.min.y >= 0.0 && msg.max.y <= l.window.h, "the message {msg:?} leaves the window");
}

const PAIR_TILES: [&str; 4] = ["3d", "pair", "attention", "maps"];
const SEQUENCE_TILES: [&str; 4] = ["4d", "frame", "timeline", "pairs"];

#[test]
fn app_pair_1280x720() {
    let mut h = window(app(false), SMALL);
    check_layout(&h.state().layout, SMALL, &PAIR_TILES);
    check_texts(&h);
    h.snapshot("app_pair_1280x720");
}

#[test]
fn app_pair_1920x1080() {
    let mut h = window(app(false), LARGE);
    check_layout(&h.state().layout, LARGE, &PAIR_TILES);
    check_texts(&h);
    h.snapshot("app_pair_1920x1080");
}

#[test]
fn app_sequence_1280x720() {
    let mut h = window(app(true), SMALL);
    check_layout(&h.state().layout, SMALL, &SEQUENCE_TILES);
    check_texts(&h);
    h.snapshot("app_sequence_1280x720");
}

#[test]
fn app_sequence_1920x1080() {
    let mut h = window(app(true), LARGE);
    check_layout(&h.state().layout, LARGE, &SEQUENCE_TILES);
    check_texts(&h);
    h.snapshot("app_sequence_1920x1080");
}

/// Press at `from`, move to `to`, release (a drag of the mouse).
fn drag(h: &mut Harness<'static, D2vizApp>, from: Pos2, to: Pos2) {
    h.hover_at(from);
    h.run_steps(1);
    h.drag_at(from);
    h.run_steps(1);
    h.hover_at(pos2((from.x + to.x) / 2.0, to.y));
    h.run_steps(1);
    h.hover_at(to);
    h.run_steps(1);
    h.drop_at(to);
    h.run_steps(2);
}

fn side(h: &Harness<'static, D2vizApp>) -> Bounds {
    h.state().layout.side_panel.expect("the side panel is shown")
}

/// The panel's edge drags; past the cap it stops there, and the tiles keep their minimum; its
/// width comes back after a restart; the View menu hides it and the tiles take its room.
#[test]
fn the_side_panel_resizes_up_to_its_cap_hides_and_keeps_its_width() {
    let mut h = window(app(false), SMALL);
    let s = side(&h);
    let edge = |s: Bounds| pos2(s.x + s.w - 1.0, 400.0);
    drag(&mut h, edge(s), pos2(1150.0, 400.0));
    let capped = side(&h);
    assert!((capped.w - SIDE_MAX * 1280.0).abs() <= 1.0, "dragged far right: {capped:?}, cap {}", SIDE_MAX * 1280.0);
    check_tiles_keep_their_minimum(&h.state().layout);
    drag(&mut h, edge(capped), pos2(400.0, 400.0));
    let dragged = side(&h);
    assert!((dragged.w - 400.0).abs() <= 1.0, "dragged to x = 400: {dragged:?}");

    // A restart: egui's memory, saved and read back as eframe does (RON under the key "egui"),
    // brings the width back.
    let mut storage = MemoryStorage::default();
    h.ctx.memory(|m| eframe::set_value(&mut storage, "egui", m));
    let mut h2 = app_harness(app(false), SMALL, true);
    let restored: egui::Memory = eframe::get_value(&storage, "egui").expect("egui's memory was stored");
    h2.ctx.memory_mut(|m| *m = restored);
    settle(&mut h2).unwrap();
    assert!((side(&h2).w - dragged.w).abs() <= 0.5, "after a restart {:?}, before {dragged:?}", side(&h2));

    // View ▸ Side panel hides it; the tiles start at the window's edge then.
    let tile1 = h2.state().layout.tiles[1].bounds;
    h2.get_by_label("View").click();
    h2.run_steps(2);
    h2.get_by_label("Side panel").click();
    h2.run_steps(6);
    let l = &h2.state().layout;
    assert!(!h2.state().side_open);
    assert_eq!(l.side_panel, None);
    assert!(l.tiles[0].bounds.x < 10.0, "{:?}", l.tiles[0]);
    assert!(l.tiles[1].bounds.w > tile1.w + 300.0, "the panel's room goes to the tiles: {:?} before {tile1:?}", l.tiles[1]);
    h2.state_mut().side_open = true;
    h2.run_steps(6);
    assert!((side(&h2).w - dragged.w).abs() <= 0.5, "shown again at its width: {:?}", side(&h2));
}

/// An eframe storage in memory (eframe's own writes a file).
#[derive(Default)]
struct MemoryStorage(std::collections::HashMap<String, String>);

impl eframe::Storage for MemoryStorage {
    fn get_string(&self, key: &str) -> Option<String> {
        self.0.get(key).cloned()
    }
    fn set_string(&mut self, key: &str, value: String) {
        self.0.insert(key.to_string(), value);
    }
    fn remove_string(&mut self, key: &str) {
        self.0.remove(key);
    }
    fn flush(&mut self) {}
}

fn check_tiles_keep_their_minimum(l: &Layout) {
    for t in &l.tiles {
        assert!(t.bounds.w >= MIN_TILE.x && t.bounds.h >= MIN_TILE.y, "{t:?}");
    }
}

/// What `snapshot --view app` warns about: a panel past its cap, a tile under its minimum or
/// outside the window.
#[test]
fn layout_problems_name_what_breaks_the_rules() {
    let tile = |name: &str, x, y, w, h| Tile { name: name.into(), bounds: Bounds { x, y, w, h } };
    let good = Layout {
        window: Size { w: 1280.0, h: 720.0 },
        side_panel: Some(Bounds { x: 0.0, y: 24.0, w: 320.0, h: 650.0 }),
        tiles: vec![tile("3d", 320.0, 24.0, 480.0, 340.0), tile("pair", 800.0, 24.0, 480.0, 340.0)],
    };
    assert_eq!(good.problems(), Vec::<String>::new());
    let bad = Layout {
        side_panel: Some(Bounds { x: 0.0, y: 24.0, w: 850.0, h: 650.0 }),
        tiles: vec![tile("3d", 850.0, 24.0, 250.0, 340.0), tile("pair", 1100.0, 24.0, 300.0, 340.0)],
        ..good
    };
    let p = bad.problems();
    assert_eq!(p.len(), 3, "{p:?}");
    assert!(p[0].contains("side panel 850 px") && p[1].contains("tile 3d is 250×340") && p[2].contains("tile pair") && p[2].contains("leaves the window"), "{p:?}");
}

/// The first start fits the monitor: 1400×900 where there is room, 90 % of a smaller screen.
#[test]
fn the_window_opens_at_a_size_that_fits_the_monitor() {
    for (monitor, want) in [((2560.0, 1440.0), (1400.0, 900.0)), ((1366.0, 768.0), (1229.4, 691.2)), ((1280.0, 1024.0), (1152.0, 900.0))] {
        let got = initial_window_size(vec2(monitor.0, monitor.1));
        // f32 rounding of 0.9 × the monitor only.
        assert!((got - vec2(want.0, want.1)).length() < 0.01, "monitor {monitor:?}: {got:?}, want {want:?}");
    }
}

/// With nothing open the central area lists the ways to start; a synthetic scene is one click.
#[test]
fn app_start_screen_offers_the_ways_to_start() {
    let mut h = window(empty_app(), SMALL);
    assert!(h.state().layout.tiles.is_empty(), "no empty tiles: {:?}", h.state().layout.tiles);
    assert!(h.state().layout.side_panel.is_some());
    for label in ["Open images, a checkpoint or a prediction… (Ctrl+O)", "Open a folder…", "Or drop files and folders on the window.", "Sample pair (Leuven, random-weight checkpoint)"] {
        h.get_by_label(label);
    }
    h.get_by_label("Synthetic scene sphere_a (exact ground truth, no network)").click();
    h.run_steps(1);
    settle(&mut h).unwrap();
    let app = h.state();
    let scene = app.state.doc.scene().expect("the synthetic pair is open");
    assert!(scene.info.source.ends_with("sphere_a/gt.safetensors"), "{}", scene.info.source);
    check_layout(&app.layout, SMALL, &PAIR_TILES);
}
