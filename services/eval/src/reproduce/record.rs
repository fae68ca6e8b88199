//! What `reproduce` keeps: the configuration's record (settings, invocations, the routes'
//! rows), the work folder's layout, and when a recorded evaluation is still current
//! ([`stale_reason`]).

use super::Settings;
use crate::report::EvalReport;
use crate::{code_version, read_json, EvalError};
use serde::{Deserialize, Serialize};
use skylane_core::wire::HeadKind;
use skylane_core::{Route, WorldKind};
use std::path::{Path, PathBuf};

/// One invocation of `reproduce` on a configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Invocation {
    /// Its command line.
    #[serde(default)]
    pub command: String,
    /// When it started, seconds since the Unix epoch.
    pub started_unix_s: u64,
    /// Wall time, seconds.
    pub wall_s: f64,
    /// Datasets collected.
    pub collected: usize,
    /// Models trained.
    pub trained: usize,
    /// Evaluations flown (the others were reused).
    pub flown: usize,
}

/// A route as flown by a configuration (Table 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RouteRow {
    /// Name.
    pub name: String,
    /// World kind.
    pub world: WorldKind,
    /// Frames in its dataset.
    pub images: usize,
    /// Length, metres.
    pub length_m: f64,
    /// Sum of Angle Change, radians.
    pub sac_rad: f64,
    /// A fresh check route (not among the paper's).
    pub fresh: bool,
    /// sha256 of the route file (TOML) flown.
    pub route_sha256: String,
}

/// `WORK/runs/<config>.json`: what a configuration is and what was run of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// The configuration's key.
    pub key: String,
    /// Its settings.
    pub settings: Settings,
    /// The latest invocation's command.
    pub command: String,
    /// The distinct commands whose flights the record holds, oldest first (the record is
    /// their union: [`RunRecord::absorb`]); empty in records from before the field.
    #[serde(default)]
    pub commands: Vec<String>,
    /// The backbone's id.
    pub backbone_id: String,
    /// The backbone's sha256.
    pub backbone_sha256: String,
    /// The routes, as flown.
    pub routes: Vec<RouteRow>,
    /// Every invocation, oldest first.
    pub invocations: Vec<Invocation>,
}

impl RunRecord {
    /// Whether `s` differs from the record's settings only in the routes and heads (so the
    /// record's evaluations were flown with `s`'s other settings).
    pub fn same_scope(&self, s: &Settings) -> bool {
        let scope = |st: &Settings| Settings {
            routes: Vec::new(),
            fresh_seeds: Vec::new(),
            heads: Vec::new(),
            ..st.clone()
        };
        scope(&self.settings) == scope(s)
    }

    /// Takes in the invocation so far: its settings and routes ([`RunRecord::absorb`]), the
    /// backbone, and the invocation itself (replacing its earlier checkpoint).
    pub(super) fn checkpoint(
        &mut self,
        s: &Settings,
        command: &str,
        rows: &[RouteRow],
        inv: &Invocation,
        backbone_id: &str,
        backbone_sha256: &str,
    ) {
        self.absorb(s, command, rows.to_vec());
        self.backbone_id = backbone_id.to_string();
        self.backbone_sha256 = backbone_sha256.to_string();
        match self.invocations.last_mut() {
            Some(last)
                if last.started_unix_s == inv.started_unix_s && last.command == inv.command =>
            {
                *last = inv.clone();
            }
            _ => self.invocations.push(inv.clone()),
        }
    }

    /// Takes in an invocation's settings, command and routes. When only the routes and heads
    /// differ from the record's, it keeps the union (routes in the order first flown, a
    /// route's row as last flown), so a run over a part of the routes or heads does not drop
    /// the others' rows from the page; any other change of settings replaces them (the
    /// evaluations flown with the old ones are then stale, and the page says so).
    pub fn absorb(&mut self, s: &Settings, command: &str, rows: Vec<RouteRow>) {
        if !self.same_scope(s) {
            self.settings = s.clone();
            self.routes = rows;
            self.commands = vec![command.to_string()];
            self.command = command.to_string();
            return;
        }
        fn union<T: PartialEq + Clone>(old: &mut Vec<T>, new: &[T]) {
            for v in new {
                if !old.contains(v) {
                    old.push(v.clone());
                }
            }
        }
        union(&mut self.settings.routes, &s.routes);
        union(&mut self.settings.fresh_seeds, &s.fresh_seeds);
        union(&mut self.settings.heads, &s.heads);
        for row in rows {
            match self.routes.iter_mut().find(|r| r.name == row.name) {
                Some(r) => *r = row,
                None => self.routes.push(row),
            }
        }
        if self.commands.is_empty() {
            self.commands.push(self.command.clone());
        }
        self.commands.retain(|c| c != command);
        self.commands.push(command.to_string());
        self.command = command.to_string();
    }
}

/// The folders of a work folder and of its records.
#[derive(Debug, Clone)]
pub struct Work {
    root: PathBuf,
    records: PathBuf,
}

/// The records folder that travels with the results page `page`: `<page folder>/<page
/// name>-records` (`docs/results.md` → `docs/results-records`).
pub fn records_beside(page: &Path) -> PathBuf {
    let stem = page
        .file_stem()
        .map_or_else(|| "results".into(), |s| s.to_string_lossy().into_owned());
    page.with_file_name(format!("{stem}-records"))
}

/// The name of an evaluation's cell: `<route>-<head>-<start>`.
fn cell_name(route: &str, head: HeadKind, random: bool) -> String {
    format!(
        "{route}-{head}-{}",
        if random { "random" } else { "nominal" }
    )
}

impl Work {
    /// The work folder at `root`, its records at `records`.
    pub fn new(root: impl Into<PathBuf>, records: impl Into<PathBuf>) -> Self {
        Self {
            root: root.into(),
            records: records.into(),
        }
    }
    /// Its root.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// Its records folder.
    pub fn records(&self) -> &Path {
        &self.records
    }
    fn dir(&self, sub: &str) -> PathBuf {
        self.root.join(sub)
    }
    /// The record of a configuration.
    pub fn run_record(&self, key: &str) -> PathBuf {
        self.records.join("runs").join(format!("{key}.json"))
    }
    /// Every configuration recorded, by key.
    pub fn run_records(&self) -> Result<Vec<RunRecord>, EvalError> {
        let dir = self.records.join("runs");
        let Ok(rd) = std::fs::read_dir(&dir) else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for e in rd.flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "json") {
                out.push(read_json::<RunRecord>(&p)?);
            }
        }
        out.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(out)
    }
    /// The dataset of a route.
    pub fn dataset(&self, route: &str, s: &Settings) -> PathBuf {
        self.dir("datasets").join(format!(
            "{route}-{}x{}-k{}-{}-s{}.mcap",
            s.width,
            s.height,
            s.aux_paths,
            s.envelope_tag(),
            s.collect_seed
        ))
    }
    /// The model of a route and head in a configuration.
    pub fn model(&self, key: &str, route: &str, head: HeadKind) -> PathBuf {
        self.dir("models").join(key).join(format!("{route}-{head}"))
    }
    /// The flight logs of a route, head and start in a configuration.
    pub fn eval(&self, key: &str, route: &str, head: HeadKind, random: bool) -> PathBuf {
        self.dir("eval")
            .join(key)
            .join(cell_name(route, head, random))
    }
    /// The recorded report of a route, head and start in a configuration.
    pub fn report(&self, key: &str, route: &str, head: HeadKind, random: bool) -> PathBuf {
        self.recorded_cell(key, route, head, random, "json")
    }
    /// The recorded flights plot of a route, head and start in a configuration.
    pub fn flights_plot(&self, key: &str, route: &str, head: HeadKind, random: bool) -> PathBuf {
        self.recorded_cell(key, route, head, random, "png")
    }
    fn recorded_cell(
        &self,
        key: &str,
        route: &str,
        head: HeadKind,
        random: bool,
        ext: &str,
    ) -> PathBuf {
        self.records
            .join("eval")
            .join(key)
            .join(format!("{}.{ext}", cell_name(route, head, random)))
    }
    /// The recorded manifest of an INT8 backbone the records were flown on.
    pub fn backbone_manifest(&self, sha256: &str) -> PathBuf {
        self.records
            .join("backbones")
            .join(format!("{sha256}.int8.json"))
    }
    /// Where fresh routes are written.
    pub fn fresh_route(&self, name: &str) -> PathBuf {
        self.dir("routes").join(format!("{name}.toml"))
    }
}

/// sha256 of a route's file form.
pub fn route_sha256(route: &Route) -> String {
    use sha2::{Digest, Sha256};
    hex::encode(Sha256::digest(route.to_toml().as_bytes()))
}

/// The name of the fresh check route of `seed`.
pub fn fresh_route_name(seed: u64) -> String {
    format!("fresh-blocks-{seed}")
}

/// Why a cached evaluation is not reused (`None`: it is).
pub fn stale_reason(
    r: &EvalReport,
    model_sha256: &str,
    route_sha: &str,
    runs: usize,
    random: bool,
    seed: u64,
) -> Option<String> {
    let now = code_version();
    if r.model_sha256 != model_sha256 {
        Some("another model".into())
    } else if r.route_sha256 != route_sha {
        Some("the route file changed".into())
    } else if r.stats.runs != runs || r.random_start != random || r.seed != seed {
        Some("other settings".into())
    } else if r.code.flight_code_sha256 != now.flight_code_sha256 {
        Some(format!(
            "flown by other code ({}, now {})",
            short(&r.code.git_commit),
            short(&now.git_commit)
        ))
    } else {
        None
    }
}

fn short(commit: &str) -> String {
    let (sha, dirty) = commit
        .strip_suffix("+dirty")
        .map_or((commit, ""), |s| (s, "+dirty"));
    format!("{}{dirty}", sha.chars().take(10).collect::<String>())
}
