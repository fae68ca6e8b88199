//! `skylane-registry`: the registry service (`serve`), and a stand-alone model follower
//! (`follow`) that prints what it installs, refuses or finds stale as JSON lines — what a drone's
//! inference service embeds, runnable alone for checks and benchmarks.
//!
//! The command line lives in the library so that two binaries run it: `skylane-registry`
//! (for systemd, `deploy/systemd/`) and `skylane service registry` (the `skylane` binary
//! runs every service itself, so one `cargo build` of it is all a machine needs). Like a
//! binary's front, it returns `anyhow` errors with context.

use anyhow::Context;
use clap::{Parser, Subcommand};
use skylane_registry::defaults::POLL_INTERVAL;
use skylane_registry::follower::{FollowEvent, Follower, FollowerConfig};
use skylane_registry::service::{self, ServiceConfig};
use skylane_registry::signing::load_verifying_key;
use skylane_zenoh::defaults::{OPERATOR_ID, REGISTRY_ID};
use skylane_zenoh::ZenohArgs;
use std::path::PathBuf;

/// The `skylane-registry` command line.
#[derive(Debug, Parser)]
#[command(
    name = "skylane-registry",
    version,
    about = "skylane's signed model registry over Zenoh"
)]
pub struct Cli {
    /// What to run.
    #[command(subcommand)]
    pub cmd: Cmd,
}

/// `skylane-registry` subcommands.
#[derive(Debug, Subcommand)]
pub enum Cmd {
    /// Serve a store over Zenoh until Ctrl-C / SIGTERM.
    Serve {
        /// The store folder.
        #[arg(long)]
        store: PathBuf,
        /// Serve only manifests whose chain (key list, signature) verifies against the
        /// fleet's root public key (root.pub, or the key folder holding it).
        #[arg(long)]
        public_key: Option<PathBuf>,
        /// Store rescan interval, milliseconds.
        #[arg(long, default_value_t = POLL_INTERVAL.as_millis() as u64)]
        poll_ms: u64,
        /// The key folder (signing.key, keylist.json): runs the rollout controller, which
        /// promotes or rolls back canary candidates on telemetry's live figures and signs
        /// its decisions. Without it candidates wait for `skylane rollout promote|rollback`.
        #[arg(long)]
        keys: Option<PathBuf>,
        /// The rollout gate's settings.
        #[command(flatten)]
        gate: GateArgs,
        /// Zenoh (default identity with --certs: skylane-registry).
        #[command(flatten)]
        net: ZenohArgs,
    },
    /// Follow a route's model and print each installed/refused model as a JSON line.
    Follow {
        /// The route to follow.
        #[arg(long)]
        route: String,
        /// The fleet's root public key (root.pub, or the key folder holding it).
        #[arg(long)]
        public_key: PathBuf,
        /// sha256 of this drone's backbone.
        #[arg(long)]
        backbone_sha256: String,
        /// Cache folder for the last good model.
        #[arg(long)]
        cache: PathBuf,
        /// Manifest re-query interval, milliseconds.
        #[arg(long)]
        requery_ms: Option<u64>,
        /// Follow as this drone: install the canary candidates that name it.
        #[arg(long)]
        drone_id: Option<String>,
        /// Zenoh (default identity with --certs: skylane-operator; a drone's to follow as it).
        #[command(flatten)]
        net: ZenohArgs,
    },
}

/// The rollout gate's settings (defaults: `skylane_core::rollout`).
#[derive(Debug, Clone, clap::Args)]
pub struct GateArgs {
    /// Completed canary flights before a candidate can be promoted (K).
    #[arg(long, default_value_t = skylane_core::rollout::DEFAULT_MIN_COMPLETED)]
    pub canary_flights: usize,
    /// Completed flights of the stable version needed to compare with.
    #[arg(long, default_value_t = skylane_core::rollout::DEFAULT_MIN_STABLE_COMPLETED)]
    pub stable_flights: usize,
    /// The candidate's mean MCTD may be at most the stable one's times this...
    #[arg(long, default_value_t = skylane_core::rollout::DEFAULT_MCTD_FACTOR)]
    pub mctd_factor: f64,
    /// ... plus this, metres.
    #[arg(long, default_value_t = skylane_core::rollout::DEFAULT_MCTD_MARGIN_M)]
    pub mctd_margin_m: f64,
}

impl GateArgs {
    /// The gate (refused: K = 0, a factor or margin that is negative or not finite).
    pub fn gate(&self) -> anyhow::Result<skylane_core::rollout::Gate> {
        if self.canary_flights == 0 {
            anyhow::bail!("--canary-flights must be at least 1");
        }
        if !(self.mctd_factor.is_finite() && self.mctd_factor > 0.0) {
            anyhow::bail!("--mctd-factor must be a positive number");
        }
        if !(self.mctd_margin_m.is_finite() && self.mctd_margin_m >= 0.0) {
            anyhow::bail!("--mctd-margin-m must be a number ≥ 0");
        }
        Ok(skylane_core::rollout::Gate {
            min_completed: self.canary_flights,
            min_stable_completed: self.stable_flights,
            mctd_factor: self.mctd_factor,
            mctd_margin_m: self.mctd_margin_m,
        })
    }
}

fn refused_json(
    version: &Option<u64>,
    sha256: &Option<String>,
    reason: &skylane_registry::Refusal,
) -> serde_json::Value {
    serde_json::json!({
        "event": "refused", "version": version, "sha256": sha256, "kind": reason.kind(),
        "reason": reason.to_string(), "transient": reason.is_transient(),
    })
}

/// The stand-alone follower has no model to load: a verified model is committed at once
/// and reported as installed.
fn event_json(e: FollowEvent) -> serde_json::Value {
    match e {
        FollowEvent::Verified(p) => {
            let (m, from_cache) = (p.model().clone(), p.from_cache());
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            match p.commit() {
                Ok(committed) => serde_json::json!({
                    "event": if committed { "installed" } else { "superseded" },
                    "version": m.version, "sha256": m.sha256, "dir": m.dir,
                    "from_cache": from_cache, "key_id": m.key_id,
                    "valid_until_unix_s": m.valid_until_unix_s,
                    "stale": now >= m.valid_until_unix_s,
                }),
                Err(reason) => refused_json(&Some(m.version), &Some(m.sha256), &reason),
            }
        }
        FollowEvent::Refused {
            version,
            sha256,
            reason,
        } => refused_json(&version, &sha256, &reason),
        FollowEvent::Stale {
            version,
            valid_until_unix_s,
        } => serde_json::json!({
            "event": "stale", "version": version, "valid_until_unix_s": valid_until_unix_s,
        }),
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
            store,
            public_key,
            poll_ms,
            keys,
            gate,
            net,
        } => {
            let public_key = public_key
                .map(|p| load_verifying_key(&p))
                .transpose()
                .context("public key")?;
            let gate = gate.gate()?;
            let signer = keys
                .map(|k| {
                    skylane_registry::signing::load_signer(&k)
                        .with_context(|| format!("the signing key in {}", k.display()))
                })
                .transpose()?;
            let zenoh = net.settings(REGISTRY_ID).build()?;
            service::run(
                ServiceConfig {
                    store,
                    zenoh,
                    poll_interval: std::time::Duration::from_millis(poll_ms.max(1)),
                    public_key,
                    signer,
                    gate,
                },
                skylane_core::process::shutdown_signal(),
            )
            .await?;
        }
        Cmd::Follow {
            route,
            public_key,
            backbone_sha256,
            cache,
            requery_ms,
            drone_id,
            net,
        } => {
            let key = load_verifying_key(&public_key).context("public key")?;
            let zenoh = net.settings(OPERATOR_ID).build()?;
            let session = zenoh::open(zenoh)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
            let mut cfg = FollowerConfig::new(route, key, backbone_sha256, cache);
            cfg.drone_id = drone_id;
            if let Some(ms) = requery_ms {
                cfg.requery_interval = std::time::Duration::from_millis(ms.max(1));
            }
            let follower = Follower::start(session.clone(), cfg, |e| {
                println!("{}", event_json(e));
            })?;
            skylane_core::process::shutdown_signal().await;
            drop(follower);
            session
                .close()
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        }
    }
    Ok(())
}
