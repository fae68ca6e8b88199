//! Helpers shared by skylane's end-to-end tests: where the built binaries and the
//! repository's config live.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Path of a workspace binary, built into the same target directory as the tests.
/// Run `cargo build --workspace` (the README's test command does) before the tests.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_default();
    dir.join(name)
}

/// A `skylane` command run from the repository root.
pub fn skylane() -> Command {
    let mut c = Command::new(bin("skylane"));
    c.current_dir(repo_root());
    c.env(
        "SKYLANE_ROUTES_DIR",
        repo_root().join("fleet-config/routes"),
    );
    c
}

/// Runs `skylane ARGS` ([`skylane`]) and returns its standard output; a failure panics with
/// its standard error.
pub fn skylane_ok(args: &[&str]) -> String {
    let out = skylane().args(args).output().expect("run skylane");
    assert!(
        out.status.success(),
        "skylane {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A temporary path as a command-line argument.
pub fn arg(p: &std::path::Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// Lines of a file that contain `what`.
pub fn lines_with(path: &Path, what: &str) -> Vec<String> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter(|l| l.contains(what))
        .map(str::to_string)
        .collect()
}

/// Runs `c` and returns its standard output; a failure panics with the command and its
/// standard error.
pub fn run_ok(c: &mut Command) -> String {
    let out = c.output().expect("run");
    assert!(
        out.status.success(),
        "{c:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A small model for the route file `route`, as `skylane demo` makes one: an envelope of
/// three auxiliary paths at `w`x`h` collected into `dir/ds.mcap`, an FCNN on a 1x2 grid
/// trained 20 epochs into `dir/model`, whose path it gives.
pub fn collect_and_train(dir: &Path, route: &Path, w: u32, h: u32) -> PathBuf {
    let ds = dir.join("ds.mcap");
    let model = dir.join("model");
    run_ok(
        skylane()
            .args(["collect", "--aux-paths", "3", "--width"])
            .arg(w.to_string())
            .arg("--height")
            .arg(h.to_string())
            .arg("--route")
            .arg(route)
            .arg("--out")
            .arg(&ds),
    );
    run_ok(
        skylane()
            .args(["train", "--head", "fcnn", "--grid", "1x2", "--epochs", "20"])
            .arg("--input")
            .arg(format!("{w}x{h}"))
            .arg("--dataset")
            .arg(&ds)
            .arg("--out")
            .arg(&model),
    );
    model
}
