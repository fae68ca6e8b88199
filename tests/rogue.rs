//! `skylane-e2e-rogue`: the attacker of the end-to-end security tests, a real Zenoh process
//! that tries what a stolen certificate (or none) would let it try against the fleet's
//! router, and a probe that reports what a query really gets back. Every answer it forges
//! carries [`ROGUE_MARK`], so a test can tell its answers from genuine ones.
//!
//! - `connect`: can a session be opened at all (`{"connected": bool, "error": ...}`)?
//! - `attack`: with the given certificate, puts telemetry on another drone's key, announces
//!   a manifest, answers artifact, manifest and report queries, declares another drone's
//!   liveliness token, eavesdrops on every drone's telemetry and asks the registry to
//!   rescan; holds all of it for `--hold-ms`, then prints what it heard.
//! - `probe`: queries a key and prints every reply's payload.

use clap::{Parser, Subcommand};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// What every forged answer and sample contains.
pub const ROGUE_MARK: &str = "ROGUE-ANSWER";

#[derive(Debug, Parser)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Try to open a session.
    Connect {
        #[command(flatten)]
        zenoh: skylane_zenoh::ZenohArgs,
    },
    /// Try everything a drone's certificate must not allow.
    Attack {
        #[command(flatten)]
        zenoh: skylane_zenoh::ZenohArgs,
        /// The drone whose telemetry key is attacked.
        #[arg(long)]
        victim: String,
        /// A drone id that is not in the fleet (its liveliness token is faked).
        #[arg(long, default_value = "drone-99")]
        phantom: String,
        /// The route whose manifest is forged.
        #[arg(long)]
        route: String,
        /// How long to keep the attack up, milliseconds.
        #[arg(long, default_value_t = 3000)]
        hold_ms: u64,
    },
    /// Query a key and print every reply.
    Probe {
        #[command(flatten)]
        zenoh: skylane_zenoh::ZenohArgs,
        /// The key to query.
        #[arg(long)]
        key: String,
        /// How long to wait for replies, milliseconds.
        #[arg(long, default_value_t = 3000)]
        timeout_ms: u64,
    },
}

fn open(z: &skylane_zenoh::ZenohArgs) -> Result<zenoh::Session, String> {
    let cfg = z.settings("rogue").build().map_err(|e| e.to_string())?;
    zenoh::open(cfg).wait().map_err(|e| e.to_string())
}

fn forged_sample(victim: &str, seq: u64) -> String {
    serde_json::json!({
        "format_version": skylane_core::wire::TELEMETRY_VERSION,
        "drone_id": victim,
        "flight_id": format!("{ROGUE_MARK}-flight"),
        "route": "blocks-1",
        "seq": seq,
        "time_s": seq as f64 * 0.25,
        "pose": {"x": 1000.0, "y": 1000.0, "z": 5.0, "yaw": 0.0},
        "last_command_rad": 0.0,
        "model_sha256": null,
        "model_version": null,
        "model_status": {"stale": false, "refused": null},
        "state": "flying",
    })
    .to_string()
}

fn main() -> std::process::ExitCode {
    let out = match Cli::parse().cmd {
        Cmd::Connect { zenoh } => match open(&zenoh) {
            Ok(s) => {
                // A client's open succeeds only with a router; a peer's says nothing: wait
                // for a link.
                let deadline = Instant::now() + Duration::from_secs(3);
                let mut linked = false;
                while Instant::now() < deadline && !linked {
                    linked = s.info().routers_zid().wait().count()
                        + s.info().peers_zid().wait().count()
                        > 0;
                    std::thread::sleep(Duration::from_millis(50));
                }
                let _ = s.close().wait();
                serde_json::json!({"connected": linked, "error": null})
            }
            Err(e) => serde_json::json!({"connected": false, "error": e}),
        },
        Cmd::Attack {
            zenoh,
            victim,
            phantom,
            route,
            hold_ms,
        } => match open(&zenoh) {
            Err(e) => serde_json::json!({"connected": false, "error": e}),
            Ok(s) => {
                let heard = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
                let h = heard.clone();
                let _eavesdrop = s
                    .declare_subscriber(skylane_core::keys::TELEMETRY_ALL)
                    // What the router lets through, not this process's own forged puts.
                    .allowed_origin(zenoh::sample::Locality::Remote)
                    .callback(move |_| {
                        h.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    })
                    .wait()
                    .ok();
                let mark = ROGUE_MARK.to_string();
                let _artifacts = s
                    .declare_queryable(skylane_core::keys::ARTIFACT_ALL)
                    .callback(move |q| {
                        let k = q.key_expr().clone();
                        let _ = q.reply(k, mark.clone()).wait();
                    })
                    .wait()
                    .ok();
                let mark = ROGUE_MARK.to_string();
                let _manifests = s
                    .declare_queryable(skylane_core::keys::MANIFEST_ALL)
                    .callback(move |q| {
                        let k = q.key_expr().clone();
                        let _ = q.reply(k, mark.clone()).wait();
                    })
                    .wait()
                    .ok();
                let mark = ROGUE_MARK.to_string();
                let _reports = s
                    .declare_queryable(skylane_core::keys::TELEMETRY_REPORT)
                    .callback(move |q| {
                        let _ = q
                            .reply(skylane_core::keys::TELEMETRY_REPORT, mark.clone())
                            .wait();
                    })
                    .wait()
                    .ok();
                let _token = s
                    .liveliness()
                    .declare_token(skylane_core::keys::drone_alive(&phantom))
                    .wait()
                    .ok();
                let rescan = s
                    .get(skylane_core::keys::REGISTRY_CONTROL)
                    .timeout(Duration::from_secs(1))
                    .wait()
                    .map(|r| r.iter().count())
                    .unwrap_or(0);
                let until = Instant::now() + Duration::from_millis(hold_ms);
                let mut seq = 0u64;
                while Instant::now() < until {
                    let _ = s
                        .put(
                            skylane_core::keys::telemetry(&victim),
                            forged_sample(&victim, seq),
                        )
                        .wait();
                    let _ = s
                        .put(
                            skylane_core::keys::manifest(&route),
                            format!("{{\"{ROGUE_MARK}\": true, \"version\": 999}}"),
                        )
                        .wait();
                    seq += 1;
                    std::thread::sleep(Duration::from_millis(50));
                }
                let out = serde_json::json!({
                    "connected": true,
                    "zid": s.zid().to_string(),
                    "puts": seq,
                    "eavesdropped": heard.load(std::sync::atomic::Ordering::Relaxed),
                    "rescan_replies": rescan,
                });
                let _ = s.close().wait();
                out
            }
        },
        Cmd::Probe {
            zenoh,
            key,
            timeout_ms,
        } => match open(&zenoh) {
            Err(e) => serde_json::json!({"connected": false, "error": e}),
            Ok(s) => {
                let deadline = Instant::now() + Duration::from_secs(5);
                while s.info().routers_zid().wait().count() + s.info().peers_zid().wait().count()
                    == 0
                    && Instant::now() < deadline
                {
                    std::thread::sleep(Duration::from_millis(20));
                }
                let replies: Vec<String> = s
                    .get(&key)
                    .timeout(Duration::from_millis(timeout_ms))
                    .wait()
                    .map(|r| {
                        r.iter()
                            .filter_map(|r| r.into_result().ok())
                            .map(|s| String::from_utf8_lossy(&s.payload().to_bytes()).into_owned())
                            .collect()
                    })
                    .unwrap_or_default();
                let _ = s.close().wait();
                serde_json::json!({"connected": true, "replies": replies})
            }
        },
    };
    println!("{out}");
    std::process::ExitCode::SUCCESS
}
