//! `skylane fleet bench`: telemetry aggregation at fleet scale, the flight history under a
//! long soak, and the time from `publish` until N followers run the new version.

use crate::{open_client, runtime, SERVICE_WAIT};
use anyhow::{bail, Context, Result};
use clap::Subcommand;
use nix::sys::signal::Signal;
use skylane_fleet::{Output, ProcessSpec, Supervisor};
use skylane_telemetry::simulate::{sample, SimSpec};
use skylane_zenoh::{wait_for_peers, ZenohSettings};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// This executable running one of its services (`skylane service NAME ...`).
fn service(name: &str, exe: &Path) -> ProcessSpec {
    ProcessSpec::new(name, exe)
        .args(["service", name])
        .env("SKYLANE_LOG", "error")
}

/// Which benchmark.
#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Samples per second one telemetry process aggregates.
    Telemetry {
        /// Fleet sizes to try (drones), each at `rate_hz`.
        #[arg(long, value_delimiter = ',', default_values_t = vec![100usize, 300, 1000])]
        drones: Vec<usize>,
        /// Samples per second per drone.
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
        /// Seconds per fleet size.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// The live view at fleet scale: the service's CPU with and without the dashboard,
    /// and a page in headless Chromium (frame rate, sample-to-page latency).
    Dashboard {
        /// Drones.
        #[arg(long, default_value_t = 1000)]
        drones: usize,
        /// Samples per second per drone.
        #[arg(long, default_value_t = 10.0)]
        rate_hz: f64,
        /// Measured seconds per phase.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// The Chromium binary.
        #[arg(long, default_value = "chromium")]
        browser: std::path::PathBuf,
    },
    /// The flight history under a long soak, in this process (the aggregator and the
    /// database, no Zenoh): D drones fly F flights each, interleaved as in real time,
    /// checkpointed and written as the service does. Prints ingest samples/s per core,
    /// database bytes per flight, p99 time from a flight's last sample to its committed
    /// row, and RSS at start and end.
    Soak {
        /// Drones.
        #[arg(long, default_value_t = 1000)]
        drones: usize,
        /// Flights per drone.
        #[arg(long, default_value_t = 10)]
        flights: usize,
        /// Samples per flight (40: a 10 s flight at 4 Hz).
        #[arg(long, default_value_t = 40)]
        samples: u64,
        /// Samples per second per drone (the simulated clock: one checkpoint per
        /// simulated second).
        #[arg(long, default_value_t = 4.0)]
        rate_hz: f64,
        /// The database (default: an SQLite file in a temporary folder; or
        /// `postgres://...`).
        #[arg(long)]
        db: Option<String>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Time from `publish` until N followers run the new version.
    Rollout {
        /// Followers.
        #[arg(long, default_value_t = 20)]
        followers: usize,
        /// Head weights size, bytes.
        #[arg(long, default_value_t = 2_000_000)]
        weights_bytes: usize,
    },
}

/// Runs a benchmark.
pub fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Telemetry {
            drones,
            rate_hz,
            seconds,
        } => telemetry(&drones, rate_hz, seconds),
        BenchCmd::Dashboard {
            drones,
            rate_hz,
            seconds,
            browser,
        } => crate::dashboard::run(&crate::dashboard::DashboardBench {
            drones,
            rate_hz,
            seconds,
            browser,
        }),
        BenchCmd::Rollout {
            followers,
            weights_bytes,
        } => rollout(followers, weights_bytes),
        BenchCmd::Soak {
            drones,
            flights,
            samples,
            rate_hz,
            db,
            json,
        } => soak(drones, flights, samples, rate_hz, db.as_deref(), json),
    }
}

fn free_endpoint() -> Result<String> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(format!("tcp/127.0.0.1:{}", l.local_addr()?.port()))
}

/// CPU seconds (user + system) a process has used, from /proc.
fn bench_route(dir: &Path) -> Result<skylane_core::Route> {
    let routes = dir.join("routes");
    std::fs::create_dir_all(&routes)?;
    let text = "name = \"bench\"\nworld = { kind = \"blocks\", seed = 1 }\nwaypoints = [[0.0, 0.0], [0.0, 40.0], [30.0, 40.0], [30.0, 80.0]]\n";
    std::fs::write(routes.join("bench.toml"), text)?;
    Ok(skylane_core::Route::resolve("bench", &routes)?)
}

fn telemetry(sizes: &[usize], rate_hz: f64, seconds: f64) -> Result<()> {
    let tmp = tempfile_dir()?;
    let route = bench_route(&tmp)?;
    let routes_dir = tmp.join("routes");
    // Baseline: the aggregator alone (parse + metrics + gap tracking) in this process.
    let spec = SimSpec {
        drones: (1..=100).map(|i| format!("b-{i}")).collect(),
        route: route.clone(),
        flight_id: "f".into(),
        rate_hz,
        first_seq: 0,
        end_seq: 200,
        finish: false,
        model: None,
        wait_for_subscriber: None,
        lose: Vec::new(),
    };
    let mut payloads = Vec::new();
    for seq in 0..spec.end_seq {
        for d in &spec.drones {
            payloads.push((
                skylane_core::keys::telemetry(d),
                serde_json::to_vec(&sample(&spec, d, seq))?,
            ));
        }
    }
    let mut agg = skylane_telemetry::Aggregator::new(&routes_dir);
    let t0 = Instant::now();
    for (k, p) in &payloads {
        let _ = agg.ingest_bytes(k, p);
    }
    let base = payloads.len() as f64 / t0.elapsed().as_secs_f64();
    println!("baseline: aggregator alone (no Zenoh) ingests {base:.0} samples/s on one core ({} samples)", payloads.len());

    let exe = skylane_fleet::local::exe()?;
    for &n in sizes {
        let ep = free_endpoint()?;
        let state = tmp.join(format!("state-{n}"));
        let mut kids = Supervisor::new();
        let tel = kids.start(
            service("telemetry", &exe)
                .args(["serve", "--listen", &ep, "--routes-dir"])
                .arg(&routes_dir)
                .arg("--state-dir")
                .arg(&state)
                .args(["--http", "off", "--foxglove", "off"]),
        )?;
        let pid = kids.pid(tel).context("telemetry is not running")?;
        std::thread::sleep(Duration::from_millis(500));
        let end = (seconds * rate_hz).round() as u64;
        let cpu0 = crate::procfs::cpu_seconds(Some(pid)).unwrap_or(0.0);
        let t0 = Instant::now();
        let out = Command::new(&exe)
            .args([
                "service",
                "telemetry",
                "simulate",
                "--route",
                "bench",
                "--drones",
                &n.to_string(),
                "--prefix",
                "d",
                "--rate-hz",
                &rate_hz.to_string(),
                "--end-seq",
                &end.to_string(),
                "--wait-subscriber-ms",
                "10000",
                "--connect",
                &ep,
                "--routes-dir",
            ])
            .arg(&routes_dir)
            .env("SKYLANE_LOG", "error")
            .output()
            .context("simulate")?;
        if !out.status.success() {
            bail!("simulate failed: {}", String::from_utf8_lossy(&out.stderr));
        }
        let stats: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        std::thread::sleep(Duration::from_millis(500));
        let wall = t0.elapsed().as_secs_f64();
        let cpu = crate::procfs::cpu_seconds(Some(pid)).unwrap_or(0.0) - cpu0;
        let rep = runtime()?
            .block_on(async {
                let s =
                    open_client(&ZenohSettings::connecting_to(std::slice::from_ref(&ep))).await?;
                let r = if wait_for_peers(&s, 1, SERVICE_WAIT).await {
                    skylane_telemetry::service::query_report(&s, Duration::from_secs(10)).await?
                } else {
                    None
                };
                let _ = s.close().await;
                anyhow::Ok(r)
            })?
            .context("no report from the telemetry service")?;
        let published = stats["published"].as_u64().unwrap_or(0);
        let pub_s = stats["elapsed_s"].as_f64().unwrap_or(f64::NAN);
        let got = rep.fleet.samples;
        let offered = published as f64 / pub_s;
        println!(
            "{n:>5} drones x {rate_hz} Hz: published {published} in {pub_s:.2} s ({offered:.0}/s offered, {} late ticks), aggregated {got} ({:.1} %), missing {}, telemetry CPU {cpu:.2} s over {wall:.2} s = {:.0} % of a core -> {:.0} samples/s per core; vs baseline {:.2}x",
            stats["late_ticks"], 100.0 * got as f64 / published.max(1) as f64, rep.fleet.missing, 100.0 * cpu / wall,
            got as f64 / cpu.max(1e-9), (got as f64 / cpu.max(1e-9)) / base
        );
        kids.stop_all_blocking(Signal::SIGTERM, Duration::from_secs(5));
    }
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}

fn soak(
    drones: usize,
    flights: usize,
    samples: u64,
    rate_hz: f64,
    db: Option<&str>,
    json: bool,
) -> Result<()> {
    use skylane_telemetry::store::{DbSpec, Store};
    if drones == 0 || flights == 0 || samples == 0 || !(rate_hz.is_finite() && rate_hz > 0.0) {
        bail!("--drones, --flights, --samples and --rate-hz must be positive");
    }
    let tmp = tempfile_dir()?;
    let route = bench_route(&tmp)?;
    let routes_dir = tmp.join("routes");
    let spec = match db {
        Some(d) => DbSpec::parse(d),
        None => DbSpec::Sqlite(tmp.join("soak.sqlite")),
    };
    let mut store = Store::open(&spec, true).with_context(|| spec.describe())?;
    let ids: Vec<String> = (1..=drones).map(|i| format!("soak-{i}")).collect();
    let mut sim = SimSpec {
        drones: Vec::new(),
        route,
        flight_id: String::new(),
        rate_hz,
        first_seq: 0,
        end_seq: samples,
        finish: true,
        model: Some((1, "ab".repeat(32))),
        wait_for_subscriber: None,
        lose: Vec::new(),
    };
    let limits = skylane_telemetry::fair::RateLimits {
        flights_per_hour: 1e12,
        flight_burst: 1e9,
        ..Default::default()
    };
    let mut agg = skylane_telemetry::Aggregator::new(&routes_dir).with_limits(limits);
    let rss_start = crate::procfs::rss_kb();
    let pid = std::process::id();
    let cpu0 = crate::procfs::cpu_seconds(Some(pid)).unwrap_or(0.0);
    let t0 = Instant::now();
    let per_second = rate_hz.round().max(1.0) as u64;
    let mut last_sample: std::collections::HashMap<(String, String), Instant> = Default::default();
    let mut latencies: Vec<f64> = Vec::new();
    let mut ingested = 0u64;
    let mut rss_peak = rss_start;
    // Each drone flies its flights back to back; all drones in step, one simulated
    // second (rate_hz samples each) between two history rounds, as the service's
    // checkpoint interval of 1 s.
    for f in 0..flights {
        sim.flight_id = format!("f{f}");
        let mut seq = 0;
        while seq < samples {
            let end = (seq + per_second).min(samples);
            for s in seq..end {
                for d in &ids {
                    let body = serde_json::to_vec(&sample(&sim, d, s))?;
                    let _ = agg.ingest_bytes(&skylane_core::keys::telemetry(d), &body);
                    ingested += 1;
                    if s + 1 == samples {
                        last_sample.insert((d.clone(), sim.flight_id.clone()), Instant::now());
                    }
                }
            }
            seq = end;
            let due = agg.due(skylane_telemetry::service::unix_ms());
            store.write(
                "soak",
                &due.rows.iter().map(|(r, _)| r.clone()).collect::<Vec<_>>(),
                &due.checkpoints
                    .iter()
                    .map(|(c, _)| c.clone())
                    .collect::<Vec<_>>(),
            )?;
            let committed = Instant::now();
            for (r, _) in &due.rows {
                if let Some(t) = last_sample.remove(&(r.drone_id.clone(), r.flight_id.clone())) {
                    latencies.push(committed.duration_since(t).as_secs_f64());
                }
            }
            agg.mark_written(&due);
            agg.evict(skylane_telemetry::service::unix_ms() + 10_000, 0);
            rss_peak = rss_peak.max(crate::procfs::rss_kb());
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu = crate::procfs::cpu_seconds(Some(pid)).unwrap_or(0.0) - cpu0;
    let rss_end = crate::procfs::rss_kb();
    let st = store.storage()?;
    latencies.sort_by(f64::total_cmp);
    let p = |q: f64| crate::percentile(&latencies, q);
    let per_core = ingested as f64 / cpu.max(1e-9);
    let out = serde_json::json!({
        "engine": spec.engine(),
        "db": spec.describe(),
        "drones": drones,
        "flights_per_drone": flights,
        "samples_per_flight": samples,
        "samples": ingested,
        "flights_written": st.flights,
        "wall_s": wall,
        "cpu_s": cpu,
        "ingest_samples_per_s_per_core": per_core,
        "db_bytes": st.bytes,
        "db_bytes_per_flight": st.bytes as f64 / st.flights.max(1) as f64,
        "last_sample_to_committed_row_p50_s": p(0.5),
        "last_sample_to_committed_row_p99_s": p(0.99),
        "rss_start_kb": rss_start,
        "rss_peak_kb": rss_peak,
        "rss_end_kb": rss_end,
        "goal_samples_per_s": 40_000,
    });
    if json {
        println!("{out}");
    } else {
        println!(
            "{} ({}): {drones} drones x {flights} flights x {samples} samples = {ingested} samples in {cpu:.2} CPU s ({wall:.2} s wall): {per_core:.0} samples/s per core (goal 40000); {} rows, {:.0} bytes per flight; last sample -> committed row p50 {:.3} s, p99 {:.3} s; RSS {rss_start} kB -> peak {rss_peak} kB -> end {rss_end} kB",
            spec.engine(), spec.describe(), st.flights, st.bytes as f64 / st.flights.max(1) as f64, p(0.5), p(0.99)
        );
    }
    drop(store);
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}

fn tempfile_dir() -> Result<std::path::PathBuf> {
    let d = std::env::temp_dir().join(format!(
        "skylane-bench-{}-{}",
        std::process::id(),
        rand_suffix()
    ));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}

fn rand_suffix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn write_model(dir: &Path, route: &str, backbone: &str, weights: &[u8]) -> Result<()> {
    use skylane_core::wire::*;
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("head.safetensors"), weights)?;
    let m = ModelManifest {
        format_version: MODEL_MANIFEST_VERSION,
        route: route.into(),
        head: HeadKind::Fcnn,
        hidden: vec![64],
        dropout: 0.0,
        backbone: BackboneSpec {
            id: "bench".into(),
            sha256: backbone.into(),
            input_width: 224,
            input_height: 224,
            feature_grid: [1, 1],
            feature_dim: 512,
            normalisation: Normalisation {
                channel_order: "rgb".into(),
                scale: 255.0,
                mean: [0.0; 3],
                std: [1.0; 3],
            },
        },
        dataset_sha256: "00".repeat(32),
        weights_sha256: skylane_registry::archive::sha256_hex(weights),
        train_loss: 0.0,
        val_loss: 0.0,
        epochs: 0,
        frame_stride: 1,
        sample_stride: 1,
        created_unix_s: 0,
    };
    std::fs::write(
        dir.join(skylane_registry::store::MODEL_MANIFEST_FILE),
        serde_json::to_vec(&m)?,
    )?;
    Ok(())
}

fn rollout(n: usize, weights_bytes: usize) -> Result<()> {
    let tmp = tempfile_dir()?;
    let keys = tmp.join("keys");
    skylane_registry::signing::init_keys(
        &keys,
        &tmp.join("root"),
        skylane_registry::defaults::KEY_LIST_EXPIRY,
    )?;
    let sk = skylane_registry::signing::load_signer(&keys)?;
    let store = skylane_registry::Store::open(tmp.join("store"))?;
    let backbone = "ab".repeat(32);
    let ep = free_endpoint()?;
    let exe = skylane_fleet::local::exe()?;
    let mut kids = Supervisor::new();
    kids.start(
        service("registry", &exe)
            .args(["serve", "--listen", &ep, "--store"])
            .arg(store.root()),
    )?;
    let (tx, rx) = std::sync::mpsc::channel::<(usize, u64, Instant)>();
    for i in 0..n {
        let id = kids.start(
            service("registry", &exe)
                .args([
                    "follow",
                    "--route",
                    "bench",
                    "--backbone-sha256",
                    &backbone,
                    "--connect",
                    &ep,
                    "--public-key",
                ])
                .arg(&keys)
                .arg("--cache")
                .arg(tmp.join(format!("cache-{i}")))
                .stdout(Output::Pipe),
        )?;
        let out = kids.take_stdout(id).context("follower stdout")?;
        let tx = tx.clone();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<serde_json::Value>(&l) {
                    if v["event"] == "installed" {
                        let _ = tx.send((i, v["version"].as_u64().unwrap_or(0), Instant::now()));
                    }
                }
            }
        });
    }
    // Let every follower connect and subscribe.
    std::thread::sleep(Duration::from_secs(3));
    for round in 1..=3u64 {
        let m = tmp.join(format!("m{round}"));
        write_model(&m, "bench", &backbone, &vec![round as u8; weights_bytes])?;
        let t0 = Instant::now();
        let body = store.publish(
            "bench",
            &m,
            &sk,
            skylane_registry::defaults::CHUNK_SIZE,
            skylane_registry::defaults::MANIFEST_EXPIRY,
        )?;
        let t_store = t0.elapsed();
        runtime()?.block_on(async {
            let s = open_client(&ZenohSettings::connecting_to(std::slice::from_ref(&ep))).await?;
            wait_for_peers(&s, 1, SERVICE_WAIT).await;
            skylane_registry::service::request_rescan(&s, SERVICE_WAIT).await?;
            let _ = s.close().await;
            anyhow::Ok(())
        })?;
        let mut done = vec![None; n];
        let deadline = Instant::now() + Duration::from_secs(60);
        while done.iter().any(Option::is_none) && Instant::now() < deadline {
            if let Ok((i, v, at)) = rx.recv_timeout(Duration::from_millis(100)) {
                if v == body.version {
                    done[i] = Some(at.duration_since(t0));
                }
            }
        }
        let mut times: Vec<f64> = done.iter().flatten().map(|d| d.as_secs_f64()).collect();
        times.sort_by(f64::total_cmp);
        let all = times.len();
        let last = times.last().copied().unwrap_or(f64::NAN);
        let first = times.first().copied().unwrap_or(f64::NAN);
        println!(
            "round {round}: version {} ({} bytes, {} chunks): store+sign {:.1} ms; {all}/{n} followers installed; first {:.0} ms, median {:.0} ms, last {:.0} ms after publish started (last / store+sign = {:.1}x)",
            body.version, body.artifact_size, body.chunk_count(), t_store.as_secs_f64() * 1e3,
            first * 1e3, times.get(all / 2).copied().unwrap_or(f64::NAN) * 1e3, last * 1e3, last / t_store.as_secs_f64()
        );
    }
    kids.stop_all_blocking(Signal::SIGTERM, Duration::from_secs(5));
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}
