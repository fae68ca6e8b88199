//! `skylane-telemetry`: the fleet telemetry service (`serve`), and a stand-in fleet
//! (`simulate`) that publishes telemetry like N drones, for tests and benchmarks.
//!
//! The command line lives in the library so that two binaries run it: `skylane-telemetry`
//! (systemd) and `skylane service telemetry` (the `skylane` binary runs every service
//! itself). Like a binary's front, it returns `anyhow` errors with context.

use anyhow::Context;
use clap::{Parser, Subcommand};
use skylane_telemetry::service::{self, LiveConfig, TelemetryConfig, DEFAULT_SNAPSHOT_INTERVAL};
use skylane_telemetry::simulate::{self, SimSpec};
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
        /// State folder (saved report; resumed from on restart).
        #[arg(long)]
        state_dir: Option<PathBuf>,
        /// Interval between state saves, milliseconds.
        #[arg(long, default_value_t = DEFAULT_SNAPSHOT_INTERVAL.as_millis() as u64)]
        snapshot_ms: u64,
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
            snapshot_ms,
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
                snapshot_interval: std::time::Duration::from_millis(snapshot_ms.max(1)),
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
            let spec = SimSpec {
                drones,
                route,
                flight_id: flight,
                rate_hz,
                first_seq,
                end_seq,
                finish,
                model: None,
                wait_for_subscriber: wait_subscriber_ms.map(std::time::Duration::from_millis),
                lose,
            };
            let stats = simulate::run(&session, &spec)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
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
