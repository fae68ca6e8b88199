//! `skylane flywheel`: fly the current model from random starts, label the states it
//! visited, retrain it (warm start), evaluate beside the oracle, repeat (crate
//! `skylane-flywheel`; this is a thin front).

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
}

/// Runs `skylane flywheel`.
pub fn run(a: FlywheelArgs) -> Result<()> {
    let route = Route::resolve(&a.route, &default_routes_dir())?;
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
    println!(
        "{:>4} {:>11} {:>9} {:>9} {:>12} {:>12} {:>7} {:>8}  model",
        "iter", "completed", "MWMD m", "MCTD m", "MCTD-oracle", "MWMD-oracle", "frames", "time s"
    );
    let record = skylane_flywheel::flywheel(&Store::from_env(), &req, &mut |s| match s {
        Stage::Done(r) => {
            let e = &r.evaluation;
            let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
            println!(
                "{:>4} {:>11} {:>9} {:>9} {:>12.2} {:>12.2} {:>7} {:>8.1}  {}",
                r.iteration,
                format!("{}/{}", e.model.completed, e.model.runs),
                fmt(e.model.mwmd_all_m),
                fmt(e.model.mctd_all_m),
                e.mctd_to_oracle_m,
                e.mwmd_to_oracle_m,
                r.retraining.as_ref().map_or(0, |t| t.dataset_frames),
                r.total_s,
                r.model_sha256
            );
        }
        other => eprintln!("{}", other.describe()),
    })
    .with_context(|| format!("the flywheel on route {}", req.route.name))?;
    let o = &record.oracle;
    println!(
        "oracle on the same starts: {}/{} completed, MCTD {}",
        o.completed,
        o.runs,
        o.mctd_all_m
            .map_or("-".to_string(), |v| format!("{v:.2} m"))
    );
    for r in record.iterations.iter().skip(1) {
        println!(
            "iteration {}: fly {:.1} s, label {:.1} s, retrain {:.1} s, evaluate {:.1} s, total {:.1} s",
            r.iteration, r.fly_s, r.label_s, r.retrain_s, r.eval_s, r.total_s
        );
    }
    println!(
        "record: {}",
        a.out.join(skylane_flywheel::iterate::RECORD_FILE).display()
    );
    if let Some(last) = record.iterations.last().filter(|r| r.iteration > 0) {
        println!(
            "to let the canary gate judge it on the fleet: skylane registry publish --route {} {} --canary 1",
            record.route,
            last.model.display()
        );
    }
    Ok(())
}
