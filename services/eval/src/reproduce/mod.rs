//! `skylane reproduce`: the paper's experiment end to end, and the results page written from
//! what it leaves in its work folder.
//!
//! For every route (the four of Table 1 and a route made fresh from a seed, which no
//! setting was chosen on), with **one setting for every route** ([`Settings`]):
//! collect the navigation envelope (MCAP) → train each head on the frozen backbone's
//! features → fly each model from the nominal start and from [`defaults::RANDOM_RUNS`]
//! random starts, beside the oracle and dead-reckoning baselines, under the strict judge.
//! Everything is kept and reused:
//!
//! ```text
//! WORK/routes/<fresh>.toml                       the generated check route
//! WORK/datasets/<route>-<W>x<H>-k<K>-j<m>m<rad>rad-s<seed>.mcap
//! WORK/models/<config>/<route>-<head>/            model artifacts     (config = <W>x<H>-<backbone id>)
//! WORK/eval/<config>/<route>-<head>-<start>/      flight logs (MCAP), flights.png
//! RECORDS/runs/<config>.json                      settings, command, invocations, wall time
//! RECORDS/eval/<config>/<route>-<head>-<start>.json  the evaluation's report
//! RECORDS/eval/<config>/<route>-<head>-<start>.png   its flights (Fig. 3 style)
//! RECORDS/backbones/<sha256>.int8.json           an INT8 backbone's manifest (`skylane backbone restore`)
//! ```
//!
//! The work folder (gigabytes) stays on the machine; the records (kilobytes: everything the
//! page is written from) sit beside the page ([`records_beside`]) and travel with it, so a
//! new machine goes on from what another flew.
//!
//! A dataset is reused when it holds the route as it is now; a model when its manifest
//! records this dataset, head, epochs, input size, frame stride and backbone; an evaluation
//! only when the model, the route file, the settings and the code version of the flight
//! ([`crate::code_version`]) all match — otherwise it is flown again. Where the work folder
//! holds no model of a route and head (a new machine), its recorded evaluations stand as long
//! as the route file, the settings and the code version match: nothing is collected, trained
//! or flown for it. The page ([`page::write`]) is written whole from the records: every
//! configuration run so far, its tables, distributions, plots, settings, command, wall time
//! and the code version that flew each evaluation.

pub mod args;
pub mod page;
pub mod paper;
mod record;

pub use record::{
    fresh_route_name, records_beside, route_sha256, stale_reason, Invocation, RouteRow, RunRecord,
    Work,
};

use crate::report::{evaluate, EvalReport};
use crate::{read_json, write_json, write_whole, EvalConfig, EvalError};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use skylane_core::wire::HeadKind;
use skylane_core::{Route, WorldKind, WorldSpec};
use skylane_models::{pipeline, BackboneConfig, Store};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// The settings `skylane reproduce` runs with unless told otherwise: one for every route.
pub mod defaults {
    use skylane_core::params;

    /// The routes of the paper's Table 1.
    pub const ROUTES: [&str; 4] = ["blocks-1", "blocks-2", "landscape-3", "landscape-4"];
    /// The check route, made fresh by [`skylane_sim::route_gen`] from this seed (its world's
    /// seed too) in the Blocks world; no setting was ever chosen on it.
    pub const FRESH_ROUTE_SEED: u64 = 20_261_216;
    /// Envelope paths besides the optimal one (the paper's 16).
    pub const AUX_PATHS: usize = params::ENVELOPE_AUX_PATHS;
    /// Camera and backbone input width. The paper's is 512 ([`params::IMAGE_WIDTH`]); the
    /// full table at 512x288 costs about 16x the backbone time, so the default run is at a
    /// quarter of each side and `--width 512 --height 288` runs the paper's input.
    pub const WIDTH: u32 = 128;
    /// Camera and backbone input height (see [`WIDTH`]).
    pub const HEIGHT: u32 = 72;
    /// Training epochs (the paper's 100).
    pub const EPOCHS: usize = params::EPOCHS;
    /// The FCNN trains on every 3rd frame of each path (0.75 m apart; a 90° turn at 1 rad/s
    /// still leaves two frames per corner and path).
    pub const FCNN_FRAME_STRIDE: u32 = 3;
    /// The GRU heads train on windows of consecutive frames, as they fly.
    pub const GRU_FRAME_STRIDE: u32 = 1;
    /// ...and learn from the window ending at every 3rd frame of each path: the FCNN's
    /// labels ([`FCNN_FRAME_STRIDE`]), each with its history of consecutive frames. Every
    /// window would be three times the training time (on blocks-1, 866 s for GRU-2 and
    /// 1582 s for GRU-4 on 2 cores) for labels a quarter metre apart.
    pub const GRU_SAMPLE_STRIDE: u32 = 3;
    /// Envelope waypoint jitter, metres per axis, for every route. Wider than the paper's
    /// U[-1, 1] m ([`params::ENVELOPE_POSITION_JITTER_M`]): with the paper's envelope a model
    /// only ever sees headings within about ±0.15 rad of the path on a leg and never learns
    /// to come back from further off: flown with it (docs/results.md, the section "envelope
    /// ±1 m / ±0.1 rad"), the FCNN's 5 random starts on blocks-2 crash into one block. Objects
    /// keep 4 m from the legs, so the paths still never touch one.
    pub const POSITION_JITTER_M: f64 = 2.0;
    /// Envelope heading jitter, radians, for every route (the paper's is
    /// [`params::ENVELOPE_HEADING_JITTER_RAD`] = 0.1; see [`POSITION_JITTER_M`]).
    pub const HEADING_JITTER_RAD: f64 = 0.3;
    /// Seed of the envelope (the datasets).
    pub const COLLECT_SEED: u64 = 0;
    /// Random starts per route and head.
    pub const RANDOM_RUNS: usize = 5;
    /// Seed of the random starts (run `i` starts from seed `START_SEED + i`).
    pub const START_SEED: u64 = 0;
}

/// One configuration of the experiment: the same for every route.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    /// Routes by name (under the routes folder) or file.
    pub routes: Vec<String>,
    /// Seeds of fresh check routes (Blocks world), generated into the work folder.
    pub fresh_seeds: Vec<u64>,
    /// Heads trained and flown on every route.
    pub heads: Vec<HeadKind>,
    /// Envelope paths besides the optimal one.
    pub aux_paths: usize,
    /// Camera and backbone input width, pixels.
    pub width: u32,
    /// Camera and backbone input height, pixels.
    pub height: u32,
    /// The backbone: `None` for the store's default (fp32), else a selector
    /// (`int8`, `fp32`, an id or a sha256; see `Store::resolve_backbone`).
    pub backbone: Option<String>,
    /// Training epochs.
    pub epochs: usize,
    /// FCNN frame stride.
    pub fcnn_frame_stride: u32,
    /// GRU frame stride.
    pub gru_frame_stride: u32,
    /// GRU sample stride: the GRU heads learn from the window ending at every N-th frame
    /// (records from before the setting read as 1, what they ran with).
    #[serde(default = "one")]
    pub gru_sample_stride: u32,
    /// Envelope waypoint jitter, metres per axis.
    pub position_jitter_m: f64,
    /// Envelope heading jitter, radians.
    pub heading_jitter_rad: f64,
    /// Seed of the envelope.
    pub collect_seed: u64,
    /// Random starts per route and head (besides the one nominal start).
    pub random_runs: usize,
    /// Seed of the random starts.
    pub start_seed: u64,
}

impl Default for Settings {
    fn default() -> Self {
        use defaults as d;
        Self {
            routes: d::ROUTES.iter().map(|s| s.to_string()).collect(),
            fresh_seeds: vec![d::FRESH_ROUTE_SEED],
            heads: vec![
                HeadKind::Fcnn,
                HeadKind::Gru { steps: 2 },
                HeadKind::Gru { steps: 4 },
            ],
            aux_paths: d::AUX_PATHS,
            width: d::WIDTH,
            height: d::HEIGHT,
            backbone: None,
            epochs: d::EPOCHS,
            fcnn_frame_stride: d::FCNN_FRAME_STRIDE,
            gru_frame_stride: d::GRU_FRAME_STRIDE,
            gru_sample_stride: d::GRU_SAMPLE_STRIDE,
            position_jitter_m: d::POSITION_JITTER_M,
            heading_jitter_rad: d::HEADING_JITTER_RAD,
            collect_seed: d::COLLECT_SEED,
            random_runs: d::RANDOM_RUNS,
            start_seed: d::START_SEED,
        }
    }
}

impl Settings {
    /// Refuses settings that cannot run, naming the setting.
    pub fn validate(&self) -> Result<(), EvalError> {
        let bad = |m: String| Err(EvalError::Config(m));
        if self.routes.is_empty() && self.fresh_seeds.is_empty() {
            return bad("no routes to fly (give --routes, or keep the fresh check route)".into());
        }
        if self.heads.is_empty() {
            return bad("no heads to train (--heads)".into());
        }
        if self.width < 32 || self.height < 32 {
            return bad(format!(
                "input {}x{} is too small: VGG-16 needs at least 32x32",
                self.width, self.height
            ));
        }
        if self.epochs == 0
            || self.fcnn_frame_stride == 0
            || self.gru_frame_stride == 0
            || self.gru_sample_stride == 0
        {
            return bad("--epochs and the frame and sample strides must be at least 1".into());
        }
        if self.random_runs == 0 {
            return bad("--runs must be at least 1".into());
        }
        let j = skylane_sim::EnvelopeJitter {
            position_m: self.position_jitter_m,
            heading_rad: self.heading_jitter_rad,
        };
        skylane_sim::collect::validate_jitter(&j).map_err(|e| EvalError::Config(e.to_string()))
    }

    /// Whether the envelope's jitter is [`defaults`]' (a configuration with another
    /// envelope is keyed and titled by it: [`config_key`]).
    pub fn has_default_envelope(&self) -> bool {
        self.position_jitter_m == defaults::POSITION_JITTER_M
            && self.heading_jitter_rad == defaults::HEADING_JITTER_RAD
    }

    /// The envelope as named in file and folder names: `j<m>m<rad>rad` (`j2m0.3rad`).
    pub fn envelope_tag(&self) -> String {
        format!("j{}m{}rad", self.position_jitter_m, self.heading_jitter_rad)
    }

    /// The envelope in words: `±<m> m / ±<rad> rad`.
    pub fn envelope_words(&self) -> String {
        format!(
            "±{} m / ±{} rad",
            self.position_jitter_m, self.heading_jitter_rad
        )
    }

    /// The frame stride a head trains on.
    pub fn frame_stride(&self, head: HeadKind) -> u32 {
        match head {
            HeadKind::Fcnn => self.fcnn_frame_stride,
            HeadKind::Gru { .. } => self.gru_frame_stride,
        }
    }

    /// The sample stride a head learns from (see [`defaults::GRU_SAMPLE_STRIDE`]); the FCNN
    /// labels every frame of its stride.
    pub fn sample_stride(&self, head: HeadKind) -> u32 {
        match head {
            HeadKind::Fcnn => 1,
            HeadKind::Gru { .. } => self.gru_sample_stride,
        }
    }
}

fn one() -> u32 {
    1
}

/// The configurations of one input size and backbone, whatever their envelope:
/// `<W>x<H>-<backbone id>`.
pub fn family_key(s: &Settings, backbone_id: &str) -> String {
    format!("{}x{}-{backbone_id}", s.width, s.height)
}

/// Where one configuration's results live: its [`family_key`], and `-j<m>m<rad>rad`
/// ([`Settings::envelope_tag`]) after it when the envelope is not [`defaults`]' (so the
/// paper's own envelope, `-j1m0.1rad`, is a configuration of its own beside ours, never a
/// change of ours).
pub fn config_key(s: &Settings, backbone_id: &str) -> String {
    let family = family_key(s, backbone_id);
    if s.has_default_envelope() {
        family
    } else {
        format!("{family}-{}", s.envelope_tag())
    }
}

/// What one invocation did.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// The configuration's key.
    pub key: String,
    /// This invocation.
    pub invocation: Invocation,
    /// The page written.
    pub page: PathBuf,
}

fn bar(what: &str, len: u64) -> ProgressBar {
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template(&format!(
            "{what} [{{bar:30}}] {{pos}}/{{len}} {{elapsed}} eta {{eta}} {{msg}}"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b
}

/// Resolves the routes of `s`: named ones from `routes_dir`, fresh ones generated (and
/// written) into the work folder. Returns (route, fresh).
pub fn routes(
    s: &Settings,
    routes_dir: &Path,
    work: &Work,
) -> Result<Vec<(Route, bool)>, EvalError> {
    let mut out = Vec::new();
    for name in &s.routes {
        let r = Route::resolve(name, routes_dir)
            .map_err(|e| EvalError::Config(format!("route {name}: {e}")))?;
        out.push((r, false));
    }
    for &seed in &s.fresh_seeds {
        let name = fresh_route_name(seed);
        let r = skylane_sim::route_gen::random_route(
            &name,
            WorldSpec {
                kind: WorldKind::Blocks,
                seed,
            },
            seed,
            &skylane_sim::route_gen::RouteGenParams::default(),
        )?;
        let path = work.fresh_route(&name);
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d).map_err(|source| EvalError::Io {
                path: d.to_path_buf(),
                source,
            })?;
        }
        std::fs::write(
            &path,
            format!(
                "# A fresh check route, generated by `skylane reproduce` (seed {seed}); no setting was chosen on it.\n{}",
                r.to_toml()
            ),
        )
        .map_err(|source| EvalError::Io {
            path: path.clone(),
            source,
        })?;
        out.push((r, true));
    }
    Ok(out)
}

/// Runs a configuration: collects, trains and flies what is missing or stale, records the
/// invocation, and writes the whole results page to `page_path` from the work folder.
pub fn run(
    s: &Settings,
    command: &str,
    work: &Work,
    routes_dir: &Path,
    page_path: &Path,
) -> Result<Summary, EvalError> {
    s.validate()?;
    let started = Instant::now();
    let started_unix_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let store = Store::from_env();
    let stored = match &s.backbone {
        Some(sel) => store.resolve_backbone(sel)?,
        None => store.default_backbone()?,
    };
    let backbone_id = store.backbone_info(&stored)?.id;
    let key = config_key(s, &backbone_id);
    let mut inv = Invocation {
        command: command.to_string(),
        started_unix_s,
        wall_s: 0.0,
        collected: 0,
        trained: 0,
        flown: 0,
    };
    let routes = routes(s, routes_dir, work)?;
    let mut rows = Vec::new();
    let mut record = open_record(s, command, work, &key, &backbone_id, &stored)?;
    let cell_count = routes.len() * s.heads.len();
    let mut cell = 0usize;
    for (route, fresh) in &routes {
        let rsha = route_sha256(route);
        // The heads whose evaluations the records settle on their own (no model of them
        // here to check them against); a route they all settle is not touched at all.
        let settled: Vec<HeadKind> = s
            .heads
            .iter()
            .copied()
            .filter(|&head| settled_by_records(work, &record, s, &key, route, &rsha, head))
            .collect();
        let recorded_row = record
            .routes
            .iter()
            .find(|r| r.name == route.name && r.route_sha256 == rsha)
            .cloned();
        if let (true, Some(row)) = (settled.len() == s.heads.len(), recorded_row) {
            cell += s.heads.len();
            eprintln!(
                "[{}] every evaluation is recorded in {} and current (this code, route and \
                 settings; this work folder holds no model of it): kept, nothing collected, \
                 trained or flown",
                route.name,
                work.records().display()
            );
            rows.push(row);
            continue;
        }
        let ds = work.dataset(&route.name, s);
        if !dataset_is_current(&ds, route) {
            collect_dataset(s, route, &ds)?;
            inv.collected += 1;
        }
        let reader = skylane_dataset::DatasetReader::open(&ds)
            .map_err(|e| EvalError::Config(format!("{}: {e}", ds.display())))?;
        rows.push(RouteRow {
            name: route.name.clone(),
            world: route.world.kind,
            images: reader.len(),
            length_m: route.length_m(),
            sac_rad: route.sac_rad(),
            fresh: *fresh,
            route_sha256: rsha.clone(),
        });
        let world = skylane_sim::World::generate(route)?;
        let mut camera = skylane_flight::SimCamera::new(&world, s.width, s.height)?;
        for &head in &s.heads {
            cell += 1;
            if settled.contains(&head) {
                eprintln!(
                    "[{}] ({cell}/{cell_count}) {head}: both evaluations recorded and current; kept",
                    route.name
                );
                continue;
            }
            let stride = s.frame_stride(head);
            let model_dir = work.model(&key, &route.name, head);
            if !model_is_current(&model_dir, &reader, head, s, stride, &stored.sha256) {
                train_head(
                    s,
                    &store,
                    route,
                    head,
                    &ds,
                    &model_dir,
                    &stored.sha256,
                    (cell, cell_count),
                )?;
                inv.trained += 1;
            }
            let model = Arc::new(skylane_models::Model::load_with_store(&model_dir, &store)?);
            inv.flown += evaluate_head(
                s,
                work,
                (route, &rsha, &key),
                head,
                (cell, cell_count),
                &world,
                (&model_dir, &model),
                &mut camera,
            )?;
        }
        // After every route: the record (this invocation's work and time so far) and the
        // page, so an invocation stopped part-way (a session's end, a crash) loses at most
        // one route's wall time from the page, and the page shows what is flown so far.
        inv.wall_s = started.elapsed().as_secs_f64();
        record.checkpoint(s, command, &rows, &inv, &backbone_id, &stored.sha256);
        write_json(&work.run_record(&key), &record)?;
        page::write(work, page_path)?;
    }
    // The last route's checkpoint wrote the record and the page (validated settings name at
    // least one route).
    Ok(Summary {
        key,
        invocation: inv,
        page: page_path.to_path_buf(),
    })
}

/// Both evaluations of a trained head (`model`, from `model_dir`) on `route` (its sha256,
/// the configuration's key): the nominal start and the random starts, each kept when its
/// record is current and flown otherwise; gives how many were flown.
#[allow(clippy::too_many_arguments)]
fn evaluate_head(
    s: &Settings,
    work: &Work,
    (route, rsha, key): (&Route, &str, &str),
    head: HeadKind,
    at: (usize, usize),
    world: &skylane_sim::World,
    (model_dir, model): (&Path, &Arc<skylane_models::Model>),
    camera: &mut skylane_flight::SimCamera,
) -> Result<usize, EvalError> {
    let mut flown = 0;
    for random in [false, true] {
        let runs = if random { s.random_runs } else { 1 };
        let recorded = work.report(key, &route.name, head, random);
        let cached = EvalReport::read(&recorded).ok();
        let stale = match &cached {
            None => Some("not flown yet".to_string()),
            Some(r) => stale_reason(r, model.sha256(), rsha, runs, random, s.start_seed),
        };
        let start = if random { "random" } else { "nominal" };
        let rep = match (cached, stale) {
            (Some(r), None) => r,
            (_, why) => {
                let cell = Cell {
                    route,
                    rsha,
                    head,
                    random,
                    runs,
                    key,
                    at,
                };
                let r = fly_cell(
                    s,
                    work,
                    &cell,
                    world,
                    model_dir,
                    model,
                    camera,
                    &why.unwrap_or_default(),
                )?;
                flown += 1;
                r
            }
        };
        eprintln!(
            "[{}] {head} {start}: {}/{} completed ({}), MWMD {} m, MCTD {} m over all flights",
            route.name,
            rep.stats.completed,
            rep.stats.runs,
            outcome_counts(&rep.stats.outcomes),
            fmt(rep.stats.mwmd_all_m),
            fmt(rep.stats.mctd_all_m)
        );
    }
    Ok(flown)
}

/// The configuration's record, or a new one: the latest settings and command; every
/// invocation's work and wall time is kept (also of earlier invocations with other
/// settings, e.g. a part of the routes), so the page's wall time is the whole cost of its
/// figures. A record that is there but unreadable is refused, not replaced: it is the
/// page's data; so is one flown on another backbone of this id. An INT8 backbone's
/// manifest is kept beside the records.
fn open_record(
    s: &Settings,
    command: &str,
    work: &Work,
    key: &str,
    backbone_id: &str,
    stored: &skylane_models::store::StoredBackbone,
) -> Result<RunRecord, EvalError> {
    let record_path = work.run_record(key);
    let record = if record_path.exists() {
        read_json::<RunRecord>(&record_path)?
    } else {
        RunRecord {
            key: key.to_string(),
            settings: s.clone(),
            command: command.to_string(),
            commands: Vec::new(),
            backbone_id: backbone_id.to_string(),
            backbone_sha256: stored.sha256.clone(),
            routes: Vec::new(),
            invocations: Vec::new(),
        }
    };
    // One configuration, one backbone: rows flown on another file of this id (an INT8
    // backbone calibrated again, say) would be shown under this one's sha256.
    if record.backbone_sha256 != stored.sha256 && !record.routes.is_empty() {
        let kept = work.backbone_manifest(&record.backbone_sha256);
        return Err(EvalError::Config(format!(
            "the records of {key} ({}) were flown on backbone {}, but this store's `{}` is {}; \
             restore that backbone{} or write other records (--records DIR)",
            record_path.display(),
            record.backbone_sha256,
            s.backbone.as_deref().unwrap_or("default"),
            stored.sha256,
            if kept.is_file() {
                format!(" (`skylane backbone restore {}`)", kept.display())
            } else {
                String::new()
            }
        )));
    }
    // An INT8 backbone travels with the records as its manifest, from which
    // `skylane backbone restore` rebuilds the same file on another machine.
    let manifest = skylane_models::int8::manifest_path(stored);
    if manifest.is_file() {
        copy_into(&manifest, &work.backbone_manifest(&stored.sha256))?;
    }
    Ok(record)
}

/// Collects `route`'s envelope dataset into `ds` with `s`'s settings.
fn collect_dataset(s: &Settings, route: &Route, ds: &Path) -> Result<(), EvalError> {
    eprintln!(
        "[{}] collecting {} envelope paths at {}x{}",
        route.name, s.aux_paths, s.width, s.height
    );
    if let Some(d) = ds.parent() {
        std::fs::create_dir_all(d).map_err(|source| EvalError::Io {
            path: d.to_path_buf(),
            source,
        })?;
    }
    let mut cfg = skylane_sim::collect::CollectConfig::new(ds);
    cfg.aux_paths = s.aux_paths;
    cfg.width = s.width;
    cfg.height = s.height;
    cfg.seed = s.collect_seed;
    cfg.jitter = skylane_sim::EnvelopeJitter {
        position_m: s.position_jitter_m,
        heading_rad: s.heading_jitter_rad,
    };
    let b = bar("collect", 0);
    let sum = skylane_sim::collect::collect(route, &cfg, |p| {
        b.set_length(p.frames_total);
        b.set_position(p.frames_done);
    })?;
    b.finish_and_clear();
    eprintln!("[{}] {sum}", route.name);
    Ok(())
}

/// Trains `head` on `ds` into `model_dir` with `s`'s settings on the backbone
/// `backbone_sha256`; `at`: (this cell, cells in all), for the progress lines.
#[allow(clippy::too_many_arguments)]
fn train_head(
    s: &Settings,
    store: &Store,
    route: &Route,
    head: HeadKind,
    ds: &Path,
    model_dir: &Path,
    backbone_sha256: &str,
    at: (usize, usize),
) -> Result<(), EvalError> {
    let (cell, cell_count) = at;
    let stride = s.frame_stride(head);
    let samples = s.sample_stride(head);
    eprintln!(
        "[{}] ({cell}/{cell_count}) training {head} for {} epochs on every {stride} frame(s){}",
        route.name,
        s.epochs,
        if samples > 1 {
            format!(", learning from every {samples}")
        } else {
            String::new()
        }
    );
    let req = pipeline::TrainRequest {
        dataset: ds.to_path_buf(),
        head,
        hidden: None,
        dropout: None,
        out: model_dir.to_path_buf(),
        backbone: BackboneConfig {
            input_width: s.width,
            input_height: s.height,
            ..BackboneConfig::default()
        },
        backbone_sha256: Some(backbone_sha256.to_string()),
        frame_stride: stride,
        train: skylane_models::train::TrainConfig {
            epochs: s.epochs,
            sample_stride: samples,
            ..Default::default()
        },
    };
    let r = pipeline::train_dataset(store, &req)?;
    eprintln!(
        "[{}] {head}: train loss {:.4}, val loss {:.4} ({} frames; features {:.0} s{}, training {:.0} s)",
        route.name,
        r.manifest.train_loss,
        r.manifest.val_loss,
        r.frames,
        r.features_s,
        if r.features_cached { " cached" } else { "" },
        r.train_s
    );
    Ok(())
}

/// One evaluation of a configuration: a head on a route from the nominal or random starts.
struct Cell<'a> {
    route: &'a Route,
    rsha: &'a str,
    head: HeadKind,
    random: bool,
    runs: usize,
    key: &'a str,
    /// (this cell, cells in all), for the progress lines.
    at: (usize, usize),
}

/// Flies a cell (its earlier flights removed first) and writes its report and plot into the
/// records; `why`: why it is flown (for the progress line).
#[allow(clippy::too_many_arguments)]
fn fly_cell(
    s: &Settings,
    work: &Work,
    c: &Cell<'_>,
    world: &skylane_sim::World,
    model_dir: &Path,
    model: &Arc<skylane_models::Model>,
    camera: &mut skylane_flight::SimCamera,
    why: &str,
) -> Result<EvalReport, EvalError> {
    let Cell {
        route,
        rsha,
        head,
        random,
        runs,
        key,
        at: (cell, cell_count),
    } = *c;
    let start = if random { "random" } else { "nominal" };
    let out = work.eval(key, &route.name, head, random);
    let recorded = work.report(key, &route.name, head, random);
    eprintln!(
        "[{}] ({cell}/{cell_count}) flying {head} from the {start} start ({runs} flight(s) + baselines): {why}",
        route.name
    );
    if out.exists() {
        std::fs::remove_dir_all(&out).map_err(|source| EvalError::Io {
            path: out.clone(),
            source,
        })?;
    }
    let mut cfg = EvalConfig::for_route(route);
    cfg.runs = runs;
    cfg.random_start = random;
    cfg.seed = s.start_seed;
    cfg.compare_lenient = true;
    let b = bar("eval", (runs * 3) as u64);
    let t0 = Instant::now();
    let mut r = evaluate(
        route,
        world,
        model_dir,
        model.clone(),
        camera,
        &cfg,
        &out,
        &mut |pilot, i, _, rr| {
            b.inc(1);
            b.set_message(format!("{pilot} {i}: {}", rr.completion.describe()));
        },
    )?;
    b.finish_and_clear();
    r.route_sha256 = rsha.to_string();
    r.wall_s = t0.elapsed().as_secs_f64();
    // The plot goes into the records beside the report, which points at it there.
    let plot = work.flights_plot(key, &route.name, head, random);
    if let Some(from) = r.plot.take() {
        copy_into(&from, &plot)?;
        r.plot = Some(plot);
    } else if plot.exists() {
        std::fs::remove_file(&plot).map_err(|source| EvalError::Io {
            path: plot.clone(),
            source,
        })?;
    }
    r.write(&recorded)?;
    Ok(r)
}

/// Whether the records settle `head` on `route` on their own: this work folder holds no
/// model of it, the record's settings are `s`'s (but for routes and heads), its row holds the
/// route as it is now, and both its evaluations are current for this route file, these
/// settings and this code, flown by the same model.
fn settled_by_records(
    work: &Work,
    record: &RunRecord,
    s: &Settings,
    key: &str,
    route: &Route,
    rsha: &str,
    head: HeadKind,
) -> bool {
    if work.model(key, &route.name, head).exists() || !record.same_scope(s) {
        return false;
    }
    let reports: Vec<EvalReport> = [false, true]
        .into_iter()
        .filter_map(|random| EvalReport::read(&work.report(key, &route.name, head, random)).ok())
        .collect();
    let [nominal, random] = reports.as_slice() else {
        return false;
    };
    nominal.model_sha256 == random.model_sha256
        && [(nominal, false, 1), (random, true, s.random_runs)]
            .into_iter()
            .all(|(r, rnd, runs)| {
                stale_reason(r, &r.model_sha256, rsha, runs, rnd, s.start_seed).is_none()
            })
}

/// Copies `from` to `to` whole ([`write_whole`]), making `to`'s folder.
fn copy_into(from: &Path, to: &Path) -> Result<(), EvalError> {
    let bytes = std::fs::read(from).map_err(|source| EvalError::Io {
        path: from.to_path_buf(),
        source,
    })?;
    write_whole(to, &bytes)
}

/// `crashed 1, completed 4` style counts of the outcomes that occurred.
pub fn outcome_counts(o: &std::collections::BTreeMap<String, usize>) -> String {
    o.iter()
        .filter(|(_, n)| **n > 0)
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

/// Whether `ds` exists and holds `route` as it is now.
fn dataset_is_current(ds: &Path, route: &Route) -> bool {
    skylane_dataset::DatasetReader::open(ds)
        .ok()
        .and_then(|r| r.route().ok())
        .is_some_and(|r| r == *route)
}

/// Whether `dir` holds a model trained by these settings on this dataset and backbone.
fn model_is_current(
    dir: &Path,
    reader: &skylane_dataset::DatasetReader,
    head: HeadKind,
    s: &Settings,
    frame_stride: u32,
    backbone_sha256: &str,
) -> bool {
    let Ok(bytes) = std::fs::read(dir.join("manifest.json")) else {
        return false;
    };
    let Ok(m) = serde_json::from_slice::<skylane_core::wire::ModelManifest>(&bytes) else {
        return false;
    };
    m.dataset_sha256 == reader.sha256()
        && m.head == head
        && m.epochs == s.epochs
        && m.backbone.input_width == s.width
        && m.backbone.input_height == s.height
        && m.backbone.sha256 == backbone_sha256
        && m.frame_stride == frame_stride
        && m.sample_stride == s.sample_stride(head)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_one_for_every_route() {
        let s = Settings::default();
        s.validate().expect("defaults");
        assert_eq!(s.routes.len(), 4);
        assert_eq!(s.fresh_seeds.len(), 1);
        assert_eq!(s.random_runs, 5);
        let mut bad = s.clone();
        bad.heads.clear();
        assert!(bad.validate().is_err());
        bad = s.clone();
        bad.width = 16;
        assert!(bad
            .validate()
            .expect_err("too small")
            .to_string()
            .contains("16x72"));
    }

    #[test]
    fn the_papers_envelope_is_a_configuration_of_its_own() {
        let ours = Settings::default();
        assert_eq!(config_key(&ours, "b"), "128x72-b");
        let paper = Settings {
            position_jitter_m: skylane_core::params::ENVELOPE_POSITION_JITTER_M,
            heading_jitter_rad: skylane_core::params::ENVELOPE_HEADING_JITTER_RAD,
            ..Settings::default()
        };
        assert_eq!(config_key(&paper, "b"), "128x72-b-j1m0.1rad");
        let heading_only = Settings {
            heading_jitter_rad: 0.1,
            ..Settings::default()
        };
        assert_eq!(config_key(&heading_only, "b"), "128x72-b-j2m0.1rad");
    }

    #[test]
    fn a_record_keeps_the_union_of_routes_and_heads_and_resets_on_other_settings() {
        let row = |name: &str, images: usize| RouteRow {
            name: name.into(),
            world: WorldKind::Blocks,
            images,
            length_m: 1.0,
            sac_rad: 0.0,
            fresh: false,
            route_sha256: "r".into(),
        };
        let full = Settings::default();
        let mut rec = RunRecord {
            key: "k".into(),
            settings: full.clone(),
            command: "skylane reproduce".into(),
            commands: Vec::new(),
            backbone_id: "b".into(),
            backbone_sha256: "s".into(),
            routes: vec![row("blocks-1", 1), row("blocks-2", 2)],
            invocations: Vec::new(),
        };
        // A run over one route and one head keeps the others' rows.
        let part = Settings {
            routes: vec!["blocks-2".into()],
            fresh_seeds: vec![],
            heads: vec![HeadKind::Fcnn],
            ..full.clone()
        };
        rec.absorb(
            &part,
            "skylane reproduce --routes blocks-2",
            vec![row("blocks-2", 5)],
        );
        assert_eq!(rec.settings, full);
        assert_eq!(rec.routes.len(), 2);
        assert_eq!(rec.routes[1].images, 5);
        assert_eq!(
            rec.commands,
            ["skylane reproduce", "skylane reproduce --routes blocks-2"]
        );
        // A new route is appended.
        let more = Settings {
            routes: vec!["my-route".into()],
            ..part.clone()
        };
        rec.absorb(&more, "c3", vec![row("my-route", 3)]);
        assert_eq!(rec.routes.len(), 3);
        assert_eq!(rec.settings.routes.len(), 5);
        // Another setting (epochs) replaces everything.
        let other = Settings { epochs: 7, ..part };
        rec.absorb(&other, "c4", vec![row("blocks-2", 9)]);
        assert_eq!(rec.settings, other);
        assert_eq!(rec.routes.len(), 1);
        assert_eq!(rec.commands, ["c4"]);
        // An invocation's checkpoints replace each other; the next invocation adds its own.
        let mut inv = Invocation {
            command: "c4".into(),
            started_unix_s: 10,
            wall_s: 1.0,
            collected: 0,
            trained: 0,
            flown: 1,
        };
        rec.checkpoint(&other, "c4", &[row("blocks-2", 9)], &inv, "b", "s");
        inv.wall_s = 2.0;
        rec.checkpoint(&other, "c4", &[row("blocks-2", 9)], &inv, "b", "s");
        assert_eq!(rec.invocations.len(), 1);
        assert_eq!(rec.invocations[0].wall_s, 2.0);
        inv.started_unix_s = 20;
        rec.checkpoint(&other, "c4", &[row("blocks-2", 9)], &inv, "b", "s");
        assert_eq!(rec.invocations.len(), 2);
    }

    #[test]
    fn a_fresh_route_is_generated_and_written() {
        let dir = tempfile::tempdir().expect("tmp");
        let work = Work::new(dir.path(), dir.path().join("records"));
        let s = Settings {
            routes: vec![],
            ..Settings::default()
        };
        let r = routes(&s, Path::new("/nonexistent"), &work).expect("routes");
        assert_eq!(r.len(), 1);
        assert!(r[0].1);
        let back = Route::load(work.fresh_route(&r[0].0.name)).expect("written");
        assert_eq!(back, r[0].0);
    }
}
