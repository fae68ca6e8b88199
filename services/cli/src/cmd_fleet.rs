//! `skylane keys`, `skylane registry` and `skylane fleet`: the ground side of the fleet —
//! the fleet's signing keys, publishing / rolling back / listing signed per-route models,
//! the fleet accuracy report, starting a local fleet, and the fleet benchmarks.
//!
//! Every Zenoh client here (the report, the publish announcement) is configured by the one
//! builder of `skylane-zenoh`: from the Zenoh flags when given, else as fleet.toml's
//! operator (its config, the router, the operator's certificate).

use anyhow::{bail, Context, Result};
use clap::Subcommand;
use skylane_fleet::local::{self, Logs};
use skylane_fleet::{Output, ProcessSpec, Supervisor};
use skylane_registry::defaults::{KEY_LIST_EXPIRY, MANIFEST_EXPIRY};
use skylane_registry::fleet::{default_fleet_file, FleetConfig, Role};
use skylane_registry::signing::{default_root_dir, init_keys, load_signer, rotate_keys};
use skylane_registry::Store;
use skylane_zenoh::defaults::OPERATOR_ID;
use skylane_zenoh::{wait_for_peers, ZenohArgs};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// How long the CLI waits to reach a ground service.
const SERVICE_WAIT: Duration = Duration::from_secs(3);

/// `skylane keys ...`
#[derive(Debug, Subcommand)]
pub enum KeysCmd {
    /// Create the fleet's keys: an offline root key (in --root) and a first signing key
    /// with the root-signed key list naming it (in DIR). Refused inside a git repository.
    Init {
        /// Key folder for the publishing machine: root.pub (give it to every drone and to
        /// the registry), signing.key (secret) and keylist.json.
        dir: PathBuf,
        /// Folder for the root's secret (root.key): keep it offline, apart from DIR
        /// (default: DIR-root beside DIR; move it to removable media afterwards).
        #[arg(long)]
        root: Option<PathBuf>,
        /// How long the key list stays valid, e.g. 365d (default: a year; rotate before).
        #[arg(long, value_parser = humantime::parse_duration)]
        list_expires_in: Option<Duration>,
    },
    /// Retire the signing key: a new signing key and a new key list (one version higher,
    /// naming only it), signed with the root key. Drones that see the new list refuse the
    /// old key's manifests, so re-sign the routes' current versions (--store does it).
    Rotate {
        /// The key folder (as for `keys init`).
        dir: PathBuf,
        /// The root key folder (default: DIR-root).
        #[arg(long)]
        root: Option<PathBuf>,
        /// How long the new key list stays valid (default: a year).
        #[arg(long, value_parser = humantime::parse_duration)]
        list_expires_in: Option<Duration>,
        /// Re-sign every route's current version in this registry store with the new key
        /// (new versions, same artifacts), so drones move to the new key at once.
        #[arg(long)]
        store: Option<PathBuf>,
        /// Validity of the re-signed manifests (default: 30 days).
        #[arg(long, value_parser = humantime::parse_duration)]
        expires_in: Option<Duration>,
    },
    /// Replace the root key itself (TUF's root rotation): a new root key, a link signed by
    /// the old root and the new one, and the key list re-signed by the new root (one
    /// version higher, the same signing keys) carrying every link; the old root's secret
    /// is replaced. Drones keep their root.pub and follow the chain; re-sign the routes
    /// (--store) so that every manifest carries it.
    RotateRoot {
        /// The key folder (as for `keys init`).
        dir: PathBuf,
        /// The root key folder (default: DIR-root).
        #[arg(long)]
        root: Option<PathBuf>,
        /// How long the new key list stays valid (default: a year).
        #[arg(long, value_parser = humantime::parse_duration)]
        list_expires_in: Option<Duration>,
        /// Re-sign every route's current version in this registry store (new versions,
        /// same artifacts), so drones follow the rotation at once.
        #[arg(long)]
        store: Option<PathBuf>,
        /// Validity of the re-signed manifests (default: 30 days).
        #[arg(long, value_parser = humantime::parse_duration)]
        expires_in: Option<Duration>,
    },
}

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

/// `skylane fleet ...`
// Parsed once per run from the command line: the size of its largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum FleetCmd {
    /// Print the fleet accuracy report and write JSON, Markdown and a PNG per route.
    Report {
        /// fleet.toml.
        #[arg(long)]
        fleet: Option<PathBuf>,
        /// Zenoh, to ask the telemetry service (default: fleet.toml's operator, through its
        /// router).
        #[command(flatten)]
        zenoh: ZenohArgs,
        /// Read this saved state (an older version's JSON) instead of asking the running
        /// service.
        #[arg(long)]
        state: Option<PathBuf>,
        /// Read the flight history database itself instead of asking the running service:
        /// an SQLite file or `postgres://...` (without a service answering, fleet.toml's
        /// `[telemetry] db` or `<state_dir>/flights.sqlite` is read).
        #[arg(long)]
        db: Option<String>,
        /// Output folder (default: <telemetry state_dir>/report).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Only flights that ended at or after this: a date (2026-12-01), a UTC time
        /// (2026-12-01T08:00Z) or a duration back from now (7d, 12h).
        #[arg(long)]
        since: Option<String>,
        /// Only flights that ended before this (same forms as --since).
        #[arg(long)]
        until: Option<String>,
        /// Only this route.
        #[arg(long)]
        route: Option<String>,
        /// Only this drone.
        #[arg(long)]
        drone: Option<String>,
        /// Only flights that count for this model version.
        #[arg(long)]
        model_version: Option<u64>,
        /// Only this outcome (completed, crashed, missed_waypoint, drifted, timed_out,
        /// landed_failsafe, in_progress).
        #[arg(long)]
        outcome: Option<String>,
        /// What to print: text (and write JSON, Markdown and the plots), or json,
        /// markdown, csv on stdout (files only with --out).
        #[arg(long, value_enum, default_value_t = ReportFormat::Text)]
        format: ReportFormat,
        /// Same as --format json.
        #[arg(long)]
        json: bool,
        /// Per route, model version and period: flights, completion rate, MWMD, MCTD
        /// p50/p90; writes a PNG of MCTD over time per route.
        #[arg(long, value_enum)]
        trend: Option<skylane_telemetry::query::Period>,
        /// Show what the database holds: rows, bytes, the oldest path kept.
        #[arg(long)]
        storage: bool,
    },
    /// Start the router, registry, telemetry and the fleet's drones on this machine, every
    /// link over mutual TLS through the router and its access control (certificates:
    /// `skylane certs init`); Ctrl-C stops all. Each simulated drone follows its route's
    /// model in the registry (publish one with `skylane registry publish`; a drone with a
    /// cached model flies it at once).
    Up {
        /// fleet.toml.
        #[arg(long)]
        fleet: Option<PathBuf>,
        /// Number of drones (default: every drone in fleet.toml).
        #[arg(long)]
        drones: Option<usize>,
        /// Fly stand-in drones that publish simulated telemetry (no camera, no model).
        #[arg(long)]
        stand_in: bool,
        /// Stand-in flight length, samples.
        #[arg(long, default_value_t = 400)]
        stand_in_samples: u64,
        /// Camera width of the simulated drones, pixels (use the model's backbone input).
        #[arg(long, default_value_t = skylane_core::params::IMAGE_WIDTH)]
        width: u32,
        /// Camera height of the simulated drones, pixels.
        #[arg(long, default_value_t = skylane_core::params::IMAGE_HEIGHT)]
        height: u32,
        /// The drones' backbone: fp32, int8, an id or a sha256 (default: the model
        /// store's default, fp32); each refuses models trained on another.
        #[arg(long)]
        backbone: Option<String>,
    },
    /// Benchmarks: telemetry aggregation rate and model rollout time.
    Bench {
        #[command(subcommand)]
        what: bench::BenchCmd,
    },
}

pub(crate) fn load_fleet(p: Option<&Path>) -> Result<FleetConfig> {
    let path = p.map(Path::to_path_buf).unwrap_or_else(default_fleet_file);
    FleetConfig::load(&path).with_context(|| format!("fleet config {}", path.display()))
}

pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("tokio runtime")
}

fn unix_date(t: u64) -> String {
    humantime::format_rfc3339_seconds(std::time::UNIX_EPOCH + Duration::from_secs(t)).to_string()
}

/// Runs `skylane keys`.
pub fn run_keys(cmd: KeysCmd) -> Result<()> {
    match cmd {
        KeysCmd::Init {
            dir,
            root,
            list_expires_in,
        } => {
            let root = root.unwrap_or_else(|| default_root_dir(&dir));
            let k = init_keys(&dir, &root, list_expires_in.unwrap_or(KEY_LIST_EXPIRY))?;
            println!(
                "root key:    {} (id {}): keep it offline; it is needed only for `skylane keys rotate`",
                k.root_secret.display(),
                k.root_key_id
            );
            println!(
                "trust anchor: {} (give it to every drone and to the registry)",
                k.root_public.display()
            );
            println!(
                "signing key: {} (id {}), on the publishing machine only",
                k.signing_secret.display(),
                k.signing_key_id
            );
            println!(
                "key list:    {} (version 1, valid until {})",
                k.key_list.display(),
                unix_date(k.list_expires_unix_s)
            );
        }
        KeysCmd::Rotate {
            dir,
            root,
            list_expires_in,
            store,
            expires_in,
        } => {
            let root = root.unwrap_or_else(|| default_root_dir(&dir));
            let r = rotate_keys(&dir, &root, list_expires_in.unwrap_or(KEY_LIST_EXPIRY))?;
            let expires_in = expires_in.unwrap_or(MANIFEST_EXPIRY);
            println!(
                "key list version {} (valid until {}): signing key {}; retired {}",
                r.list_version,
                unix_date(r.list_expires_unix_s),
                r.new_key_id,
                if r.retired.is_empty() {
                    "none".to_string()
                } else {
                    r.retired.join(", ")
                }
            );
            resign_store(&dir, store.as_deref(), expires_in)?;
        }
        KeysCmd::RotateRoot {
            dir,
            root,
            list_expires_in,
            store,
            expires_in,
        } => {
            let root = root.unwrap_or_else(|| default_root_dir(&dir));
            let r = skylane_registry::signing::rotate_root(
                &dir,
                &root,
                list_expires_in.unwrap_or(KEY_LIST_EXPIRY),
            )?;
            println!(
                "root version {} (key {}), signed by root {}: key list version {} (valid until {}); the old root's secret in {} is replaced",
                r.root_version,
                r.new_root_key_id,
                r.previous_root_key_id,
                r.list_version,
                unix_date(r.list_expires_unix_s),
                root.display()
            );
            resign_store(
                &dir,
                store.as_deref(),
                expires_in.unwrap_or(MANIFEST_EXPIRY),
            )?;
        }
    }
    Ok(())
}

/// Re-signs every route's current version of `store` with the signer of `dir` (after a
/// rotation), or says how to.
fn resign_store(dir: &Path, store: Option<&Path>, expires_in: Duration) -> Result<()> {
    match store {
        Some(s) => {
            let signer = load_signer(dir)?;
            let store = Store::open(s).with_context(|| format!("store {}", s.display()))?;
            let listing = store.list()?;
            report_skipped(&listing.skipped);
            for rv in &listing.routes {
                let b = store.resign(&rv.route, &signer, expires_in)?;
                println!(
                    "route {}: re-signed as version {} (model of version {})",
                    b.route,
                    b.version,
                    b.rollback_of.unwrap_or(b.version)
                );
            }
            println!("a running registry announces them at its next rescan");
        }
        None => println!(
            "drones take the new key list with the next manifest that carries it: \
             re-sign each route (`skylane registry resign --route R`)"
        ),
    }
    Ok(())
}

fn report_skipped(skipped: &[skylane_registry::store::Skipped]) {
    for s in skipped {
        eprintln!("skipped {}: {}", s.path.display(), s.why);
    }
}

/// The Zenoh settings of a command-line client: the flags when any is given, else fleet
/// `f`'s operator.
pub fn client_settings(
    flags: &ZenohArgs,
    f: &Result<FleetConfig>,
) -> Result<skylane_zenoh::ZenohSettings> {
    if flags.zenoh_config.is_some() || !flags.connect.is_empty() {
        return Ok(flags.settings(OPERATOR_ID));
    }
    match f {
        Ok(f) => Ok(f.operator_args().settings(OPERATOR_ID)),
        Err(e) => bail!("no --connect or --zenoh-config, and no fleet config: {e:#}"),
    }
}

/// A Zenoh session of a command-line client.
pub async fn open_client(s: &skylane_zenoh::ZenohSettings) -> Result<zenoh::Session> {
    let cfg = s.build()?;
    zenoh::open(cfg)
        .await
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// Where a client connects, for messages.
pub(crate) fn target(s: &skylane_zenoh::ZenohSettings) -> String {
    if s.connect.is_empty() {
        "the configured router".to_string()
    } else {
        s.connect.join(", ")
    }
}

pub(crate) fn notify_registry(s: &skylane_zenoh::ZenohSettings) -> Result<bool> {
    runtime()?.block_on(async {
        let session = open_client(s).await?;
        let reached = wait_for_peers(&session, 1, SERVICE_WAIT).await;
        let answered = if reached {
            skylane_registry::service::request_rescan(&session, SERVICE_WAIT)
                .await?
                .is_some()
        } else {
            false
        };
        let _ = session.close().await;
        Ok(answered)
    })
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
    let store_dir = match (&opts.store, &fleet) {
        (Some(s), _) => s.clone(),
        (None, Ok(f)) => f.registry.store.clone(),
        (None, Err(e)) => bail!("no --store and no fleet config: {e:#}"),
    };
    let store =
        Store::open(&store_dir).with_context(|| format!("store {}", store_dir.display()))?;
    let key = || -> Result<_> {
        let k = match (&opts.keys, &fleet) {
            (Some(k), _) => k.clone(),
            (None, Ok(f)) => f.keys.dir.clone(),
            (None, Err(e)) => bail!("no --keys and no fleet config: {e:#}"),
        };
        load_signer(&k).with_context(|| format!("signing keys in {}", k.display()))
    };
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
        } => {
            let spec: skylane_registry::rollout::CanarySpec = spec.parse()?;
            let f = fleet.as_ref().map_err(|e| {
                anyhow::anyhow!("--canary chooses drones from the fleet file: {e:#}")
            })?;
            let drones: Vec<String> = f
                .drones
                .iter()
                .filter(|d| d.route == *route)
                .map(|d| d.id.clone())
                .collect();
            let model = skylane_registry::store::read_model_dir(model_dir)?;
            let chosen = skylane_registry::rollout::choose_drones(
                route,
                &drones,
                spec,
                &model.weights_sha256,
            )?;
            let b = store.publish_canary(
                route,
                model_dir,
                &key()?,
                chunk,
                expires_in.unwrap_or(MANIFEST_EXPIRY),
                &chosen,
            )?;
            println!(
                "canary: version {} goes to {} of the route's {} drone(s) ({}); the others keep version {}",
                b.version,
                chosen.len(),
                drones.len(),
                chosen.join(", "),
                b.canary.as_ref().map_or(0, |c| c.stable_version)
            );
            b
        }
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
        RegistryCmd::List { .. } => {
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
                        b.version,
                        b.artifact_sha256,
                        b.artifact_size,
                        b.model.head,
                        b.model.backbone.id
                    );
                }
            }
            report_skipped(&listing.skipped);
            return Ok(());
        }
    };
    println!(
        "{action}: route {} version {} sha256 {} ({} bytes), valid until {}",
        body.route,
        body.version,
        body.artifact_sha256,
        body.artifact_size,
        unix_date(body.expires_unix_s)
    );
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
    Ok(())
}

/// Runs `skylane fleet`.
pub fn run_fleet(cmd: FleetCmd) -> Result<()> {
    match cmd {
        FleetCmd::Report {
            fleet,
            zenoh,
            state,
            db,
            out,
            since,
            until,
            route,
            drone,
            model_version,
            outcome,
            format,
            json,
            trend,
            storage,
        } => {
            let now = skylane_telemetry::service::unix_ms();
            let time = |flag: &str, v: &Option<String>| {
                v.as_deref()
                    .map(|v| skylane_telemetry::query::parse_time(flag, v, now))
                    .transpose()
            };
            if let Some(o) = &outcome {
                let known =
                    skylane_core::Completion::OUTCOMES.contains(&o.as_str()) || o == "in_progress";
                if !known {
                    bail!(
                        "--outcome {o:?}: expected one of {}, in_progress",
                        skylane_core::Completion::OUTCOMES.join(", ")
                    );
                }
            }
            let filter = skylane_telemetry::store::FlightFilter {
                since_unix_ms: time("--since", &since)?,
                until_unix_ms: time("--until", &until)?,
                route,
                drone,
                model_version,
                outcome,
                paths: format == ReportFormat::Text && trend.is_none() && !storage,
            };
            let format = if json { ReportFormat::Json } else { format };
            report(
                fleet.as_deref(),
                &zenoh,
                ReportArgs {
                    state,
                    db,
                    out,
                    filter,
                    format,
                    trend,
                    storage,
                },
            )
        }
        FleetCmd::Up {
            fleet,
            drones,
            stand_in,
            stand_in_samples,
            width,
            height,
            backbone,
        } => up(
            fleet.as_deref(),
            drones,
            stand_in,
            stand_in_samples,
            (width, height),
            backbone.as_deref(),
        ),
        FleetCmd::Bench { what } => bench::run(what),
    }
}

/// What `skylane fleet report` prints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReportFormat {
    /// Text tables (and the JSON, Markdown and plot files).
    Text,
    /// The report as JSON.
    Json,
    /// The report as Markdown.
    Markdown,
    /// One row per flight (or per trend row).
    Csv,
}

/// `skylane fleet report`'s arguments past fleet.toml and Zenoh.
struct ReportArgs {
    state: Option<PathBuf>,
    db: Option<String>,
    out: Option<PathBuf>,
    filter: skylane_telemetry::store::FlightFilter,
    format: ReportFormat,
    trend: Option<skylane_telemetry::query::Period>,
    storage: bool,
}

/// The database fleet.toml names: `[telemetry] db`, else `<state_dir>/flights.sqlite`.
fn fleet_db(f: &FleetConfig) -> skylane_telemetry::store::DbSpec {
    match &f.telemetry.db {
        Some(d) => skylane_telemetry::store::DbSpec::parse(d),
        None => skylane_telemetry::store::DbSpec::Sqlite(
            f.telemetry
                .state_dir
                .join(skylane_telemetry::defaults::DB_FILE),
        ),
    }
}

/// The report read from the database, on a thread of its own (the PostgreSQL client runs
/// its own runtime, which cannot start inside this one's).
fn read_db(
    spec: &skylane_telemetry::store::DbSpec,
    filter: &skylane_telemetry::store::FlightFilter,
    storage: bool,
) -> Result<skylane_telemetry::FleetReport> {
    let (spec, filter) = (spec.clone(), filter.clone());
    std::thread::spawn(move || skylane_telemetry::service::report_from_db(&spec, &filter, storage))
        .join()
        .map_err(|_| anyhow::anyhow!("the database reader panicked"))?
        .map_err(anyhow::Error::from)
}

fn report(fleet: Option<&Path>, zenoh: &ZenohArgs, a: ReportArgs) -> Result<()> {
    use skylane_telemetry::service::ReportQuery;
    use skylane_telemetry::store::DbSpec;
    let f = load_fleet(fleet);
    let routes_dir = f
        .as_ref()
        .map(|f| f.telemetry.routes_dir.clone())
        .unwrap_or_else(|_| skylane_core::default_routes_dir());
    let query = ReportQuery {
        filter: a.filter.clone(),
        storage: a.storage,
    };
    let rep = if let Some(s) = &a.state {
        let r = skylane_telemetry::service::load_state(s)?
            .with_context(|| format!("{} does not exist", s.display()))?;
        let flights = r
            .flights
            .iter()
            .filter(|x| a.filter.matches(x))
            .cloned()
            .collect();
        skylane_telemetry::FleetReport { flights, ..r }
    } else if let Some(d) = &a.db {
        let spec = DbSpec::parse(d);
        read_db(&spec, &a.filter, a.storage)
            .with_context(|| format!("reading the flight history {}", spec.describe()))?
    } else {
        let client = client_settings(zenoh, &f)?;
        let ep = target(&client);
        let got = runtime()?.block_on(async {
            let session = open_client(&client).await?;
            let r = if wait_for_peers(&session, 1, SERVICE_WAIT).await {
                skylane_telemetry::service::query_report_with(&session, &query, SERVICE_WAIT)
                    .await?
            } else {
                None
            };
            let _ = session.close().await;
            anyhow::Ok(r)
        })?;
        match got {
            Some(r) => r,
            None => {
                // Read the database the service writes.
                let spec = f
                    .as_ref()
                    .ok()
                    .map(fleet_db)
                    .with_context(|| format!("no telemetry service answered at {ep}, and no fleet.toml names its database (--db)"))?;
                eprintln!(
                    "no telemetry service answered at {ep}; reading its database {}",
                    spec.describe()
                );
                read_db(&spec, &a.filter, a.storage).with_context(|| {
                    format!(
                        "no telemetry service answered at {ep}, and its database {} does not read",
                        spec.describe()
                    )
                })?
            }
        }
    };
    let out_dir = match (&a.out, &f) {
        (Some(o), _) => o.clone(),
        (None, Ok(f)) => f.telemetry.state_dir.join("report"),
        (None, Err(_)) => PathBuf::from("fleet-report"),
    };
    if a.storage {
        let s = rep
            .storage
            .as_ref()
            .context("the telemetry service has no flight history database (memory only)")?;
        if a.format == ReportFormat::Json {
            println!("{}", serde_json::to_string_pretty(s)?);
        } else {
            let when =
                |v: Option<u64>| v.map_or("-".to_string(), skylane_telemetry::query::date_of);
            println!(
                "database: {} ({}, schema {})",
                s.db, s.engine, s.schema_version
            );
            println!("flights (rows): {}", s.flights);
            println!(
                "paths kept: {} ({} bytes compressed), oldest from {}",
                s.paths,
                s.path_bytes,
                when(s.oldest_path_unix_ms)
            );
            println!("flights in progress checkpointed: {}", s.in_progress);
            println!("bytes on disk: {}", s.bytes);
            println!("oldest flight: {}", when(s.oldest_flight_unix_ms));
            println!("paths are kept {} days", s.path_retention_s / 86_400);
        }
        return Ok(());
    }
    if let Some(period) = a.trend {
        let rows = skylane_telemetry::query::trend(&rep.flights, period);
        match a.format {
            ReportFormat::Json => println!("{}", serde_json::to_string_pretty(&rows)?),
            ReportFormat::Csv => print!("{}", skylane_telemetry::query::trend_table(&rows, "csv")),
            ReportFormat::Markdown => print!(
                "{}",
                skylane_telemetry::query::trend_table(&rows, "markdown")
            ),
            ReportFormat::Text => {
                print!("{}", skylane_telemetry::query::trend_table(&rows, "text"))
            }
        }
        std::fs::create_dir_all(&out_dir)
            .with_context(|| format!("creating {}", out_dir.display()))?;
        let png = out_dir.join("trend-mctd.png");
        skylane_telemetry::query::plot_trend(&rows, &png)?;
        eprintln!("plot of MCTD over time per route: {}", png.display());
        return Ok(());
    }
    match a.format {
        ReportFormat::Json => println!("{}", serde_json::to_string_pretty(&rep)?),
        ReportFormat::Csv => print!("{}", skylane_telemetry::query::flights_csv(&rep)),
        ReportFormat::Markdown => print!("{}", rep.to_markdown(&[])),
        ReportFormat::Text => {
            print!("{}", rep.to_text());
            if rep.truncated {
                println!("(more flights matched than one report carries: the newest {} are shown; narrow it with --since, --route, ...)", rep.flights.len());
            }
            let w = skylane_telemetry::report::write_report(&rep, &out_dir, &routes_dir)?;
            println!("wrote {} and {}", w.json.display(), w.markdown.display());
            for (route, p) in &w.plots {
                println!("plot of route {route}: {}", p.display());
            }
        }
    }
    if a.format != ReportFormat::Text && a.out.is_some() {
        let w = skylane_telemetry::report::write_report(&rep, &out_dir, &routes_dir)?;
        eprintln!("wrote {} and {}", w.json.display(), w.markdown.display());
    }
    Ok(())
}

/// Checks that the certificates fleet `f` needs are in its certificate folder.
pub fn check_certs(f: &FleetConfig) -> Result<()> {
    let dir = &f.zenoh.certs;
    let ids = f.identities();
    let missing: Vec<&str> = ids
        .all()
        .into_iter()
        .filter(|id| {
            let t = skylane_zenoh::TlsIdentity::in_folder(dir, id);
            !(t.ca.is_file() && t.cert.is_file() && t.key.is_file())
        })
        .collect();
    if !missing.is_empty() {
        bail!(
            "no certificate for {} in {}: run `skylane certs init` (it issues what is missing)",
            missing.join(", "),
            dir.display()
        );
    }
    // The router's own settings, checked here (key permissions, files) before it starts.
    skylane_zenoh::router::RouterArgs {
        config: f.zenoh.router_config.clone(),
        listen: vec![local::router_listen(f)],
        certs: Some(dir.clone()),
        identity: f.identities.router.clone(),
        cfg: Vec::new(),
    }
    .settings()?
    .build()
    .with_context(|| format!("the router's config {}", f.zenoh.router_config.display()))?;
    Ok(())
}

fn up(
    fleet: Option<&Path>,
    drones: Option<usize>,
    stand_in: bool,
    stand_in_samples: u64,
    camera: (u32, u32),
    backbone: Option<&str>,
) -> Result<()> {
    let fleet_file = fleet
        .map(Path::to_path_buf)
        .unwrap_or_else(default_fleet_file);
    let f = load_fleet(Some(&fleet_file))?;
    check_certs(&f)?;
    let exe = local::exe()?;
    let mut sup = Supervisor::new();
    for spec in local::ground(&f, &exe, &Logs::Inherit) {
        sup.start(spec)?;
    }
    let n = drones.unwrap_or(f.drones.len());
    if n > 0 && f.drones.is_empty() {
        bail!("fleet.toml lists no drones");
    }
    if n > f.drones.len() {
        bail!(
            "--drones {n}: fleet.toml lists {} (each drone needs its entry, certificate and access-control rules: add entries, then `skylane certs init`)",
            f.drones.len()
        );
    }
    let flights = f.telemetry.state_dir.join("..").join("flights");
    std::fs::create_dir_all(&flights).with_context(|| format!("creating {}", flights.display()))?;
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    for d in f.drones.iter().take(n) {
        let spec = if stand_in {
            ProcessSpec::new(&format!("stand-in {}", d.id), &exe)
                .args(["service", "telemetry", "simulate", "--route", &d.route])
                .args(["--id", &d.id, "--wait-subscriber-ms", "5000"])
                .args(["--end-seq", &stand_in_samples.to_string(), "--finish"])
                .arg("--routes-dir")
                .arg(&f.telemetry.routes_dir)
                .args(f.zenoh_args(Role::Drone, &d.id).to_args())
                .stdout(Output::Null)
        } else {
            let log = flights.join(format!("{}-{stamp}.mcap", d.id));
            let mut spec = local::drone(&fleet_file, &d.id, &d.route, camera, &log, &exe);
            if let Some(b) = backbone {
                spec = spec.args(["--backbone", b]);
            }
            spec
        };
        sup.start(spec)
            .context("start a drone (use --stand-in to fly simulated telemetry instead)")?;
    }
    println!(
        "fleet up: router at {} (mutual TLS, access control from {}), certificates in {}, {} drone(s){}; Ctrl-C stops all",
        f.zenoh.router,
        f.zenoh.router_config.display(),
        f.zenoh.certs.display(),
        n,
        if stand_in { " (stand-ins)" } else { "" }
    );
    let at = |v: &Option<String>, default: &str| {
        let a = v.clone().unwrap_or_else(|| default.to_string());
        (!a.eq_ignore_ascii_case("off")).then_some(a)
    };
    if let Some(h) = at(&f.telemetry.http, skylane_telemetry::defaults::HTTP_ADDR) {
        println!("dashboard: http://{h}/");
    }
    if let Some(x) = at(
        &f.telemetry.foxglove,
        skylane_telemetry::defaults::FOXGLOVE_ADDR,
    ) {
        println!("Foxglove feed: ws://{x}");
    }
    let rt = runtime()?;
    rt.block_on(async {
        loop {
            tokio::select! {
                // Restarts are logged by the supervisor; drones end on their own.
                _ = sup.next_events() => {}
                _ = crate::shutdown_signal() => break,
            }
        }
        println!("stopping the fleet");
        sup.stop_all(
            nix::sys::signal::Signal::SIGTERM,
            skylane_fleet::defaults::STOP_GRACE,
        )
        .await;
        anyhow::Ok(())
    })
}

/// `skylane fleet bench`: figures measured in one run, each with its baseline.
mod bench {
    use super::{open_client, runtime, SERVICE_WAIT};
    use anyhow::{bail, Context, Result};
    use clap::Subcommand;
    use nix::sys::signal::Signal;
    use skylane_fleet::{Output, ProcessSpec, Supervisor};
    use skylane_telemetry::simulate::{sample, SimSpec};
    use skylane_zenoh::{wait_for_peers, ZenohSettings};
    use std::io::{BufRead, BufReader};
    use std::path::Path;
    use std::process::Command;
    use std::time::{Duration, Instant};

    /// This executable running one of its services (`skylane service NAME ...`).
    fn service(name: &str, exe: &Path) -> ProcessSpec {
        ProcessSpec::new(name, exe)
            .args(["service", name])
            .env("SKYLANE_LOG", "error")
    }

    /// Which benchmark.
    #[derive(Debug, Subcommand)]
    pub enum BenchCmd {
        /// Samples per second one telemetry process aggregates.
        Telemetry {
            /// Fleet sizes to try (drones), each at `rate_hz`.
            #[arg(long, value_delimiter = ',', default_values_t = vec![100usize, 300, 1000])]
            drones: Vec<usize>,
            /// Samples per second per drone.
            #[arg(long, default_value_t = 10.0)]
            rate_hz: f64,
            /// Seconds per fleet size.
            #[arg(long, default_value_t = 5.0)]
            seconds: f64,
        },
        /// The live view at fleet scale: the service's CPU with and without the dashboard,
        /// and a page in headless Chromium (frame rate, sample-to-page latency).
        Dashboard {
            /// Drones.
            #[arg(long, default_value_t = 1000)]
            drones: usize,
            /// Samples per second per drone.
            #[arg(long, default_value_t = 10.0)]
            rate_hz: f64,
            /// Measured seconds per phase.
            #[arg(long, default_value_t = 20.0)]
            seconds: f64,
            /// The Chromium binary.
            #[arg(long, default_value = "chromium")]
            browser: std::path::PathBuf,
        },
        /// The flight history under a long soak, in this process (the aggregator and the
        /// database, no Zenoh): D drones fly F flights each, interleaved as in real time,
        /// checkpointed and written as the service does. Prints ingest samples/s per core,
        /// database bytes per flight, p99 time from a flight's last sample to its committed
        /// row, and RSS at start and end.
        Soak {
            /// Drones.
            #[arg(long, default_value_t = 1000)]
            drones: usize,
            /// Flights per drone.
            #[arg(long, default_value_t = 10)]
            flights: usize,
            /// Samples per flight (40: a 10 s flight at 4 Hz).
            #[arg(long, default_value_t = 40)]
            samples: u64,
            /// Samples per second per drone (the simulated clock: one checkpoint per
            /// simulated second).
            #[arg(long, default_value_t = 4.0)]
            rate_hz: f64,
            /// The database (default: an SQLite file in a temporary folder; or
            /// `postgres://...`).
            #[arg(long)]
            db: Option<String>,
            /// Print one JSON object.
            #[arg(long)]
            json: bool,
        },
        /// Time from `publish` until N followers run the new version.
        Rollout {
            /// Followers.
            #[arg(long, default_value_t = 20)]
            followers: usize,
            /// Head weights size, bytes.
            #[arg(long, default_value_t = 2_000_000)]
            weights_bytes: usize,
        },
    }

    /// Runs a benchmark.
    pub fn run(cmd: BenchCmd) -> Result<()> {
        match cmd {
            BenchCmd::Telemetry {
                drones,
                rate_hz,
                seconds,
            } => telemetry(&drones, rate_hz, seconds),
            BenchCmd::Dashboard {
                drones,
                rate_hz,
                seconds,
                browser,
            } => crate::bench_dashboard::run(&crate::bench_dashboard::DashboardBench {
                drones,
                rate_hz,
                seconds,
                browser,
            }),
            BenchCmd::Rollout {
                followers,
                weights_bytes,
            } => rollout(followers, weights_bytes),
            BenchCmd::Soak {
                drones,
                flights,
                samples,
                rate_hz,
                db,
                json,
            } => soak(drones, flights, samples, rate_hz, db.as_deref(), json),
        }
    }

    fn free_endpoint() -> Result<String> {
        let l = std::net::TcpListener::bind("127.0.0.1:0")?;
        Ok(format!("tcp/127.0.0.1:{}", l.local_addr()?.port()))
    }

    /// CPU seconds (user + system) a process has used, from /proc.
    fn bench_route(dir: &Path) -> Result<skylane_core::Route> {
        let routes = dir.join("routes");
        std::fs::create_dir_all(&routes)?;
        let text = "name = \"bench\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0, 0.0], [0.0, 40.0], [30.0, 40.0], [30.0, 80.0]]\n";
        std::fs::write(routes.join("bench.toml"), text)?;
        Ok(skylane_core::Route::resolve("bench", &routes)?)
    }

    fn telemetry(sizes: &[usize], rate_hz: f64, seconds: f64) -> Result<()> {
        let tmp = tempfile_dir()?;
        let route = bench_route(&tmp)?;
        let routes_dir = tmp.join("routes");
        // Baseline: the aggregator alone (parse + metrics + gap tracking) in this process.
        let spec = SimSpec {
            drones: (1..=100).map(|i| format!("b-{i}")).collect(),
            route: route.clone(),
            flight_id: "f".into(),
            rate_hz,
            first_seq: 0,
            end_seq: 200,
            finish: false,
            model: None,
            wait_for_subscriber: None,
            lose: Vec::new(),
        };
        let mut payloads = Vec::new();
        for seq in 0..spec.end_seq {
            for d in &spec.drones {
                payloads.push((
                    skylane_core::keys::telemetry(d),
                    serde_json::to_vec(&sample(&spec, d, seq))?,
                ));
            }
        }
        let mut agg = skylane_telemetry::Aggregator::new(&routes_dir);
        let t0 = Instant::now();
        for (k, p) in &payloads {
            let _ = agg.ingest_bytes(k, p);
        }
        let base = payloads.len() as f64 / t0.elapsed().as_secs_f64();
        println!("baseline: aggregator alone (no Zenoh) ingests {base:.0} samples/s on one core ({} samples)", payloads.len());

        let exe = skylane_fleet::local::exe()?;
        for &n in sizes {
            let ep = free_endpoint()?;
            let state = tmp.join(format!("state-{n}"));
            let mut kids = Supervisor::new();
            let tel = kids.start(
                service("telemetry", &exe)
                    .args(["serve", "--listen", &ep, "--routes-dir"])
                    .arg(&routes_dir)
                    .arg("--state-dir")
                    .arg(&state)
                    .args(["--http", "off", "--foxglove", "off"]),
            )?;
            let pid = kids.pid(tel).context("telemetry is not running")?;
            std::thread::sleep(Duration::from_millis(500));
            let end = (seconds * rate_hz).round() as u64;
            let cpu0 = crate::cmd_bench::cpu_seconds(Some(pid)).unwrap_or(0.0);
            let t0 = Instant::now();
            let out = Command::new(&exe)
                .args([
                    "service",
                    "telemetry",
                    "simulate",
                    "--route",
                    "bench",
                    "--drones",
                    &n.to_string(),
                    "--prefix",
                    "d",
                    "--rate-hz",
                    &rate_hz.to_string(),
                    "--end-seq",
                    &end.to_string(),
                    "--wait-subscriber-ms",
                    "10000",
                    "--connect",
                    &ep,
                    "--routes-dir",
                ])
                .arg(&routes_dir)
                .env("SKYLANE_LOG", "error")
                .output()
                .context("simulate")?;
            if !out.status.success() {
                bail!("simulate failed: {}", String::from_utf8_lossy(&out.stderr));
            }
            let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
            std::thread::sleep(Duration::from_millis(500));
            let wall = t0.elapsed().as_secs_f64();
            let cpu = crate::cmd_bench::cpu_seconds(Some(pid)).unwrap_or(0.0) - cpu0;
            let rep = runtime()?
                .block_on(async {
                    let s = open_client(&ZenohSettings::connecting_to(std::slice::from_ref(&ep)))
                        .await?;
                    let r = if wait_for_peers(&s, 1, SERVICE_WAIT).await {
                        skylane_telemetry::service::query_report(&s, Duration::from_secs(10))
                            .await?
                    } else {
                        None
                    };
                    let _ = s.close().await;
                    anyhow::Ok(r)
                })?
                .context("no report from the telemetry service")?;
            let published = stats["published"].as_u64().unwrap_or(0);
            let pub_s = stats["elapsed_s"].as_f64().unwrap_or(f64::NAN);
            let got = rep.fleet.samples;
            let offered = published as f64 / pub_s;
            println!(
                "{n:>5} drones x {rate_hz} Hz: published {published} in {pub_s:.2} s ({offered:.0}/s offered, {} late ticks), aggregated {got} ({:.1} %), missing {}, telemetry CPU {cpu:.2} s over {wall:.2} s = {:.0} % of a core -> {:.0} samples/s per core; vs baseline {:.2}x",
                stats["late_ticks"], 100.0 * got as f64 / published.max(1) as f64, rep.fleet.missing, 100.0 * cpu / wall,
                got as f64 / cpu.max(1e-9), (got as f64 / cpu.max(1e-9)) / base
            );
            kids.stop_all_blocking(Signal::SIGTERM, Duration::from_secs(5));
        }
        let _ = std::fs::remove_dir_all(&tmp);
        Ok(())
    }

    /// Resident memory of this process, kB.
    fn rss_kb() -> u64 {
        std::fs::read_to_string("/proc/self/status")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find_map(|l| l.strip_prefix("VmRSS:"))
                    .and_then(|v| v.split_whitespace().next())
                    .and_then(|v| v.parse().ok())
            })
            .unwrap_or(0)
    }

    fn soak(
        drones: usize,
        flights: usize,
        samples: u64,
        rate_hz: f64,
        db: Option<&str>,
        json: bool,
    ) -> Result<()> {
        use skylane_telemetry::store::{DbSpec, Store};
        if drones == 0 || flights == 0 || samples == 0 || !(rate_hz.is_finite() && rate_hz > 0.0) {
            bail!("--drones, --flights, --samples and --rate-hz must be positive");
        }
        let tmp = tempfile_dir()?;
        let route = bench_route(&tmp)?;
        let routes_dir = tmp.join("routes");
        let spec = match db {
            Some(d) => DbSpec::parse(d),
            None => DbSpec::Sqlite(tmp.join("soak.sqlite")),
        };
        let mut store = Store::open(&spec, true).with_context(|| spec.describe())?;
        let ids: Vec<String> = (1..=drones).map(|i| format!("soak-{i}")).collect();
        let mut sim = SimSpec {
            drones: Vec::new(),
            route,
            flight_id: String::new(),
            rate_hz,
            first_seq: 0,
            end_seq: samples,
            finish: true,
            model: Some((1, "ab".repeat(32))),
            wait_for_subscriber: None,
            lose: Vec::new(),
        };
        let limits = skylane_telemetry::fair::RateLimits {
            flights_per_hour: 1e12,
            flight_burst: 1e9,
            ..Default::default()
        };
        let mut agg = skylane_telemetry::Aggregator::new(&routes_dir).with_limits(limits);
        let rss_start = rss_kb();
        let pid = std::process::id();
        let cpu0 = crate::cmd_bench::cpu_seconds(Some(pid)).unwrap_or(0.0);
        let t0 = Instant::now();
        let per_second = rate_hz.round().max(1.0) as u64;
        let mut last_sample: std::collections::HashMap<(String, String), Instant> =
            Default::default();
        let mut latencies: Vec<f64> = Vec::new();
        let mut ingested = 0u64;
        let mut rss_peak = rss_start;
        // Each drone flies its flights back to back; all drones in step, one simulated
        // second (rate_hz samples each) between two history rounds, as the service's
        // checkpoint interval of 1 s.
        for f in 0..flights {
            sim.flight_id = format!("f{f}");
            let mut seq = 0;
            while seq < samples {
                let end = (seq + per_second).min(samples);
                for s in seq..end {
                    for d in &ids {
                        let body = serde_json::to_vec(&sample(&sim, d, s))?;
                        let _ = agg.ingest_bytes(&skylane_core::keys::telemetry(d), &body);
                        ingested += 1;
                        if s + 1 == samples {
                            last_sample.insert((d.clone(), sim.flight_id.clone()), Instant::now());
                        }
                    }
                }
                seq = end;
                let due = agg.due(skylane_telemetry::service::unix_ms());
                store.write(
                    "soak",
                    &due.rows.iter().map(|(r, _)| r.clone()).collect::<Vec<_>>(),
                    &due.checkpoints
                        .iter()
                        .map(|(c, _)| c.clone())
                        .collect::<Vec<_>>(),
                )?;
                let committed = Instant::now();
                for (r, _) in &due.rows {
                    if let Some(t) = last_sample.remove(&(r.drone_id.clone(), r.flight_id.clone()))
                    {
                        latencies.push(committed.duration_since(t).as_secs_f64());
                    }
                }
                agg.mark_written(&due);
                agg.evict(skylane_telemetry::service::unix_ms() + 10_000, 0);
                rss_peak = rss_peak.max(rss_kb());
            }
        }
        let wall = t0.elapsed().as_secs_f64();
        let cpu = crate::cmd_bench::cpu_seconds(Some(pid)).unwrap_or(0.0) - cpu0;
        let rss_end = rss_kb();
        let st = store.storage()?;
        latencies.sort_by(f64::total_cmp);
        let p = |q: f64| {
            latencies
                .get(((latencies.len() as f64 - 1.0) * q).round().max(0.0) as usize)
                .copied()
                .unwrap_or(f64::NAN)
        };
        let per_core = ingested as f64 / cpu.max(1e-9);
        let out = serde_json::json!({
            "engine": spec.engine(),
            "db": spec.describe(),
            "drones": drones,
            "flights_per_drone": flights,
            "samples_per_flight": samples,
            "samples": ingested,
            "flights_written": st.flights,
            "wall_s": wall,
            "cpu_s": cpu,
            "ingest_samples_per_s_per_core": per_core,
            "db_bytes": st.bytes,
            "db_bytes_per_flight": st.bytes as f64 / st.flights.max(1) as f64,
            "last_sample_to_committed_row_p50_s": p(0.5),
            "last_sample_to_committed_row_p99_s": p(0.99),
            "rss_start_kb": rss_start,
            "rss_peak_kb": rss_peak,
            "rss_end_kb": rss_end,
            "goal_samples_per_s": 40_000,
        });
        if json {
            println!("{out}");
        } else {
            println!(
                "{} ({}): {drones} drones x {flights} flights x {samples} samples = {ingested} samples in {cpu:.2} CPU s ({wall:.2} s wall): {per_core:.0} samples/s per core (goal 40000); {} rows, {:.0} bytes per flight; last sample -> committed row p50 {:.3} s, p99 {:.3} s; RSS {rss_start} kB -> peak {rss_peak} kB -> end {rss_end} kB",
                spec.engine(), spec.describe(), st.flights, st.bytes as f64 / st.flights.max(1) as f64, p(0.5), p(0.99)
            );
        }
        drop(store);
        let _ = std::fs::remove_dir_all(&tmp);
        Ok(())
    }

    fn tempfile_dir() -> Result<std::path::PathBuf> {
        let d = std::env::temp_dir().join(format!(
            "skylane-bench-{}-{}",
            std::process::id(),
            rand_suffix()
        ));
        std::fs::create_dir_all(&d)?;
        Ok(d)
    }

    fn rand_suffix() -> u64 {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0)
    }

    fn write_model(dir: &Path, route: &str, backbone: &str, weights: &[u8]) -> Result<()> {
        use skylane_core::wire::*;
        std::fs::create_dir_all(dir)?;
        std::fs::write(dir.join("head.safetensors"), weights)?;
        let m = ModelManifest {
            format_version: MODEL_MANIFEST_VERSION,
            route: route.into(),
            head: HeadKind::Fcnn,
            hidden: vec![64],
            dropout: 0.0,
            backbone: BackboneSpec {
                id: "bench".into(),
                sha256: backbone.into(),
                input_width: 224,
                input_height: 224,
                feature_grid: [1, 1],
                feature_dim: 512,
                normalisation: Normalisation {
                    channel_order: "rgb".into(),
                    scale: 255.0,
                    mean: [0.0; 3],
                    std: [1.0; 3],
                },
            },
            dataset_sha256: "00".repeat(32),
            weights_sha256: skylane_registry::archive::sha256_hex(weights),
            train_loss: 0.0,
            val_loss: 0.0,
            epochs: 0,
            frame_stride: 1,
            sample_stride: 1,
            created_unix_s: 0,
        };
        std::fs::write(
            dir.join(skylane_registry::store::MODEL_MANIFEST_FILE),
            serde_json::to_vec(&m)?,
        )?;
        Ok(())
    }

    fn rollout(n: usize, weights_bytes: usize) -> Result<()> {
        let tmp = tempfile_dir()?;
        let keys = tmp.join("keys");
        skylane_registry::signing::init_keys(
            &keys,
            &tmp.join("root"),
            skylane_registry::defaults::KEY_LIST_EXPIRY,
        )?;
        let sk = skylane_registry::signing::load_signer(&keys)?;
        let store = skylane_registry::Store::open(tmp.join("store"))?;
        let backbone = "ab".repeat(32);
        let ep = free_endpoint()?;
        let exe = skylane_fleet::local::exe()?;
        let mut kids = Supervisor::new();
        kids.start(
            service("registry", &exe)
                .args(["serve", "--listen", &ep, "--store"])
                .arg(store.root()),
        )?;
        let (tx, rx) = std::sync::mpsc::channel::<(usize, u64, Instant)>();
        for i in 0..n {
            let id = kids.start(
                service("registry", &exe)
                    .args([
                        "follow",
                        "--route",
                        "bench",
                        "--backbone-sha256",
                        &backbone,
                        "--connect",
                        &ep,
                        "--public-key",
                    ])
                    .arg(&keys)
                    .arg("--cache")
                    .arg(tmp.join(format!("cache-{i}")))
                    .stdout(Output::Pipe),
            )?;
            let out = kids.take_stdout(id).context("follower stdout")?;
            let tx = tx.clone();
            std::thread::spawn(move || {
                for l in BufReader::new(out).lines().map_while(Result::ok) {
                    if let Ok(v) = serde_json::from_str::<serde_json::Value>(&l) {
                        if v["event"] == "installed" {
                            let _ =
                                tx.send((i, v["version"].as_u64().unwrap_or(0), Instant::now()));
                        }
                    }
                }
            });
        }
        // Let every follower connect and subscribe.
        std::thread::sleep(Duration::from_secs(3));
        for round in 1..=3u64 {
            let m = tmp.join(format!("m{round}"));
            write_model(&m, "bench", &backbone, &vec![round as u8; weights_bytes])?;
            let t0 = Instant::now();
            let body = store.publish(
                "bench",
                &m,
                &sk,
                skylane_registry::defaults::CHUNK_SIZE,
                skylane_registry::defaults::MANIFEST_EXPIRY,
            )?;
            let t_store = t0.elapsed();
            runtime()?.block_on(async {
                let s =
                    open_client(&ZenohSettings::connecting_to(std::slice::from_ref(&ep))).await?;
                wait_for_peers(&s, 1, SERVICE_WAIT).await;
                skylane_registry::service::request_rescan(&s, SERVICE_WAIT).await?;
                let _ = s.close().await;
                anyhow::Ok(())
            })?;
            let mut done = vec![None; n];
            let deadline = Instant::now() + Duration::from_secs(60);
            while done.iter().any(Option::is_none) && Instant::now() < deadline {
                if let Ok((i, v, at)) = rx.recv_timeout(Duration::from_millis(100)) {
                    if v == body.version {
                        done[i] = Some(at.duration_since(t0));
                    }
                }
            }
            let mut times: Vec<f64> = done.iter().flatten().map(|d| d.as_secs_f64()).collect();
            times.sort_by(f64::total_cmp);
            let all = times.len();
            let last = times.last().copied().unwrap_or(f64::NAN);
            let first = times.first().copied().unwrap_or(f64::NAN);
            println!(
                "round {round}: version {} ({} bytes, {} chunks): store+sign {:.1} ms; {all}/{n} followers installed; first {:.0} ms, median {:.0} ms, last {:.0} ms after publish started (last / store+sign = {:.1}x)",
                body.version, body.artifact_size, body.chunk_count(), t_store.as_secs_f64() * 1e3,
                first * 1e3, times.get(all / 2).copied().unwrap_or(f64::NAN) * 1e3, last * 1e3, last / t_store.as_secs_f64()
            );
        }
        kids.stop_all_blocking(Signal::SIGTERM, Duration::from_secs(5));
        let _ = std::fs::remove_dir_all(&tmp);
        Ok(())
    }
}
