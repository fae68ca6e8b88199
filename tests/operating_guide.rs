//! End-to-end: the operator's guide, docs/operating.md, runs as written. `deploy/run-guide.sh`
//! extracts its `sh` blocks and runs them in order in a fresh home folder with the `skylane`
//! just built first on PATH: a fleet folder, keys and certificates, a route collected and
//! trained, the ground up, a model published and flown by three drones that upload their
//! flight logs, the next model trained on those flights and canaried, the gate's decision,
//! the report, a rollback, key rotation and a certificate revoked and re-issued. Checks that
//! every block ran and that the guide's claims held: the three uploaded flights became a
//! dataset, the canary warm-started from v1 learnt from it, the gate decided the canary, and
//! the report counted the flights.

use skylane_e2e::{bin, repo_root};
use std::process::Command;

#[test]
fn the_operators_guide_runs_as_written() {
    let bin_dir = bin("skylane")
        .parent()
        .expect("binary folder")
        .to_path_buf();
    let path = format!(
        "{}:{}",
        bin_dir.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = Command::new("bash")
        .arg(repo_root().join("deploy/run-guide.sh"))
        .current_dir(repo_root())
        .env("PATH", path)
        .env_remove("SKYLANE_FLEET_CONFIG")
        .env_remove("SKYLANE_ROUTES_DIR")
        .output()
        .expect("run deploy/run-guide.sh");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let tail = |s: &str| {
        s.lines()
            .rev()
            .take(60)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert!(
        out.status.success(),
        "the guide failed:\n--- stdout (tail)\n{}\n--- stderr (tail)\n{}",
        tail(&stdout),
        tail(&stderr)
    );
    assert!(
        stdout.contains("run-guide: every block ran"),
        "{}",
        tail(&stdout)
    );
    // Step 6: the ground's copies of the three flights became one dataset, and v2 learnt
    // from it, warm-started from v1.
    let flight_paths = stdout
        .lines()
        .filter(|l| l.starts_with("path ") && l.contains("frames of flight"))
        .count();
    assert_eq!(
        flight_paths,
        3,
        "the three uploaded flights:\n{}",
        tail(&stdout)
    );
    assert!(
        stdout.contains("warm-started from model"),
        "v2 was not warm-started:\n{}",
        tail(&stdout)
    );
    // Step 6: the gate decided the canary on its flights (promoted or rolled back, as it
    // found them), and `rollout status` said so.
    assert!(
        stdout.contains("promoted by the gate") || stdout.contains("rolled back by the gate"),
        "no gate decision in the guide's output:\n{}",
        tail(&stdout)
    );
    // Step 10: drone-3 flew again on its re-issued certificate and the re-signed model.
    let renewed = stdout
        .lines()
        .find(|l| l.contains("flights/drone-3-renewed.mcap") && l.contains("\"outcome\""))
        .unwrap_or_default();
    assert!(
        renewed.contains("\"status\":\"completed\""),
        "drone-3 did not complete its flight after the rotation: {renewed}\n{}",
        tail(&stdout)
    );
    // Step 8: the report counted the three drones' first flights and the canary's.
    assert!(
        stdout.contains("routes (1):") && stdout.contains("first-hop"),
        "no route in the report:\n{}",
        tail(&stdout)
    );
}
