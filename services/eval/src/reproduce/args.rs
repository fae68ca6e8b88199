//! `skylane reproduce`'s flags and the [`Settings`] they ask for (one setting for every
//! route), and the command line that runs them again.

use super::{defaults, Settings};
use crate::EvalError;
use skylane_core::wire::HeadKind;
use std::fmt::Write as _;
use std::path::PathBuf;

/// Default work folder of `skylane reproduce`.
pub const DEFAULT_WORK: &str = "out/reproduce";
/// Default results page of `skylane reproduce`.
pub const DEFAULT_RESULTS: &str = "docs/results.md";

/// Arguments of `skylane reproduce`. Every setting is one for all routes.
#[derive(Debug, Clone, clap::Args)]
pub struct ReproduceArgs {
    /// Reduced run that finishes within about 15 minutes on 2 cores: blocks-1 only, no fresh
    /// route, FCNN, 4 envelope paths, 20 epochs, 2 random starts.
    #[arg(long)]
    pub quick: bool,
    /// Only write the results page from what the work folder holds (no collecting, training
    /// or flying; the settings flags are ignored).
    #[arg(long)]
    pub page_only: bool,
    /// Routes, by name under fleet-config/routes or file (default: the four of Table 1).
    #[arg(long, value_delimiter = ',')]
    pub routes: Option<Vec<String>>,
    /// Seeds of fresh check routes made in the Blocks world, comma-separated; `none` for none
    /// (default: one, seed 20261216).
    #[arg(long, value_delimiter = ',')]
    pub fresh: Option<Vec<String>>,
    /// Heads: fcnn, gru2, gru4 (default: all three).
    #[arg(long, value_delimiter = ',')]
    pub heads: Option<Vec<String>>,
    /// Envelope paths besides the optimal one (default 16, as in Table 1).
    #[arg(long)]
    pub aux_paths: Option<usize>,
    /// Camera and backbone input width (default 128; the paper's 512 costs 16x the CNN time).
    #[arg(long)]
    pub width: Option<u32>,
    /// Camera and backbone input height (default 72; the paper's is 288).
    #[arg(long)]
    pub height: Option<u32>,
    /// The backbone: `int8`, `fp32`, an id or a sha256 in the model store (default: the
    /// store's default, fp32 VGG-16). `int8` needs `skylane backbone quantize` first.
    #[arg(long)]
    pub backbone: Option<String>,
    /// Training epochs (default 100, as in the paper).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// The FCNN trains on every N-th frame of each path (default 3).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub frame_stride: Option<u32>,
    /// The GRU heads train on windows of every N-th frame (default 1: consecutive frames).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub gru_frame_stride: Option<u32>,
    /// The GRU heads learn from the window ending at every N-th frame of each path (default
    /// 3, the FCNN's labels; 1: every window, three times the training time).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub gru_sample_stride: Option<u32>,
    /// Envelope heading jitter, radians (default 0.3; the paper's 0.1).
    #[arg(long)]
    pub heading_jitter: Option<f64>,
    /// Envelope waypoint jitter, metres per axis (default 2; the paper's 1).
    #[arg(long)]
    pub position_jitter: Option<f64>,
    /// Random starts per route and head, besides the nominal one (default 5).
    #[arg(long)]
    pub runs: Option<usize>,
    /// Work folder: datasets, models, flight logs (kept between runs to resume).
    #[arg(long, default_value = DEFAULT_WORK)]
    pub work: PathBuf,
    /// The results page to write (whole, from the records; a configuration with no record
    /// keeps its section from the page this one replaces).
    #[arg(long, default_value = DEFAULT_RESULTS)]
    pub results: PathBuf,
    /// The records the page is written from, kept to travel with it: each configuration's
    /// settings and invocations, every evaluation's report and flights plot (default: beside
    /// the page, `<page>-records`, e.g. docs/results-records). Evaluations recorded here that
    /// are current for this code, route and settings are not flown again, even on a machine
    /// whose work folder is new.
    #[arg(long)]
    pub records: Option<PathBuf>,
}

fn parse_head(s: &str) -> Result<HeadKind, EvalError> {
    match s {
        "fcnn" => Ok(HeadKind::Fcnn),
        "gru2" => Ok(HeadKind::Gru { steps: 2 }),
        "gru4" => Ok(HeadKind::Gru { steps: 4 }),
        other => Err(EvalError::Config(format!(
            "--heads: unknown head `{other}` (fcnn, gru2, gru4)"
        ))),
    }
}

/// The settings these arguments ask for.
pub fn settings(a: &ReproduceArgs) -> Result<Settings, EvalError> {
    let mut s = Settings::default();
    if a.quick {
        s.routes = vec![defaults::ROUTES[0].to_string()];
        s.fresh_seeds.clear();
        s.heads = vec![HeadKind::Fcnn];
        s.aux_paths = 4;
        s.epochs = 20;
        s.random_runs = 2;
    }
    if let Some(r) = &a.routes {
        s.routes = r.clone();
    }
    if let Some(f) = &a.fresh {
        s.fresh_seeds = if f.iter().any(|x| x == "none") {
            Vec::new()
        } else {
            f.iter()
                .map(|x| {
                    x.parse::<u64>().map_err(|_| {
                        EvalError::Config(format!("--fresh: `{x}` is not a seed (or `none`)"))
                    })
                })
                .collect::<Result<_, _>>()?
        };
    }
    if let Some(h) = &a.heads {
        s.heads = h.iter().map(|x| parse_head(x)).collect::<Result<_, _>>()?;
    }
    s.aux_paths = a.aux_paths.unwrap_or(s.aux_paths);
    s.width = a.width.unwrap_or(s.width);
    s.height = a.height.unwrap_or(s.height);
    s.backbone = a.backbone.clone();
    s.epochs = a.epochs.unwrap_or(s.epochs);
    s.fcnn_frame_stride = a.frame_stride.unwrap_or(s.fcnn_frame_stride);
    s.gru_frame_stride = a.gru_frame_stride.unwrap_or(s.gru_frame_stride);
    s.gru_sample_stride = a.gru_sample_stride.unwrap_or(s.gru_sample_stride);
    s.heading_jitter_rad = a.heading_jitter.unwrap_or(s.heading_jitter_rad);
    s.position_jitter_m = a.position_jitter.unwrap_or(s.position_jitter_m);
    s.random_runs = a.runs.unwrap_or(s.random_runs);
    s.validate()?;
    Ok(s)
}

/// The command line that runs these arguments again (recorded with each invocation).
pub fn command_line(a: &ReproduceArgs) -> String {
    let mut c = String::from("skylane reproduce");
    if a.quick {
        c.push_str(" --quick");
    }
    let j = |v: &[String]| v.join(",");
    let options = [
        ("--routes", a.routes.as_deref().map(j)),
        ("--fresh", a.fresh.as_deref().map(j)),
        ("--heads", a.heads.as_deref().map(j)),
        ("--aux-paths", a.aux_paths.map(|v| v.to_string())),
        ("--width", a.width.map(|v| v.to_string())),
        ("--height", a.height.map(|v| v.to_string())),
        ("--backbone", a.backbone.clone()),
        ("--epochs", a.epochs.map(|v| v.to_string())),
        ("--frame-stride", a.frame_stride.map(|v| v.to_string())),
        (
            "--gru-frame-stride",
            a.gru_frame_stride.map(|v| v.to_string()),
        ),
        (
            "--gru-sample-stride",
            a.gru_sample_stride.map(|v| v.to_string()),
        ),
        ("--heading-jitter", a.heading_jitter.map(|v| v.to_string())),
        (
            "--position-jitter",
            a.position_jitter.map(|v| v.to_string()),
        ),
        ("--runs", a.runs.map(|v| v.to_string())),
        (
            "--work",
            Some(a.work.display().to_string()).filter(|w| w != DEFAULT_WORK),
        ),
        (
            "--results",
            Some(a.results.display().to_string()).filter(|r| r != DEFAULT_RESULTS),
        ),
        (
            "--records",
            a.records.as_ref().map(|r| r.display().to_string()),
        ),
    ];
    for (k, v) in options
        .iter()
        .filter_map(|(k, v)| v.as_ref().map(|v| (k, v)))
    {
        let _ = write!(c, " {k} {v}");
    }
    c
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

    fn settings_of(args: &[&str]) -> Result<Settings, String> {
        let cli = Cli::try_parse_from(std::iter::once("reproduce").chain(args.iter().copied()))
            .map_err(|e| e.to_string())?;
        settings(&cli.a).map_err(|e| e.to_string())
    }

    #[test]
    fn one_setting_for_every_route() {
        let s = settings_of(&["--routes", "blocks-1,blocks-2", "--heads", "fcnn,gru2"])
            .expect("settings");
        assert_eq!(s.heads, vec![HeadKind::Fcnn, HeadKind::Gru { steps: 2 }]);
        assert_eq!(s.random_runs, defaults::RANDOM_RUNS);
        // Per-route values are not a thing any more.
        assert!(settings_of(&["--heading-jitter", "0.1,0.3"]).is_err());
        let s = settings_of(&["--fresh", "none"]).expect("settings");
        assert!(s.fresh_seeds.is_empty());
        let e = settings_of(&["--heads", "gru3"]).expect_err("refused");
        assert!(e.contains("gru3"), "{e}");
        let e = settings_of(&["--fresh", "x1"]).expect_err("refused");
        assert!(e.contains("x1"), "{e}");
    }

    #[test]
    fn the_command_line_round_trips() {
        let cli = Cli::try_parse_from([
            "reproduce",
            "--width",
            "512",
            "--height",
            "288",
            "--heads",
            "fcnn",
        ])
        .expect("args");
        assert_eq!(
            command_line(&cli.a),
            "skylane reproduce --heads fcnn --width 512 --height 288"
        );
    }
}
