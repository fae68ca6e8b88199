//! `skylane rollout`: where each route's canary rollout stands, and an operator's decision
//! about a candidate.
//!
//! `status` reads the registry's store (verified records only: the stable version, the
//! candidate and its drones, every decision with its reason and figures) and asks the
//! telemetry service for the flights of the versions involved (as fleet.toml's operator,
//! through its router), counted as the gate counts them with the default gate settings
//! (the candidate's canary drones only, capped per drone; what was left out and why);
//! without an answer it says so and shows the store alone. `promote` and `rollback` record a
//! signed decision by the operator and carry it out, exactly as the registry's controller
//! does; a version that is not the route's pending candidate is refused.

use crate::cmd_client::{client_settings, load_fleet, notify_registry, runtime, target};
use crate::cmd_registry::RegistryOpts;
use anyhow::{bail, Context, Result};
use clap::Subcommand;
use skylane_core::rollout::{
    DecisionKind, Gate, GateCandidate, GateFigures, RolloutState, VersionFigures,
};
use skylane_registry::rollout;
use skylane_registry::signing::load_verifying_key;
use skylane_registry::verify::Verifier;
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
    let store = crate::cmd_registry::open_store(opts, &fleet)?;
    Ok((store, fleet))
}

/// Asks the telemetry service for each candidate's flights and counts them as the gate
/// does (None when unreachable).
fn figures(
    settings: &skylane_zenoh::ZenohSettings,
    cands: &[GateCandidate],
) -> Option<Vec<GateFigures>> {
    let rt = runtime().ok()?;
    rt.block_on(async {
        let s = crate::cmd_client::open_client(settings).await.ok()?;
        let mut out = Vec::new();
        if wait_for_peers(&s, 1, FIGURES_WAIT).await {
            for c in cands {
                let r =
                    skylane_registry::service::query_flights(&s, &c.query(), FIGURES_WAIT).await?;
                out.push(Gate::default().figures(c, &r.flights));
            }
        } else {
            return None;
        }
        let _ = s.close().await;
        Some(out)
    })
}

/// The fleet's root key for verifying the store's records: the key folder's root.pub.
fn verifier(
    opts: &RegistryOpts,
    fleet: &Result<skylane_registry::fleet::FleetConfig>,
) -> Result<Verifier> {
    let keys = crate::cmd_registry::keys_dir(opts, fleet)?;
    let root = load_verifying_key(&keys)
        .with_context(|| format!("the fleet's root key in {}", keys.display()))?;
    Ok(Verifier::new(root, None))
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
    let v = verifier(opts, &fleet)?;
    let listing = store.list()?;
    let mut states: Vec<RolloutState> = Vec::new();
    for rv in &listing.routes {
        if only.as_ref().is_some_and(|r| *r != rv.route) {
            continue;
        }
        states.push(rollout::state(&store, &rv.route, "", &v)?);
    }
    if let Some(r) = &only {
        if states.is_empty() {
            bail!("route {r:?} has no version in {}", store.root().display());
        }
    }
    let cands: Vec<GateCandidate> = states
        .iter()
        .filter_map(|st| {
            rollout::gate_candidate(&store, &v, &st.route)
                .ok()
                .flatten()
        })
        .collect();
    let figs = client_settings(&opts.zenoh, &fleet)
        .ok()
        .and_then(|c| figures(&c, &cands));
    let of = |st: &RolloutState| -> Option<GateFigures> {
        let f = figs.as_ref()?;
        cands
            .iter()
            .zip(f)
            .find(|(c, _)| c.route == st.route)
            .map(|(_, g)| g.clone())
    };
    if json {
        let routes: Vec<serde_json::Value> = states
            .iter()
            .map(|st| {
                let g = of(st);
                let mut v = serde_json::to_value(st).unwrap_or_default();
                v["figures"] = serde_json::json!({
                    "candidate": g.as_ref().map(|g| &g.candidate),
                    "stable": g.as_ref().map(|g| &g.stable),
                    "count": g.as_ref().map(|g| &g.count),
                });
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
        if let Some(g) = of(st) {
            println!("  {}", figures_line("candidate", &g.candidate));
            println!("  {}", figures_line("stable", &g.stable));
            if !g.count.left_out.is_empty() {
                let lo: Vec<String> = g
                    .count
                    .left_out
                    .iter()
                    .map(|(why, n)| format!("{n} {why}"))
                    .collect();
                println!("  flights left out: {}", lo.join(", "));
            }
        }
    }
    if figs.is_none() && !cands.is_empty() {
        println!("(the telemetry service did not answer: no live figures)");
    }
    if v.refused_total() > 0 {
        println!(
            "{} record(s) in the store did not verify and were left out (see the log)",
            v.refused_total()
        );
    }
    Ok(())
}

fn decide(a: &DecideArgs, kind: DecisionKind) -> Result<()> {
    let (route, version, reason, opts) = (&a.route, a.version, &a.reason, &a.opts);
    let (store, fleet) = open_store(opts)?;
    let signer = crate::cmd_registry::signer(opts, &fleet)?;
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
