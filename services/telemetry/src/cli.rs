//! `skylane-telemetry`: the fleet telemetry service (`serve`), and a stand-in fleet
//! (`simulate`) that publishes telemetry like N drones, for tests and benchmarks.
//!
//! The command line lives in the library so that two binaries run it: `skylane-telemetry`
//! (systemd) and `skylane service telemetry` (the `skylane` binary runs every service
//! itself). Like a binary's front, it returns `anyhow` errors with context.

use anyhow::Context;
use clap::{Parser, Subcommand};
use skylane_telemetry::fair::RateLimits;
use skylane_telemetry::service::{self, LiveConfig, TelemetryConfig, DEFAULT_CHECKPOINT_INTERVAL};
use skylane_telemetry::simulate::{self, SimSpec};
use skylane_telemetry::store::DbSpec;
use skylane_telemetry::{defaults, foxfeed::FeedConfig, http::HttpConfig, live::AlertSettings};
use skylane_zenoh::defaults::TELEMETRY_ID;
use skylane_zenoh::ZenohArgs;
use std::path::PathBuf;

/// The `skylane-telemetry` command line.
#[derive(Debug, Parser)]
#[command(
    name = "skylane-telemetry",
    version,
    about = "skylane's fleet telemetry service"
)]
pub struct Cli {
    /// What to run.
    #[command(subcommand)]
    pub cmd: Cmd,
}

/// `skylane-telemetry` subcommands.
#[derive(Debug, Subcommand)]
pub enum Cmd {
    /// Aggregate the fleet's telemetry until Ctrl-C / SIGTERM.
    Serve {
        /// Route files folder.
        #[arg(long, env = "SKYLANE_ROUTES_DIR")]
        routes_dir: Option<PathBuf>,
        /// State folder (the embedded flight history database `flights.sqlite`; an older
        /// `fleet-state.json` is imported from it once).
        #[arg(long)]
        state_dir: Option<PathBuf>,
        /// The flight history database: `postgres://USER@HOST:PORT/DB`, or an SQLite file
        /// (default: STATE_DIR/flights.sqlite).
        #[arg(long)]
        db: Option<String>,
        /// Interval between checkpoints of the flights in progress, milliseconds.
        #[arg(long, alias = "snapshot-ms", default_value_t = DEFAULT_CHECKPOINT_INTERVAL.as_millis() as u64)]
        checkpoint_ms: u64,
        /// An ended flight stays in memory (the live view, late samples) this long after its
        /// last sample, milliseconds.
        #[arg(long, default_value_t = defaults::FLUSH_QUIET.as_millis() as u64)]
        ended_linger_ms: u64,
        /// This service's shard name (its checkpoints and counters in a shared database).
        #[arg(long, default_value = "main")]
        shard: String,
        /// The drones this shard takes, as a key expression chunk (`*`: all; `east-*`).
        #[arg(long, default_value = "*")]
        drones: String,
        /// Samples per second one drone may send, sustained.
        #[arg(long, default_value_t = defaults::SAMPLE_RATE_PER_DRONE)]
        sample_rate: f64,
        /// Samples one drone may send at once above its rate.
        #[arg(long, default_value_t = defaults::SAMPLE_BURST_PER_DRONE)]
        sample_burst: f64,
        /// New flights one drone may start per hour, sustained.
        #[arg(long, default_value_t = defaults::FLIGHTS_PER_HOUR_PER_DRONE)]
        flights_per_hour: f64,
        /// New flights one drone may start at once above its rate.
        #[arg(long, default_value_t = defaults::FLIGHT_BURST_PER_DRONE)]
        flight_burst: f64,
        /// Serve the operator's dashboard on ADDR (port 0: any free port), or `off`.
        /// Another address than loopback needs --http-token-file.
        #[arg(long, default_value = defaults::HTTP_ADDR)]
        http: String,
        /// A file holding the token every dashboard request must carry (required when
        /// --http is not a loopback address).
        #[arg(long)]
        http_token_file: Option<PathBuf>,
        /// Serve the dashboard over HTTPS with DIR/cert.pem and DIR/key.pem (e.g. the
        /// `skylane-dashboard` folder `skylane certs init` issues from the fleet's CA).
        #[arg(long, value_name = "DIR")]
        http_tls: Option<PathBuf>,
        /// A dashboard session (what the token exchanges for) lasts this long, seconds.
        #[arg(long, default_value_t = defaults::HTTP_SESSION_TTL.as_secs())]
        http_session_s: u64,
        /// Serve the Foxglove WebSocket feed on ADDR (port 0: any free port), or `off`.
        /// Another address than loopback needs --foxglove-token-file.
        #[arg(long, default_value = defaults::FOXGLOVE_ADDR)]
        foxglove: String,
        /// A file holding the token every Foxglove client must present
        /// (`ws://HOST:PORT/?token=TOKEN` or `Authorization: Bearer TOKEN`).
        #[arg(long)]
        foxglove_token_file: Option<PathBuf>,
        /// Another origin whose pages may open the Foxglove feed (repeatable; Foxglove's
        /// own app origins and native clients, which send none, always may).
        #[arg(long = "foxglove-origin", value_name = "ORIGIN")]
        foxglove_origins: Vec<String>,
        /// Most Foxglove clients at once.
        #[arg(long, default_value_t = defaults::FOXGLOVE_MAX_CLIENTS)]
        foxglove_max_clients: usize,
        /// Alert when a drone is farther than this from its route, metres.
        #[arg(long, default_value_t = defaults::ALERT_CROSS_TRACK_M)]
        alert_cross_track_m: f64,
        /// Alert when a flight in progress sends nothing for this long, seconds.
        #[arg(long, default_value_t = defaults::ALERT_GAP_S)]
        alert_gap_s: f64,
        /// Zenoh (default identity with --certs: skylane-telemetry).
        #[command(flatten)]
        net: ZenohArgs,
    },
    /// Publish simulated telemetry of N drones along a route.
    Simulate {
        /// Route name or file.
        #[arg(long)]
        route: String,
        /// Route files folder.
        #[arg(long, env = "SKYLANE_ROUTES_DIR")]
        routes_dir: Option<PathBuf>,
        /// Number of drones (ids PREFIX-1 .. PREFIX-N).
        #[arg(long, default_value_t = 1)]
        drones: usize,
        /// Drone id prefix.
        #[arg(long, default_value = "sim")]
        prefix: String,
        /// Explicit drone ids (repeatable; replaces --drones/--prefix).
        #[arg(long)]
        id: Vec<String>,
        /// Flight id.
        #[arg(long, default_value = "f1")]
        flight: String,
        /// Fly this many flights one after the other, each to its end and the ground's
        /// receipt (lock-step), with ids FLIGHT-1 .. FLIGHT-N (1: one flight named FLIGHT).
        #[arg(long, default_value_t = 1)]
        flights: u64,
        /// Report running this model registry version (with --model-sha256).
        #[arg(long, requires = "model_sha256")]
        model_version: Option<u64>,
        /// Report running the model of this artifact sha256 (with --model-version).
        #[arg(long, requires = "model_version")]
        model_sha256: Option<String>,
        /// Samples per second per drone.
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
        /// First sequence number.
        #[arg(long, default_value_t = 0)]
        first_seq: u64,
        /// One past the last sequence number.
        #[arg(long)]
        end_seq: u64,
        /// Mark the last sample as done.
        #[arg(long)]
        finish: bool,
        /// Wait up to this many milliseconds for the telemetry service to subscribe.
        #[arg(long)]
        wait_subscriber_ms: Option<u64>,
        /// Stand in for a lossy link: do not put this sequence number the first time, only
        /// when the telemetry service asks for it again (repeatable).
        #[arg(long)]
        lose: Vec<u64>,
        /// Zenoh (default identity with --certs: the first drone id).
        #[command(flatten)]
        net: ZenohArgs,
    },
}

/// `off`, or a socket address.
fn address(flag: &str, v: &str) -> anyhow::Result<Option<std::net::SocketAddr>> {
    if v.eq_ignore_ascii_case("off") {
        return Ok(None);
    }
    v.parse()
        .map(Some)
        .with_context(|| format!("--{flag} {v:?}: expected HOST:PORT (e.g. 127.0.0.1:8080) or off"))
}

/// A shard name: letters, digits, `-`, `_`.
fn shard_name(v: &str) -> anyhow::Result<String> {
    if !v.is_empty()
        && v.len() <= 64
        && v.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        Ok(v.to_string())
    } else {
        anyhow::bail!("--shard {v:?}: expected 1-64 letters, digits, '-' or '_'")
    }
}

/// The drones' key expression chunk: one chunk (no `/`), `*`, or a name with Zenoh's
/// sub-chunk wildcard `$*` in it (`east-$*`).
fn drone_chunk(v: &str) -> anyhow::Result<String> {
    let ok = !v.is_empty()
        && v.len() <= 128
        && v.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '*' | '.' | '$'))
        && zenoh::key_expr::KeyExpr::try_from(format!("skylane/telemetry/{v}")).is_ok();
    if ok {
        Ok(v.to_string())
    } else {
        anyhow::bail!("--drones {v:?}: expected one key expression chunk such as * or east-$*")
    }
}

/// A positive, finite number of a flag.
fn positive(flag: &str, v: f64) -> anyhow::Result<f64> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        anyhow::bail!("--{flag} must be a positive number, not {v}")
    }
}

/// Runs a parsed command line until it is done or Ctrl-C / SIGTERM.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?
        .block_on(run_async(cli))
}

async fn run_async(cli: Cli) -> anyhow::Result<()> {
    match cli.cmd {
        Cmd::Serve {
            routes_dir,
            state_dir,
            db,
            checkpoint_ms,
            ended_linger_ms,
            shard,
            drones,
            sample_rate,
            sample_burst,
            flights_per_hour,
            flight_burst,
            http,
            http_token_file,
            http_tls,
            http_session_s,
            foxglove,
            foxglove_token_file,
            foxglove_origins,
            foxglove_max_clients,
            alert_cross_track_m,
            alert_gap_s,
            net,
        } => {
            let live = LiveConfig {
                http: address("http", &http)?
                    .map(|a| {
                        HttpConfig::new(a, http_token_file.as_deref()).map(|c| {
                            c.with_tls(http_tls.clone())
                                .with_session_ttl(std::time::Duration::from_secs(http_session_s))
                        })
                    })
                    .transpose()?,
                foxglove: address("foxglove", &foxglove)?
                    .map(|a| {
                        FeedConfig::new(
                            a,
                            foxglove_token_file.as_deref(),
                            &foxglove_origins,
                            foxglove_max_clients,
                        )
                    })
                    .transpose()?,
                alerts: AlertSettings {
                    cross_track_m: positive("alert-cross-track-m", alert_cross_track_m)?,
                    gap_s: positive("alert-gap-s", alert_gap_s)?,
                },
            };
            let zenoh = net.settings(TELEMETRY_ID).build()?;
            let cfg = TelemetryConfig {
                zenoh,
                routes_dir: routes_dir.unwrap_or_else(skylane_core::default_routes_dir),
                state_dir,
                db: db.as_deref().map(DbSpec::parse),
                checkpoint_interval: std::time::Duration::from_millis(checkpoint_ms.max(1)),
                ended_linger: std::time::Duration::from_millis(ended_linger_ms),
                limits: RateLimits {
                    samples_per_s: positive("sample-rate", sample_rate)?,
                    sample_burst: positive("sample-burst", sample_burst)?,
                    flights_per_hour: positive("flights-per-hour", flights_per_hour)?,
                    flight_burst: positive("flight-burst", flight_burst)?,
                },
                shard: shard_name(&shard)?,
                drones: drone_chunk(&drones)?,
                live,
            };
            service::run(cfg, skylane_core::process::shutdown_signal()).await?;
        }
        Cmd::Simulate {
            route,
            routes_dir,
            drones,
            prefix,
            id,
            flight,
            flights,
            model_version,
            model_sha256,
            rate_hz,
            first_seq,
            end_seq,
            finish,
            wait_subscriber_ms,
            lose,
            net,
        } => {
            let routes_dir = routes_dir.unwrap_or_else(skylane_core::default_routes_dir);
            let route = skylane_core::Route::resolve(&route, &routes_dir).context("route")?;
            let drones: Vec<String> = if id.is_empty() {
                (1..=drones).map(|i| format!("{prefix}-{i}")).collect()
            } else {
                id
            };
            let zenoh = net
                .settings(drones.first().map_or("", String::as_str))
                .build()?;
            let session = zenoh::open(zenoh)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
            let mut spec = SimSpec {
                drones,
                route,
                flight_id: flight.clone(),
                rate_hz,
                first_seq,
                end_seq,
                finish,
                model: model_version.zip(model_sha256),
                wait_for_subscriber: wait_subscriber_ms.map(std::time::Duration::from_millis),
                lose,
            };
            let stats = fly_flights(&session, &mut spec, &flight, flights).await?;
            println!(
                "{}",
                serde_json::json!({"published": stats.published, "elapsed_s": stats.elapsed_s, "late_ticks": stats.late_ticks, "resent": stats.resent, "resent_at_receipt": stats.resent_at_receipt})
            );
            session
                .close()
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        }
    }
    Ok(())
}

/// Flies `flights` flights of `spec` one after the other (ids `FLIGHT-1` .. `FLIGHT-N`; one:
/// `FLIGHT`), each to its end and the ground's receipt (lock-step); their figures added up.
async fn fly_flights(
    session: &zenoh::Session,
    spec: &mut SimSpec,
    flight: &str,
    flights: u64,
) -> anyhow::Result<simulate::SimStats> {
    let mut stats = simulate::SimStats {
        published: 0,
        elapsed_s: 0.0,
        late_ticks: 0,
        resent: 0,
        resent_at_receipt: 0,
    };
    for i in 1..=flights.max(1) {
        if flights > 1 {
            spec.flight_id = format!("{flight}-{i}");
        }
        let s = simulate::run(session, spec)
            .await
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        stats.published += s.published;
        stats.elapsed_s += s.elapsed_s;
        stats.late_ticks += s.late_ticks;
        stats.resent += s.resent;
        stats.resent_at_receipt += s.resent_at_receipt;
        if flights > 1 {
            // Lock-step: the ground's receipt answers behind every sample of the
            // flight, so the next flight starts once this one is taken.
            for d in &spec.drones {
                let (s, drone, f) = (session.clone(), d.clone(), spec.flight_id.clone());
                let _ = tokio::task::spawn_blocking(move || {
                    skylane_zenoh::receipt::ask(
                        &s,
                        &drone,
                        &f,
                        skylane_zenoh::receipt::RECEIPT_TIMEOUT,
                    )
                })
                .await;
            }
        }
        // Only the first flight waits for the service.
        spec.wait_for_subscriber = None;
    }
    Ok(stats)
}
