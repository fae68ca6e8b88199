//! `skylane registry`: publishing, rolling back and listing signed per-route models.

use crate::cmd_client::{
    client_settings, load_fleet, notify_registry, report_skipped, target, unix_date,
};
use anyhow::{bail, Context, Result};
use clap::Subcommand;
use skylane_registry::defaults::MANIFEST_EXPIRY;
use skylane_registry::signing::load_signer;
use skylane_registry::{ManifestBody, Store};
use skylane_zenoh::ZenohArgs;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Options shared by registry commands.
#[derive(Debug, clap::Args)]
pub struct RegistryOpts {
    /// fleet.toml (default: $SKYLANE_FLEET_CONFIG or fleet-config/fleet.toml).
    #[arg(long)]
    pub(crate) fleet: Option<PathBuf>,
    /// Store folder (default: fleet.toml's registry.store).
    #[arg(long)]
    pub(crate) store: Option<PathBuf>,
    /// Key folder with signing.key and keylist.json (default: fleet.toml's keys.dir).
    #[arg(long)]
    pub(crate) keys: Option<PathBuf>,
    /// Zenoh, to reach the registry and the telemetry service (default: fleet.toml's
    /// operator, through its router).
    #[command(flatten)]
    pub(crate) zenoh: ZenohArgs,
}

/// `skylane registry ...`
#[derive(Debug, Subcommand)]
pub enum RegistryCmd {
    /// Publish MODEL_DIR as the next version of a route's model.
    Publish {
        /// The route.
        #[arg(long)]
        route: String,
        /// The model directory (manifest.json + weights).
        model_dir: PathBuf,
        /// How long the signed manifest stays valid, e.g. 30d or 12h (default: 30 days);
        /// a drone flying it afterwards reports model_stale.
        #[arg(long, value_parser = humantime::parse_duration)]
        expires_in: Option<Duration>,
        /// Publish as a canary candidate on N drones of the route (or P% of them, rounded
        /// up), chosen from the fleet file; the others keep the current version. The
        /// registry's rollout controller promotes it to every drone or rolls it back on
        /// its live flights (`skylane rollout status`).
        #[arg(long, value_name = "N|P%")]
        canary: Option<String>,
        #[command(flatten)]
        opts: RegistryOpts,
    },
    /// Make an older version's model current again (as a new version).
    Rollback {
        /// The route.
        #[arg(long)]
        route: String,
        /// The version whose model to bring back.
        #[arg(long)]
        to: u64,
        /// How long the new manifest stays valid (default: 30 days).
        #[arg(long, value_parser = humantime::parse_duration)]
        expires_in: Option<Duration>,
        #[command(flatten)]
        opts: RegistryOpts,
    },
    /// Re-sign a route's current version as a new version (same model) with a fresh
    /// expiry and the current signing key: before manifests expire, after `keys rotate`.
    Resign {
        /// The route.
        #[arg(long)]
        route: String,
        /// How long the new manifest stays valid (default: 30 days).
        #[arg(long, value_parser = humantime::parse_duration)]
        expires_in: Option<Duration>,
        #[command(flatten)]
        opts: RegistryOpts,
    },
    /// List every route's versions.
    List {
        #[command(flatten)]
        opts: RegistryOpts,
    },
}

/// Runs `skylane registry`.
pub fn run_registry(cmd: RegistryCmd) -> Result<()> {
    let (opts, action) = match &cmd {
        RegistryCmd::Publish { opts, .. } => (opts, "publish"),
        RegistryCmd::Rollback { opts, .. } => (opts, "rollback"),
        RegistryCmd::Resign { opts, .. } => (opts, "resign"),
        RegistryCmd::List { opts } => (opts, "list"),
    };
    let fleet = load_fleet(opts.fleet.as_deref());
    let store = open_store(opts, &fleet)?;
    let key = || signer(opts, &fleet);
    let client = client_settings(&opts.zenoh, &fleet);
    let chunk = fleet
        .as_ref()
        .map(|f| f.registry.chunk_size)
        .unwrap_or(skylane_registry::defaults::CHUNK_SIZE);
    let body = match &cmd {
        RegistryCmd::Publish {
            route,
            model_dir,
            expires_in,
            canary: Some(spec),
            ..
        } => publish_canary(
            &store,
            &fleet,
            route,
            model_dir,
            spec,
            (&key()?, chunk),
            expires_in.unwrap_or(MANIFEST_EXPIRY),
        )?,
        RegistryCmd::Publish {
            route,
            model_dir,
            expires_in,
            ..
        } => store.publish(
            route,
            model_dir,
            &key()?,
            chunk,
            expires_in.unwrap_or(MANIFEST_EXPIRY),
        )?,
        RegistryCmd::Rollback {
            route,
            to,
            expires_in,
            ..
        } => store.rollback(route, *to, &key()?, expires_in.unwrap_or(MANIFEST_EXPIRY))?,
        RegistryCmd::Resign {
            route, expires_in, ..
        } => store.resign(route, &key()?, expires_in.unwrap_or(MANIFEST_EXPIRY))?,
        RegistryCmd::List { .. } => return print_listing(&store),
    };
    println!(
        "{action}: route {} version {} sha256 {} ({} bytes), valid until {}",
        body.route,
        body.version,
        body.artifact_sha256,
        body.artifact_size,
        unix_date(body.expires_unix_s)
    );
    announce(client);
    Ok(())
}

/// The store `--store` names, else fleet.toml's.
pub(crate) fn open_store(
    opts: &RegistryOpts,
    fleet: &Result<skylane_registry::fleet::FleetConfig>,
) -> Result<Store> {
    let dir = match (&opts.store, fleet) {
        (Some(s), _) => s.clone(),
        (None, Ok(f)) => f.registry.store.clone(),
        (None, Err(e)) => bail!("no --store and no fleet config: {e:#}"),
    };
    Store::open(&dir).with_context(|| format!("store {}", dir.display()))
}

/// The key folder `--keys` names, else fleet.toml's.
pub(crate) fn keys_dir(
    opts: &RegistryOpts,
    fleet: &Result<skylane_registry::fleet::FleetConfig>,
) -> Result<PathBuf> {
    Ok(match (&opts.keys, fleet) {
        (Some(k), _) => k.clone(),
        (None, Ok(f)) => f.keys.dir.clone(),
        (None, Err(e)) => bail!("no --keys and no fleet config: {e:#}"),
    })
}

/// The signing key of [`keys_dir`].
pub(crate) fn signer(
    opts: &RegistryOpts,
    fleet: &Result<skylane_registry::fleet::FleetConfig>,
) -> Result<skylane_registry::Signer> {
    let k = keys_dir(opts, fleet)?;
    load_signer(&k).with_context(|| format!("signing keys in {}", k.display()))
}

/// Checks, before a long job that ends in `registry publish --canary SPEC` (the
/// flywheel), that it will be able to: the spec parses, the fleet file loads (the canary
/// drones come from it), the store opens and the signing key loads.
pub(crate) fn check_canary_publish(opts: &RegistryOpts, spec: &str) -> Result<()> {
    let _: skylane_registry::rollout::CanarySpec = spec.parse()?;
    let fleet = load_fleet(opts.fleet.as_deref());
    if let Err(e) = &fleet {
        bail!("--canary chooses drones from the fleet file: {e:#}");
    }
    open_store(opts, &fleet)?;
    signer(opts, &fleet)?;
    Ok(())
}

/// `registry list`: every route's versions, the current one marked.
fn print_listing(store: &Store) -> Result<()> {
    let listing = store.list()?;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    for rv in &listing.routes {
        println!("{}:", rv.route);
        let last = rv.versions.last().map(|b| b.version);
        for b in &rv.versions {
            let mut rb = b
                .rollback_of
                .map(|v| format!(" (rollback to v{v})"))
                .unwrap_or_default();
            if let Some(v) = b.promoted_from {
                rb.push_str(&format!(" (promotes candidate v{v})"));
            }
            if let Some(c) = &b.canary {
                rb.push_str(&format!(
                    " (canary on {}; the others keep v{})",
                    c.drones.join(", "),
                    c.stable_version
                ));
            }
            let cur = if Some(b.version) == last {
                "  <- current"
            } else {
                ""
            };
            let exp = if b.is_expired(now) {
                " EXPIRED".to_string()
            } else {
                format!(" until {}", unix_date(b.expires_unix_s))
            };
            println!(
                "  v{:<4} {} {:>9} B  {} {}{exp}{rb}{cur}",
                b.version, b.artifact_sha256, b.artifact_size, b.model.head, b.model.backbone.id
            );
        }
    }
    report_skipped(&listing.skipped);
    Ok(())
}

/// `registry publish --canary`: the drones chosen from the fleet file get the candidate.
fn publish_canary(
    store: &Store,
    fleet: &Result<skylane_registry::fleet::FleetConfig>,
    route: &str,
    model_dir: &Path,
    spec: &str,
    (key, chunk): (&skylane_registry::Signer, u64),
    expires: Duration,
) -> Result<ManifestBody> {
    let spec: skylane_registry::rollout::CanarySpec = spec.parse()?;
    let f = fleet
        .as_ref()
        .map_err(|e| anyhow::anyhow!("--canary chooses drones from the fleet file: {e:#}"))?;
    let (drones, chosen) =
        skylane_registry::rollout::choose_fleet_drones(f, route, model_dir, spec)?;
    let b = store.publish_canary(route, model_dir, key, chunk, expires, &chosen)?;
    println!(
        "canary: version {} goes to {} of the route's {} drone(s) ({}); the others keep version {}",
        b.version,
        chosen.len(),
        drones.len(),
        chosen.join(", "),
        b.canary.as_ref().map_or(0, |c| c.stable_version)
    );
    Ok(b)
}

/// Tells the registry service a new version is there (it also finds it on its next rescan).
fn announce(client: Result<skylane_zenoh::ZenohSettings>) {
    match client {
        Ok(c) => {
            let ep = target(&c);
            match notify_registry(&c) {
                Ok(true) => println!("registry at {ep} announced it"),
                Ok(false) => println!("no registry answered at {ep}; it announces the new version when it (re)starts or rescans"),
                Err(e) => println!("could not reach the registry at {ep} ({e:#}); it announces the new version when it (re)starts"),
            }
        }
        Err(e) => println!(
            "not announced ({e:#}); the registry announces the new version on its next rescan"
        ),
    }
}
