//! `skylane reproduce`: the paper's experiment end to end — collect, train, evaluate on the
//! routes of Table 1 with the heads FCNN, GRU-2 and GRU-4, nominal and random start — and
//! `docs/results.md` with our Table 1 and Table 2 beside the paper's. It resumes from what
//! is already in the work folder (datasets, cached features, models, evaluations).

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use skylane_core::wire::HeadKind;
use skylane_core::{default_routes_dir, Route};
use skylane_eval::{report::evaluate, EvalConfig, EvalReport};
use skylane_models::{pipeline, BackboneConfig, Store};
use skylane_sim::{SimCamera, World};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The paper's Table 1: route, environment, training images, length (m), SAC (rad).
const PAPER_TABLE1: &[(&str, &str, u32, f64, f64)] = &[
    ("blocks-1", "Blocks", 6824, 145.90, 5.00),
    ("blocks-2", "Blocks", 19490, 239.39, 4.48),
    ("landscape-3", "Landscape", 20993, 267.22, 4.23),
    ("landscape-4", "Landscape", 32364, 412.16, 6.63),
];

/// The paper's Table 2: (route, random start) → [MWMD FCNN, GRU-2, GRU-4, MCTD FCNN, GRU-2, GRU-4].
const PAPER_TABLE2: &[(&str, bool, [Option<f64>; 6])] = &[
    (
        "blocks-1",
        false,
        [
            Some(0.92),
            Some(1.2),
            Some(0.94),
            Some(1.62),
            Some(0.93),
            Some(0.92),
        ],
    ),
    (
        "blocks-1",
        true,
        [
            Some(0.92),
            Some(1.25),
            Some(1.01),
            Some(1.64),
            Some(0.97),
            Some(0.96),
        ],
    ),
    (
        "blocks-2",
        false,
        [
            Some(1.12),
            Some(1.57),
            Some(2.51),
            Some(1.55),
            Some(2.63),
            Some(3.90),
        ],
    ),
    (
        "blocks-2",
        true,
        [
            Some(1.16),
            Some(1.64),
            Some(2.86),
            Some(1.53),
            Some(2.66),
            Some(4.34),
        ],
    ),
    (
        "landscape-3",
        false,
        [
            Some(0.86),
            Some(2.62),
            Some(2.77),
            Some(1.07),
            Some(2.85),
            Some(3.44),
        ],
    ),
    (
        "landscape-3",
        true,
        [
            Some(0.87),
            Some(2.62),
            Some(2.01),
            Some(1.41),
            Some(2.89),
            Some(3.56),
        ],
    ),
    (
        "landscape-4",
        false,
        [Some(0.82), Some(1.28), None, Some(1.05), Some(1.65), None],
    ),
    (
        "landscape-4",
        true,
        [Some(0.83), Some(1.29), None, Some(1.1), Some(1.73), None],
    ),
];

/// Default work folder of `skylane reproduce`.
const DEFAULT_WORK: &str = "out/reproduce";
/// Default results page of `skylane reproduce`.
const DEFAULT_RESULTS: &str = "docs/results.md";

/// Arguments of `skylane reproduce`.
#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// Reduced run that finishes within about 15 minutes on 2 cores: blocks-1 only, FCNN,
    /// 4 envelope paths, 20 epochs, 128x72 input.
    #[arg(long)]
    pub quick: bool,
    /// Routes (default: the four of Table 1).
    #[arg(long, value_delimiter = ',')]
    pub routes: Option<Vec<String>>,
    /// Heads (default: fcnn,gru2,gru4). `ROUTE:HEAD` trains and flies that head on that
    /// route only (e.g. `fcnn,gru2,blocks-1:gru4`).
    #[arg(long, value_delimiter = ',')]
    pub heads: Option<Vec<String>>,
    /// Envelope paths besides the optimal one (default 16, as in Table 1).
    #[arg(long)]
    pub aux_paths: Option<usize>,
    /// Camera and backbone input width (default 256; the paper's 512 costs 4x the CNN time).
    #[arg(long)]
    pub width: Option<u32>,
    /// Camera and backbone input height (default 144).
    #[arg(long)]
    pub height: Option<u32>,
    /// Training epochs (default 100, as in the paper).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Train on every N-th frame of each envelope path (default 1: all frames; 2 halves
    /// the backbone time, frames 0.5 m apart). One value for every route, or one per route
    /// in the order of --routes (comma-separated)
    #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u32).range(1..))]
    pub frame_stride: Option<Vec<u32>>,
    /// The GRU heads' frame stride (default 1: the last T consecutive frames, as in the
    /// paper; a GRU trained on every 3rd frame flies a window it has not seen once the
    /// drone leaves the envelope's spacing). One value, or one per route.
    #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u32).range(1..))]
    pub gru_frame_stride: Option<Vec<u32>>,
    /// Heading jitter of the envelope's auxiliary paths, radians (default 0.1, the paper's).
    /// One value for every route, or one per route in the order of --routes.
    #[arg(long, value_delimiter = ',')]
    pub heading_jitter: Option<Vec<f64>>,
    /// Waypoint jitter of the envelope's auxiliary paths, metres per axis (default 1, the
    /// paper's). One value for every route, or one per route.
    #[arg(long, value_delimiter = ',')]
    pub position_jitter: Option<Vec<f64>>,
    /// Evaluation flights per route, head and start mode.
    #[arg(long, default_value_t = 1)]
    pub runs: usize,
    /// Work folder: datasets, models, evaluations (kept between runs to resume).
    #[arg(long, default_value = DEFAULT_WORK)]
    pub work: PathBuf,
    /// The results page to write.
    #[arg(long, default_value = DEFAULT_RESULTS)]
    pub results: PathBuf,
}

struct Plan {
    routes: Vec<String>,
    /// Heads, each for every route (`None`) or for one.
    heads: Vec<(Option<String>, HeadKind)>,
    aux_paths: usize,
    width: u32,
    height: u32,
    epochs: usize,
    runs: usize,
    /// One per route (FCNN).
    frame_stride: Vec<u32>,
    /// One per route (GRU heads).
    gru_frame_stride: Vec<u32>,
    /// Envelope jitter, one per route.
    jitter: Vec<skylane_sim::EnvelopeJitter>,
}

/// One value per route from a flag that takes one value, or one per route.
fn per_route<T: Copy>(flag: &str, v: Option<&[T]>, default: T, routes: usize) -> Result<Vec<T>> {
    match v {
        None | Some([]) => Ok(vec![default; routes]),
        Some(&[one]) => Ok(vec![one; routes]),
        Some(v) if v.len() == routes => Ok(v.to_vec()),
        Some(v) => anyhow::bail!(
            "{flag} has {} values for {routes} routes (give one, or one per route)",
            v.len()
        ),
    }
}

/// `HEAD` or `ROUTE:HEAD`.
fn parse_route_head(s: &str, routes: &[String]) -> Result<(Option<String>, HeadKind)> {
    match s.rsplit_once(':') {
        None => Ok((None, parse_head(s)?)),
        Some((r, h)) if routes.iter().any(|x| x == r) => Ok((Some(r.to_string()), parse_head(h)?)),
        Some((r, _)) => anyhow::bail!(
            "--heads {s}: route `{r}` is not one of --routes ({})",
            routes.join(", ")
        ),
    }
}

fn parse_head(s: &str) -> Result<HeadKind> {
    match s {
        "fcnn" => Ok(HeadKind::Fcnn),
        "gru2" => Ok(HeadKind::Gru { steps: 2 }),
        "gru4" => Ok(HeadKind::Gru { steps: 4 }),
        other => anyhow::bail!("unknown head `{other}` (fcnn, gru2, gru4)"),
    }
}

fn plan(a: &ReproduceArgs) -> Result<Plan> {
    let (routes, heads, aux, w, h, epochs) = if a.quick {
        (
            vec!["blocks-1".to_string()],
            vec!["fcnn".to_string()],
            4,
            128,
            72,
            20,
        )
    } else {
        (
            PAPER_TABLE1.iter().map(|r| r.0.to_string()).collect(),
            vec!["fcnn".into(), "gru2".into(), "gru4".into()],
            skylane_core::params::ENVELOPE_AUX_PATHS,
            256,
            144,
            skylane_core::params::EPOCHS,
        )
    };
    let routes = a.routes.clone().unwrap_or(routes);
    let n = routes.len();
    let frame_stride = per_route("--frame-stride", a.frame_stride.as_deref(), 1, n)?;
    let gru_frame_stride = per_route("--gru-frame-stride", a.gru_frame_stride.as_deref(), 1, n)?;
    let paper = skylane_sim::EnvelopeJitter::default();
    let heading = per_route(
        "--heading-jitter",
        a.heading_jitter.as_deref(),
        paper.heading_rad,
        n,
    )?;
    let position = per_route(
        "--position-jitter",
        a.position_jitter.as_deref(),
        paper.position_m,
        n,
    )?;
    let jitter = heading
        .iter()
        .zip(&position)
        .map(|(&heading_rad, &position_m)| skylane_sim::EnvelopeJitter {
            position_m,
            heading_rad,
        })
        .collect();
    let heads = a
        .heads
        .clone()
        .unwrap_or(heads)
        .iter()
        .map(|h| parse_route_head(h, &routes))
        .collect::<Result<_>>()?;
    Ok(Plan {
        routes,
        heads,
        aux_paths: a.aux_paths.unwrap_or(aux),
        width: a.width.unwrap_or(w),
        height: a.height.unwrap_or(h),
        epochs: a.epochs.unwrap_or(epochs),
        runs: a.runs.max(1),
        frame_stride,
        gru_frame_stride,
        jitter,
    })
}

/// Runs `skylane reproduce`.
pub fn run(a: ReproduceArgs) -> Result<()> {
    let p = plan(&a)?;
    let started = std::time::Instant::now();
    let store = Store::from_env();
    for dir in ["datasets", "models", "eval"] {
        std::fs::create_dir_all(a.work.join(dir))
            .with_context(|| format!("creating {}", a.work.join(dir).display()))?;
    }
    let mut table1 = Vec::new();
    let mut reports: Vec<EvalReport> = Vec::new();
    // Datasets collected, models trained and evaluations flown by this invocation.
    let mut fresh = 0usize;
    for (ri, (name, &jitter)) in p.routes.iter().zip(&p.jitter).enumerate() {
        let route = Route::resolve(name, &default_routes_dir())?;
        // The paper's envelope keeps the names datasets had before the jitter was a flag.
        let envelope = if jitter == skylane_sim::EnvelopeJitter::default() {
            String::new()
        } else {
            format!("-j{}m{}rad", jitter.position_m, jitter.heading_rad)
        };
        let ds = a.work.join("datasets").join(format!(
            "{}-{}x{}-k{}{envelope}.mcap",
            route.name, p.width, p.height, p.aux_paths
        ));
        if !ds.exists() {
            eprintln!(
                "[{}] collecting {} envelope paths at {}x{}",
                route.name, p.aux_paths, p.width, p.height
            );
            let mut cfg = skylane_sim::collect::CollectConfig::new(&ds);
            cfg.aux_paths = p.aux_paths;
            cfg.width = p.width;
            cfg.height = p.height;
            cfg.jitter = jitter;
            let bar = bar("collect", 0);
            let s = skylane_sim::collect::collect(&route, &cfg, |pr| {
                bar.set_length(pr.frames_total);
                bar.set_position(pr.frames_done);
            })?;
            bar.finish_and_clear();
            eprintln!("[{}] {s}", route.name);
            fresh += 1;
        }
        let reader = skylane_dataset::DatasetReader::open(&ds)?;
        table1.push((route.clone(), reader.len()));
        let heads = p
            .heads
            .iter()
            .filter(|(r, _)| r.as_ref().is_none_or(|r| r == name))
            .map(|(_, h)| h);
        for head in heads {
            let frame_stride = match head {
                HeadKind::Fcnn => p.frame_stride[ri],
                HeadKind::Gru { .. } => p.gru_frame_stride[ri],
            };
            let model_dir = a.work.join("models").join(format!("{}-{head}", route.name));
            if !model_is_current(&model_dir, &reader, *head, &p, frame_stride) {
                eprintln!("[{}] training {head} for {} epochs", route.name, p.epochs);
                let train = skylane_models::train::TrainConfig {
                    epochs: p.epochs,
                    ..Default::default()
                };
                let req = pipeline::TrainRequest {
                    dataset: ds.clone(),
                    head: *head,
                    hidden: None,
                    dropout: None,
                    out: model_dir.clone(),
                    backbone: BackboneConfig {
                        input_width: p.width,
                        input_height: p.height,
                        ..BackboneConfig::default()
                    },
                    backbone_sha256: None,
                    frame_stride,
                    train,
                };
                let r = pipeline::train_dataset(&store, &req)?;
                fresh += 1;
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
            }
            let model = Arc::new(skylane_models::Model::load_with_store(&model_dir, &store)?);
            let world = World::generate(&route)?;
            let mut camera = SimCamera::new(&world, p.width, p.height)?;
            for random in [false, true] {
                let out = a.work.join("eval").join(format!(
                    "{}-{head}-{}",
                    route.name,
                    if random { "random" } else { "nominal" }
                ));
                let report_path = out.join("report.json");
                let existing = std::fs::read(&report_path)
                    .ok()
                    .and_then(|b| serde_json::from_slice::<EvalReport>(&b).ok())
                    .filter(|r| r.model_sha256 == model.sha256() && r.runs == p.runs);
                let rep = match existing {
                    Some(r) => r,
                    None => {
                        let mut cfg = EvalConfig::for_route(&route);
                        cfg.runs = p.runs;
                        cfg.random_start = random;
                        let bar = bar("eval", (p.runs * 3) as u64);
                        let r = evaluate(
                            &route,
                            &model_dir,
                            model.clone(),
                            &mut camera,
                            &cfg,
                            &out,
                            &mut |_, _, _, _| bar.inc(1),
                        )?;
                        bar.finish_and_clear();
                        fresh += 1;
                        r
                    }
                };
                eprintln!(
                    "[{}] {head} {} start: completed {}/{}, MWMD {}, MCTD {}",
                    route.name,
                    if random { "random" } else { "nominal" },
                    rep.completed,
                    rep.runs,
                    fmt(rep.mwmd_m),
                    fmt(rep.mctd_m)
                );
                reports.push(rep);
            }
        }
    }
    let wall = (fresh > 0).then(|| started.elapsed().as_secs_f64());
    let page = results_page(&a, &p, &table1, &reports, wall)?;
    if let Some(dir) = a.results.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&a.results, page).with_context(|| format!("writing {}", a.results.display()))?;
    println!("wrote {}", a.results.display());
    Ok(())
}

/// Whether `dir` holds a model trained by this plan on this dataset (resuming reuses it;
/// anything else — another dataset, input size, head or epoch count — is retrained).
fn model_is_current(
    dir: &std::path::Path,
    reader: &skylane_dataset::DatasetReader,
    head: HeadKind,
    p: &Plan,
    frame_stride: u32,
) -> bool {
    let Ok(bytes) = std::fs::read(dir.join("manifest.json")) else {
        return false;
    };
    let Ok(m) = serde_json::from_slice::<skylane_core::wire::ModelManifest>(&bytes) else {
        return false;
    };
    // Manifests written before the stride was recorded: an FCNN flies the same whatever
    // stride it was trained at, so it is kept (the results page states the plan's stride);
    // a GRU's window depends on it, so it is retrained.
    let recorded = serde_json::from_slice::<serde_json::Value>(&bytes)
        .is_ok_and(|v| v.get("frame_stride").is_some());
    let stride_ok = m.frame_stride == frame_stride || (!recorded && head == HeadKind::Fcnn);
    m.dataset_sha256 == reader.sha256()
        && m.head == head
        && m.epochs == p.epochs
        && m.backbone.input_width == p.width
        && m.backbone.input_height == p.height
        && stride_ok
}

fn bar(what: &str, len: u64) -> ProgressBar {
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template(&format!("{what} [{{bar:30}}] {{pos}}/{{len}} {{eta}}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

/// `v`'s values written out, separated by `sep`.
fn join<T: ToString>(v: &[T], sep: &str) -> String {
    v.iter().map(T::to_string).collect::<Vec<_>>().join(sep)
}

fn command_line(a: &ReproduceArgs) -> String {
    let mut c = String::from("skylane reproduce");
    if a.quick {
        c.push_str(" --quick");
    }
    let options = [
        ("--routes", a.routes.as_ref().map(|v| v.join(","))),
        ("--heads", a.heads.as_ref().map(|v| v.join(","))),
        ("--aux-paths", a.aux_paths.map(|v| v.to_string())),
        ("--width", a.width.map(|v| v.to_string())),
        ("--height", a.height.map(|v| v.to_string())),
        ("--epochs", a.epochs.map(|v| v.to_string())),
        (
            "--frame-stride",
            a.frame_stride.as_deref().map(|v| join(v, ",")),
        ),
        (
            "--gru-frame-stride",
            a.gru_frame_stride.as_deref().map(|v| join(v, ",")),
        ),
        (
            "--heading-jitter",
            a.heading_jitter.as_deref().map(|v| join(v, ",")),
        ),
        (
            "--position-jitter",
            a.position_jitter.as_deref().map(|v| join(v, ",")),
        ),
        (
            "--work",
            Some(a.work.display().to_string()).filter(|w| w != DEFAULT_WORK),
        ),
        (
            "--results",
            Some(a.results.display().to_string()).filter(|r| r != DEFAULT_RESULTS),
        ),
    ];
    for (k, v) in options
        .iter()
        .filter_map(|(k, v)| v.as_ref().map(|v| (k, v)))
    {
        let _ = write!(c, " {k} {v}");
    }
    if a.runs != 1 {
        let _ = write!(c, " --runs {}", a.runs);
    }
    c
}

/// Sums for the averages of Table 2: ours over completed routes, the paper's beside them.
#[derive(Default)]
struct Sums {
    ours_mwmd: f64,
    ours_mctd: f64,
    ours_n: usize,
    paper_mwmd: f64,
    paper_mctd: f64,
    paper_n: usize,
}

fn head_col(h: &str) -> Option<usize> {
    match h {
        "fcnn" => Some(0),
        "gru2" => Some(1),
        "gru4" => Some(2),
        _ => None,
    }
}

fn results_page(
    a: &ReproduceArgs,
    p: &Plan,
    table1: &[(Route, usize)],
    reports: &[EvalReport],
    wall_s: Option<f64>,
) -> Result<String> {
    let mut s = String::new();
    let _ = writeln!(s, "# Results: reproducing Amer et al., Tables 1 and 2\n");
    let _ = writeln!(
        s,
        "Regenerate with `{}` (from the repository root, after `bash deploy/setup.sh`). \
         {} Settings: {} envelope paths, camera and \
         backbone input {}x{}, FCNN trained on every {} frame(s) of each path and the GRU heads on windows of every {} frame(s), envelope jitter ±{} m and ±{} rad (per route), {} epochs, {} \
         evaluation flight(s) per route, head and start.\n",
        command_line(a),
        match wall_s {
            Some(w) => format!("This run took {:.0} minutes on this machine.", w / 60.0),
            None => "This invocation reused every dataset, model and evaluation of the work \
                     folder (it only rewrote this page)."
                .to_string(),
        },
        p.aux_paths,
        p.width,
        p.height,
        join(&p.frame_stride, "/"),
        join(&p.gru_frame_stride, "/"),
        join(&p.jitter.iter().map(|j| j.position_m).collect::<Vec<_>>(), "/"),
        join(&p.jitter.iter().map(|j| j.heading_rad).collect::<Vec<_>>(), "/"),
        p.epochs,
        p.runs
    );
    let _ = writeln!(s, "## Table 1: routes\n");
    let _ = writeln!(s, "| route | world | images (ours) | images (paper) | distance m (ours / paper) | SAC rad (ours / paper) |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for (r, n) in table1 {
        let paper = PAPER_TABLE1.iter().find(|t| t.0 == r.name);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.2} / {} | {:.2} / {} |",
            r.name,
            r.world.kind,
            n,
            paper.map_or("-".into(), |t| t.2.to_string()),
            r.length_m(),
            paper.map_or("-".into(), |t| format!("{:.2}", t.3)),
            r.sac_rad(),
            paper.map_or("-".into(), |t| format!("{:.2}", t.4)),
        );
    }
    let _ = writeln!(
        s,
        "\n## Table 2: closed-loop errors (metres), ours / paper\n"
    );
    let _ = writeln!(s, "Means over completed flights; `n/m` is flights completed. Baselines flown under the same settings: the oracle steers with the true pose, dead reckoning from the start pose with a drifting gyro.\n");
    let _ = writeln!(s, "| route | random start | head | completed | MWMD ours | MWMD paper | MCTD ours | MCTD paper | oracle MWMD / MCTD | dead reckoning MWMD / MCTD |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    let mut avg: std::collections::BTreeMap<(String, bool), Sums> = Default::default();
    for r in reports {
        let paper = PAPER_TABLE2
            .iter()
            .find(|t| t.0 == r.route && t.1 == r.random_start)
            .map(|t| t.2);
        let col = head_col(&r.head);
        let pm = paper.zip(col).and_then(|(v, c)| v[c]);
        let pc = paper.zip(col).and_then(|(v, c)| v[c + 3]);
        let base = |name: &str| {
            r.baselines
                .iter()
                .find(|b| b.pilot == name)
                .map_or("-".into(), |b| {
                    format!("{} / {}", fmt(b.mwmd_m), fmt(b.mctd_m))
                })
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {}/{} | {} | {} | {} | {} | {} | {} |",
            r.route,
            if r.random_start { "yes" } else { "no" },
            r.head,
            r.completed,
            r.runs,
            fmt(r.mwmd_m),
            fmt(pm),
            fmt(r.mctd_m),
            fmt(pc),
            base("oracle"),
            base("dead-reckoning"),
        );
        let e = avg.entry((r.head.clone(), r.random_start)).or_default();
        if let (Some(m), Some(c)) = (r.mwmd_m, r.mctd_m) {
            e.ours_mwmd += m;
            e.ours_mctd += c;
            e.ours_n += 1;
        }
        if let (Some(m), Some(c)) = (pm, pc) {
            e.paper_mwmd += m;
            e.paper_mctd += c;
            e.paper_n += 1;
        }
    }
    let _ = writeln!(s, "\n### Averages over the routes flown\n");
    let _ = writeln!(
        s,
        "| head | random start | routes | MWMD ours | MWMD paper | MCTD ours | MCTD paper |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for ((head, random), e) in &avg {
        let ours = |v: f64| {
            if e.ours_n > 0 {
                format!("{:.2}", v / e.ours_n as f64)
            } else {
                "-".into()
            }
        };
        let paper = |v: f64| {
            if e.paper_n > 0 {
                format!("{:.2}", v / e.paper_n as f64)
            } else {
                "-".into()
            }
        };
        let routes = if e.ours_n == e.paper_n {
            e.ours_n.to_string()
        } else {
            format!("{} / {}", e.ours_n, e.paper_n)
        };
        let _ = writeln!(
            s,
            "| {head} | {} | {routes} | {} | {} | {} | {} |",
            if *random { "yes" } else { "no" },
            ours(e.ours_mwmd),
            paper(e.paper_mwmd),
            ours(e.ours_mctd),
            paper(e.paper_mctd)
        );
    }
    let _ = writeln!(
        s,
        "\nOurs average over the routes this run flew; the paper's over the same routes where it \
         reports a figure (where the two differ, `routes` gives both counts: the paper's GRU-4 has \
         no figure for path 4, whose flight drifted away).\n"
    );
    let _ = writeln!(
        s,
        "## Plots (Fig. 3 style: waypoints red, flown path blue)\n"
    );
    let img_dir = a
        .results
        .parent()
        .unwrap_or(Path::new("."))
        .join("img/results");
    std::fs::create_dir_all(&img_dir)?;
    for r in reports {
        if let Some(plot) = &r.plot {
            let name = format!(
                "{}-{}-{}.png",
                r.route,
                r.head,
                if r.random_start { "random" } else { "nominal" }
            );
            if std::fs::copy(plot, img_dir.join(&name)).is_ok() {
                let _ = writeln!(
                    s,
                    "![{}](img/results/{name})",
                    name.trim_end_matches(".png")
                );
            }
        }
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        a: ReproduceArgs,
    }

    fn plan_of(args: &[&str]) -> Result<Plan> {
        let cli = Cli::try_parse_from(std::iter::once("reproduce").chain(args.iter().copied()))?;
        plan(&cli.a)
    }

    #[test]
    fn heads_for_one_route_and_strides_per_head_kind() {
        let p = plan_of(&[
            "--routes",
            "blocks-1,blocks-2",
            "--heads",
            "fcnn,gru2,blocks-1:gru4",
            "--frame-stride",
            "3",
            "--gru-frame-stride",
            "1,2",
        ])
        .expect("plan");
        assert_eq!(
            p.heads,
            vec![
                (None, HeadKind::Fcnn),
                (None, HeadKind::Gru { steps: 2 }),
                (Some("blocks-1".into()), HeadKind::Gru { steps: 4 }),
            ]
        );
        assert_eq!(p.frame_stride, vec![3, 3]);
        assert_eq!(p.gru_frame_stride, vec![1, 2]);
        // The GRU stride defaults to consecutive frames whatever the FCNN's.
        let p = plan_of(&["--routes", "blocks-1", "--frame-stride", "3"]).expect("plan");
        assert_eq!(p.gru_frame_stride, vec![1]);
    }

    #[test]
    fn a_head_for_a_route_not_flown_is_refused_by_name() {
        let e = plan_of(&["--routes", "blocks-1", "--heads", "landscape-3:gru4"])
            .err()
            .expect("refused");
        assert!(e.to_string().contains("landscape-3"), "{e}");
        let e = plan_of(&["--heads", "gru3"]).err().expect("refused");
        assert!(e.to_string().contains("gru3"), "{e}");
    }
}
