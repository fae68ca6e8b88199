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
        /// Zenoh (default identity with --certs: skylane-operator; a drone's to follow as it).
        #[command(flatten)]
        net: ZenohArgs,
    },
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
            net,
        } => {
            let public_key = public_key
                .map(|p| load_verifying_key(&p))
                .transpose()
                .context("public key")?;
            let zenoh = net.settings(REGISTRY_ID).build()?;
            service::run(
                ServiceConfig {
                    store,
                    zenoh,
                    poll_interval: std::time::Duration::from_millis(poll_ms.max(1)),
                    public_key,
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
            net,
        } => {
            let key = load_verifying_key(&public_key).context("public key")?;
            let zenoh = net.settings(OPERATOR_ID).build()?;
            let session = zenoh::open(zenoh)
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
            let mut cfg = FollowerConfig::new(route, key, backbone_sha256, cache);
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
