//! `skylane bench drone`: the frame hand-off controller -> inference -> controller
//! (iceoryx2 against Zenoh, event-driven and spinning), the camera thumbnail's cost, the
//! end-to-end step rate of a model against its backbone alone, and the command latency
//! over MAVLink.

use crate::step_profile::{RoundTimes, StepProfile, TimedCamera};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// `skylane bench drone`.
#[derive(Debug, clap::Args)]
pub struct DroneBench {
    /// Timed round trips per transport and waiting mode.
    #[arg(long, default_value_t = 2000)]
    pub iterations: usize,
    /// Untimed round trips first.
    #[arg(long, default_value_t = 200)]
    pub warmup: usize,
    /// Frame width, pixels.
    #[arg(long, default_value_t = skylane_core::params::IMAGE_WIDTH)]
    pub width: u32,
    /// Frame height, pixels.
    #[arg(long, default_value_t = skylane_core::params::IMAGE_HEIGHT)]
    pub height: u32,
    /// TCP port on 127.0.0.1 for the Zenoh loopback pair.
    #[arg(long, default_value_t = 17461)]
    pub zenoh_port: u16,
    /// A model artifact (repeatable, e.g. one per backbone: fp32 and int8): also measure
    /// its end-to-end step rate against its backbone alone (lock-step), and a flight in
    /// the real-time clock at the control rate (4 Hz): steps/s, failsafe steps, answers/s.
    #[arg(long)]
    pub model: Vec<PathBuf>,
    /// Steps of the real-time flight per model (at 0.25 s a step).
    #[arg(long, default_value_t = 40)]
    pub real_time_steps: u64,
    /// Route for the end-to-end step rate (its world is rendered).
    #[arg(long, default_value = "blocks-1")]
    pub route: String,
    /// Steps timed for the end-to-end rate (and frames for the backbone alone), split
    /// over --rounds.
    #[arg(long, default_value_t = 100)]
    pub steps: u64,
    /// Rounds that alternate the backbone alone and the end-to-end flight, so that a
    /// change of load on a shared machine falls on both; the ratio is the median round's.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..))]
    pub rounds: u64,
    /// Print the figures as one JSON object on stdout (the tables go to stderr); per
    /// model (`models`) the backbone's id and sha256, `lock_step` (`step_ms`,
    /// `backbone_ms`, `overhead_median`, and `profile_ms`: where the step goes, ms per step —
    /// `render`, `hand_offs`, `convert`, `backbone`, `head`, `answer_rest`, `controller_rest`,
    /// `step`, `backbone_alone`) and `real_time` (`step_hz`, `failsafe_steps`, `outcome`), each
    /// with the command latency, frame published -> command received
    /// (`command_latency_p50_ms`, `_p99_ms`, `_max_ms`, `_samples`).
    #[arg(long)]
    pub json: bool,
    /// Write the JSON object to this file too.
    #[arg(long, value_name = "FILE")]
    pub json_out: Option<PathBuf>,
    /// Measure the command latency over MAVLink instead: take off on this autopilot
    /// (e.g. `mavlink:tcp:127.0.0.1:5760`, a `skylane sim vehicle`; `mavlink:sim`: the
    /// bench starts its own `skylane sim vehicle` on 127.0.0.1 for --route and stops it at
    /// the end), then frame → (iceoryx2 echo as the model) → command →
    /// SET_POSITION_TARGET_LOCAL_NED on the wire, and setpoint → the vehicle's
    /// LOCAL_POSITION_NED showing it applied; p50/p99/max; then land.
    #[arg(long, value_name = "ENDPOINT")]
    pub autopilot: Option<String>,
    /// Timed commands over MAVLink (with --autopilot).
    #[arg(long, default_value_t = 200)]
    pub autopilot_iterations: usize,
}

/// A line of the bench's tables: stdout, or stderr when the JSON goes to stdout.
pub(crate) fn say(a: &DroneBench, line: String) {
    if a.json {
        eprintln!("{line}");
    } else {
        println!("{line}");
    }
}

/// Round-trip times, microseconds, sorted.
#[derive(Debug, Clone)]
struct Rtt(Vec<f64>);

impl Rtt {
    fn new(mut v: Vec<f64>) -> Self {
        v.sort_by(f64::total_cmp);
        Self(v)
    }
    fn q(&self, p: f64) -> f64 {
        crate::percentile(&self.0, p)
    }
    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "rtt_median_us": self.q(0.5), "rtt_p99_us": self.q(0.99),
            "one_way_median_us": self.q(0.5) / 2.0, "one_way_p99_us": self.q(0.99) / 2.0,
            "samples": self.0.len(),
        })
    }
}

/// iceoryx2 round trips: frame out (zero-copy loan), command back.
fn bench_iceoryx2(a: &DroneBench, spin: bool) -> Result<Rtt> {
    use skylane_shm::{
        ChannelConfig, CommandMsg, CommandReceiver, CommandSender, FrameHeader, FrameReceiver,
        FrameSender,
    };
    use std::time::Instant;
    let id = format!(
        "bench-{}-{}",
        std::process::id(),
        if spin { "spin" } else { "event" }
    );
    let len = a.width as usize * a.height as usize * 3;
    let cfg = ChannelConfig {
        max_frame_bytes: len,
        ..ChannelConfig::default()
    };
    let total = a.warmup + a.iterations;
    let ready = std::sync::Arc::new(std::sync::Barrier::new(2));
    let r2 = ready.clone();
    let id2 = id.clone();
    // The "inference" side: read the header and the pixels in place, answer.
    let echo = std::thread::spawn(move || -> Result<()> {
        let (node, _) = skylane_shm::open_node("bench-echo")?;
        let frames = FrameReceiver::for_drone(&node, &id2, &cfg)?;
        let cmds = CommandSender::for_drone(&node, &id2, &cfg)?;
        r2.wait();
        for _ in 0..total {
            let f = if spin {
                frames.spin(Duration::from_secs(10))?
            } else {
                frames.wait(&node, Duration::from_secs(10))?
            };
            let f = f.context("echo: no frame within 10 s")?;
            let h = *f.user_header();
            let px = f.payload();
            let touch = px.first().copied().unwrap_or(0) ^ px.last().copied().unwrap_or(0);
            drop(f);
            cmds.send(CommandMsg::from_command(
                &skylane_core::wire::YawCommand {
                    format_version: skylane_core::wire::YAW_COMMAND_VERSION,
                    frame_seq: h.seq,
                    yaw_rad: f64::from(touch),
                    model_sha256: String::new(),
                    compute_us: 0,
                },
                None,
            ))?;
        }
        Ok(())
    });
    let (node, _) = skylane_shm::open_node("bench-controller")?;
    let frames = FrameSender::for_drone(&node, &id, &cfg)?;
    let cmds = CommandReceiver::for_drone(&node, &id, &cfg)?;
    ready.wait();
    // Let the echo side connect before the first frame.
    std::thread::sleep(Duration::from_millis(100));
    let mut rtts = Vec::with_capacity(a.iterations);
    for i in 0..total {
        let mut t0 = Instant::now();
        let header = FrameHeader::rgb8(i as u64, 0.0, a.width, a.height);
        frames.send_with(header, len, |buf| {
            buf[0] = i as u8;
            // Timing starts when the frame is complete in the loan (what a render leaves).
            t0 = Instant::now();
            Ok::<(), std::convert::Infallible>(())
        })??;
        let c = if spin {
            cmds.spin(Duration::from_secs(10))?
        } else {
            cmds.wait(&node, Duration::from_secs(10))?
        };
        let c = c.context("no command within 10 s")?;
        let dt = t0.elapsed().as_secs_f64() * 1e6;
        if c.frame_seq != i as u64 {
            bail!("answer to frame {} for frame {i}", c.frame_seq);
        }
        if i >= a.warmup {
            rtts.push(dt);
        }
    }
    echo.join()
        .map_err(|_| anyhow::anyhow!("echo thread panicked"))??;
    Ok(Rtt::new(rtts))
}

/// Zenoh round trips on loopback TCP between two peer sessions: the same frame bytes out,
/// a command back.
fn bench_zenoh(a: &DroneBench, spin: bool) -> Result<Rtt> {
    use std::time::Instant;
    use zenoh::Wait;
    let ep = format!("tcp/127.0.0.1:{}", a.zenoh_port + u16::from(spin));
    let za = |e| anyhow::anyhow!("zenoh: {e}");
    let cfg_a = skylane_zenoh::ZenohSettings {
        listen: vec![ep.clone()],
        ..Default::default()
    }
    .build()?;
    let cfg_b = skylane_zenoh::ZenohSettings::connecting_to(std::slice::from_ref(&ep)).build()?;
    let sa = zenoh::open(cfg_a).wait().map_err(za)?;
    let sb = zenoh::open(cfg_b).wait().map_err(za)?;
    let kf = format!("skylane/bench/{}/frames", std::process::id());
    let kc = format!("skylane/bench/{}/commands", std::process::id());
    let cmd_pub = sb
        .declare_publisher(kc.clone())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(za)?;
    // The "inference" side answers in its subscriber callback.
    let _echo = sb
        .declare_subscriber(kf.clone())
        .callback(move |s| {
            let px = s.payload().to_bytes();
            let seq = px
                .get(..8)
                .map_or(0, |b| u64::from_le_bytes(b.try_into().unwrap_or([0; 8])));
            let _ = cmd_pub.put(seq.to_le_bytes().to_vec()).wait();
        })
        .wait()
        .map_err(za)?;
    let answers = sa.declare_subscriber(kc).wait().map_err(za)?;
    let frame_pub = sa
        .declare_publisher(kf)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(za)?;
    let deadline = Instant::now() + Duration::from_secs(10);
    while !frame_pub.matching_status().wait().map_err(za)?.matching() {
        if Instant::now() > deadline {
            bail!("zenoh peers did not connect on {ep}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let len = a.width as usize * a.height as usize * 3;
    let frame = vec![7u8; len];
    let mut rtts = Vec::with_capacity(a.iterations);
    for i in 0..a.warmup + a.iterations {
        // The frame as a render leaves it, in a buffer Zenoh takes by value (no copy in put).
        let mut buf = frame.clone();
        buf[..8].copy_from_slice(&(i as u64).to_le_bytes());
        // Timing starts, as for iceoryx2, when the frame is complete in the buffer that goes
        // out: the clone above is the render's work, not the hand-off's.
        let t0 = Instant::now();
        frame_pub.put(buf).wait().map_err(za)?;
        let got = if spin {
            loop {
                if let Some(s) = answers.try_recv().map_err(za)? {
                    break s;
                }
                if Instant::now() > t0 + Duration::from_secs(10) {
                    bail!("no zenoh answer within 10 s");
                }
                std::hint::spin_loop();
            }
        } else {
            answers
                .recv_timeout(Duration::from_secs(10))
                .map_err(za)?
                .context("no zenoh answer within 10 s")?
        };
        let dt = t0.elapsed().as_secs_f64() * 1e6;
        let seq = got.payload().to_bytes().get(..8).map_or(u64::MAX, |b| {
            u64::from_le_bytes(b.try_into().unwrap_or([0xff; 8]))
        });
        if seq != i as u64 {
            bail!("zenoh answer to frame {seq} for frame {i}");
        }
        if i >= a.warmup {
            rtts.push(dt);
        }
    }
    let _ = sb.close().wait();
    let _ = sa.close().wait();
    Ok(Rtt::new(rtts))
}

/// Runs `skylane bench drone`.
pub fn run(a: DroneBench) -> Result<()> {
    if let Some(ep) = a.autopilot.clone() {
        let out = crate::mavlink::bench(&a, &ep)?;
        if a.json {
            println!("{out}");
        }
        if let Some(p) = &a.json_out {
            std::fs::write(p, serde_json::to_vec_pretty(&out)?)
                .with_context(|| format!("writing {}", p.display()))?;
        }
        return Ok(());
    }
    say(&a, format!(
        "frame hand-off controller -> inference -> controller, {}x{} RGB ({} bytes), {} round trips each (+{} warm-up)",
        a.width,
        a.height,
        a.width as usize * a.height as usize * 3,
        a.iterations,
        a.warmup
    ));
    let ice_ev = bench_iceoryx2(&a, false).context("iceoryx2, event-driven")?;
    let ice_sp = bench_iceoryx2(&a, true).context("iceoryx2, spinning")?;
    let z_ev = bench_zenoh(&a, false).context("zenoh, event-driven")?;
    let z_sp = bench_zenoh(&a, true).context("zenoh, spinning")?;
    say(
        &a,
        format!(
            "{:<28} {:>12} {:>12} {:>14} {:>14}",
            "transport / waiting", "rtt med µs", "rtt p99 µs", "one-way med µs", "one-way p99 µs"
        ),
    );
    for (name, r) in [
        ("iceoryx2 event-driven", &ice_ev),
        ("iceoryx2 spinning", &ice_sp),
        ("zenoh loopback event-driven", &z_ev),
        ("zenoh loopback spinning", &z_sp),
    ] {
        say(
            &a,
            format!(
                "{name:<28} {:>12.1} {:>12.1} {:>14.2} {:>14.2}",
                r.q(0.5),
                r.q(0.99),
                r.q(0.5) / 2.0,
                r.q(0.99) / 2.0
            ),
        );
    }
    let ratio_p99 = z_ev.q(0.99) / ice_ev.q(0.99);
    let ratio_med = z_ev.q(0.5) / ice_ev.q(0.5);
    say(&a, format!(
        "event-driven: zenoh / iceoryx2 = {ratio_med:.1}x at the median, {ratio_p99:.1}x at p99 (target >= 10x at p99)"
    ));
    let (encode_ms, copy_us) = thumbnail_cost(a.width, a.height)?;
    let step_ms = skylane_core::params::TIME_STEP_S * 1e3;
    let hz = skylane_controller::thumbnail::DEFAULT_THUMBNAIL_HZ;
    say(&a, format!(
        "camera thumbnail ({}x{} -> {} px wide JPEG): encoded on its own thread in {encode_ms:.2} ms (median), {:.2} % of a core at {hz} Hz; on the control loop only a copy of the frame, {copy_us:.1} µs = {:.3} % of a {step_ms:.0} ms step ({:.1}x the iceoryx2 hand-off's median one-way)",
        a.width,
        a.height,
        skylane_controller::thumbnail::DEFAULT_THUMBNAIL_WIDTH,
        encode_ms * hz / 10.0,
        100.0 * copy_us / (step_ms * 1e3),
        copy_us / (ice_ev.q(0.5) / 2.0)
    ));
    let mut out = serde_json::json!({
        "thumbnail_encode_ms": encode_ms, "thumbnail_copy_us": copy_us,
        "width": a.width, "height": a.height, "iterations": a.iterations,
        "iceoryx2_event": ice_ev.json(), "iceoryx2_spin": ice_sp.json(),
        "zenoh_event": z_ev.json(), "zenoh_spin": z_sp.json(),
        "zenoh_over_iceoryx2_event_p99": ratio_p99,
        "zenoh_over_iceoryx2_event_median": ratio_med,
    });
    let mut per_model = Vec::new();
    for model in &a.model {
        per_model.push(
            step_rate(&a, model)
                .with_context(|| format!("end-to-end step rate of {}", model.display()))?,
        );
    }
    out["models"] = serde_json::Value::Array(per_model);
    if a.json {
        println!("{out}");
    }
    if let Some(p) = &a.json_out {
        std::fs::write(p, serde_json::to_vec_pretty(&out)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// The camera thumbnail's cost: (median encode time in ms on the thumbnail thread, median
/// time of the frame copy the control loop makes in µs), over a rendered-like frame.
fn thumbnail_cost(width: u32, height: u32) -> Result<(f64, f64)> {
    const ROUNDS: usize = 31;
    let rgb: Vec<u8> = (0..width as usize * height as usize * 3)
        .map(|i| ((i * 7919) % 251) as u8)
        .collect();
    let (mut enc, mut copy) = (Vec::new(), Vec::new());
    for _ in 0..ROUNDS {
        let t = std::time::Instant::now();
        let c = std::hint::black_box(rgb.to_vec());
        copy.push(t.elapsed().as_secs_f64() * 1e6);
        let t = std::time::Instant::now();
        skylane_controller::thumbnail::encode(
            &c,
            width,
            height,
            skylane_controller::thumbnail::DEFAULT_THUMBNAIL_WIDTH,
        )?;
        enc.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    Ok((med(&mut enc), med(&mut copy)))
}

/// The backbone alone on frames rendered beforehand: the step rate's baseline.
struct Baseline {
    backbone: std::sync::Arc<skylane_models::backbone::Backbone>,
    frames: Vec<image::RgbImage>,
}

impl Baseline {
    /// Frames rendered along the first steps straight on from the route's nominal start.
    const FRAMES: usize = 8;

    /// Renders the frames with `cam` in `world`.
    fn render(
        a: &DroneBench,
        route: &skylane_core::Route,
        world: &skylane_sim::World,
        cam: &mut skylane_flight::SimCamera,
        backbone: std::sync::Arc<skylane_models::backbone::Backbone>,
    ) -> Result<Self> {
        use skylane_flight::{Camera, Motion, SimFlight, Start};
        let mut motion = SimFlight::new(route, world, Start::Nominal)?;
        let mut frames = Vec::new();
        for _ in 0..Self::FRAMES {
            let mut buf = vec![0u8; cam.frame_len()];
            let p = motion.pose();
            cam.capture(&p, &mut buf)?;
            frames.push(image::RgbImage::from_raw(a.width, a.height, buf).context("frame")?);
            let dt = motion.time_step_s();
            motion.step(0.0, dt)?;
        }
        Ok(Self { backbone, frames })
    }

    /// Mean seconds per frame of the backbone over `n` frames (the rendered ones in turn).
    fn seconds_per_frame(&self, n: u64) -> Result<f64> {
        let t0 = std::time::Instant::now();
        for i in 0..n {
            self.backbone
                .features(&self.frames[i as usize % self.frames.len()])?;
        }
        Ok(t0.elapsed().as_secs_f64() / n.max(1) as f64)
    }
}

/// The inference service on its own thread, as on the drone, until `stop`; `stats` follows
/// its counters (answers, and where their time went).
struct InferenceThread {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    stats: std::sync::Arc<std::sync::Mutex<skylane_inference::ServiceStats>>,
    handle: std::thread::JoinHandle<Result<()>>,
}

impl InferenceThread {
    fn spawn(
        id: String,
        model: std::sync::Arc<skylane_models::Model>,
        frame: (u32, u32),
        channels: skylane_shm::ChannelConfig,
    ) -> Self {
        use std::sync::atomic::{AtomicBool, Ordering};
        use std::sync::{Arc, Mutex};
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(skylane_inference::ServiceStats::default()));
        let (stop2, stats2) = (stop.clone(), stats.clone());
        let handle = std::thread::spawn(move || -> Result<()> {
            let fm = Box::new(skylane_inference::model::ArtifactModel::new(model, frame));
            let mut svc = skylane_inference::InferenceService::new(&id, fm, &channels)?;
            while !stop2.load(Ordering::Relaxed) {
                if svc.serve_one(Duration::from_millis(200))? {
                    if let Ok(mut s) = stats2.lock() {
                        *s = svc.stats();
                    }
                }
            }
            Ok(())
        });
        Self {
            stop,
            stats,
            handle,
        }
    }

    /// The service's counters so far (after its last answer).
    fn stats(&self) -> skylane_inference::ServiceStats {
        self.stats.lock().map(|s| *s).unwrap_or_default()
    }

    /// Answers so far.
    fn answered(&self) -> u64 {
        self.stats().answered
    }

    /// Stops the service and waits for its thread.
    fn stop(self) -> Result<()> {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.handle
            .join()
            .map_err(|_| anyhow::anyhow!("inference thread panicked"))?
    }
}

/// Per lock-step round: (backbone seconds per frame, end-to-end seconds per step).
type Rounds = Vec<(f64, f64)>;

/// The lock-step rounds: the backbone alone for a round's steps, then a flight of as many
/// steps (`timed`); per round (backbone s/frame, end-to-end s/step), and every round's
/// times summed (render, command latency, the inference's answers) for the step's profile.
fn lock_step_rounds(
    rounds: u64,
    timed: &skylane_controller::ControllerConfig,
    cam: &mut skylane_flight::SimCamera,
    ch: &skylane_controller::Channels<'_>,
    inf: &InferenceThread,
    base: &Baseline,
    world: &skylane_sim::World,
) -> Result<(Rounds, RoundTimes)> {
    use skylane_flight::{SimFlight, Start};
    let per_round = timed.max_steps.unwrap_or(1);
    let mut out = Vec::new();
    let mut times = RoundTimes::default();
    for _ in 0..rounds {
        let bb = base.seconds_per_frame(per_round)?;
        let mut motion = SimFlight::new(&timed.route, world, Start::Nominal)?;
        let mut timed_cam = TimedCamera::new(cam);
        let before = inf.stats();
        let t0 = std::time::Instant::now();
        let s =
            skylane_controller::fly(timed, &mut timed_cam, &mut motion, ch, Default::default())?;
        let flight_s = t0.elapsed().as_secs_f64();
        if s.failsafe_steps > 0 {
            bail!(
                "{} of {} timed steps were failsafe (no answer within {:?}): the figure would not be the step rate",
                s.failsafe_steps,
                s.flight.steps,
                timed.failsafe.command_timeout
            );
        }
        // The last answer's counters are in once its command is back (they are stored
        // right after the send): wait briefly for the service's copy to catch up.
        let after = settled_stats(inf, before.answered + s.flight.steps);
        times.add(&RoundTimes {
            steps: s.flight.steps,
            flight_s,
            render_s: timed_cam.capture_s,
            latency_us: s.command_latency_us.clone(),
            answer: after.time.since(&before.time),
            answered: after.answered - before.answered,
        });
        out.push((bb, flight_s / s.flight.steps.max(1) as f64));
    }
    Ok((out, times))
}

/// The service's counters once it has `answered` answers (or after 1 s, as they are).
fn settled_stats(inf: &InferenceThread, answered: u64) -> skylane_inference::ServiceStats {
    let deadline = std::time::Instant::now() + Duration::from_secs(1);
    loop {
        let s = inf.stats();
        if s.answered >= answered || std::time::Instant::now() > deadline {
            return s;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// What [`step_rate`] measured, for [`step_report`].
struct StepMeasured {
    /// Per lock-step round: (backbone s/frame, end-to-end s/step).
    rounds: Rounds,
    per_round: u64,
    /// The lock-step rounds' times, summed (their command latencies included).
    lock_times: RoundTimes,
    /// The real-time flight, its wall seconds and the answers during it.
    rt: skylane_controller::FlightSummary,
    rt_s: f64,
    rt_answered: u64,
    /// The real-time clock's step, seconds.
    step_s: f64,
}

/// End-to-end step rate of one drone (render + hand-offs + backbone + head, lock-step,
/// inference on its own thread over the real iceoryx2 services) against the backbone
/// alone on the same frames.
fn step_rate(a: &DroneBench, model_dir: &Path) -> Result<serde_json::Value> {
    use skylane_controller::{ClockMode, ControllerConfig, FailsafeConfig};
    use skylane_flight::{SimCamera, SimFlight, Start};
    use std::sync::Arc;
    use std::time::Instant;
    let route = skylane_core::Route::resolve(&a.route, &skylane_core::default_routes_dir())
        .with_context(|| format!("route {}", a.route))?;
    let frame = (a.width, a.height);
    let model = Arc::new(skylane_models::Model::load(model_dir).context("loading the model")?);

    // Baseline: the backbone alone, on frames rendered beforehand.
    let world = skylane_sim::World::generate(&route)?;
    let mut cam = SimCamera::new(&world, a.width, a.height)?;
    let base = Baseline::render(a, &route, &world, &mut cam, model.backbone().clone())?;
    let warm_s = base.seconds_per_frame(3)?;
    let per_round = (a.steps / a.rounds).max(1);
    // Lock-step waits for every answer: the failsafe timeout must not cut even a very slow
    // backbone short, or the figure would count hover steps.
    let failsafe = FailsafeConfig {
        command_timeout: ClockMode::LockStep
            .default_command_timeout()
            .max(Duration::from_secs_f64(warm_s * 20.0 + 1.0)),
        ..FailsafeConfig::default()
    };

    // End to end: controller loop + inference service, as on the drone.
    let id = format!("bench-e2e-{}", std::process::id());
    let channels = skylane_shm::ChannelConfig {
        max_frame_bytes: a.width as usize * a.height as usize * 3,
        ..skylane_shm::ChannelConfig::default()
    };
    let inf = InferenceThread::spawn(id.clone(), model.clone(), frame, channels);
    let (node, _) = skylane_shm::open_node("bench-e2e-controller")?;
    let fs = skylane_shm::FrameSender::for_drone(&node, &id, &channels)?;
    let cr = skylane_shm::CommandReceiver::for_drone(&node, &id, &channels)?;
    let mut motion = SimFlight::new(&route, &world, Start::Nominal)?;
    let cfg = ControllerConfig {
        drone_id: id.clone(),
        flight_id: "bench".into(),
        route: route.clone(),
        clock: ClockMode::LockStep,
        time_step_s: motion.time_step_s(),
        failsafe,
        max_steps: Some(3),
    };
    let ch = skylane_controller::Channels {
        node: &node,
        frames: &fs,
        commands: &cr,
    };
    // Warm-up flight (inference connects, sessions warm), then the timed one.
    skylane_controller::fly(&cfg, &mut cam, &mut motion, &ch, Default::default())?;
    let timed = ControllerConfig {
        max_steps: Some(per_round),
        ..cfg
    };
    // Rounds: the backbone alone on the pre-rendered frames, then a flight of as many steps.
    let (rounds, lock_times) =
        lock_step_rounds(a.rounds, &timed, &mut cam, &ch, &inf, &base, &world)?;
    // The real-time clock: one step per 0.25 s of wall time whatever the inference does;
    // the newest answer steers, none for the timeout is a failsafe step.
    let rt_cfg = ControllerConfig {
        clock: ClockMode::RealTime,
        failsafe: FailsafeConfig::default(),
        max_steps: Some(a.real_time_steps.max(1)),
        flight_id: "bench-real-time".into(),
        ..timed.clone()
    };
    let mut motion = SimFlight::new(&route, &world, Start::Nominal)?;
    let before = inf.answered();
    let t0 = Instant::now();
    let rt = skylane_controller::fly(&rt_cfg, &mut cam, &mut motion, &ch, Default::default())?;
    let rt_s = t0.elapsed().as_secs_f64();
    let rt_answered = inf.answered().saturating_sub(before);
    inf.stop()?;
    let m = StepMeasured {
        rounds,
        per_round,
        lock_times,
        rt,
        rt_s,
        rt_answered,
        step_s: rt_cfg.time_step_s,
    };
    Ok(step_report(a, model_dir, &model, &m))
}

/// Prints the step rate's two lines and returns its JSON object.
fn step_report(
    a: &DroneBench,
    model_dir: &Path,
    model: &skylane_models::Model,
    m: &StepMeasured,
) -> serde_json::Value {
    let (rounds, per_round, rt) = (&m.rounds, m.per_round, &m.rt);
    let (rt_s, rt_answered, step_s) = (m.rt_s, m.rt_answered, m.step_s);
    let n = rounds.len() as f64;
    let backbone_s = rounds.iter().map(|r| r.0).sum::<f64>() / n;
    let e2e_s = rounds.iter().map(|r| r.1).sum::<f64>() / n;
    let mut ratios: Vec<f64> = rounds.iter().map(|(b, e)| e / b - 1.0).collect();
    ratios.sort_by(f64::total_cmp);
    let overhead = ratios[ratios.len() / 2];
    let lock_latency = crate::Spread::of(&m.lock_times.latency_us).scaled(1e-3);
    let profile = StepProfile::of(&m.lock_times, backbone_s * 1e3);
    let rt_latency = crate::Spread::of(&rt.command_latency_us).scaled(1e-3);
    say(a, format!(
        "end to end ({} rounds x {per_round} steps, {}x{}): {:.2} steps/s ({:.1} ms/step); backbone alone {:.2} frames/s ({:.1} ms); overhead {:+.1} % median round (rounds {}) (target <= 5 %); {}",
        rounds.len(),
        a.width,
        a.height,
        1.0 / e2e_s,
        e2e_s * 1e3,
        1.0 / backbone_s,
        backbone_s * 1e3,
        overhead * 100.0,
        ratios
            .iter()
            .map(|r| format!("{:+.1}", r * 100.0))
            .collect::<Vec<_>>()
            .join(" "),
        latency_text(&lock_latency)
    ));
    match &profile {
        Some(p) => p.lines().into_iter().for_each(|l| say(a, l)),
        None => say(
            a,
            "  (no profile of the step: the model reports no split)".into(),
        ),
    }
    let steps = rt.flight.steps.max(1);
    let step_hz = steps as f64 / rt_s;
    let answer_hz = rt_answered as f64 / rt_s;
    let bspec = &model.manifest().backbone;
    say(a, format!(
        "real time ({} steps at {:.0} ms, {} backbone {} ({}), {} head): {step_hz:.2} steps/s, {} failsafe steps, {} answers ({answer_hz:.2}/s); {}; the backbone alone takes {:.0} ms of the {:.0} ms step ({:.2}x margin){}",
        steps,
        step_s * 1e3,
        bspec.id,
        &bspec.sha256[..12],
        format_args!("{}x{}", bspec.input_width, bspec.input_height),
        model.manifest().head,
        rt.failsafe_steps,
        rt_answered,
        latency_text(&rt_latency),
        backbone_s * 1e3,
        step_s * 1e3,
        step_s / backbone_s,
        match (rt.failsafe_steps, rt_answered >= steps) {
            (0, true) => ": holds the control rate".to_string(),
            (0, false) => format!(
                ": no failsafe step, but {} of {steps} steps had no fresh answer (no margin)",
                steps - rt_answered
            ),
            _ => ": does NOT hold the control rate".to_string(),
        }
    ));
    let mut out = serde_json::json!({
        "model": model_dir, "head": model.manifest().head.to_string(),
        "backbone": bspec.id, "backbone_sha256": bspec.sha256,
        "width": a.width, "height": a.height,
        "lock_step": {
            "rounds": rounds.len(), "steps_per_round": per_round, "step_ms": e2e_s * 1e3,
            "backbone_ms": backbone_s * 1e3, "overhead_median": overhead, "overhead_rounds": ratios,
        },
        "real_time": {
            "steps": steps, "seconds": rt_s, "step_hz": step_hz,
            "failsafe_steps": rt.failsafe_steps, "failsafe_entries": rt.failsafe_entries,
            "outcome": skylane_controller::cli::outcome_json(rt).unwrap_or_default(),
            "answered": rt_answered, "answer_hz": answer_hz,
            "margin": step_s / backbone_s,
        },
    });
    lock_latency.put(&mut out["lock_step"], COMMAND_LATENCY_KEY, "ms");
    if let Some(p) = &profile {
        out["lock_step"]["profile_ms"] = p.json();
    }
    rt_latency.put(&mut out["real_time"], COMMAND_LATENCY_KEY, "ms");
    out
}

/// The JSON keys of the command latency (frame published → its command received by the
/// controller): `command_latency_{p50,p99,max}_ms` and `command_latency_samples`, in a
/// model's `lock_step` and `real_time`.
pub const COMMAND_LATENCY_KEY: &str = "command_latency";

/// The command latency as the tables print it.
fn latency_text(l: &crate::Spread) -> String {
    if l.samples == 0 {
        return "command latency (frame published -> command received): no answers".into();
    }
    format!(
        "command latency (frame published -> command received, {} answers) p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
        l.samples, l.p50, l.p99, l.max
    )
}
