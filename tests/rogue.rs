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
//! - `fly`: a drone with its own certificate reporting flights it chooses: N flights under
//!   different flight ids, each the same perfect pass along the route (samples of
//!   `skylane_telemetry::simulate`, the stand-in drone), claiming any model version and
//!   sha256, optionally ending in its own claim of a crash; as fast as the link takes them
//!   (the ground judges the drone's clock, `time_s`, not the arrival).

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
    /// Report flights as drone `--drone` (its certificate in the Zenoh flags).
    Fly {
        #[command(flatten)]
        zenoh: skylane_zenoh::ZenohArgs,
        /// The drone whose telemetry key is used (the certificate's).
        #[arg(long)]
        drone: String,
        /// Route name.
        #[arg(long)]
        route: String,
        /// Route files folder.
        #[arg(long)]
        routes_dir: std::path::PathBuf,
        /// Flight id prefix: flights PREFIX-0 .. PREFIX-(N-1).
        #[arg(long)]
        flight: String,
        /// How many flights (the same pass each time).
        #[arg(long, default_value_t = 1)]
        flights: usize,
        /// Model version claimed.
        #[arg(long)]
        model_version: u64,
        /// Model sha256 claimed.
        #[arg(long)]
        model_sha256: String,
        /// End each flight with the drone's own claim of a crash.
        #[arg(long)]
        crash: bool,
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

/// Sample interval of a reported flight on the drone's clock, seconds.
const FLY_DT_S: f64 = 0.1;
/// Flight time past the route's length at its speed, seconds (the ground completes a
/// flight at its closest approach to the goal, once the distance grows again).
const FLY_EXTRA_S: f64 = 3.0;
/// How long a crashing flight's last sample (the drone's claim) is held back after the rest
/// of the flight: many of the rollout controller's looks (every 0.5 s), well within the
/// ground's wait for a final sample (`skylane_telemetry::defaults::FLIGHT_CLOSE_GRACE`).
const CLAIM_HOLD: Duration = Duration::from_secs(3);

/// Puts `n` flights of `drone` (see the module doc); returns what it put.
fn fly(
    s: &zenoh::Session,
    drone: &str,
    route: &skylane_core::Route,
    prefix: &str,
    n: usize,
    model: (u64, String),
    crash: bool,
) -> serde_json::Value {
    use skylane_telemetry::simulate::{sample, SimSpec};
    let length: f64 = route
        .waypoints
        .windows(2)
        .map(|w| (w[1] - w[0]).norm())
        .sum();
    let samples = ((length / route.speed_mps + FLY_EXTRA_S) / FLY_DT_S).ceil() as u64;
    let _token = s
        .liveliness()
        .declare_token(skylane_core::keys::drone_alive(drone))
        .wait()
        .ok();
    let Ok(publisher) = s
        .declare_publisher(skylane_core::keys::telemetry(drone))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
    else {
        return serde_json::json!({"connected": true, "error": "no publisher"});
    };
    let deadline = Instant::now() + Duration::from_secs(15);
    while !publisher
        .matching_status()
        .wait()
        .map(|m| m.matching())
        .unwrap_or(false)
        && Instant::now() < deadline
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut put = 0u64;
    for i in 0..n {
        let spec = SimSpec {
            drones: vec![drone.to_string()],
            route: route.clone(),
            flight_id: format!("{prefix}-{i}"),
            rate_hz: 1.0 / FLY_DT_S,
            first_seq: 0,
            end_seq: samples,
            finish: true,
            model: Some(model.clone()),
            wait_for_subscriber: None,
            lose: Vec::new(),
        };
        for seq in 0..spec.end_seq {
            let mut x = sample(&spec, drone, seq);
            if crash && seq + 1 == spec.end_seq {
                // The race, on purpose: the route is flown out (the ground judged the flight
                // completed from its positions samples ago) and the crash only the drone saw
                // comes on its last sample, held back past several of the gate's looks.
                std::thread::sleep(CLAIM_HOLD);
                x.state = skylane_core::wire::FlightState::Crashed;
                x.outcome = Some(skylane_core::Completion::Crashed {
                    time_s: x.time_s,
                    position: [x.pose.x, x.pose.y, x.pose.z],
                    object: "block 1".into(),
                });
            }
            let Ok(json) = serde_json::to_vec(&x) else {
                continue;
            };
            if publisher.put(json).wait().is_ok() {
                put += 1;
            }
            // Paced lightly: the link and the ground's ingest keep up.
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    // Let the last samples leave before the session closes.
    std::thread::sleep(Duration::from_millis(500));
    serde_json::json!({"connected": true, "flights": n, "samples": put})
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
        Cmd::Fly {
            zenoh,
            drone,
            route,
            routes_dir,
            flight,
            flights,
            model_version,
            model_sha256,
            crash,
        } => match (
            open(&zenoh),
            skylane_core::Route::resolve(&route, &routes_dir),
        ) {
            (Err(e), _) => serde_json::json!({"connected": false, "error": e}),
            (_, Err(e)) => serde_json::json!({"connected": false, "error": e.to_string()}),
            (Ok(s), Ok(route)) => {
                let out = fly(
                    &s,
                    &drone,
                    &route,
                    &flight,
                    flights,
                    (model_version, model_sha256),
                    crash,
                );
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
