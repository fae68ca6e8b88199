//! A whole evaluation: every pilot flies `runs` flights; the report holds per-run figures and
//! the series' statistics — completion rate with its 95 % Wilson interval, counts per
//! outcome, MWMD and MCTD means over **all** flights and over completed flights, median and
//! 90th percentile MCTD — and is written as JSON beside the flight logs and a Fig.-3 style
//! plot.

use crate::pilots::Pilot;
use crate::run::{fly, start_pose, EvalConfig};
use crate::stats::{mean, quantile, wilson_interval, Z_95};
use crate::EvalError;
use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use skylane_core::{Completion, Route};
use skylane_flight::Camera;
use skylane_sim::World;
use std::collections::BTreeMap;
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
    /// Mean Cross Track Distance (the paper's definition), metres.
    pub mctd_m: f64,
    /// Mean cross-track distance to the nearest leg, metres (not the paper's MCTD).
    pub xtd_m: f64,
    /// Largest distance to the nearest leg, metres.
    pub max_cross_track_m: f64,
    /// Waypoints passed in order.
    pub waypoints_passed: usize,
    /// Completed the route (every waypoint in order, no collision, no drift, in time).
    pub completed: bool,
    /// The outcome's name: completed, crashed, missed_waypoint, drifted, timed_out,
    /// landed_failsafe.
    pub outcome: String,
    /// How the flight ended, with its particulars.
    pub completion: Completion,
    /// Steps flown.
    pub steps: u64,
    /// The flight log (MCAP).
    pub log: Option<PathBuf>,
    /// A failed flight flown again from the same start under the old, lenient judge
    /// (`EvalConfig::compare_lenient`).
    #[serde(default)]
    pub lenient: Option<LenientCheck>,
}

/// What the old, lenient judge said of a flight the strict judge failed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LenientCheck {
    /// It would have been called completed.
    pub completed: bool,
    /// Its outcome under the lenient judge.
    pub outcome: String,
    /// MWMD of that flight, metres.
    pub mwmd_m: f64,
    /// MCTD of that flight, metres.
    pub mctd_m: f64,
}

/// Statistics of a series of flights (one pilot's).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SeriesStats {
    /// Flights.
    pub runs: usize,
    /// Flights that completed.
    pub completed: usize,
    /// `completed / runs`.
    pub completion_rate: f64,
    /// 95 % Wilson interval of the completion rate, `[low, high]`.
    pub completion_ci95: [f64; 2],
    /// Flights per outcome name (every outcome listed, zeros included).
    pub outcomes: BTreeMap<String, usize>,
    /// Mean MWMD over all flights, metres.
    pub mwmd_all_m: Option<f64>,
    /// Mean MCTD over all flights, metres.
    pub mctd_all_m: Option<f64>,
    /// Mean MWMD over completed flights, metres.
    pub mwmd_m: Option<f64>,
    /// Mean MCTD over completed flights, metres.
    pub mctd_m: Option<f64>,
    /// Median MCTD over all flights, metres.
    pub mctd_median_m: Option<f64>,
    /// 90th percentile of MCTD over all flights, metres.
    pub mctd_p90_m: Option<f64>,
    /// Mean cross-track to the nearest leg over all flights, metres (not the paper's MCTD).
    pub xtd_all_m: Option<f64>,
}

impl SeriesStats {
    /// The statistics of `runs`.
    pub fn of(runs: &[RunReport]) -> Self {
        let done = || runs.iter().filter(|r| r.completed);
        let completed = done().count();
        let mut outcomes: BTreeMap<String, usize> = Completion::OUTCOMES
            .iter()
            .map(|o| (o.to_string(), 0))
            .collect();
        for r in runs {
            *outcomes.entry(r.outcome.clone()).or_default() += 1;
        }
        let mctd: Vec<f64> = runs.iter().map(|r| r.mctd_m).collect();
        Self {
            runs: runs.len(),
            completed,
            completion_rate: if runs.is_empty() {
                0.0
            } else {
                completed as f64 / runs.len() as f64
            },
            completion_ci95: wilson_interval(completed, runs.len(), Z_95),
            outcomes,
            mwmd_all_m: mean(runs.iter().map(|r| r.mwmd_m)),
            mctd_all_m: mean(mctd.iter().copied()),
            mwmd_m: mean(done().map(|r| r.mwmd_m)),
            mctd_m: mean(done().map(|r| r.mctd_m)),
            mctd_median_m: quantile(&mctd, 0.5),
            mctd_p90_m: quantile(&mctd, 0.9),
            xtd_all_m: mean(runs.iter().map(|r| r.xtd_m)),
        }
    }
}

/// A pilot's flights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PilotReport {
    /// The pilot ("model", "oracle", "dead-reckoning").
    pub pilot: String,
    /// The series' statistics (completion rate and interval, outcomes, means, percentiles).
    #[serde(flatten)]
    pub stats: SeriesStats,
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
    /// The backbone the model runs on (its id, e.g. `vgg16-imagenet`).
    #[serde(default)]
    pub backbone: String,
    /// Whether starts were randomised.
    pub random_start: bool,
    /// Seed of the random starts (run `i` starts from `seed + i`).
    #[serde(default)]
    pub seed: u64,
    /// sha256 of the route file flown (set by `reproduce`).
    #[serde(default)]
    pub route_sha256: String,
    /// Wall time of the whole evaluation, seconds.
    #[serde(default)]
    pub wall_s: f64,
    /// The model's series: runs, completed, completion rate and interval, outcomes, means
    /// over all and over completed flights, median and p90 MCTD.
    #[serde(flatten)]
    pub stats: SeriesStats,
    /// The model's flights.
    pub per_run: Vec<RunReport>,
    /// Baselines flown under the same settings.
    pub baselines: Vec<PilotReport>,
    /// The Fig.-3 style plot.
    pub plot: Option<PathBuf>,
    /// The code that flew it: see [`crate::code_version`].
    #[serde(default)]
    pub code: crate::CodeVersion,
}

/// The positions of one flight.
pub type FlownPath = Vec<Point2<f64>>;

/// Flies `cfg.runs` flights with one pilot; logs go to `out_dir/<prefix>-run<i>.mcap`.
/// Also returns each flight's positions for plotting.
#[allow(clippy::too_many_arguments)]
pub fn fly_runs(
    route: &Route,
    world: &World,
    camera: &mut dyn Camera,
    pilot: &mut dyn Pilot,
    model_sha256: &str,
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
            world,
            camera,
            pilot,
            model_sha256,
            cfg,
            start,
            cfg.seed.wrapping_add(i as u64),
            Some(&log),
        )?;
        let m = o.flight.metrics;
        let r = RunReport {
            run: i,
            start: [start.x, start.y, start.yaw],
            mwmd_m: m.mwmd_m,
            mctd_m: m.mctd_m,
            xtd_m: m.xtd_m,
            max_cross_track_m: m.max_cross_track_m,
            waypoints_passed: m.waypoints_passed,
            completed: m.completion.is_completed(),
            outcome: m.completion.outcome().to_string(),
            completion: m.completion,
            steps: o.flight.steps,
            log: o.log,
            lenient: None,
        };
        on_run(i, &r);
        per_run.push(r);
        paths.push(o.flight.positions);
    }
    Ok((summarise(pilot.name(), per_run), paths))
}

/// A pilot's report: its flights and their statistics.
pub fn summarise(pilot: &str, per_run: Vec<RunReport>) -> PilotReport {
    PilotReport {
        pilot: pilot.to_string(),
        stats: SeriesStats::of(&per_run),
        per_run,
    }
}

impl EvalReport {
    /// Writes the report as pretty JSON.
    pub fn write(&self, path: &Path) -> Result<(), EvalError> {
        crate::write_json(path, self)
    }

    /// Reads a report written by [`EvalReport::write`].
    pub fn read(path: &Path) -> Result<Self, EvalError> {
        crate::read_json(path)
    }

    /// The baseline flown by `pilot`, if any.
    pub fn baseline(&self, pilot: &str) -> Option<&PilotReport> {
        self.baselines.iter().find(|b| b.pilot == pilot)
    }
}

/// Progress of an evaluation: (pilot, run index, runs, the run's report).
pub type EvalProgress<'a> = dyn FnMut(&str, usize, usize, &RunReport) + 'a;

/// `skylane eval`: flies the model and both baselines `cfg.runs` times each in `world`,
/// writes the flight logs, `report.json` and `flights.png` into `out_dir`, and returns the
/// report. A model trained for another route is refused.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    route: &Route,
    world: &World,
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
    let backbone = m.backbone.id.clone();
    let sha = model.sha256().to_string();
    let mut model_pilot = crate::pilots::ModelPilot::new(model);
    let mut oracle = crate::pilots::OraclePilot::new(route);
    let mut dr = crate::pilots::DeadReckoningPilot::new(route);
    let runs = cfg.runs;
    let (mut model_rep, model_paths) = fly_runs(
        route,
        world,
        camera,
        &mut model_pilot,
        &sha,
        cfg,
        out_dir,
        "model",
        |i, r| progress("model", i, runs, r),
    )?;
    if cfg.compare_lenient {
        let lenient = EvalConfig {
            judge: crate::run::Judge::Lenient,
            ..cfg.clone()
        };
        for r in model_rep.per_run.iter_mut().filter(|r| !r.completed) {
            let start = start_pose(route, cfg.random_start, cfg.seed, r.run);
            let o = fly(
                route,
                world,
                camera,
                &mut model_pilot,
                &sha,
                &lenient,
                start,
                cfg.seed.wrapping_add(r.run as u64),
                None,
            )?;
            let m = o.flight.metrics;
            r.lenient = Some(LenientCheck {
                completed: m.completion.is_completed(),
                outcome: m.completion.outcome().to_string(),
                mwmd_m: m.mwmd_m,
                mctd_m: m.mctd_m,
            });
        }
    }
    let (oracle_rep, oracle_paths) = fly_runs(
        route,
        world,
        camera,
        &mut oracle,
        "",
        cfg,
        out_dir,
        "oracle",
        |i, r| progress("oracle", i, runs, r),
    )?;
    let (dr_rep, dr_paths) = fly_runs(
        route,
        world,
        camera,
        &mut dr,
        "",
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
        backbone,
        random_start: cfg.random_start,
        seed: cfg.seed,
        route_sha256: String::new(),
        wall_s: 0.0,
        stats: model_rep.stats,
        per_run: model_rep.per_run,
        baselines: vec![oracle_rep, dr_rep],
        plot: Some(plot),
        code: crate::code_version(),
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
    use skylane_flight::SimCamera;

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

    fn world_and_camera(r: &Route) -> (World, SimCamera) {
        let world = World::generate(r).expect("world");
        let cam = SimCamera::new(&world, 64, 36).expect("camera (needs mesa-vulkan-drivers)");
        (world, cam)
    }

    #[test]
    fn oracle_flies_the_route_and_the_log_recomputes_the_report() {
        let r = route();
        let (world, mut cam) = world_and_camera(&r);
        let dir = tempfile::tempdir().expect("tmp");
        let mut cfg = EvalConfig::for_route(&r);
        cfg.runs = 2;
        cfg.random_start = true;
        cfg.seed = 11;
        let (rep, paths) = fly_runs(
            &r,
            &world,
            &mut cam,
            &mut OraclePilot::new(&r),
            "",
            &cfg,
            dir.path(),
            "oracle",
            |_, _| {},
        )
        .expect("fly");
        assert_eq!(rep.stats.completed, 2, "{rep:?}");
        assert_eq!(rep.stats.outcomes["completed"], 2);
        assert_eq!(rep.stats.completion_rate, 1.0);
        let mwmd_m = rep.stats.mwmd_m.expect("completed");
        let mctd_m = rep.stats.mctd_m.expect("completed");
        assert!(mwmd_m < 0.6, "oracle MWMD {mwmd_m}");
        // From a start up to 1.4 m off the route, the first metres count too.
        assert!(mctd_m < 0.4, "oracle MCTD {mctd_m}");
        // From the nominal start only the corners (turn radius v / yaw rate) cost anything.
        cfg.random_start = false;
        cfg.runs = 1;
        let (nominal, _) = fly_runs(
            &r,
            &world,
            &mut cam,
            &mut OraclePilot::new(&r),
            "",
            &cfg,
            dir.path(),
            "n",
            |_, _| {},
        )
        .expect("fly");
        let (a, b, x) = (
            nominal.stats.mwmd_m.expect("completed"),
            nominal.stats.mctd_m.expect("completed"),
            nominal.stats.xtd_all_m.expect("flown"),
        );
        // The paper's MCTD counts the corners more than the distance to the nearest leg does.
        assert!(
            a < 0.4 && b < 0.25 && x < 0.15 && x <= b,
            "nominal oracle MWMD {a} MCTD {b} XTD {x}"
        );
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
        let (world, mut cam) = world_and_camera(&r);
        let dir = tempfile::tempdir().expect("tmp");
        let mut cfg = EvalConfig::for_route(&r);
        cfg.runs = 3;
        cfg.random_start = true;
        let (o, _) = fly_runs(
            &r,
            &world,
            &mut cam,
            &mut OraclePilot::new(&r),
            "",
            &cfg,
            dir.path(),
            "o",
            |_, _| {},
        )
        .expect("oracle");
        let (d, _) = fly_runs(
            &r,
            &world,
            &mut cam,
            &mut DeadReckoningPilot::new(&r),
            "",
            &cfg,
            dir.path(),
            "d",
            |_, _| {},
        )
        .expect("dead reckoning");
        let (dc, oc) = (d.stats.mctd_all_m, o.stats.mctd_all_m);
        assert!(dc > oc, "dr {dc:?} vs oracle {oc:?}");
        let (dw, ow) = (d.stats.mwmd_all_m, o.stats.mwmd_all_m);
        assert!(dw > ow, "dr {dw:?} vs oracle {ow:?}");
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
