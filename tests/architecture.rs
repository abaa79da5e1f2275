//! The rooms of the crate stay apart (issue 17, ARCHITECTURE.md): no module outside `src/app/`
//! imports the app, the app's own modules import each other without a cycle (the table of
//! views imports every view; no view, nor the state they share, imports it back), the views
//! read the shared state and return commands (no view takes `&mut AppState`; each is one file
//! and one line of the table), and the library's pair model and comparison import one way
//! (`compare` → `pair`).
//!
//! The import graph is read from the sources: every `crate::…`, `super::…`, `self::…` path and
//! every path through a child module a file declares, `use` groups (`super::{a, b::c}`) expanded,
//! comments and string literals left out. The binary (`src/main.rs`) is the one place that hands
//! the app to the command line, and is not part of the library's graph.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// The source without comments, string and char literals (so that a path named in a doc comment
/// or a message is no import).
fn strip(src: &str) -> String {
    let b = src.as_bytes();
    let mut out = String::with_capacity(src.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'/' if b.get(i + 1) == Some(&b'/') => {
                while i < b.len() && b[i] != b'\n' {
                    i += 1;
                }
            }
            b'/' if b.get(i + 1) == Some(&b'*') => {
                let mut depth = 0;
                while i < b.len() {
                    if b[i] == b'/' && b.get(i + 1) == Some(&b'*') {
                        depth += 1;
                        i += 2;
                    } else if b[i] == b'*' && b.get(i + 1) == Some(&b'/') {
                        depth -= 1;
                        i += 2;
                        if depth == 0 {
                            break;
                        }
                    } else {
                        i += 1;
                    }
                }
            }
            b'r' if (b.get(i + 1) == Some(&b'"') || b.get(i + 1) == Some(&b'#')) && (i == 0 || !is_ident(b[i - 1])) => {
                // A raw string r"…" or r#"…"#: skip to the quote and as many hashes.
                let mut j = i + 1;
                let mut hashes = 0;
                while b.get(j) == Some(&b'#') {
                    hashes += 1;
                    j += 1;
                }
                if b.get(j) != Some(&b'"') {
                    out.push('r');
                    i += 1;
                    continue;
                }
                j += 1;
                loop {
                    if j >= b.len() {
                        break;
                    }
                    if b[j] == b'"' && b[j + 1..].iter().take(hashes).filter(|&&c| c == b'#').count() == hashes {
                        j += 1 + hashes;
                        break;
                    }
                    j += 1;
                }
                out.push_str("\"\"");
                i = j;
            }
            b'"' => {
                i += 1;
                while i < b.len() && b[i] != b'"' {
                    i += if b[i] == b'\\' { 2 } else { 1 };
                }
                i += 1;
                out.push_str("\"\"");
            }
            // A char literal ('a', '\n', '"'), not a lifetime ('a without a closing quote).
            b'\'' if b.get(i + 2) == Some(&b'\'') || b.get(i + 1) == Some(&b'\\') => {
                i += 1;
                while i < b.len() && b[i] != b'\'' {
                    i += if b[i] == b'\\' { 2 } else { 1 };
                }
                i += 1;
            }
            c => {
                out.push(c as char);
                i += 1;
            }
        }
    }
    out
}

fn is_ident(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_'
}

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    Ident(String),
    Colons,
    Open,
    Close,
    Comma,
    Other,
}

fn tokens(src: &str) -> Vec<Tok> {
    let b = src.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        if is_ident(c) {
            let s = i;
            while i < b.len() && is_ident(b[i]) {
                i += 1;
            }
            out.push(Tok::Ident(src[s..i].to_string()));
            continue;
        }
        out.push(match c {
            b':' if b.get(i + 1) == Some(&b':') => {
                i += 1;
                Tok::Colons
            }
            b'{' => Tok::Open,
            b'}' => Tok::Close,
            b',' => Tok::Comma,
            c if c.is_ascii_whitespace() => {
                i += 1;
                continue;
            }
            _ => Tok::Other,
        });
        i += 1;
    }
    out
}

/// The paths of `toks[i..]` that start with `prefix` and go on after `::`: one path, or a
/// `{…}` group's (nested groups too). Returns the paths and the index after them.
fn expand(toks: &[Tok], mut i: usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
    let mut path = prefix;
    loop {
        match toks.get(i) {
            Some(Tok::Ident(s)) => {
                path.push(s.clone());
                i += 1;
                if toks.get(i) == Some(&Tok::Colons) {
                    i += 1;
                    continue;
                }
                out.push(path);
                return i;
            }
            Some(Tok::Open) => {
                i += 1;
                loop {
                    match toks.get(i) {
                        Some(Tok::Close) => return i + 1,
                        Some(Tok::Comma) => i += 1,
                        Some(Tok::Ident(_)) | Some(Tok::Open) => i = expand(toks, i, path.clone(), out),
                        None => return i,
                        Some(_) => i += 1,
                    }
                }
            }
            _ => {
                out.push(path);
                return i;
            }
        }
    }
}

/// Every path of `src` whose first segment is `crate`, `super`, `self` or one of `children`.
fn paths(src: &str, children: &BTreeSet<String>) -> Vec<Vec<String>> {
    let toks = tokens(&strip(src));
    let mut out = Vec::new();
    let mut i = 0;
    while i < toks.len() {
        let starts = matches!(&toks[i], Tok::Ident(s) if matches!(s.as_str(), "crate" | "super" | "self") || children.contains(s));
        let after_colons = i > 0 && toks[i - 1] == Tok::Colons;
        if starts && !after_colons && toks.get(i + 1) == Some(&Tok::Colons) {
            i = expand(&toks, i, Vec::new(), &mut out);
        } else {
            i += 1;
        }
    }
    out
}

/// `path` (as written in the module `module`) made absolute from the crate root.
fn resolve(module: &[String], path: &[String]) -> Vec<String> {
    let mut at: Vec<String> = module.to_vec();
    let mut rest = path;
    match path.first().map(String::as_str) {
        Some("crate") => {
            at.clear();
            rest = &path[1..];
        }
        Some("self") => rest = &path[1..],
        Some("super") => {
            while rest.first().map(String::as_str) == Some("super") {
                at.pop();
                rest = &rest[1..];
            }
        }
        _ => {}
    }
    at.extend(rest.iter().cloned());
    at
}

/// The crate's modules: module path → (file, its source).
fn modules(src: &Path) -> BTreeMap<Vec<String>, (String, String)> {
    fn walk(dir: &Path, base: &Path, out: &mut BTreeMap<Vec<String>, (String, String)>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, base, out);
                continue;
            }
            if p.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let rel = p.strip_prefix(base).unwrap().with_extension("");
            let mut m: Vec<String> = rel.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
            if m == ["main"] {
                continue;
            }
            if m.last().is_some_and(|l| l == "mod" || l == "lib") {
                m.pop();
            }
            let text = std::fs::read_to_string(&p).unwrap();
            out.insert(m, (rel.display().to_string(), text));
        }
    }
    let mut out = BTreeMap::new();
    walk(src, src, &mut out);
    out
}

/// `mod x;` declarations of a source.
fn children(src: &str) -> BTreeSet<String> {
    let toks = tokens(&strip(src));
    toks.windows(2).filter_map(|w| match (&w[0], &w[1]) {
        (Tok::Ident(m), Tok::Ident(name)) if m == "mod" => Some(name.clone()),
        _ => None,
    })
    .collect()
}

/// Each module's imports: the longest known module each path reaches.
fn imports(mods: &BTreeMap<Vec<String>, (String, String)>) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    mods.iter()
        .map(|(m, (_, text))| {
            let targets = paths(text, &children(text))
                .iter()
                .map(|p| resolve(m, p))
                .filter_map(|abs| (0..=abs.len()).rev().map(|n| abs[..n].to_vec()).find(|pre| mods.contains_key(pre)))
                .filter(|t| t != m && !t.is_empty())
                .collect();
            (m.clone(), targets)
        })
        .collect()
}

/// A cycle of `graph`, as its nodes in order, if it has one.
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(n: &str, graph: &BTreeMap<String, BTreeSet<String>>, state: &mut BTreeMap<String, u8>, stack: &mut Vec<String>) -> Option<Vec<String>> {
        state.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for m in graph.get(n).into_iter().flatten() {
            match state.get(m.as_str()).copied().unwrap_or(0) {
                1 => {
                    let at = stack.iter().position(|s| s == m).unwrap();
                    let mut c = stack[at..].to_vec();
                    c.push(m.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(m, graph, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in graph.keys() {
        if state.get(n.as_str()).copied().unwrap_or(0) == 0
            && let Some(c) = visit(n, graph, &mut state, &mut Vec::new())
        {
            return Some(c);
        }
    }
    None
}

/// The app's import graph between its rooms: `app::state::compare` is the state's; an item of
/// `app/mod.rs` itself is the node `app`.
fn app_graph(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> BTreeMap<String, BTreeSet<String>> {
    rooms_graph(graph, |m| match m {
        [a] if a == "app" => Some("app".into()),
        [a, r, ..] if a == "app" => Some(r.clone()),
        _ => None,
    })
}

/// The import graph between the library's top modules named in `rooms` (`pair::query` is
/// `pair`'s).
fn library_graph(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>, rooms: &[&str]) -> BTreeMap<String, BTreeSet<String>> {
    rooms_graph(graph, |m| m.first().filter(|r| rooms.contains(&r.as_str())).cloned())
}

/// `graph` between rooms, each module in the room `room` names (or in none); one room importing
/// another is one arrow.
fn rooms_graph(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>, room: impl Fn(&[String]) -> Option<String>) -> BTreeMap<String, BTreeSet<String>> {
    let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (m, targets) in graph {
        let Some(from) = room(m) else { continue };
        let entry = out.entry(from.clone()).or_default();
        entry.extend(targets.iter().filter_map(|t| room(t)).filter(|t| *t != from));
    }
    out
}

fn crate_graph() -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    imports(&modules(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src")))
}

#[test]
fn nothing_outside_the_app_imports_it() {
    let graph = crate_graph();
    assert!(graph.contains_key(&vec!["app".to_string(), "state".to_string()]), "the walk found the app's modules");
    let bad: Vec<String> = graph
        .iter()
        .filter(|(m, _)| m.first().is_none_or(|r| r != "app"))
        .flat_map(|(m, ts)| ts.iter().filter(|t| t[0] == "app").map(move |t| format!("{} → {}", m.join("::"), t.join("::"))))
        .collect();
    assert!(bad.is_empty(), "library modules import the app (move the code they need out of app/): {bad:#?}");
}

#[test]
fn the_app_has_no_import_cycle() {
    let app = app_graph(&crate_graph());
    assert!(app.get("views").is_some_and(|v| v.contains("view_3d")), "the table of views imports the views: {:?}", app.get("views"));
    assert_eq!(find_cycle(&app), None, "an import cycle in app/ (break it: move the shared item down a layer)");
}

/// Whether `src` takes the app's state mutably: `&mut AppState`, `&'a mut AppState`,
/// `&mut super::state::AppState`.
fn mut_app_state(src: &str) -> bool {
    let toks = tokens(&strip(src));
    toks.iter().enumerate().any(|(i, t)| {
        *t == Tok::Ident("mut".into()) && toks[i + 1..].iter().take_while(|t| matches!(t, Tok::Ident(_) | Tok::Colons)).last() == Some(&Tok::Ident("AppState".into()))
    })
}

/// Views read `&AppState` and return commands (issue 17, `app::view`): no view file takes or
/// holds the shared state mutably, and each view is its file and one line of the table.
#[test]
fn views_read_the_state_and_return_commands() {
    let mods = modules(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"));
    let views: Vec<(&String, &String)> = mods.iter().filter(|(m, _)| m.len() == 2 && m[0] == "app" && m[1].starts_with("view_")).map(|(m, (_, text))| (&m[1], text)).collect();
    assert!(views.len() >= 18, "the walk found the views: {}", views.len());
    let mutating: Vec<&String> = views.iter().filter(|(_, text)| mut_app_state(text)).map(|(name, _)| *name).collect();
    assert!(mutating.is_empty(), "views that change the shared state (return a `ViewCommand` instead, keep view-only memory in `ViewLocal`): {mutating:?}");
    let table = strip(&mods[&vec!["app".to_string(), "views".to_string()]].1);
    for (name, text) in &views {
        assert!(strip(text).contains("pub const VIEW"), "{name} exports its entry `VIEW`");
        assert_eq!(table.matches(&format!("super::{name}::VIEW")).count(), 1, "{name} has one line in `views::ALL`");
    }
}

/// The reader of [`views_read_the_state_and_return_commands`] on the forms it must see and those it must not.
#[test]
fn the_reader_sees_a_mutable_state() {
    for src in ["fn show(ui: &mut egui::Ui, state: &mut AppState)", "fn f<'a>(s: &'a mut AppState)", "fn f(s: &mut super::state::AppState)"] {
        assert!(mut_app_state(src), "{src}");
    }
    for src in ["fn show(ui: &mut egui::Ui, state: &AppState)", "// &mut AppState in a comment", "let s = \"&mut AppState\";", "fn f(s: &mut AppStateLike)"] {
        assert!(!mut_app_state(src), "{src}");
    }
}

/// The displayed pair is below the comparison: `compare` (model B, diffs, attention statistics)
/// reads `pair::PairModel`, and `pair` never reaches back (B's result travels beside A's scene
/// in the app's document, not inside the pair model).
#[test]
fn the_pair_model_and_the_comparison_import_one_way() {
    let lib = library_graph(&crate_graph(), &["pair", "compare"]);
    assert!(lib.get("compare").is_some_and(|t| t.contains("pair")), "compare reads the pair model: {lib:?}");
    assert_eq!(find_cycle(&lib), None, "an import cycle between pair/ and compare/ (move the shared item into the lower one)");
}

/// The reader itself, on sources with every form of path it must see and the forms it must not.
#[test]
fn the_reader_sees_every_form_of_import() {
    let kids: BTreeSet<String> = ["child".to_string()].into();
    let src = r#"
        use super::{state::{AppState, Settings}, widgets};
        use crate::app::views::ALL; // crate::app::shell in a comment
        /// [`super::doc_only`] in a doc comment
        fn f() { let s = "super::in_a_string"; child::go(); self::own::x(); super::super::up::y(); }
        let c = '"'; let l: &'static str = super::after_a_char::z;
    "#;
    let mut got: Vec<String> = paths(src, &kids).iter().map(|p| p.join("::")).collect();
    got.sort();
    assert_eq!(
        got,
        [
            "child::go",
            "crate::app::views::ALL",
            "self::own::x",
            "super::after_a_char::z",
            "super::state::AppState",
            "super::state::Settings",
            "super::super::up::y",
            "super::widgets",
        ]
    );
    let m: Vec<String> = ["app", "state", "compare"].map(String::from).to_vec();
    assert_eq!(resolve(&m, &["super".into(), "Textures".into()]), ["app", "state", "Textures"]);
    assert_eq!(resolve(&m, &["super".into(), "super".into(), "widgets".into()]), ["app", "widgets"]);
    assert_eq!(resolve(&m, &["crate".into(), "pair".into()]), ["pair"]);
}

#[test]
fn a_cycle_is_found_and_a_layered_graph_has_none() {
    let g = |edges: &[(&str, &str)]| {
        let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            out.entry(a.to_string()).or_default().insert(b.to_string());
            out.entry(b.to_string()).or_default();
        }
        out
    };
    let layered = g(&[("shell", "views"), ("views", "view_3d"), ("view_3d", "state"), ("shell", "state")]);
    assert_eq!(find_cycle(&layered), None);
    let circle = g(&[("views", "view_3d"), ("view_3d", "state"), ("state", "views")]);
    let c = find_cycle(&circle).expect("the circle through the table");
    assert_eq!(c.first(), c.last());
    assert_eq!(c.len(), 4, "{c:?}");
}
