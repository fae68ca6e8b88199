//! The loop: fly the current model from random starts, label the states it visited, retrain
//! it on them (warm start, every iteration's flights aggregated as DAgger does), evaluate the
//! new model on fixed starts beside the oracle, record the iteration, repeat.
//!
//! ```text
//! model_k ─fly TRAIN_FLIGHTS random starts─▶ flight logs (every frame kept)
//!    ─label (label rule, true pose)─▶ flights_k.mcap
//!    ─train (warm from model_k; envelope + flights_1..k)─▶ model_k+1
//!    ─fly EVAL_FLIGHTS fixed starts─▶ completion, MWMD, MCTD; minus the oracle's ─▶ record
//! ```
//! Iteration 0 is the initial model, evaluated only. Every iteration's record is written as
//! it ends (`iter-<k>/record.json`, and the whole run in `flywheel.json`), so a run stopped
//! part-way keeps what it measured.

use crate::from_flights::dataset_from_flights;
use crate::{defaults as d, FlywheelError};
use serde::{Deserialize, Serialize};
use skylane_core::wire::ModelManifest;
use skylane_core::Route;
use skylane_eval::pilots::{ModelPilot, OraclePilot};
use skylane_eval::report::{fly_runs, PilotReport, RunReport};
use skylane_eval::{EvalConfig, SeriesStats};
use skylane_flight::SimCamera;
use skylane_models::pipeline::{train_datasets, TrainRequest};
use skylane_models::train::TrainConfig;
use skylane_models::{BackboneConfig, Model, Store};
use skylane_sim::World;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Format version of [`FlywheelRecord`] and [`IterationRecord`].
pub const FLYWHEEL_RECORD_VERSION: u32 = 1;
/// File name of the whole run's record in the output folder.
pub const RECORD_FILE: &str = "flywheel.json";

/// How the flywheel runs; [`Default`] is the crate's [`defaults`](crate::defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlywheelSettings {
    /// Iterations after the initial model.
    pub iterations: usize,
    /// Flights flown for labels per iteration.
    pub train_flights: usize,
    /// Flights the model and the oracle are judged on (fixed starts).
    pub eval_flights: usize,
    /// Seed of the training starts.
    pub train_seed: u64,
    /// Seed of the evaluation starts.
    pub eval_seed: u64,
    /// Epochs of each retraining.
    pub epochs: usize,
    /// Steps between kept frames of a training flight.
    pub image_every: u64,
    /// Train on every iteration's flights so far (DAgger's aggregate); `false`: on the
    /// latest iteration's only.
    pub aggregate: bool,
    /// ONNX Runtime threads (0: all cores).
    pub threads: usize,
}

impl Default for FlywheelSettings {
    fn default() -> Self {
        Self {
            iterations: d::ITERATIONS,
            train_flights: d::TRAIN_FLIGHTS,
            eval_flights: d::EVAL_FLIGHTS,
            train_seed: d::TRAIN_SEED,
            eval_seed: d::EVAL_SEED,
            epochs: d::EPOCHS,
            image_every: d::IMAGE_EVERY,
            aggregate: true,
            threads: 0,
        }
    }
}

impl FlywheelSettings {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), FlywheelError> {
        let bad = |m: &str| Err(FlywheelError::Config(m.to_string()));
        if self.train_flights == 0 || self.eval_flights == 0 {
            return bad("train and eval flights must be at least 1");
        }
        if self.epochs == 0 {
            return bad("epochs must be at least 1");
        }
        if self.image_every == 0 {
            return bad("image_every must be at least 1 (a flight must keep frames to learn from)");
        }
        Ok(())
    }
}

/// What the flywheel starts from.
#[derive(Debug, Clone)]
pub struct FlywheelRequest {
    /// The route.
    pub route: Route,
    /// The current model's artifact folder (trained for the route).
    pub model: PathBuf,
    /// The dataset it was trained on (the envelope), trained on again beside the flights;
    /// `None`: the flights alone (then at least two training flights).
    pub envelope: Option<PathBuf>,
    /// Output folder (flight logs, datasets, models, records).
    pub out: PathBuf,
    /// The settings.
    pub settings: FlywheelSettings,
}

/// One flight's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightFigures {
    /// Its start: x, y, yaw.
    pub start: [f64; 3],
    /// Outcome (`completed`, `crashed`, `drifted`, ...).
    pub outcome: String,
    /// Waypoints passed in order.
    pub waypoints_passed: usize,
    /// MWMD, metres.
    pub mwmd_m: f64,
    /// MCTD, metres.
    pub mctd_m: f64,
    /// Its flight log.
    pub log: Option<PathBuf>,
}

impl From<&RunReport> for FlightFigures {
    fn from(r: &RunReport) -> Self {
        Self {
            start: r.start,
            outcome: r.outcome.clone(),
            waypoints_passed: r.waypoints_passed,
            mwmd_m: r.mwmd_m,
            mctd_m: r.mctd_m,
            log: r.log.clone(),
        }
    }
}

/// The retraining of an iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Retraining {
    /// The dataset built from this iteration's flights.
    pub dataset: PathBuf,
    /// Its sha256.
    pub dataset_sha256: String,
    /// Its frames.
    pub dataset_frames: u64,
    /// Every dataset trained on (the envelope first when given).
    pub trained_on: Vec<PathBuf>,
    /// Frames trained and validated on, all datasets together.
    pub frames: usize,
    /// Final training MSE, rad².
    pub train_loss: f64,
    /// Final validation MSE, rad².
    pub val_loss: f64,
    /// Seconds getting features (cached datasets cost nothing).
    pub features_s: f64,
    /// Seconds training.
    pub train_s: f64,
}

/// The model's figures on the evaluation starts, beside the oracle's on the same starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// The model's statistics (completion, MWMD, MCTD, outcomes).
    pub model: SeriesStats,
    /// Its flights.
    pub flights: Vec<FlightFigures>,
    /// Completion rate of the model minus the oracle's.
    pub completion_to_oracle: f64,
    /// Mean over the starts of the model's MCTD minus the oracle's from the same start, m.
    pub mctd_to_oracle_m: f64,
    /// Mean over the starts of the model's MWMD minus the oracle's from the same start, m.
    pub mwmd_to_oracle_m: f64,
}

/// One iteration of the flywheel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IterationRecord {
    /// [`FLYWHEEL_RECORD_VERSION`].
    pub format_version: u32,
    /// 0: the initial model; k: after k retrainings.
    pub iteration: usize,
    /// The model this iteration ends with.
    pub model: PathBuf,
    /// Its artifact sha256.
    pub model_sha256: String,
    /// The flights flown for labels (by the previous model; empty at iteration 0).
    pub train_flights: Vec<FlightFigures>,
    /// The retraining (absent at iteration 0).
    pub retraining: Option<Retraining>,
    /// The model judged on the evaluation starts.
    pub evaluation: Evaluation,
    /// Seconds flying the training flights.
    pub fly_s: f64,
    /// Seconds labelling (building the dataset).
    pub label_s: f64,
    /// Seconds retraining (features and training).
    pub retrain_s: f64,
    /// Seconds evaluating.
    pub eval_s: f64,
    /// Seconds the whole iteration took.
    pub total_s: f64,
}

/// A whole flywheel run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlywheelRecord {
    /// [`FLYWHEEL_RECORD_VERSION`].
    pub format_version: u32,
    /// The route.
    pub route: String,
    /// The head.
    pub head: String,
    /// Camera and backbone input, pixels.
    pub input: [u32; 2],
    /// The settings.
    pub settings: FlywheelSettings,
    /// The initial model's folder.
    pub initial_model: PathBuf,
    /// The envelope dataset trained on beside the flights.
    pub envelope: Option<PathBuf>,
    /// The oracle on the evaluation starts.
    pub oracle: SeriesStats,
    /// Every iteration so far, iteration 0 first.
    pub iterations: Vec<IterationRecord>,
    /// The code that flew the flights.
    pub code: skylane_eval::CodeVersion,
}

/// What the flywheel is doing, for a progress display.
#[derive(Debug, Clone, PartialEq)]
pub enum Stage {
    /// Flying the oracle on the evaluation starts (once).
    Oracle,
    /// Iteration `k`: flying the training flights.
    Flying(usize),
    /// Iteration `k`: labelling.
    Labelling(usize),
    /// Iteration `k`: retraining.
    Retraining(usize),
    /// Iteration `k`: evaluating.
    Evaluating(usize),
    /// Iteration `k` ended.
    Done(Box<IterationRecord>),
}

impl Stage {
    /// What the stage is doing, in words; for [`Stage::Done`] the iteration's figures
    /// ([`IterationRecord::one_line`]).
    pub fn describe(&self) -> String {
        match self {
            Stage::Oracle => "flying the oracle from the evaluation starts".into(),
            Stage::Flying(k) => format!("iteration {k}: flying the model from random starts"),
            Stage::Labelling(k) => format!("iteration {k}: labelling the frames it kept"),
            Stage::Retraining(k) => format!("iteration {k}: retraining (warm start)"),
            Stage::Evaluating(k) => format!("iteration {k}: evaluating"),
            Stage::Done(r) => r.one_line(),
        }
    }
}

impl IterationRecord {
    /// The iteration in one line: the model on the evaluation starts beside the oracle, the
    /// frames it learnt from and its time.
    pub fn one_line(&self) -> String {
        let e = &self.evaluation;
        let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2} m"));
        format!(
            "iteration {}: {}/{} evaluation flights completed, MWMD {}, MCTD {} ({:+.2} m to the oracle from the same starts); {} frames learnt from; {:.0} s",
            self.iteration,
            e.model.completed,
            e.model.runs,
            fmt(e.model.mwmd_all_m),
            fmt(e.model.mctd_all_m),
            e.mctd_to_oracle_m,
            self.retraining.as_ref().map_or(0, |t| t.dataset_frames),
            self.total_s
        )
    }
}

/// Runs the flywheel (see the module doc) and returns its record, also written to
/// `out/flywheel.json`.
pub fn flywheel(
    store: &Store,
    req: &FlywheelRequest,
    progress: &mut dyn FnMut(&Stage),
) -> Result<FlywheelRecord, FlywheelError> {
    let s = &req.settings;
    let route = &req.route;
    let model0 = initial_model(store, req)?;
    let m0 = model0.manifest().clone();
    let (w, h) = (m0.backbone.input_width, m0.backbone.input_height);
    let world = World::generate(route)?;
    let mut camera = SimCamera::new(&world, w, h)?;
    std::fs::create_dir_all(&req.out).map_err(|source| FlywheelError::Io {
        path: req.out.clone(),
        source,
    })?;
    let mut eval_cfg = EvalConfig::for_route(route);
    eval_cfg.runs = s.eval_flights;
    eval_cfg.random_start = true;
    eval_cfg.seed = s.eval_seed;
    progress(&Stage::Oracle);
    let (oracle, _) = fly_runs(
        route,
        &world,
        &mut camera,
        &mut OraclePilot::new(route),
        "",
        &eval_cfg,
        &req.out.join("oracle"),
        "oracle",
        |_, _| {},
    )?;
    let mut record = FlywheelRecord {
        format_version: FLYWHEEL_RECORD_VERSION,
        route: route.name.clone(),
        head: m0.head.to_string(),
        input: [w, h],
        settings: s.clone(),
        initial_model: req.model.clone(),
        envelope: req.envelope.clone(),
        oracle: oracle.stats.clone(),
        iterations: Vec::new(),
        code: skylane_eval::code_version(),
    };
    let wheel = Wheel {
        store,
        req,
        world: &world,
        eval_cfg,
        oracle,
    };
    let t0 = Instant::now();
    progress(&Stage::Evaluating(0));
    let ev0 = wheel.evaluate(
        model0.clone(),
        &req.out.join("iter-0").join("eval"),
        &mut camera,
    )?;
    let rec0 = IterationRecord {
        format_version: FLYWHEEL_RECORD_VERSION,
        iteration: 0,
        model: req.model.clone(),
        model_sha256: model0.sha256().to_string(),
        train_flights: Vec::new(),
        retraining: None,
        evaluation: ev0,
        fly_s: 0.0,
        label_s: 0.0,
        retrain_s: 0.0,
        eval_s: t0.elapsed().as_secs_f64(),
        total_s: t0.elapsed().as_secs_f64(),
    };
    finish_iteration(&req.out, &mut record, rec0, progress)?;
    let mut current = (req.model.clone(), model0);
    let mut flight_sets: Vec<PathBuf> = Vec::new();
    for k in 1..=s.iterations {
        let (rec, next) = wheel.iteration(k, &current, &mut flight_sets, &mut camera, progress)?;
        finish_iteration(&req.out, &mut record, rec, progress)?;
        current = next;
    }
    Ok(record)
}

/// The request's checked settings and its initial model, trained for the request's route.
fn initial_model(store: &Store, req: &FlywheelRequest) -> Result<Arc<Model>, FlywheelError> {
    req.settings.validate()?;
    if req.envelope.is_none() && req.settings.train_flights < 2 {
        return Err(FlywheelError::Config(
            "without an envelope dataset at least two training flights are needed (one is held out for validation)".into(),
        ));
    }
    let model0 = Arc::new(Model::load_with_store(&req.model, store)?);
    let trained_for = &model0.manifest().route;
    if *trained_for != req.route.name {
        return Err(FlywheelError::Config(format!(
            "model {} was trained for route `{}`, not `{}`",
            req.model.display(),
            trained_for,
            req.route.name
        )));
    }
    Ok(model0)
}

/// What every iteration shares: the request, the route's world and the evaluation starts
/// with the oracle's flights from them.
struct Wheel<'a> {
    store: &'a Store,
    req: &'a FlywheelRequest,
    world: &'a World,
    eval_cfg: EvalConfig,
    oracle: PilotReport,
}

impl Wheel<'_> {
    /// Flies `model` from the evaluation starts (logs under `dir`) and compares it with the
    /// oracle from the same starts.
    fn evaluate(
        &self,
        model: Arc<Model>,
        dir: &Path,
        camera: &mut SimCamera,
    ) -> Result<Evaluation, FlywheelError> {
        let sha = model.sha256().to_string();
        let (rep, _) = fly_runs(
            &self.req.route,
            self.world,
            camera,
            &mut ModelPilot::new(model),
            &sha,
            &self.eval_cfg,
            dir,
            "model",
            |_, _| {},
        )?;
        Ok(compare(
            &rep.per_run,
            &self.oracle.per_run,
            &rep.stats,
            &self.oracle.stats,
        ))
    }

    /// Iteration `k`: the current model (its folder and itself) flies the training
    /// flights, they are labelled into a dataset (kept in `flight_sets` when aggregating),
    /// the head is retrained from the current one and evaluated. Gives the iteration's
    /// record and the new current model.
    fn iteration(
        &self,
        k: usize,
        current: &(PathBuf, Arc<Model>),
        flight_sets: &mut Vec<PathBuf>,
        camera: &mut SimCamera,
        progress: &mut dyn FnMut(&Stage),
    ) -> Result<(IterationRecord, (PathBuf, Arc<Model>)), FlywheelError> {
        let (s, route) = (&self.req.settings, &self.req.route);
        let dir = self.req.out.join(format!("iter-{k}"));
        let t_start = Instant::now();
        progress(&Stage::Flying(k));
        let fly_cfg = training_flights(route, s, k);
        let sha = current.1.sha256().to_string();
        let (flown, _) = fly_runs(
            route,
            self.world,
            camera,
            &mut ModelPilot::new(current.1.clone()),
            &sha,
            &fly_cfg,
            &dir.join("flights"),
            "flight",
            |_, _| {},
        )?;
        let fly_s = t_start.elapsed().as_secs_f64();
        progress(&Stage::Labelling(k));
        let t1 = Instant::now();
        let logs: Vec<PathBuf> = flown.per_run.iter().filter_map(|r| r.log.clone()).collect();
        let ds_path = dir.join("flights.mcap");
        let built = dataset_from_flights(route, &logs, &ds_path)?;
        let label_s = t1.elapsed().as_secs_f64();
        if !s.aggregate {
            flight_sets.clear();
        }
        flight_sets.push(ds_path.clone());
        progress(&Stage::Retraining(k));
        let t2 = Instant::now();
        let (base, extra): (PathBuf, Vec<PathBuf>) = match &self.req.envelope {
            Some(e) => (e.clone(), flight_sets.clone()),
            None => (flight_sets[0].clone(), flight_sets[1..].to_vec()),
        };
        let model_dir = dir.join("model");
        let treq = retrain_request(current.1.manifest(), &base, &model_dir, s);
        let tr = train_datasets(self.store, &treq, &extra, Some(current.0.as_path()))?;
        let retrain_s = t2.elapsed().as_secs_f64();
        let mut trained_on = vec![base];
        trained_on.extend(extra);
        let next = Arc::new(Model::load_with_store(&model_dir, self.store)?);
        progress(&Stage::Evaluating(k));
        let t3 = Instant::now();
        let ev = self.evaluate(next.clone(), &dir.join("eval"), camera)?;
        let eval_s = t3.elapsed().as_secs_f64();
        let rec = IterationRecord {
            format_version: FLYWHEEL_RECORD_VERSION,
            iteration: k,
            model: model_dir.clone(),
            model_sha256: next.sha256().to_string(),
            train_flights: flown.per_run.iter().map(FlightFigures::from).collect(),
            retraining: Some(Retraining {
                dataset: ds_path,
                dataset_sha256: built.summary.sha256.clone(),
                dataset_frames: built.summary.frames,
                trained_on,
                frames: tr.frames,
                train_loss: tr.manifest.train_loss,
                val_loss: tr.manifest.val_loss,
                features_s: tr.features_s,
                train_s: tr.train_s,
            }),
            evaluation: ev,
            fly_s,
            label_s,
            retrain_s,
            eval_s,
            total_s: t_start.elapsed().as_secs_f64(),
        };
        Ok((rec, (model_dir, next)))
    }
}

/// Iteration `k`'s training flights: `s.train_flights` random starts, seeds after those of
/// the iterations before, frames kept every `s.image_every` steps.
fn training_flights(route: &Route, s: &FlywheelSettings, k: usize) -> EvalConfig {
    let mut fly_cfg = EvalConfig::for_route(route);
    fly_cfg.runs = s.train_flights;
    fly_cfg.random_start = true;
    fly_cfg.seed = s
        .train_seed
        .wrapping_add(((k - 1) * s.train_flights) as u64);
    fly_cfg.log.image_every = s.image_every;
    fly_cfg
}

/// Retraining the current model's head (`cm`: its manifest) on `dataset` into `out`: the
/// same backbone, input, head and strides, `s`'s epochs and threads.
fn retrain_request(
    cm: &ModelManifest,
    dataset: &Path,
    out: &Path,
    s: &FlywheelSettings,
) -> TrainRequest {
    TrainRequest {
        dataset: dataset.to_path_buf(),
        head: cm.head,
        hidden: None,
        dropout: None,
        out: out.to_path_buf(),
        backbone: BackboneConfig {
            input_width: cm.backbone.input_width,
            input_height: cm.backbone.input_height,
            grid: cm.backbone.feature_grid,
            threads: s.threads,
        },
        backbone_sha256: Some(cm.backbone.sha256.clone()),
        frame_stride: cm.frame_stride.max(1),
        train: TrainConfig {
            epochs: s.epochs,
            sample_stride: cm.sample_stride.max(1),
            progress: false,
            ..TrainConfig::default()
        },
    }
}

fn finish_iteration(
    out: &Path,
    record: &mut FlywheelRecord,
    rec: IterationRecord,
    progress: &mut dyn FnMut(&Stage),
) -> Result<(), FlywheelError> {
    write_json(
        &out.join(format!("iter-{}", rec.iteration))
            .join("record.json"),
        &rec,
    )?;
    record.iterations.push(rec.clone());
    write_json(&out.join(RECORD_FILE), record)?;
    progress(&Stage::Done(Box::new(rec)));
    Ok(())
}

/// The model's flights beside the oracle's from the same starts (run `i` of each).
pub fn compare(
    model: &[RunReport],
    oracle: &[RunReport],
    model_stats: &SeriesStats,
    oracle_stats: &SeriesStats,
) -> Evaluation {
    let pairs: Vec<(&RunReport, &RunReport)> = model
        .iter()
        .filter_map(|m| oracle.iter().find(|o| o.run == m.run).map(|o| (m, o)))
        .collect();
    let n = pairs.len().max(1) as f64;
    Evaluation {
        model: model_stats.clone(),
        flights: model.iter().map(FlightFigures::from).collect(),
        completion_to_oracle: model_stats.completion_rate - oracle_stats.completion_rate,
        mctd_to_oracle_m: pairs.iter().map(|(m, o)| m.mctd_m - o.mctd_m).sum::<f64>() / n,
        mwmd_to_oracle_m: pairs.iter().map(|(m, o)| m.mwmd_m - o.mwmd_m).sum::<f64>() / n,
    }
}

/// Writes pretty JSON through a temporary file and a rename (folders created).
fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), FlywheelError> {
    let io = |source| FlywheelError::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let json = serde_json::to_vec_pretty(v).map_err(|e| FlywheelError::Config(e.to_string()))?;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, json).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
