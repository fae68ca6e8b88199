//! `skylane demo`: one flight per drone of model A, watched live, then the fleet report.

use crate::ground::{query, Ground};
use crate::prepare::{self, Published, Trained};
use crate::{Progress, Settings};
use anyhow::{bail, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use nix::sys::signal::Signal;
use skylane_fleet::{Event, ProcId};
use skylane_telemetry::report::FleetReport;
use skylane_zenoh::defaults::OPERATOR_ID;
use std::path::Path;
use std::process::ExitStatus;
use std::time::{Duration, Instant};

/// How long the demo waits for the flights before stopping them.
const FLIGHT_LIMIT: Duration = Duration::from_secs(480);
/// Interval between two looks at the telemetry report while the drones fly.
const POLL: Duration = Duration::from_millis(500);
/// How long the demo waits after the flights for their last samples.
const SETTLE: Duration = Duration::from_secs(5);

/// Runs `skylane demo`: steps 1 to 4, then every drone flies once, then the report.
pub fn run(s: &Settings, progress: &dyn Progress) -> Result<()> {
    let started = Instant::now();
    let drones = s.drones()?;
    let t = prepare::train(s, progress)?;
    prepare::note_trained(&t, progress);
    let p = prepare::publish(s, &t, drones, progress)?;
    progress.step(
        5,
        &format!(
            "flying {drones} simulated drones: router, registry, telemetry and drones as processes, every link over mutual TLS through the router"
        ),
    );
    let t0 = Instant::now();
    let mut ground = Ground::start(&p.fleet, &t.dirs.certs, &t.dirs.work, p.live, progress)?;
    let flights_dir = t.dirs.work.join("flights");
    std::fs::create_dir_all(&flights_dir)?;
    let mut ids = Vec::new();
    for (i, d) in p.fleet.drones.iter().enumerate() {
        let log = flights_dir.join(format!("{}.mcap", d.id));
        ids.push((
            d.id.clone(),
            ground.start_drone(&p.fleet_file, &p.fleet, i, (s.width, s.height), &log)?,
        ));
    }
    progress.note(&format!(
        "  router {} (mutual TLS, access control), registry and telemetry behind it; logs in {}",
        p.fleet.zenoh.router,
        ground.logs.display()
    ));
    let watched = watch(&mut ground, &p, &t, &ids)?;
    let fly_s = t0.elapsed().as_secs_f64();
    note_exits(&ground, &ids, &watched.exits, progress);
    progress.step(6, "the fleet report");
    let Some(report) = &watched.report else {
        bail!(
            "the telemetry service did not answer; its saved state is in {}",
            p.fleet.telemetry.state_dir.display()
        );
    };
    print_report(report, &t, &p, &ground, &flights_dir, watched.stopped_early)?;
    print_times(&t, started, fly_s);
    print_access(s, &t, &p);
    keep_running(s, &mut ground);
    ground.stop();
    Ok(())
}

/// What watching the flights saw.
struct Watched {
    /// How each drone's process ended (`None`: stopped at the time limit).
    exits: Vec<Option<ExitStatus>>,
    /// The last report.
    report: Option<FleetReport>,
    /// Whether the time limit stopped the flights.
    stopped_early: bool,
}

/// One progress bar per drone, moved by the telemetry report.
struct Bars {
    multi: MultiProgress,
    bars: Vec<(String, ProgressBar)>,
}

impl Bars {
    fn new(p: &Published, t: &Trained) -> Bars {
        let multi = MultiProgress::new();
        let steps = (t.route.nominal_time_s() / skylane_core::params::TIME_STEP_S).ceil() as u64;
        let style =
            ProgressStyle::with_template("  {prefix:<8} [{bar:30}] {pos:>3}/{len} steps {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ");
        let bars = p
            .fleet
            .drones
            .iter()
            .map(|d| {
                let b = multi.add(ProgressBar::new(steps));
                b.set_style(style.clone());
                b.set_prefix(d.id.clone());
                b.set_message("waiting for its model");
                (d.id.clone(), b)
            })
            .collect();
        Bars { multi, bars }
    }

    fn update(&self, rep: &FleetReport) {
        for (id, b) in &self.bars {
            let Some(f) = rep.flights.iter().rev().find(|f| &f.drone_id == id) else {
                continue;
            };
            if f.samples > b.length().unwrap_or(0) {
                b.set_length(f.samples);
            }
            b.set_position(f.samples);
            let model = f
                .models
                .last()
                .map(|m| format!("model v{}", m.version.unwrap_or(0)))
                .unwrap_or_default();
            let state = match (f.state, &f.completion) {
                (s, Some(c)) if s.is_final() && c.is_final() => c.describe(),
                (s, _) => skylane_telemetry::report::state_word(s).to_string(),
            };
            let mctd = f.mctd_m.map_or("-".into(), |v| format!("{v:.2} m"));
            b.set_message(format!("{state}, {model}, MCTD {mctd}"));
        }
    }

    fn finish(&self) {
        for (_, b) in &self.bars {
            b.finish();
        }
    }
}

/// Waits for every drone's process to end (or the time limit), showing each flight's
/// progress, then for the flights' last samples.
fn watch(
    ground: &mut Ground,
    p: &Published,
    t: &Trained,
    ids: &[(String, ProcId)],
) -> Result<Watched> {
    let bars = Bars::new(p, t);
    let t0 = Instant::now();
    let mut exits: Vec<Option<ExitStatus>> = vec![None; ids.len()];
    let mut stopped_early = false;
    let mut last_query = Instant::now() - POLL;
    loop {
        for e in ground.sup.wait_events(Duration::from_millis(100)) {
            if let Event::Exited { id, status, .. } = e {
                if let Some(i) = ids.iter().position(|(_, d)| *d == id) {
                    exits[i] = Some(status);
                }
            }
        }
        if last_query.elapsed() >= POLL {
            last_query = Instant::now();
            if let Some(rep) = query(&ground.rt, &ground.session) {
                bars.update(&rep);
            }
        }
        if exits.iter().all(Option::is_some) {
            break;
        }
        if t0.elapsed() > FLIGHT_LIMIT {
            stopped_early = true;
            bars.multi
                .println("  the flights ran out of time: stopping the drones")?;
            let procs: Vec<ProcId> = ids.iter().map(|(_, d)| *d).collect();
            ground
                .sup
                .stop_ids_blocking(&procs, Signal::SIGTERM, Duration::from_secs(10));
            break;
        }
    }
    // The last samples are on their way: wait until every flight is done (or a moment).
    let settle = Instant::now();
    let mut report = None;
    while settle.elapsed() < SETTLE {
        if let Some(rep) = query(&ground.rt, &ground.session) {
            bars.update(&rep);
            let done = rep.flights.len() >= p.fleet.drones.len()
                && rep.flights.iter().all(|f| f.state.is_final());
            report = Some(rep);
            if done {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    bars.finish();
    Ok(Watched {
        exits,
        report,
        stopped_early,
    })
}

/// A line per drone whose process failed or was stopped.
fn note_exits(
    ground: &Ground,
    ids: &[(String, ProcId)],
    exits: &[Option<ExitStatus>],
    progress: &dyn Progress,
) {
    for ((id, _), st) in ids.iter().zip(exits) {
        match st {
            Some(s) if s.success() => {}
            Some(s) => progress.note(&format!(
                "  drone {id} exited with {s}: see {}",
                ground.logs.join(format!("{id}.log")).display()
            )),
            None => progress.note(&format!("  drone {id} was stopped")),
        }
    }
}

/// Prints the fleet report and writes it (JSON, Markdown, plots) into the work folder.
fn print_report(
    report: &FleetReport,
    t: &Trained,
    p: &Published,
    ground: &Ground,
    flights_dir: &Path,
    stopped_early: bool,
) -> Result<()> {
    print!("{}", report.to_text());
    let out = t.dirs.work.join("report");
    let w = skylane_telemetry::report::write_report(report, &out, &t.dirs.routes)?;
    let completed = report.fleet.completed;
    // Counted against the drones started: one that never reported is a flight that failed.
    let silent: Vec<&str> = p
        .fleet
        .drones
        .iter()
        .map(|d| d.id.as_str())
        .filter(|id| !report.flights.iter().any(|f| f.drone_id == *id))
        .collect();
    println!();
    let failures = report.fleet.failures();
    println!(
        "{completed} of {} flights completed the route{}{}.",
        p.fleet.drones.len(),
        if failures.is_empty() {
            String::new()
        } else {
            format!(" ({failures})")
        },
        if stopped_early {
            " (stopped at the time limit)"
        } else {
            ""
        }
    );
    if !silent.is_empty() {
        println!(
            "no telemetry at all from: {} (see the drone logs in {})",
            silent.join(", "),
            ground.logs.display()
        );
    }
    println!(
        "model: {} (registry version {}), trained on {} frames, validation loss {:.4} rad²",
        &p.body.artifact_sha256[..16.min(p.body.artifact_sha256.len())],
        p.body.version,
        t.report.frames,
        t.report.manifest.val_loss
    );
    println!("report: {} and {}", w.json.display(), w.markdown.display());
    for (r, plot) in &w.plots {
        println!(
            "plot of route {r} (waypoints red, flown paths blue): {}",
            plot.display()
        );
    }
    println!(
        "flight logs (MCAP, open in Foxglove Studio): {}",
        flights_dir.display()
    );
    Ok(())
}

/// The time line.
fn print_times(t: &Trained, started: Instant, fly_s: f64) {
    println!(
        "time: {:.0} s in all (collect {:.0} s, train {:.0} s, fly {:.0} s)",
        started.elapsed().as_secs_f64(),
        t.collect_s,
        t.train_s,
        fly_s,
    );
}

/// Where the router and the certificates are, and what stays up.
fn print_access(s: &Settings, t: &Trained, p: &Published) {
    let certs = &t.dirs.certs;
    let operator_dir = p
        .fleet
        .identities
        .operators
        .first()
        .map_or_else(|| certs.join(OPERATOR_ID), |o| certs.join(o));
    println!(
        "router: {} (mutual TLS; access control {}); certificates: {} (an operator's: {})",
        p.fleet.zenoh.router,
        p.fleet.zenoh.router_config.display(),
        certs.display(),
        operator_dir.display()
    );
    if s.keep_running > 0 {
        println!(
            "dashboard http://{}/ and Foxglove feed ws://{} stay up too",
            p.live.0, p.live.1
        );
        println!(
            "keeping the router and the ground services up {} s; try:\n  skylane fleet report --fleet {}\n  (or any Zenoh client over tls/ with a certificate of {}: the access control decides)",
            s.keep_running,
            p.fleet_file.display(),
            certs.display()
        );
    }
}

/// With `--keep-running S`: the ground stays up S seconds more.
fn keep_running(s: &Settings, ground: &mut Ground) {
    let until = Instant::now() + Duration::from_secs(s.keep_running);
    while Instant::now() < until {
        let _ = ground.sup.wait_events(
            until
                .saturating_duration_since(Instant::now())
                .min(Duration::from_secs(1)),
        );
    }
}
