//! `skylane fleet bench dashboard`: the live view at fleet scale. A stand-in fleet of N
//! drones publishes telemetry at R Hz to the telemetry service twice in one run:
//!
//! 1. the baseline: the service with the live view off (aggregation alone);
//! 2. the service with the dashboard and the Foxglove feed on and one page open in headless
//!    Chromium, which logs the page's own figures every second (frames drawn per second, the
//!    time from a sample's arrival at the service to the frame that drew it).
//!
//! It prints the service's CPU in both (and their ratio), the page's frame rate and latency,
//! against the targets: 1,000 drones within one core, the page drawing at 10 fps or more and
//! every update within a second.

use anyhow::{bail, Context, Result};
use nix::sys::signal::Signal;
use skylane_fleet::{Output, ProcessSpec, Supervisor};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Target: the service's CPU with the dashboard, in cores.
pub const TARGET_CORES: f64 = 1.0;
/// Target: the page's frames per second.
pub const TARGET_FPS: f64 = 10.0;
/// Target: sample → page, milliseconds.
pub const TARGET_LATENCY_MS: f64 = 1000.0;
/// Seconds of each phase not measured (start-up, the page's first snapshot).
pub const WARM_UP_S: f64 = 4.0;
/// What the page logs its figures after, on the browser's console.
const PAGE_TAG: &str = "skylane-bench ";

/// Settings of the benchmark.
#[derive(Debug, Clone)]
pub struct DashboardBench {
    /// Drones.
    pub drones: usize,
    /// Samples per second per drone.
    pub rate_hz: f64,
    /// Measured seconds per phase.
    pub seconds: f64,
    /// The Chromium binary.
    pub browser: PathBuf,
}

fn free_port() -> Result<String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(l.local_addr()?.to_string())
}

fn free_endpoint() -> Result<String> {
    Ok(format!("tcp/{}", free_port()?))
}

/// One phase's measurement of the service.
struct Phase {
    cpu_cores: f64,
    samples: u64,
    wall_s: f64,
}

/// The telemetry service, this executable's own (`skylane service telemetry serve`).
fn serve(exe: &Path, routes: &Path, ep: &str, live: Option<(&str, &str)>) -> ProcessSpec {
    let c = ProcessSpec::new("telemetry", exe)
        .args([
            "service",
            "telemetry",
            "serve",
            "--listen",
            ep,
            "--routes-dir",
        ])
        .arg(routes)
        .env("SKYLANE_LOG", "error")
        .stdout(Output::Null);
    match live {
        Some((http, fox)) => c.args(["--http", http, "--foxglove", fox]),
        None => c.args(["--http", "off", "--foxglove", "off"]),
    }
}

fn simulate(exe: &Path, b: &DashboardBench, routes: &Path, ep: &str) -> Command {
    let total = ((WARM_UP_S + b.seconds) * b.rate_hz).round() as u64;
    let mut c = Command::new(exe);
    c.args([
        "service",
        "telemetry",
        "simulate",
        "--route",
        "bench",
        "--prefix",
        "d",
        "--drones",
    ])
    .arg(b.drones.to_string())
    .args([
        "--rate-hz",
        &b.rate_hz.to_string(),
        "--end-seq",
        &total.to_string(),
    ])
    .args([
        "--wait-subscriber-ms",
        "15000",
        "--connect",
        ep,
        "--routes-dir",
    ])
    .arg(routes)
    .env("SKYLANE_LOG", "error")
    .stdin(Stdio::null())
    .stdout(Stdio::null());
    c
}

fn report_samples(ep: &str) -> Result<u64> {
    // Zenoh refuses Tokio's current-thread scheduler: one worker thread.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let s = crate::open_client(&skylane_zenoh::ZenohSettings::connecting_to(&[
            ep.to_string()
        ]))
        .await?;
        skylane_zenoh::wait_for_peers(&s, 1, Duration::from_secs(5)).await;
        let r = skylane_telemetry::service::query_report(&s, Duration::from_secs(20)).await?;
        let _ = s.close().await;
        Ok(r.map_or(0, |r| r.fleet.samples))
    })
}

/// Runs the fleet against one service; `during` runs once the warm-up is over and returns
/// when the measured window ends.
fn phase(
    b: &DashboardBench,
    routes: &Path,
    live: Option<(&str, &str)>,
    during: impl FnOnce(Instant) -> Result<()>,
) -> Result<Phase> {
    let ep = free_endpoint()?;
    let exe = skylane_fleet::local::exe()?;
    let mut kids = Supervisor::new();
    let tel = kids.start(serve(&exe, routes, &ep, live))?;
    let pid = kids.pid(tel).context("telemetry is not running")?;
    std::thread::sleep(Duration::from_millis(500));
    let mut sim = simulate(&exe, b, routes, &ep)
        .spawn()
        .context("start the stand-in fleet")?;
    let start = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(WARM_UP_S));
    let cpu0 = crate::procfs::cpu_seconds(Some(pid)).unwrap_or(0.0);
    let t0 = Instant::now();
    during(t0 + Duration::from_secs_f64(b.seconds))?;
    let left = Duration::from_secs_f64(b.seconds).saturating_sub(t0.elapsed());
    std::thread::sleep(left);
    let cpu = crate::procfs::cpu_seconds(Some(pid)).unwrap_or(0.0) - cpu0;
    let wall_s = t0.elapsed().as_secs_f64();
    let st = sim.wait().context("the stand-in fleet")?;
    if !st.success() {
        bail!("the stand-in fleet failed ({st})");
    }
    let samples = report_samples(&ep)?;
    tracing::debug!(total_s = start.elapsed().as_secs_f64(), "phase over");
    kids.stop_all_blocking(Signal::SIGTERM, Duration::from_secs(5));
    Ok(Phase {
        cpu_cores: cpu / wall_s.max(1e-9),
        samples,
        wall_s,
    })
}

/// The page's figures, one line a second.
#[derive(Debug, Default)]
struct PageFigures {
    fps: Vec<f64>,
    latency_p95: Vec<f64>,
    latency_max: f64,
    draw_ms: Vec<f64>,
    flights: u64,
}

/// Runs `skylane fleet bench dashboard`.
pub fn run(b: &DashboardBench) -> Result<()> {
    if b.drones == 0
        || !(b.rate_hz.is_finite() && b.rate_hz > 0.0)
        || !(b.seconds.is_finite() && b.seconds > 0.0)
    {
        bail!("--drones, --rate-hz and --seconds must be positive");
    }
    let tmp = std::env::temp_dir().join(format!("skylane-bench-dashboard-{}", std::process::id()));
    std::fs::create_dir_all(tmp.join("routes"))?;
    let routes = tmp.join("routes");
    std::fs::write(
        routes.join("bench.toml"),
        "name = \"bench\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0, 0.0], [0.0, 40.0], [30.0, 40.0], [30.0, 80.0]]\n",
    )?;
    println!(
        "{} stand-in drones x {} Hz = {:.0} samples/s, {} s measured per phase (after {WARM_UP_S} s of warm-up); the machine's other load counts too",
        b.drones,
        b.rate_hz,
        b.drones as f64 * b.rate_hz,
        b.seconds
    );
    let base = phase(b, &routes, None, |_| Ok(()))?;
    println!(
        "baseline, live view off:  telemetry CPU {:.0} % of a core over {:.1} s ({} samples aggregated)",
        100.0 * base.cpu_cores,
        base.wall_s,
        base.samples
    );
    let (http, fox) = (free_port()?, free_port()?);
    let mut page = PageFigures::default();
    let live = phase(b, &routes, Some((&http, &fox)), |end| {
        let profile = tmp.join("browser-profile");
        std::fs::create_dir_all(&profile)?;
        let mut chromium =
            skylane_fleet::browser::headless_chromium(&b.browser, &profile, 1400, 1000)
                .args(["--enable-logging=stderr", "--v=0"])
                .arg(format!("http://{http}/?bench"))
                .stderr(Stdio::piped())
                .spawn()
                .with_context(|| {
                    format!(
                        "start {} (deploy/setup.sh installs Debian's chromium)",
                        b.browser.display()
                    )
                })?;
        let err = chromium.stderr.take().context("chromium's stderr")?;
        let (tx, rx) = std::sync::mpsc::channel::<serde_json::Value>();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                if let Some(i) = line.find(PAGE_TAG) {
                    let rest = &line[i + PAGE_TAG.len()..];
                    // Chromium quotes the message: `"skylane-bench {...}", source: …`.
                    let json = rest.rsplit_once("\", source").map_or(rest, |(j, _)| j);
                    if let Ok(v) = serde_json::from_str::<serde_json::Value>(json) {
                        if tx.send(v).is_err() {
                            break;
                        }
                    }
                }
            }
        });
        // The page's first seconds load the snapshot: measured from the warm-up on.
        let skip_until = Instant::now() + Duration::from_secs_f64(WARM_UP_S);
        while Instant::now() < end {
            let Ok(v) = rx.recv_timeout(Duration::from_millis(200)) else {
                continue;
            };
            if Instant::now() < skip_until {
                continue;
            }
            page.fps.push(v["fps"].as_f64().unwrap_or(f64::NAN));
            page.latency_p95
                .push(v["latency_ms_p95"].as_f64().unwrap_or(f64::NAN));
            page.latency_max = page
                .latency_max
                .max(v["latency_ms_max"].as_f64().unwrap_or(0.0));
            page.draw_ms
                .push(v["draw_ms_mean"].as_f64().unwrap_or(f64::NAN));
            page.flights = v["flights"].as_u64().unwrap_or(0);
        }
        let _ = chromium.kill();
        let _ = chromium.wait();
        let _ = reader.join();
        Ok(())
    })?;
    println!(
        "dashboard + Foxglove feed on, one page open: telemetry CPU {:.0} % of a core over {:.1} s ({} samples aggregated); {:.2}x the baseline",
        100.0 * live.cpu_cores,
        live.wall_s,
        live.samples,
        live.cpu_cores / base.cpu_cores.max(1e-9)
    );
    if page.fps.is_empty() {
        bail!(
            "the page logged no figures: is {} a working Chromium?",
            b.browser.display()
        );
    }
    let fps = crate::median(&page.fps);
    let fps_min = page.fps.iter().copied().fold(f64::INFINITY, f64::min);
    let lat = crate::median(&page.latency_p95);
    println!(
        "page in headless Chromium ({} flights on the map): {:.0} fps median ({:.0} lowest second), draw {:.1} ms a frame; sample → page p95 {:.0} ms (median over {} s), worst {:.0} ms",
        page.flights,
        fps,
        fps_min,
        crate::median(&page.draw_ms),
        lat,
        page.fps.len(),
        page.latency_max
    );
    let verdict = |ok: bool| if ok { "met" } else { "MISSED" };
    println!(
        "targets: service within {TARGET_CORES} core: {} ({:.2} cores); page ≥ {TARGET_FPS} fps: {} ({fps:.0}); updates within {TARGET_LATENCY_MS:.0} ms: {} (p95 {lat:.0} ms, worst {:.0} ms)",
        verdict(live.cpu_cores <= TARGET_CORES),
        live.cpu_cores,
        verdict(fps_min >= TARGET_FPS),
        verdict(page.latency_max <= TARGET_LATENCY_MS),
        page.latency_max
    );
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}
