//! What the README promises a new user (issue 8 item 13): its install command runs with and
//! without `sudo`, every screenshot from the random-weight test checkpoint says so under it and
//! the README leads with ones that mean something, and `cargo test` itself does not print
//! Mesa's "XDG_RUNTIME_DIR is invalid or not set" on each adapter probe.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn readme() -> String {
    std::fs::read_to_string(repo().join("README.md")).expect("README.md")
}

/// The first ```sh block: the quick start's install-and-run command.
fn install_command(readme: &str) -> String {
    let start = readme.find("```sh\n").expect("an sh block") + "```sh\n".len();
    let len = readme[start..].find("```").expect("its end");
    readme[start..start + len].trim().to_string()
}

/// Runs `script` with only stand-ins on the PATH: `id -u` answers `uid`, `apt-get` and `cargo`
/// log their arguments, and `sudo` (when `with_sudo`) logs itself and runs the rest. Returns the
/// exit status and the log.
fn run_with_stand_ins(script: &str, uid: u32, with_sudo: bool) -> (bool, String) {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::Builder::new().prefix("d2viz-readme-").tempdir().expect("temp dir");
    let log = dir.path().join("log");
    let bin = dir.path().join("bin");
    std::fs::create_dir(&bin).expect("bin");
    let mut tools = vec![
        ("id", format!("#!/bin/sh\necho {uid}\n")),
        ("apt-get", format!("#!/bin/sh\necho \"apt-get $1\" >> '{}'\n", log.display())),
        ("cargo", format!("#!/bin/sh\necho \"cargo $1\" >> '{}'\n", log.display())),
    ];
    if with_sudo {
        tools.push(("sudo", format!("#!/bin/sh\nprintf 'sudo ' >> '{}'\nexec \"$@\"\n", log.display())));
    }
    for (name, body) in tools {
        let p = bin.join(name);
        std::fs::write(&p, body).expect("stand-in");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    }
    let out = Command::new("/bin/bash").arg("-c").arg(script).env_clear().env("PATH", &bin).output().expect("bash");
    (out.status.success(), std::fs::read_to_string(&log).unwrap_or_default() + &String::from_utf8_lossy(&out.stderr))
}

#[test]
fn the_install_command_works_as_root_without_sudo_and_as_a_user_with_it() {
    let cmd = install_command(&readme());
    assert!(cmd.contains("apt-get install") && cmd.contains("cargo run --release"), "{cmd}");
    // Root in a container: no sudo at all.
    let (ok, log) = run_with_stand_ins(&cmd, 0, false);
    assert!(ok, "as root without sudo: {log}");
    assert_eq!(log.lines().collect::<Vec<_>>(), ["apt-get update", "apt-get install", "cargo run"], "as root: {log}");
    // A user: the package steps go through sudo.
    let (ok, log) = run_with_stand_ins(&cmd, 1000, true);
    assert!(ok, "as a user: {log}");
    assert_eq!(log.lines().collect::<Vec<_>>(), ["sudo apt-get update", "sudo apt-get install", "cargo run"], "as a user: {log}");
}

/// `(alt text, path, the next non-empty line)` of every image in the README.
fn images(readme: &str) -> Vec<(String, String, String)> {
    let lines: Vec<&str> = readme.lines().collect();
    let mut out = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let Some(rest) = line.trim().strip_prefix("![") else { continue };
        let (alt, rest) = rest.split_once("](").expect("an image link");
        let path = rest.split_once(')').expect("its end").0;
        let next = lines[i + 1..].iter().find(|l| !l.trim().is_empty()).copied().unwrap_or_default();
        out.push((alt.to_string(), path.to_string(), next.to_string()));
    }
    out
}

#[test]
fn random_weight_screenshots_say_so_and_the_readme_leads_with_meaningful_ones() {
    let readme = readme();
    let imgs = images(&readme);
    assert!(imgs.len() >= 3, "{imgs:?}");
    // screenshots/make.sh renders screenshots/*.png from MODEL (the random-weight checkpoint by
    // default) and screenshots/synthetic/*.png from a synthetic pair's exact ground truth.
    let make = std::fs::read_to_string(repo().join("screenshots/make.sh")).expect("make.sh");
    assert!(make.contains("RANDOM-WEIGHTS.pth") && make.contains("--gt assets/synthetic/"), "make.sh changed: update this test");
    for (alt, path, next) in &imgs {
        assert!(repo().join(path).is_file(), "{path} is missing");
        let synthetic = Path::new(path).starts_with("screenshots/synthetic");
        assert!(synthetic || Path::new(path).starts_with("screenshots"), "{path}: not made by screenshots/make.sh");
        if !synthetic {
            let says = |t: &str| t.to_lowercase().contains("random-weight");
            assert!(says(alt) || says(next), "{path}: say under it that it comes from the random-weight test checkpoint");
        }
    }
    assert!(Path::new(&imgs[0].1).starts_with("screenshots/synthetic"), "the README leads with {}", imgs[0].1);
}

/// Not only a check of its own: the child that `cargo_test_gives_mesa_a_runtime_dir` runs.
/// Probes every adapter (Vulkan and GL, whose EGL probe is what asks for a Wayland display).
#[test]
fn an_adapter_probe_finds_lavapipe() {
    let gpu = d2viz::backend::gpu::GpuBackend::new(true);
    assert!(gpu.is_ok(), "{:?}", gpu.err().map(|e| e.to_string()));
}

#[test]
fn cargo_test_gives_mesa_a_runtime_dir() {
    // The test binaries (and the binaries they start) inherit XDG_RUNTIME_DIR from cargo's
    // `[env]` (.cargo/config.toml) when the environment has none: no `set_var` in any test.
    let dir = std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from);
    assert!(dir.as_ref().is_some_and(|d| d.is_absolute()), "XDG_RUNTIME_DIR {dir:?}: Mesa wants an absolute path");
    // And what a user sees: this test binary probing adapters prints nothing about it.
    let out = Command::new(std::env::current_exe().expect("test binary"))
        .args(["--exact", "an_adapter_probe_finds_lavapipe", "--nocapture", "--test-threads=1"])
        .output()
        .expect("run the probe");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the probe failed: {stderr}");
    assert!(!stderr.contains("XDG_RUNTIME_DIR"), "{stderr}");
}
