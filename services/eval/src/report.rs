//! A whole evaluation: every pilot flies `runs` flights; the report holds per-run and mean
//! figures (means over completed runs, as the paper reports them) and is written as JSON
//! beside the flight logs and a Fig.-3 style plot.

use crate::pilots::Pilot;
use crate::run::{fly, start_pose, EvalConfig};
use crate::EvalError;
use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use skylane_core::{Completion, Route};
use skylane_sim::Camera;
use std::path::{Path, PathBuf};

/// One flight's figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunReport {
    /// Run index.
    pub run: usize,
    /// The start pose: [x, y, yaw].
    pub start: [f64; 3],
    /// Mean Waypoints Minimum Distance, metres.
    pub mwmd_m: f64,
    /// Mean Cross Track Distance, metres.
    pub mctd_m: f64,
    /// Largest cross-track distance, metres.
    pub max_cross_track_m: f64,
    /// Reached the last waypoint within the goal radius in time.
    pub completed: bool,
    /// How the flight ended.
    pub completion: Completion,
    /// Steps flown.
    pub steps: u64,
    /// The flight log (MCAP).
    pub log: Option<PathBuf>,
}

/// A pilot's flights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PilotReport {
    /// The pilot ("model", "oracle", "dead-reckoning").
    pub pilot: String,
    /// Flights flown.
    pub runs: usize,
    /// Flights that completed.
    pub completed: usize,
    /// Mean MWMD over completed flights, metres (null when none completed).
    pub mwmd_m: Option<f64>,
    /// Mean MCTD over completed flights, metres (null when none completed).
    pub mctd_m: Option<f64>,
    /// Mean MWMD over all flights, metres.
    pub mwmd_all_m: f64,
    /// Mean MCTD over all flights, metres.
    pub mctd_all_m: f64,
    /// Each flight.
    pub per_run: Vec<RunReport>,
}

/// `report.json` of `skylane eval`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalReport {
    /// The route's name.
    pub route: String,
    /// The model's folder.
    pub model: String,
    /// sha256 of the model.
    pub model_sha256: String,
    /// Head kind ("fcnn", "gru2", ...).
    pub head: String,
    /// Flights per pilot.
    pub runs: usize,
    /// Whether starts were randomised.
    pub random_start: bool,
    /// The model's flights: completed count.
    pub completed: usize,
    /// The model's mean MWMD over completed flights, metres.
    pub mwmd_m: Option<f64>,
    /// The model's mean MCTD over completed flights, metres.
    pub mctd_m: Option<f64>,
    /// The model's flights.
    pub per_run: Vec<RunReport>,
    /// Baselines flown under the same settings.
    pub baselines: Vec<PilotReport>,
    /// The Fig.-3 style plot.
    pub plot: Option<PathBuf>,
}

/// The positions of one flight.
pub type FlownPath = Vec<Point2<f64>>;

/// Flies `cfg.runs` flights with one pilot; logs go to `out_dir/<prefix>-run<i>.mcap`.
/// Also returns each flight's positions for plotting.
pub fn fly_runs(
    route: &Route,
    camera: &mut dyn Camera,
    pilot: &mut dyn Pilot,
    cfg: &EvalConfig,
    out_dir: &Path,
    prefix: &str,
    mut on_run: impl FnMut(usize, &RunReport),
) -> Result<(PilotReport, Vec<FlownPath>), EvalError> {
    let mut per_run = Vec::with_capacity(cfg.runs);
    let mut paths = Vec::with_capacity(cfg.runs);
    for i in 0..cfg.runs {
        let start = start_pose(route, cfg.random_start, cfg.seed, i);
        let log = out_dir.join(format!("{prefix}-run{i}.mcap"));
        let o = fly(
            route,
            camera,
            pilot,
            cfg,
            start,
            cfg.seed.wrapping_add(i as u64),
            Some(&log),
        )?;
        let r = RunReport {
            run: i,
            start: [start.x, start.y, start.yaw],
            mwmd_m: o.metrics.mwmd_m,
            mctd_m: o.metrics.mctd_m,
            max_cross_track_m: o.metrics.max_cross_track_m,
            completed: o.metrics.completion.is_completed(),
            completion: o.metrics.completion,
            steps: o.steps,
            log: o.log,
        };
        on_run(i, &r);
        per_run.push(r);
        paths.push(o.positions);
    }
    Ok((summarise(pilot.name(), per_run), paths))
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Means over completed and over all flights.
pub fn summarise(pilot: &str, per_run: Vec<RunReport>) -> PilotReport {
    let done = || per_run.iter().filter(|r| r.completed);
    PilotReport {
        pilot: pilot.to_string(),
        runs: per_run.len(),
        completed: done().count(),
        mwmd_m: mean(done().map(|r| r.mwmd_m)),
        mctd_m: mean(done().map(|r| r.mctd_m)),
        mwmd_all_m: mean(per_run.iter().map(|r| r.mwmd_m)).unwrap_or(f64::NAN),
        mctd_all_m: mean(per_run.iter().map(|r| r.mctd_m)).unwrap_or(f64::NAN),
        per_run,
    }
}

impl EvalReport {
    /// Writes the report as pretty JSON.
    pub fn write(&self, path: &Path) -> Result<(), EvalError> {
        let json = serde_json::to_string_pretty(self)
            .map_err(|e| EvalError::Config(format!("report: {e}")))?;
        std::fs::write(path, json).map_err(|source| EvalError::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Progress of an evaluation: (pilot, run index, runs, the run's report).
pub type EvalProgress<'a> = dyn FnMut(&str, usize, usize, &RunReport) + 'a;

/// `skylane eval`: flies the model and both baselines `cfg.runs` times each, writes the
/// flight logs, `report.json` and `flights.png` into `out_dir`, and returns the report.
/// A model trained for another route is refused.
pub fn evaluate(
    route: &Route,
    model_dir: &Path,
    model: std::sync::Arc<skylane_models::Model>,
    camera: &mut dyn Camera,
    cfg: &EvalConfig,
    out_dir: &Path,
    progress: &mut EvalProgress<'_>,
) -> Result<EvalReport, EvalError> {
    let m = model.manifest();
    if m.route != route.name {
        return Err(EvalError::WrongRoute {
            model: model_dir.display().to_string(),
            model_route: m.route.clone(),
            route: route.name.clone(),
        });
    }
    std::fs::create_dir_all(out_dir).map_err(|source| EvalError::Io {
        path: out_dir.to_path_buf(),
        source,
    })?;
    let head = m.head.to_string();
    let sha = model.sha256().to_string();
    let mut model_pilot = crate::pilots::ModelPilot::new(model);
    let mut oracle = crate::pilots::OraclePilot::new(route);
    let mut dr = crate::pilots::DeadReckoningPilot::new(route);
    let runs = cfg.runs;
    let (model_rep, model_paths) = fly_runs(
        route,
        camera,
        &mut model_pilot,
        cfg,
        out_dir,
        "model",
        |i, r| progress("model", i, runs, r),
    )?;
    let (oracle_rep, oracle_paths) = fly_runs(
        route,
        camera,
        &mut oracle,
        cfg,
        out_dir,
        "oracle",
        |i, r| progress("oracle", i, runs, r),
    )?;
    let (dr_rep, dr_paths) = fly_runs(
        route,
        camera,
        &mut dr,
        cfg,
        out_dir,
        "dead-reckoning",
        |i, r| progress("dead-reckoning", i, runs, r),
    )?;
    let plot = out_dir.join("flights.png");
    let title = format!(
        "{} — {} ({} start)",
        route.name,
        head,
        if cfg.random_start {
            "random"
        } else {
            "nominal"
        }
    );
    crate::plot::plot_flights(
        &plot,
        &title,
        &route.waypoints,
        &[
            crate::plot::Series {
                label: "model (flown path)",
                flights: &model_paths,
                color: plotters::style::BLUE,
            },
            crate::plot::Series {
                label: "oracle",
                flights: &oracle_paths,
                color: plotters::style::RGBColor(150, 200, 150),
            },
            crate::plot::Series {
                label: "dead reckoning",
                flights: &dr_paths,
                color: plotters::style::RGBColor(190, 190, 190),
            },
        ],
        (900, 700),
    )?;
    let report = EvalReport {
        route: route.name.clone(),
        model: model_dir.display().to_string(),
        model_sha256: sha,
        head,
        runs,
        random_start: cfg.random_start,
        completed: model_rep.completed,
        mwmd_m: model_rep.mwmd_m,
        mctd_m: model_rep.mctd_m,
        per_run: model_rep.per_run,
        baselines: vec![oracle_rep, dr_rep],
        plot: Some(plot),
    };
    report.write(&out_dir.join("report.json"))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pilots::{DeadReckoningPilot, OraclePilot};
    use crate::run::read_log_positions;
    use skylane_core::{mctd, mwmd, WorldKind, WorldSpec};
    use skylane_sim::{SimCamera, World};

    fn route() -> Route {
        Route::new(
            "eval-test",
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 5,
            },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 15.0),
                Point2::new(12.0, 15.0),
                Point2::new(12.0, 30.0),
            ],
        )
        .expect("route")
    }

    fn camera(r: &Route) -> SimCamera {
        let world = World::generate(r).expect("world");
        SimCamera::new(&world, 64, 36).expect("camera (needs mesa-vulkan-drivers)")
    }

    #[test]
    fn oracle_flies_the_route_and_the_log_recomputes_the_report() {
        let r = route();
        let mut cam = camera(&r);
        let dir = tempfile::tempdir().expect("tmp");
        let mut cfg = EvalConfig::for_route(&r);
        cfg.runs = 2;
        cfg.random_start = true;
        cfg.seed = 11;
        let (rep, paths) = fly_runs(
            &r,
            &mut cam,
            &mut OraclePilot::new(&r),
            &cfg,
            dir.path(),
            "oracle",
            |_, _| {},
        )
        .expect("fly");
        assert_eq!(rep.completed, 2, "{rep:?}");
        let mwmd_m = rep.mwmd_m.expect("completed");
        let mctd_m = rep.mctd_m.expect("completed");
        assert!(mwmd_m < 0.6, "oracle MWMD {mwmd_m}");
        // From a start up to 1.4 m off the route, the first metres count too.
        assert!(mctd_m < 0.4, "oracle MCTD {mctd_m}");
        // From the nominal start only the corners (turn radius v / yaw rate) cost anything.
        cfg.random_start = false;
        cfg.runs = 1;
        let (nominal, _) = fly_runs(
            &r,
            &mut cam,
            &mut OraclePilot::new(&r),
            &cfg,
            dir.path(),
            "n",
            |_, _| {},
        )
        .expect("fly");
        let (a, b) = (
            nominal.mwmd_m.expect("completed"),
            nominal.mctd_m.expect("completed"),
        );
        assert!(a < 0.4 && b < 0.15, "nominal oracle MWMD {a} MCTD {b}");
        for (run, flown) in rep.per_run.iter().zip(&paths) {
            let log = run.log.as_ref().expect("log");
            let pos = read_log_positions(log).expect("read log");
            assert_eq!(pos.len(), flown.len());
            let a = mwmd(&r.waypoints, &pos).expect("positions");
            let b = mctd(&r.waypoints, &pos).expect("positions");
            assert!((a - run.mwmd_m).abs() < 1e-9, "{a} vs {}", run.mwmd_m);
            assert!((b - run.mctd_m).abs() < 1e-9, "{b} vs {}", run.mctd_m);
        }
    }

    #[test]
    fn dead_reckoning_is_worse_than_the_oracle_from_random_starts() {
        let r = route();
        let mut cam = camera(&r);
        let dir = tempfile::tempdir().expect("tmp");
        let mut cfg = EvalConfig::for_route(&r);
        cfg.runs = 3;
        cfg.random_start = true;
        let (o, _) = fly_runs(
            &r,
            &mut cam,
            &mut OraclePilot::new(&r),
            &cfg,
            dir.path(),
            "o",
            |_, _| {},
        )
        .expect("oracle");
        let (d, _) = fly_runs(
            &r,
            &mut cam,
            &mut DeadReckoningPilot::new(&r),
            &cfg,
            dir.path(),
            "d",
            |_, _| {},
        )
        .expect("dead reckoning");
        assert!(
            d.mctd_all_m > o.mctd_all_m,
            "dr {} vs oracle {}",
            d.mctd_all_m,
            o.mctd_all_m
        );
        assert!(
            d.mwmd_all_m > o.mwmd_all_m,
            "dr {} vs oracle {}",
            d.mwmd_all_m,
            o.mwmd_all_m
        );
    }

    #[test]
    fn random_starts_are_seeded_and_bounded() {
        let r = route();
        let a = start_pose(&r, true, 3, 0);
        assert_eq!(a, start_pose(&r, true, 3, 0));
        assert_ne!(a, start_pose(&r, true, 3, 1));
        let n = start_pose(&r, false, 3, 0);
        assert!((a.x - n.x).abs() <= 1.0 && (a.y - n.y).abs() <= 1.0);
        assert!((a.yaw - n.yaw).abs() <= 0.1 + 1e-12);
    }
}
