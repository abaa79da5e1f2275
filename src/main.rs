use clap::Parser;

fn main() {
    quiet_mesa_runtime_dir();
    let cli = d2viz::cli::Cli::parse();
    let app = d2viz::cli::AppEntry { window: d2viz::app::run_native, snapshot: d2viz::app::snapshot::run };
    if let Err(err) = d2viz::cli::run(cli, app) {
        // One line naming the problem; the chain of causes joined with ": ".
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

/// Mesa prints "XDG_RUNTIME_DIR is invalid or not set" on every adapter probe when the variable
/// is missing (headless machines, CI); give it a private folder instead.
fn quiet_mesa_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let user = std::env::var("USER").unwrap_or_else(|_| "user".into());
    let dir = std::env::temp_dir().join(format!("d2viz-runtime-{user}"));
    if std::fs::create_dir_all(&dir).is_ok() {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        // SAFETY: called first thing in main, before any other thread exists.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
    }
}
