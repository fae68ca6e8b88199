//! `skylane flywheel`: fly the current model from random starts, label the states it
//! visited, retrain it (warm start), evaluate beside the oracle, repeat (crate
//! `skylane-flywheel`; this is a thin front).

use crate::cmd_registry::{check_canary_publish, run_registry, RegistryCmd, RegistryOpts};
use anyhow::{Context, Result};
use clap::Args;
use skylane_core::{default_routes_dir, Route};
use skylane_flywheel::defaults as d;
use skylane_flywheel::{FlywheelRequest, FlywheelSettings, Stage};
use skylane_models::Store;
use std::path::PathBuf;

/// Arguments of `skylane flywheel`.
#[derive(Debug, Args)]
pub struct FlywheelArgs {
    /// Route name under fleet-config/routes, or a route file.
    #[arg(long)]
    route: String,
    /// The current model's artifact folder (trained for the route).
    #[arg(long)]
    model: PathBuf,
    /// The dataset the model was trained on (the envelope), trained on again beside the
    /// flights; without it the flights alone.
    #[arg(long)]
    envelope: Option<PathBuf>,
    /// Iterations (each: fly, label, retrain, evaluate).
    #[arg(long, default_value_t = d::ITERATIONS)]
    iterations: usize,
    /// Flights from random starts per iteration, to label.
    #[arg(long, default_value_t = d::TRAIN_FLIGHTS)]
    train_flights: usize,
    /// Flights from fixed random starts the model and the oracle are judged on.
    #[arg(long, default_value_t = d::EVAL_FLIGHTS)]
    eval_flights: usize,
    /// Epochs of each retraining (warm-started).
    #[arg(long, default_value_t = d::EPOCHS)]
    epochs: usize,
    /// Keep every N-th frame of a training flight.
    #[arg(long, default_value_t = d::IMAGE_EVERY)]
    image_every: u64,
    /// Train on the latest iteration's flights only, not on all so far.
    #[arg(long)]
    no_aggregate: bool,
    /// ONNX Runtime threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Output folder: flight logs, datasets, models, flywheel.json.
    #[arg(long)]
    out: PathBuf,
    /// After the last iteration, publish its model as the route's canary candidate on N
    /// drones (or P% of them, rounded up) chosen from the fleet file, as `skylane registry
    /// publish --canary` does; the registry's gate then promotes it or rolls it back on the
    /// fleet's live flights (`skylane rollout status`). Checked before the first flight.
    #[arg(long, value_name = "N|P%")]
    publish_canary: Option<String>,
    /// Where to publish (with --publish-canary).
    #[command(flatten, next_help_heading = "Publishing (with --publish-canary)")]
    registry: RegistryOpts,
}

/// Runs `skylane flywheel`.
pub fn run(a: FlywheelArgs) -> Result<()> {
    let route = Route::resolve(&a.route, &default_routes_dir())?;
    if let Some(spec) = &a.publish_canary {
        check_canary_publish(&a.registry, spec).context("--publish-canary")?;
    }
    let req = FlywheelRequest {
        route,
        model: a.model.clone(),
        envelope: a.envelope.clone(),
        out: a.out.clone(),
        settings: FlywheelSettings {
            iterations: a.iterations,
            train_flights: a.train_flights,
            eval_flights: a.eval_flights,
            epochs: a.epochs,
            image_every: a.image_every,
            aggregate: !a.no_aggregate,
            threads: a.threads,
            ..FlywheelSettings::default()
        },
    };
    println!("{}", skylane_flywheel::table::header());
    let record = skylane_flywheel::flywheel(&Store::from_env(), &req, &mut |s| match s {
        Stage::Done(r) => println!("{}", r.table_row()),
        other => eprintln!("{}", other.describe()),
    })
    .with_context(|| format!("the flywheel on route {}", req.route.name))?;
    for line in record.closing_lines() {
        println!("{line}");
    }
    println!(
        "record: {}",
        a.out.join(skylane_flywheel::iterate::RECORD_FILE).display()
    );
    let last = record.iterations.last().filter(|r| r.iteration > 0);
    match (last, a.publish_canary) {
        (Some(last), Some(spec)) => run_registry(RegistryCmd::Publish {
            route: record.route.clone(),
            model_dir: last.model.clone(),
            expires_in: None,
            canary: Some(spec),
            opts: a.registry,
        })
        .context("publishing the flywheel's model as a canary")?,
        (Some(last), None) => println!(
            "to let the canary gate judge it on the fleet: skylane registry publish --route {} {} --canary 1 (or run with --publish-canary 1)",
            record.route,
            last.model.display()
        ),
        (None, Some(_)) => println!("--publish-canary: no iteration retrained a model, nothing published"),
        (None, None) => {}
    }
    Ok(())
}
