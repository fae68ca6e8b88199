//! `skylane rollout`: where each route's canary rollout stands, and an operator's decision
//! about a candidate.
//!
//! `status` reads the registry's store (the stable version, the candidate and its drones,
//! every decision with its reason and figures) and asks the telemetry service for the live
//! figures of the versions involved (as fleet.toml's operator, through its router; without
//! an answer it says so and shows the store alone). `promote` and `rollback` record a
//! signed decision by the operator and carry it out, exactly as the registry's controller
//! does; a version that is not the route's pending candidate is refused.

use crate::cmd_fleet::{
    client_settings, load_fleet, notify_registry, runtime, target, RegistryOpts,
};
use anyhow::{bail, Context, Result};
use clap::Subcommand;
use skylane_core::rollout::{DecisionKind, RolloutState, VersionFigures, VersionFiguresReply};
use skylane_registry::rollout;
use skylane_registry::signing::load_signer;
use skylane_registry::Store;
use skylane_zenoh::wait_for_peers;
use std::time::Duration;

/// How long `status` waits for the telemetry service.
const FIGURES_WAIT: Duration = Duration::from_secs(3);

/// `skylane rollout ...`
#[derive(Debug, Subcommand)]
pub enum RolloutCmd {
    /// Per route: the stable version, the candidate, its drones, the flights it has flown
    /// and the decisions so far.
    Status {
        /// Only this route.
        #[arg(long)]
        route: Option<String>,
        /// One JSON object: `routes`, each a rollout state with the live `figures` of the
        /// candidate and of the stable version (null without the telemetry service).
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        opts: RegistryOpts,
    },
    /// Promote the route's pending candidate to every drone now (an operator's decision).
    Promote(DecideArgs),
    /// Roll the route's pending candidate back now: every drone flies the stable version.
    Rollback(DecideArgs),
}

/// An operator's decision about a candidate.
#[derive(Debug, clap::Args)]
pub struct DecideArgs {
    /// The route.
    #[arg(long)]
    route: String,
    /// The candidate's version (refused when it is not the pending candidate).
    #[arg(long)]
    version: u64,
    /// Why (recorded in the signed decision).
    #[arg(long, default_value = "")]
    reason: String,
    #[command(flatten)]
    opts: RegistryOpts,
}

fn open_store(
    opts: &RegistryOpts,
) -> Result<(Store, Result<skylane_registry::fleet::FleetConfig>)> {
    let fleet = load_fleet(opts.fleet.as_deref());
    let dir = match (&opts.store, &fleet) {
        (Some(s), _) => s.clone(),
        (None, Ok(f)) => f.registry.store.clone(),
        (None, Err(e)) => bail!("no --store and no fleet config: {e:#}"),
    };
    let store = Store::open(&dir).with_context(|| format!("store {}", dir.display()))?;
    Ok((store, fleet))
}

/// Asks the telemetry service for its live figures (None when unreachable).
fn figures(settings: &skylane_zenoh::ZenohSettings) -> Option<VersionFiguresReply> {
    let rt = runtime().ok()?;
    rt.block_on(async {
        let s = crate::cmd_fleet::open_client(settings).await.ok()?;
        let f = if wait_for_peers(&s, 1, FIGURES_WAIT).await {
            skylane_registry::service::query_figures(&s, FIGURES_WAIT).await
        } else {
            None
        };
        let _ = s.close().await;
        f
    })
}

fn fmt_m(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3} m"))
}

fn figures_line(what: &str, f: &VersionFigures) -> String {
    let failed = f.failures();
    format!(
        "{what} v{}: {} flights, {} ended, {} completed{}; MWMD {}, MCTD {} (p50 {}, p90 {})",
        f.version,
        f.flights,
        f.ended,
        f.completed,
        if failed.is_empty() {
            String::new()
        } else {
            format!(" ({failed})")
        },
        fmt_m(f.mean_mwmd_m),
        fmt_m(f.mean_mctd_m),
        fmt_m(f.mctd_p50_m),
        fmt_m(f.mctd_p90_m)
    )
}

/// Runs `skylane rollout`.
pub fn run(cmd: RolloutCmd) -> Result<()> {
    match cmd {
        RolloutCmd::Status { route, json, opts } => status(route, json, &opts),
        RolloutCmd::Promote(d) => decide(&d, DecisionKind::Promoted),
        RolloutCmd::Rollback(d) => decide(&d, DecisionKind::RolledBack),
    }
}

fn status(only: Option<String>, json: bool, opts: &RegistryOpts) -> Result<()> {
    let (store, fleet) = open_store(opts)?;
    let listing = store.list()?;
    let mut states: Vec<RolloutState> = Vec::new();
    for rv in &listing.routes {
        if only.as_ref().is_some_and(|r| *r != rv.route) {
            continue;
        }
        states.push(rollout::state(&store, &rv.route, "")?);
    }
    if let Some(r) = &only {
        if states.is_empty() {
            bail!("route {r:?} has no version in {}", store.root().display());
        }
    }
    let figs = client_settings(&opts.zenoh, &fleet)
        .ok()
        .and_then(|c| figures(&c));
    let of = |st: &RolloutState| -> (Option<VersionFigures>, Option<VersionFigures>) {
        let Some(f) = &figs else { return (None, None) };
        let cand = st
            .candidate
            .as_ref()
            .map(|c| rollout::figures_of(f, &st.route, c.version));
        let stable = st.stable_version.and_then(|v| {
            let b = store.manifest(&st.route, v).ok()?.body_unverified().ok()?;
            Some(rollout::figures_of_artifact(
                f,
                &st.route,
                v,
                &b.artifact_sha256,
            ))
        });
        (cand, stable)
    };
    if json {
        let routes: Vec<serde_json::Value> = states
            .iter()
            .map(|st| {
                let (c, s) = of(st);
                let mut v = serde_json::to_value(st).unwrap_or_default();
                v["figures"] = serde_json::json!({ "candidate": c, "stable": s });
                v
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({ "routes": routes, "telemetry_answered": figs.is_some() })
        );
        return Ok(());
    }
    if states.is_empty() {
        println!("no route has a version in {}", store.root().display());
    }
    for st in &states {
        print!("{}", skylane_telemetry::report::rollout_text(st));
        let (c, s) = of(st);
        if let Some(c) = c {
            println!("  {}", figures_line("candidate", &c));
        }
        if let Some(s) = s {
            println!("  {}", figures_line("stable", &s));
        }
    }
    if figs.is_none() {
        println!("(the telemetry service did not answer: no live figures)");
    }
    Ok(())
}

fn decide(a: &DecideArgs, kind: DecisionKind) -> Result<()> {
    let (route, version, reason, opts) = (&a.route, a.version, &a.reason, &a.opts);
    let (store, fleet) = open_store(opts)?;
    let keys = match (&opts.keys, &fleet) {
        (Some(k), _) => k.clone(),
        (None, Ok(f)) => f.keys.dir.clone(),
        (None, Err(e)) => bail!("no --keys and no fleet config: {e:#}"),
    };
    let signer =
        load_signer(&keys).with_context(|| format!("signing keys in {}", keys.display()))?;
    let d = rollout::decide_by_operator(&store, &signer, route, version, kind, reason)?;
    println!("{}", skylane_telemetry::report::decision_line(&d));
    if let Ok(c) = client_settings(&opts.zenoh, &fleet) {
        match notify_registry(&c) {
            Ok(true) => println!("registry at {} announced it", target(&c)),
            _ => println!(
                "no registry answered at {}; it announces the new version when it rescans",
                target(&c)
            ),
        }
    }
    Ok(())
}
