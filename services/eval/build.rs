//! Records the code version of what flies an evaluation, for `skylane reproduce`'s cache and
//! its results page: a sha256 over the sources a closed-loop flight runs (the simulator, the
//! flight loop, eval's pilots and flight series, the core's metric/label/route code, and the
//! models' inference code), and the git commit they were built from. What only reads or
//! presents flights (statistics, plots, the results page) is left out, so changing it does
//! not force every flight to be flown again: the page recomputes the statistics itself.

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Folders (recursively) and files whose content decides how a flight flies and is judged.
const SOURCES: &[&str] = &[
    "../sim/src",
    "../flight/src",
    "src/run.rs",
    "src/pilots.rs",
    "src/report.rs",
    "../core/src/metrics.rs",
    "../core/src/label.rs",
    "../core/src/params.rs",
    "../core/src/geometry.rs",
    "../core/src/route.rs",
    "../../models/src/model.rs",
    "../../models/src/heads.rs",
    "../../models/src/backbone.rs",
];

fn files(p: &Path, out: &mut Vec<PathBuf>) {
    if p.is_dir() {
        if let Ok(rd) = std::fs::read_dir(p) {
            for e in rd.flatten() {
                files(&e.path(), out);
            }
        }
    } else if p.is_file() {
        out.push(p.to_path_buf());
    }
}

fn git(args: &[&str]) -> Option<String> {
    let o = Command::new("git").args(args).output().ok()?;
    o.status
        .success()
        .then(|| String::from_utf8_lossy(&o.stdout).trim().to_string())
}

fn main() {
    let mut all = Vec::new();
    for s in SOURCES {
        println!("cargo:rerun-if-changed={s}");
        files(Path::new(s), &mut all);
    }
    all.sort();
    let mut h = Sha256::new();
    for f in &all {
        h.update(f.to_string_lossy().as_bytes());
        h.update([0]);
        h.update(std::fs::read(f).unwrap_or_default());
        h.update([0]);
    }
    let digest: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    println!("cargo:rustc-env=SKYLANE_FLIGHT_CODE_SHA256={digest}");

    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    // Uncommitted changes to these sources make the commit "+dirty".
    let mut status = vec!["status", "--porcelain", "--untracked-files=no", "--"];
    status.extend_from_slice(SOURCES);
    let dirty = git(&status).is_some_and(|s| !s.is_empty());
    println!(
        "cargo:rustc-env=SKYLANE_GIT_COMMIT={commit}{}",
        if dirty { "+dirty" } else { "" }
    );
    if let Some(dir) = git(&["rev-parse", "--git-dir"]) {
        let dir = PathBuf::from(dir);
        println!("cargo:rerun-if-changed={}", dir.join("HEAD").display());
        if let Some(r) = git(&["symbolic-ref", "-q", "HEAD"]) {
            println!("cargo:rerun-if-changed={}", dir.join(r).display());
        }
    }
}
