//! The results page, written whole from the records of `skylane reproduce`: nothing on it is
//! typed by hand.
//!
//! For every configuration recorded in `RECORDS/runs/` (input size × backbone), in this order:
//! the command and settings, the wall time, Table 1, Table 2 over every flight under the
//! strict judge (completion with its 95 % interval, outcomes, MWMD/MCTD over all and over
//! completed flights, MCTD median and 90th percentile, the paper's figures, the baselines),
//! the averages over the paper's routes, a box plot per route (MWMD and MCTD per head), the
//! flights (Fig. 3 style), what the old lenient judge would have called those flights, and
//! the code version (git commit) that flew each evaluation. An evaluation flown by other
//! code than this binary's, or missing, is listed as such and left out of the tables.
//!
//! The records travel with the page (a work folder's datasets and models do not). A
//! configuration with no record at all (flown before the records existed, or with records
//! since lost) keeps its section from the page being replaced, word for word under a note
//! that says so: losing records, or flying one configuration elsewhere, never deletes another
//! configuration's results.

use super::{fresh_route_name, outcome_counts, paper, stale_reason, RunRecord, Settings, Work};
use crate::plot::{box_plot, BoxGroup, BoxPanel};
use crate::report::EvalReport;
use crate::{code_version, write_whole, EvalError};
use skylane_core::wire::HeadKind;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

fn f2(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

fn start_word(random: bool) -> &'static str {
    if random {
        "random"
    } else {
        "nominal"
    }
}

fn pct(v: f64) -> String {
    format!("{:.0} %", v * 100.0)
}

fn minutes(s: f64) -> String {
    let m = (s / 60.0).round() as u64;
    if m >= 60 {
        format!("{} h {:02} min", m / 60, m % 60)
    } else {
        format!("{m} min")
    }
}

/// A loaded evaluation of a configuration and whether it is current.
struct Cell {
    route: String,
    fresh: bool,
    head: HeadKind,
    random: bool,
    report: Option<EvalReport>,
    stale: Option<String>,
}

impl Cell {
    /// The cell's first three columns in a table: route (fresh or not), head, start.
    fn label(&self) -> String {
        format!(
            "{}{} | {} | {}",
            self.route,
            if self.fresh { " (fresh)" } else { "" },
            self.head,
            start_word(self.random)
        )
    }
}

/// The routes the record's settings name (and their fresh routes) that have no row yet.
fn pending_routes(rec: &RunRecord) -> Vec<String> {
    let st = &rec.settings;
    let names = st
        .routes
        .iter()
        .map(|r| {
            // A route given as a file is named by its `name`; an unreadable one by its path.
            let p = Path::new(r);
            if p.is_file() {
                skylane_core::Route::load(p).map_or(r.clone(), |route| route.name)
            } else {
                r.clone()
            }
        })
        .chain(st.fresh_seeds.iter().map(|&seed| fresh_route_name(seed)));
    names
        .filter(|n| !rec.routes.iter().any(|r| &r.name == n))
        .collect()
}

/// Writes the page for every configuration of `work` to `path`; images go to
/// `<page folder>/img/results/<config>/`. A section of the page at `path` whose configuration
/// `work` has no record of is kept, marked as kept, in its place.
pub fn write(work: &Work, path: &Path) -> Result<(), EvalError> {
    let records = work.run_records()?;
    let page_dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut s = String::new();
    let _ = writeln!(s, "# Results: reproducing Amer et al., Tables 1 and 2\n");
    let now = code_version();
    let _ = writeln!(
        s,
        "Written whole by `skylane reproduce` from its records (`{}`: each configuration's \
         settings and invocations, and every evaluation's report and flights plot), by the build \
         of commit `{}`; do not edit it by hand — findings written by hand are in \
         [`findings.md`](findings.md) and quote only figures shown here.\n",
        work.records().display(),
        now.git_commit
    );
    let _ = writeln!(
        s,
        "**The judge.** A flight *completes* when it passes every waypoint in order (each within \
         {:.0} m, the last within {:.0} m), never collides (the drone is a sphere of {:.1} m \
         radius, tested each step against every box, tree, boulder and cabin and the ground, \
         swept between the step's two poses), never drifts more than {:.0} m from the nearest \
         leg, and ends within the time limit ({}× the nominal time + {:.0} s). Otherwise it ends \
         `crashed`, `missed_waypoint`, `drifted` or `timed_out`. **MCTD is the paper's \
         definition**: for each position, the distance to the segment between the two waypoints \
         closest to it, averaged over the flight; *XTD* (to the nearest leg) is shown only where \
         named. Means are over **all** flights unless a column says *completed*. Baselines fly \
         the same starts: the oracle steers with the true pose, dead reckoning from the start \
         with a drifting gyro.\n",
        skylane_core::params::WAYPOINT_PASS_RADIUS_M,
        skylane_core::params::GOAL_RADIUS_M,
        skylane_core::params::DRONE_BODY_RADIUS_M,
        skylane_core::params::MAX_CROSS_TRACK_M,
        skylane_core::params::TIME_LIMIT_FACTOR,
        skylane_core::params::TIME_LIMIT_SLACK_S,
    );
    // The sections of the page being replaced, so that a configuration with no record (flown
    // before the records existed, or with records since lost) keeps its section as the
    // invocations that flew it wrote it.
    let earlier = match std::fs::read_to_string(path) {
        Ok(text) => page_sections(&text),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(source) => {
            return Err(EvalError::Io {
                path: path.to_path_buf(),
                source,
            })
        }
    };
    // (opening, text, family: the input size and backbone, whatever the envelope).
    let mut generated: Vec<(String, String, String)> = Vec::new();
    for rec in &records {
        let mut text = String::new();
        section(&mut text, work, rec, &records, page_dir)?;
        generated.push((section_prefix(rec), text, family(rec)));
    }
    let on_earlier = |p: &str| earlier.iter().any(|(o, _)| o.starts_with(p));
    let mut body = String::new();
    for (opening, text) in &earlier {
        match generated
            .iter()
            .position(|(p, _, _)| opening.starts_with(p.as_str()))
        {
            Some(i) => {
                let (_, text, fam) = generated.remove(i);
                body.push_str(&text);
                // A configuration new to the page that differs from this one only in its
                // envelope goes right after it, to be read beside it.
                while let Some(j) = generated
                    .iter()
                    .position(|(p, _, f)| *f == fam && !on_earlier(p))
                {
                    body.push_str(&generated.remove(j).1);
                }
            }
            None => body.push_str(&carried(text)),
        }
    }
    for (_, text, _) in generated {
        body.push_str(&text);
    }
    if body.is_empty() {
        let _ = writeln!(s, "Nothing has been recorded in these records yet.");
    }
    s.push_str(&body);
    // Whole or not at all: the next page keeps its sections from this one.
    write_whole(path, s.as_bytes())
}

/// The start of the line that opens a configuration's section: its input size, backbone id
/// and, when it is not the default, its envelope (one configuration, one section, whatever
/// the backbone's sha).
fn section_prefix(rec: &RunRecord) -> String {
    let st = &rec.settings;
    let envelope = if st.has_default_envelope() {
        String::new()
    } else {
        format!(", envelope {}", st.envelope_words())
    };
    format!(
        "## {}x{}, backbone {}{envelope} (",
        st.width, st.height, rec.backbone_id
    )
}

/// A configuration's family: its input size and backbone (configurations of one family
/// differ in their envelope only).
fn family(rec: &RunRecord) -> String {
    super::family_key(&rec.settings, &rec.backbone_id)
}

/// The configuration sections of a page: (opening line, whole text of the section). What
/// comes before the first section (the page's own preamble) is not a section.
fn page_sections(text: &str) -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = Vec::new();
    for line in text.split_inclusive('\n') {
        if line.starts_with("## ") {
            out.push((line.trim_end().to_string(), String::new()));
        }
        if let Some((_, body)) = out.last_mut() {
            body.push_str(line);
        }
    }
    out
}

/// What a section kept from the page being replaced says of itself, under its opening line.
const CARRIED_NOTE: &str = "*Kept from the page this one replaced: the work folder it was \
     written from holds no record of this configuration, so the section stands as the \
     invocations listed in it wrote it, flown by the code versions named at its end. Write the \
     page to a new file (`--results`) to leave it out.*";

/// A section of the page being replaced, marked as kept (once).
fn carried(text: &str) -> String {
    if text.contains(CARRIED_NOTE) {
        return text.to_string();
    }
    let (opening, rest) = text.split_once('\n').unwrap_or((text, ""));
    let rest = rest.strip_prefix('\n').unwrap_or(rest);
    format!("{opening}\n\n{CARRIED_NOTE}\n\n{rest}")
}

/// A configuration's section of the page: its settings and cost, Table 1, Table 2, the
/// averages, the strict judge against the old one, the distributions, the flights and the
/// code that flew them.
fn section(
    s: &mut String,
    work: &Work,
    rec: &RunRecord,
    records: &[RunRecord],
    page_dir: &Path,
) -> Result<(), EvalError> {
    header(s, rec);
    let cells = cells_of(work, rec);
    table1(s, rec);
    table2(s, &cells);
    averages(s, &rec.settings, &cells);
    beside_default_envelope(s, work, rec, records, &cells);
    old_judge(s, &cells);
    // Distributions and flights.
    let img_rel = format!("img/results/{}", rec.key);
    let img_dir = page_dir.join(&img_rel);
    std::fs::create_dir_all(&img_dir).map_err(|source| EvalError::Io {
        path: img_dir.clone(),
        source,
    })?;
    distributions(s, rec, &cells, &img_rel, &img_dir)?;
    flights(s, work, rec, &cells, &img_rel, &img_dir);
    provenance(s, &cells);
    let _ = writeln!(s);
    Ok(())
}

/// The section's opening line, its command(s), settings and wall time.
fn header(s: &mut String, rec: &RunRecord) {
    let st = &rec.settings;
    let heads: Vec<String> = st.heads.iter().map(|h| h.to_string()).collect();
    let _ = writeln!(
        s,
        "{}`{}`)\n",
        section_prefix(rec),
        &rec.backbone_sha256.chars().take(12).collect::<String>()
    );
    let wall: f64 = rec.invocations.iter().map(|i| i.wall_s).sum();
    match rec.commands.as_slice() {
        [] => {
            let _ = writeln!(s, "Command: `{}`\n", rec.command);
        }
        [one] => {
            let _ = writeln!(s, "Command: `{one}`\n");
        }
        many => {
            let list: Vec<String> = many.iter().map(|c| format!("`{c}`")).collect();
            let _ = writeln!(
                s,
                "Commands (each flew a part of the routes or heads below; the settings are the \
                 same), oldest first: {}\n",
                list.join("; ")
            );
        }
    }
    // How each head's training frames are chosen, for the heads this configuration has.
    let mut sampling = Vec::new();
    if st.heads.contains(&HeadKind::Fcnn) {
        sampling.push(format!(
            "the FCNN on every {} frame(s) of each path",
            st.fcnn_frame_stride
        ));
    }
    if st.heads.iter().any(|h| *h != HeadKind::Fcnn) {
        sampling.push(format!(
            "the GRU heads on windows of every {} frame(s), one window ending at every {} \
             frame(s)",
            st.gru_frame_stride, st.gru_sample_stride
        ));
    }
    let _ = writeln!(
        s,
        "Settings, the same for every route: heads {}; {} envelope paths with waypoint jitter \
         ±{} m and heading jitter ±{} rad (seed {}); camera and backbone input {}x{}; {} epochs; \
         {}; one nominal start and {} random starts per route and head (seeds {}..{}).\n",
        heads.join(", "),
        st.aux_paths,
        st.position_jitter_m,
        st.heading_jitter_rad,
        st.collect_seed,
        st.width,
        st.height,
        st.epochs,
        sampling.join(", "),
        st.random_runs,
        st.start_seed,
        st.start_seed + st.random_runs as u64 - 1
    );
    let _ = writeln!(
        s,
        "Wall time on this machine (2 shared cores): {} over {} invocation(s) of `reproduce` for \
         this configuration (collection, features, training and flights; an invocation reuses what \
         is current).\n",
        minutes(wall),
        rec.invocations.len()
    );
}

/// Every evaluation of the configuration, with its report where it is current.
fn cells_of(work: &Work, rec: &RunRecord) -> Vec<Cell> {
    let st = &rec.settings;
    let mut cells = Vec::new();
    for r in &rec.routes {
        for &head in &st.heads {
            for random in [false, true] {
                let report = EvalReport::read(&work.report(&rec.key, &r.name, head, random)).ok();
                let runs = if random { st.random_runs } else { 1 };
                let stale = match &report {
                    None => Some("not flown".to_string()),
                    Some(rep) => stale_reason(
                        rep,
                        &rep.model_sha256,
                        &r.route_sha256,
                        runs,
                        random,
                        st.start_seed,
                    ),
                };
                cells.push(Cell {
                    route: r.name.clone(),
                    fresh: r.fresh,
                    head,
                    random,
                    report,
                    stale,
                });
            }
        }
    }
    cells
}

/// A cell's report, where it is current.
fn current(c: &Cell) -> Option<&EvalReport> {
    c.stale.is_none().then_some(c.report.as_ref()).flatten()
}

/// Table 1: the routes, ours beside the paper's; the routes not flown yet.
fn table1(s: &mut String, rec: &RunRecord) {
    let _ = writeln!(s, "### Table 1: routes\n");
    let _ = writeln!(
        s,
        "| route | world | images (ours) | images (paper) | distance m (ours / paper) | SAC rad (ours / paper) |"
    );
    let _ = writeln!(s, "|---|---|---:|---:|---|---|");
    for r in &rec.routes {
        let p = paper::table1(&r.name);
        let _ = writeln!(
            s,
            "| {}{} | {} | {} | {} | {:.2} / {} | {:.2} / {} |",
            r.name,
            if r.fresh { " (fresh)" } else { "" },
            r.world,
            r.images,
            p.map_or("-".into(), |t| t.2.to_string()),
            r.length_m,
            p.map_or("-".into(), |t| format!("{:.2}", t.3)),
            r.sac_rad,
            p.map_or("-".into(), |t| format!("{:.2}", t.4)),
        );
    }
    let pending = pending_routes(rec);
    if !pending.is_empty() {
        let _ = writeln!(
            s,
            "\n**Not flown yet with these settings:** {} (not reached by the invocations recorded \
             so far; `skylane reproduce` with these settings goes on from here). The tables below \
             cover only the routes above.",
            pending.join(", ")
        );
    }
}

/// Table 2: the closed-loop errors of every current evaluation.
fn table2(s: &mut String, cells: &[Cell]) {
    let _ = writeln!(
        s,
        "\n### Table 2: closed-loop errors (metres) of every flight\n"
    );
    let _ = writeln!(
        s,
        "| route | head | start | completed (95 % CI) | outcomes | MWMD all | MWMD completed | MWMD paper | MCTD all | MCTD completed | MCTD paper | MCTD p50 / p90 | oracle MWMD / MCTD | dead reckoning MWMD / MCTD |"
    );
    let _ = writeln!(
        s,
        "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---|---|---|"
    );
    for c in cells {
        let Some(r) = current(c) else { continue };
        let (pm, pc) = if c.fresh {
            (None, None)
        } else {
            paper::table2(&c.route, c.random, &c.head.to_string())
        };
        let base = |name: &str| {
            r.baseline(name).map_or("-".into(), |b| {
                let st = crate::report::SeriesStats::of(&b.per_run);
                format!("{} / {}", f2(st.mwmd_all_m), f2(st.mctd_all_m))
            })
        };
        // Recomputed from the flights, so the figures follow this build's statistics.
        let st = &crate::report::SeriesStats::of(&r.per_run);
        let _ = writeln!(
            s,
            "| {} | {}/{} ({}–{}) | {} | {} | {} | {} | {} | {} | {} | {} / {} | {} | {} |",
            c.label(),
            st.completed,
            st.runs,
            pct(st.completion_ci95[0]),
            pct(st.completion_ci95[1]),
            outcome_counts(&st.outcomes),
            f2(st.mwmd_all_m),
            f2(st.mwmd_m),
            f2(pm),
            f2(st.mctd_all_m),
            f2(st.mctd_m),
            f2(pc),
            f2(st.mctd_median_m),
            f2(st.mctd_p90_m),
            base("oracle"),
            base("dead-reckoning"),
        );
    }
}

/// The averages over the paper's routes, ours beside the paper's printed and recomputed.
fn averages(s: &mut String, st: &Settings, cells: &[Cell]) {
    let _ = writeln!(
        s,
        "\n### Averages over the paper's routes (all flights)\n\nOurs: the mean over routes of each route's all-flight mean. The paper's: its Table 2 \"Average\" row as printed, and beside it our recomputation, the mean of its per-route figures over the same routes where it reports one (its GRU-4 has none for path 4, whose flight drifted away); the two differ where the paper rounded. The printed average is shown only where we flew all of the paper's routes.\n"
    );
    let _ = writeln!(
        s,
        "| head | start | routes (ours / paper) | flights completed | MWMD ours | MWMD paper (printed) | MWMD paper (recomputed) | MCTD ours | MCTD paper (printed) | MCTD paper (recomputed) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---:|---:|---:|---:|---:|---:|");
    for &head in &st.heads {
        for random in [false, true] {
            let mut ours = (0.0, 0.0, 0usize);
            let mut theirs = (0.0, 0.0, 0usize);
            let (mut done, mut flights) = (0usize, 0usize);
            for c in cells
                .iter()
                .filter(|c| !c.fresh && c.head == head && c.random == random)
            {
                let Some(r) = current(c) else { continue };
                let st = crate::report::SeriesStats::of(&r.per_run);
                if let (Some(m), Some(t)) = (st.mwmd_all_m, st.mctd_all_m) {
                    ours = (ours.0 + m, ours.1 + t, ours.2 + 1);
                }
                done += st.completed;
                flights += st.runs;
                if let (Some(m), Some(t)) = paper::table2(&c.route, random, &head.to_string()) {
                    theirs = (theirs.0 + m, theirs.1 + t, theirs.2 + 1);
                }
            }
            if ours.2 == 0 {
                continue;
            }
            let avg = |t: (f64, f64, usize), i: usize| {
                (t.2 > 0).then(|| if i == 0 { t.0 } else { t.1 } / t.2 as f64)
            };
            // The printed average is over all of the paper's routes: shown only beside ours
            // over all of them too.
            let printed = paper::table2_average(random, &head.to_string())
                .filter(|_| ours.2 == paper::TABLE1.len());
            let _ = writeln!(
                s,
                "| {head} | {} | {} / {} | {done}/{flights} | {} | {} | {} | {} | {} | {} |",
                start_word(random),
                ours.2,
                theirs.2,
                f2(avg(ours, 0)),
                printed.map_or("-", |p| p.0),
                f2(avg(theirs, 0)),
                f2(avg(ours, 1)),
                printed.map_or("-", |p| p.1),
                f2(avg(theirs, 1)),
            );
        }
    }
}

/// For a configuration with another envelope than the default: every flown evaluation beside
/// the same route, head and start of the default envelope's configuration of its family (the
/// same input, backbone, seeds and starts), and the totals over the routes both flew.
fn beside_default_envelope(
    s: &mut String,
    work: &Work,
    rec: &RunRecord,
    records: &[RunRecord],
    cells: &[Cell],
) {
    if rec.settings.has_default_envelope() {
        return;
    }
    let Some(base) = records
        .iter()
        .find(|o| o.settings.has_default_envelope() && family(o) == family(rec))
    else {
        return;
    };
    let base_cells = cells_of(work, base);
    let (ours, theirs) = (
        rec.settings.envelope_words(),
        base.settings.envelope_words(),
    );
    let _ = writeln!(
        s,
        "\n### Beside the {theirs} envelope\n\nEach evaluation above beside the same route, head \
         and start flown by the configuration `{}` (the same input, backbone, seeds and starts; \
         only the envelope differs). All-flight means, metres; the last row adds up the flights \
         completed and takes the mean of the rows' MCTD.\n",
        base.key
    );
    let _ = writeln!(
        s,
        "| route | head | start | completed {ours} | completed {theirs} | MWMD {ours} | MWMD {theirs} | MCTD {ours} | MCTD {theirs} |"
    );
    let _ = writeln!(s, "|---|---|---|---:|---:|---:|---:|---:|---:|");
    // Totals over the rows both flew: flights completed, and MCTD summed for the mean.
    let mut total = [(0usize, 0usize, 0.0f64); 2];
    let mut rows = 0usize;
    for c in cells {
        let Some(r) = current(c) else { continue };
        let Some(o) = base_cells
            .iter()
            .find(|o| o.route == c.route && o.head == c.head && o.random == c.random)
            .and_then(current)
        else {
            continue;
        };
        let (x, y) = (
            crate::report::SeriesStats::of(&r.per_run),
            crate::report::SeriesStats::of(&o.per_run),
        );
        for (t, st) in total.iter_mut().zip([&x, &y]) {
            t.0 += st.completed;
            t.1 += st.runs;
            t.2 += st.mctd_all_m.unwrap_or(f64::NAN);
        }
        rows += 1;
        let _ = writeln!(
            s,
            "| {} | {}/{} | {}/{} | {} | {} | {} | {} |",
            c.label(),
            x.completed,
            x.runs,
            y.completed,
            y.runs,
            f2(x.mwmd_all_m),
            f2(y.mwmd_all_m),
            f2(x.mctd_all_m),
            f2(y.mctd_all_m),
        );
    }
    if rows > 0 {
        let mean = |t: (usize, usize, f64)| f2(Some(t.2 / rows as f64).filter(|m| m.is_finite()));
        let _ = writeln!(
            s,
            "| all {rows} rows | | | {}/{} | {}/{} | | | {} | {} |",
            total[0].0,
            total[0].1,
            total[1].0,
            total[1].1,
            mean(total[0]),
            mean(total[1]),
        );
    } else {
        let _ = writeln!(
            s,
            "\nNo evaluation of this configuration has its counterpart flown yet."
        );
    }
}

/// The failed flights the old, lenient judge would have called completed.
fn old_judge(s: &mut String, cells: &[Cell]) {
    let mut lenient_rows = Vec::new();
    let mut failed = 0usize;
    for c in cells {
        let Some(r) = current(c) else { continue };
        for run in r.per_run.iter().filter(|x| !x.completed) {
            failed += 1;
            if let Some(l) = &run.lenient {
                if l.completed {
                    lenient_rows.push(format!(
                        "{} {} {} run {}: {} (old judge: completed, MWMD {:.2} m)",
                        c.route,
                        c.head,
                        start_word(c.random),
                        run.run,
                        run.completion.describe(),
                        l.mwmd_m
                    ));
                }
            }
        }
    }
    let _ = writeln!(
        s,
        "\n### The strict judge against the old one\n\n{failed} model flight(s) failed the strict \
         judge. Each was flown again from the same start under the old, lenient judge (no \
         collisions; only the last waypoint within {:.0} m): {} of them it would have called \
         completed{}\n",
        skylane_core::params::GOAL_RADIUS_M,
        lenient_rows.len(),
        if lenient_rows.is_empty() { "." } else { ":" }
    );
    for row in &lenient_rows {
        let _ = writeln!(s, "- {row}");
    }
}

/// Box plots of every flight's MWMD and MCTD per route and head.
fn distributions(
    s: &mut String,
    rec: &RunRecord,
    cells: &[Cell],
    img_rel: &str,
    img_dir: &Path,
) -> Result<(), EvalError> {
    let _ = writeln!(
        s,
        "\n### Distributions: every flight of each head (nominal and random starts)\n"
    );
    for r in &rec.routes {
        let mut per_head: BTreeMap<String, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
        for c in cells.iter().filter(|c| c.route == r.name) {
            let Some(rep) = current(c) else { continue };
            let e = per_head.entry(c.head.to_string()).or_default();
            for run in &rep.per_run {
                e.0.push(run.mwmd_m);
                e.1.push(run.mctd_m);
            }
        }
        if per_head.is_empty() {
            continue;
        }
        let name = format!("box-{}.png", r.name);
        let mwmd = BoxPanel {
            title: "MWMD",
            groups: per_head
                .iter()
                .map(|(h, v)| BoxGroup {
                    label: h,
                    values: &v.0,
                })
                .collect(),
        };
        let mctd = BoxPanel {
            title: "MCTD (paper's)",
            groups: per_head
                .iter()
                .map(|(h, v)| BoxGroup {
                    label: h,
                    values: &v.1,
                })
                .collect(),
        };
        box_plot(
            &img_dir.join(&name),
            &format!("{} — every flight", r.name),
            &[mwmd, mctd],
            (900, 380),
        )?;
        let _ = writeln!(s, "![{} distributions]({img_rel}/{name})", r.name);
    }
    Ok(())
}

/// Every current evaluation's flights plot, copied beside the page.
fn flights(
    s: &mut String,
    work: &Work,
    rec: &RunRecord,
    cells: &[Cell],
    img_rel: &str,
    img_dir: &Path,
) {
    let _ = writeln!(
        s,
        "\n### Flights (Fig. 3 style: waypoints red, the model's flights blue, oracle green, dead reckoning grey)\n"
    );
    for c in cells {
        if current(c).is_none() {
            continue;
        }
        let plot = work.flights_plot(&rec.key, &c.route, c.head, c.random);
        let name = format!("{}-{}-{}.png", c.route, c.head, start_word(c.random));
        if std::fs::copy(&plot, img_dir.join(&name)).is_ok() {
            let _ = writeln!(s, "![{}]({img_rel}/{name})", name.trim_end_matches(".png"));
        }
    }
}

/// Every evaluation with the code that flew it, and why one is left out.
fn provenance(s: &mut String, cells: &[Cell]) {
    let _ = writeln!(s, "\n### Evaluations and the code that flew them\n");
    let _ = writeln!(
        s,
        "| route | head | start | flights | wall | git commit | flight code sha256 | status |"
    );
    let _ = writeln!(s, "|---|---|---|---:|---:|---|---|---|");
    for c in cells {
        let (flights, wall, commit, code) =
            c.report
                .as_ref()
                .map_or(("-".into(), "-".into(), "-".into(), "-".into()), |r| {
                    (
                        r.stats.runs.to_string(),
                        format!("{:.0} s", r.wall_s),
                        format!(
                            "`{}`",
                            r.code.git_commit.chars().take(16).collect::<String>()
                        ),
                        format!(
                            "`{}`",
                            r.code
                                .flight_code_sha256
                                .chars()
                                .take(12)
                                .collect::<String>()
                        ),
                    )
                });
        let _ = writeln!(
            s,
            "| {} | {} | {} | {flights} | {wall} | {commit} | {code} | {} |",
            c.route,
            c.head,
            start_word(c.random),
            c.stale
                .as_ref()
                .map_or("current".to_string(), |w| format!("left out: {w}")),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reproduce::{RouteRow, Settings};
    use skylane_core::WorldKind;

    #[test]
    fn routes_of_the_settings_without_a_row_are_pending() {
        let row = |name: &str| RouteRow {
            name: name.into(),
            world: WorldKind::Blocks,
            images: 1,
            length_m: 1.0,
            sac_rad: 0.0,
            fresh: false,
            route_sha256: "r".into(),
        };
        let dir = tempfile::tempdir().expect("tmp");
        let file = dir.path().join("a.toml");
        std::fs::write(
            &file,
            "name = \"my-route\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0, 0.0], [10.0, 0.0]]\n",
        )
        .expect("route file");
        let settings = Settings {
            routes: vec!["blocks-1".into(), file.display().to_string()],
            fresh_seeds: vec![7],
            ..Settings::default()
        };
        let mut rec = RunRecord {
            routes: vec![row("blocks-1")],
            ..record(settings)
        };
        assert_eq!(pending_routes(&rec), ["my-route", "fresh-blocks-7"]);
        rec.routes.push(row("my-route"));
        rec.routes.push(row("fresh-blocks-7"));
        assert!(pending_routes(&rec).is_empty());
    }

    /// A record of `settings` with nothing flown (backbone `b`, sha `s`).
    fn record(settings: Settings) -> RunRecord {
        RunRecord {
            key: "k".into(),
            settings,
            command: "c".into(),
            commands: Vec::new(),
            backbone_id: "b".into(),
            backbone_sha256: "s".into(),
            routes: Vec::new(),
            invocations: Vec::new(),
        }
    }

    #[test]
    fn another_envelope_opens_a_section_of_its_own() {
        let ours = section_prefix(&record(Settings::default()));
        assert_eq!(ours, "## 128x72, backbone b (");
        let paper = section_prefix(&record(Settings {
            position_jitter_m: 1.0,
            heading_jitter_rad: 0.1,
            ..Settings::default()
        }));
        assert_eq!(paper, "## 128x72, backbone b, envelope ±1 m / ±0.1 rad (");
        // Neither section is taken for the other when the page is rewritten.
        assert!(!paper.starts_with(&ours) && !ours.starts_with(&paper));
    }

    #[test]
    fn the_settings_line_names_only_the_heads_of_the_configuration() {
        let dir = tempfile::tempdir().expect("tmp");
        let work = Work::new(dir.path().join("work"), dir.path().join("records"));
        let record = |heads: Vec<HeadKind>| {
            record(Settings {
                heads,
                ..Settings::default()
            })
        };
        // The settings paragraph only: other text of the section may name any head.
        let text = |heads| {
            let mut s = String::new();
            section(&mut s, &work, &record(heads), &[], dir.path()).expect("section");
            s.lines()
                .find(|l| l.starts_with("Settings, the same for every route"))
                .map(str::to_owned)
                .expect("a settings line")
        };
        let fcnn = text(vec![HeadKind::Fcnn]);
        assert!(fcnn.contains("the FCNN on every"), "{fcnn}");
        assert!(!fcnn.contains("GRU"), "{fcnn}");
        let all = text(Settings::default().heads);
        assert!(
            all.contains("the FCNN on every") && all.contains("the GRU heads on windows"),
            "{all}"
        );
    }

    #[test]
    fn the_papers_envelope_goes_right_after_ours_and_is_compared_with_it() {
        let dir = tempfile::tempdir().expect("tmp");
        let work = Work::new(dir.path().join("work"), dir.path().join("records"));
        let empty = Settings {
            routes: Vec::new(),
            fresh_seeds: Vec::new(),
            ..Settings::default()
        };
        let ours = RunRecord {
            key: "128x72-b".into(),
            ..record(empty.clone())
        };
        let paper = RunRecord {
            key: "128x72-b-j1m0.1rad".into(),
            ..record(Settings {
                position_jitter_m: 1.0,
                heading_jitter_rad: 0.1,
                ..empty
            })
        };
        for r in [&ours, &paper] {
            crate::write_json(&work.run_record(&r.key), r).expect("record");
        }
        let page = dir.path().join("results.md");
        std::fs::write(
            &page,
            "# Results\n\n## 128x72, backbone b (`s`)\n\nours\n\n## 512x288, backbone other (`a`)\n\nkept\n",
        )
        .expect("old page");
        write(&work, &page).expect("write");
        let once = std::fs::read_to_string(&page).expect("page");
        let at = |p: &str| once.find(p).unwrap_or_else(|| panic!("{p} in {once}"));
        assert!(
            at("## 128x72, backbone b (") < at("## 128x72, backbone b, envelope ±1 m / ±0.1 rad (")
        );
        assert!(at("## 128x72, backbone b, envelope") < at("## 512x288, backbone other"));
        // Only the other envelope's section compares itself with ours.
        assert_eq!(
            once.matches("### Beside the ±2 m / ±0.3 rad envelope")
                .count(),
            1,
            "{once}"
        );
        // In place on the page the next time: written again, the same page.
        write(&work, &page).expect("write again");
        assert_eq!(std::fs::read_to_string(&page).expect("page"), once);
    }

    #[test]
    fn a_configuration_without_a_record_keeps_its_section_and_one_with_a_record_is_rewritten() {
        let dir = tempfile::tempdir().expect("tmp");
        let work = Work::new(dir.path().join("work"), dir.path().join("records"));
        let rec = RunRecord {
            key: "128x72-b".into(),
            ..record(Settings {
                width: 128,
                height: 72,
                routes: Vec::new(),
                fresh_seeds: Vec::new(),
                ..Settings::default()
            })
        };
        crate::write_json(&work.run_record(&rec.key), &rec).expect("record");
        let page = dir.path().join("results.md");
        std::fs::write(
            &page,
            "# Results\n\npreamble\n\n## 64x36, backbone other (`aaa`)\n\nold text A\n\n\
             ### Table\n\nrow A\n\n## 128x72, backbone b (`old`)\n\nold text B\n",
        )
        .expect("old page");
        write(&work, &page).expect("write");
        let once = std::fs::read_to_string(&page).expect("page");
        assert_eq!(once.matches("old text A").count(), 1, "{once}");
        assert_eq!(once.matches("row A").count(), 1, "{once}");
        assert_eq!(once.matches(CARRIED_NOTE).count(), 1, "{once}");
        assert!(!once.contains("old text B"), "{once}");
        assert!(!once.contains("preamble"), "{once}");
        let kept = once.find("## 64x36, backbone other").expect("kept section");
        let new = once
            .find("## 128x72, backbone b (`s`)")
            .expect("rewritten section");
        assert!(kept < new, "the kept section stays in its place: {once}");
        // Written again, the kept section is kept as it is: one note, no copy.
        write(&work, &page).expect("write again");
        assert_eq!(std::fs::read_to_string(&page).expect("page"), once);
    }
}
