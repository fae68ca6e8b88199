//! `skylane eval`: closed-loop evaluation of a model in the simulator, with baselines.

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use skylane_core::{default_routes_dir, Route};
use skylane_eval::{report::evaluate, EvalConfig};
use skylane_flight::SimCamera;
use skylane_sim::World;
use std::path::PathBuf;
use std::sync::Arc;

/// Arguments of `skylane eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Route name under fleet-config/routes, or a route file.
    #[arg(long)]
    pub route: String,
    /// Model artifact folder (from `skylane train`); must be trained for this route.
    #[arg(long)]
    pub model: PathBuf,
    /// Flights per pilot (the model, and the oracle and dead-reckoning baselines).
    #[arg(long, default_value_t = 1)]
    pub runs: usize,
    /// Displace each start by U[-1, 1] m per axis and U[-0.1, 0.1] rad (paper, section 5).
    #[arg(long)]
    pub random_start: bool,
    /// Seed of the random starts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Camera width (default: the model's input width).
    #[arg(long)]
    pub width: Option<u32>,
    /// Camera height (default: the model's input height).
    #[arg(long)]
    pub height: Option<u32>,
    /// Output folder: flight logs (MCAP), report.json, flights.png.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `skylane eval`.
pub fn run(a: EvalArgs) -> Result<()> {
    let route = Route::resolve(&a.route, &default_routes_dir())?;
    if a.runs == 0 {
        anyhow::bail!("--runs must be at least 1");
    }
    let model = Arc::new(
        skylane_models::Model::load(&a.model)
            .with_context(|| format!("loading model {}", a.model.display()))?,
    );
    let b = &model.manifest().backbone;
    let (w, h) = (
        a.width.unwrap_or(b.input_width),
        a.height.unwrap_or(b.input_height),
    );
    let world = World::generate(&route).context("generating the world")?;
    let mut camera = SimCamera::new(&world, w, h).context("starting the camera")?;
    let mut cfg = EvalConfig::for_route(&route);
    cfg.runs = a.runs;
    cfg.random_start = a.random_start;
    cfg.seed = a.seed;
    let bar = ProgressBar::new((a.runs * 3) as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} eval [{bar:30}] {pos}/{len} flights {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let report = evaluate(
        &route,
        &world,
        &a.model,
        model.clone(),
        &mut camera,
        &cfg,
        &a.out,
        &mut |pilot, i, _n, r| {
            bar.inc(1);
            bar.set_message(format!(
                "{pilot} run {i}: {}, MWMD {:.2} m, MCTD {:.2} m",
                r.completion.describe(),
                r.mwmd_m,
                r.mctd_m,
            ));
        },
    )?;
    bar.finish_and_clear();
    let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    println!(
        "route {}  head {}  start {}  runs {}  (MCTD: the paper's definition; means over all flights, and over completed ones)",
        report.route,
        report.head,
        if report.random_start {
            "random"
        } else {
            "nominal"
        },
        report.stats.runs
    );
    println!(
        "{:<15} {:>18} {:>9} {:>9} {:>9} {:>9} {:>11}  outcomes",
        "pilot",
        "completed (95% CI)",
        "MWMD all",
        "MCTD all",
        "MWMD cmp",
        "MCTD cmp",
        "MCTD p50/90"
    );
    let row = |name: &str, st: &skylane_eval::SeriesStats| {
        println!(
            "{:<15} {:>18} {:>9} {:>9} {:>9} {:>9} {:>11}  {}",
            name,
            format!(
                "{}/{} ({:.0}-{:.0}%)",
                st.completed,
                st.runs,
                st.completion_ci95[0] * 100.0,
                st.completion_ci95[1] * 100.0
            ),
            fmt(st.mwmd_all_m),
            fmt(st.mctd_all_m),
            fmt(st.mwmd_m),
            fmt(st.mctd_m),
            format!("{}/{}", fmt(st.mctd_median_m), fmt(st.mctd_p90_m)),
            skylane_eval::reproduce::outcome_counts(&st.outcomes),
        );
    };
    row("model", &report.stats);
    for b in &report.baselines {
        row(&b.pilot, &b.stats);
    }
    println!("report: {}", a.out.join("report.json").display());
    if let Some(p) = &report.plot {
        println!("plot:   {}", p.display());
    }
    Ok(())
}
