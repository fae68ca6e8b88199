//! `skylane-registry`: the registry service (`serve`), and a stand-alone model follower
//! (`follow`) that prints what it installs, refuses or finds stale as JSON lines — what a drone's
//! inference service embeds, runnable alone for checks and benchmarks.

use anyhow::Context;
use clap::{Parser, Subcommand};
use skylane_registry::defaults::POLL_INTERVAL;
use skylane_registry::follower::{FollowEvent, Follower, FollowerConfig};
use skylane_registry::net::{peer_config, Endpoints};
use skylane_registry::service::{self, ServiceConfig};
use skylane_registry::signing::load_verifying_key;
use std::path::PathBuf;
use tracing_subscriber::EnvFilter;

#[derive(Debug, Parser)]
#[command(
    name = "skylane-registry",
    version,
    about = "skylane's signed model registry over Zenoh"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, clap::Args)]
struct Net {
    /// Zenoh endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoint to connect to (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// A json5 Zenoh config to start from.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
enum Cmd {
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
        #[command(flatten)]
        net: Net,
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
        #[command(flatten)]
        net: Net,
    },
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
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

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_env("SKYLANE_LOG").unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        // Colours only on a terminal: logs redirected to files stay plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match Cli::parse().cmd {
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
            let zenoh = peer_config(
                net.zenoh_config.as_deref(),
                &Endpoints {
                    listen: net.listen,
                    connect: net.connect,
                },
            )?;
            service::run(
                ServiceConfig {
                    store,
                    zenoh,
                    poll_interval: std::time::Duration::from_millis(poll_ms.max(1)),
                    public_key,
                },
                shutdown_signal(),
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
            let zenoh = peer_config(
                net.zenoh_config.as_deref(),
                &Endpoints {
                    listen: net.listen,
                    connect: net.connect,
                },
            )?;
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
            shutdown_signal().await;
            drop(follower);
            session
                .close()
                .await
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        }
    }
    Ok(())
}
