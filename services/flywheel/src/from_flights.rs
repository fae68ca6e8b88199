//! `skylane dataset from-flights`: the frames a route's flights kept, each labelled by the
//! label rule ([`skylane_core::WaypointTracker`], the rule the envelope's frames are labelled
//! by) from the pose the drone had when the frame was captured, written as an MCAP dataset
//! like `collect`'s. Flight `i` of the list becomes dataset path `i + 1` (path 0, the
//! envelope's optimal path, is never a flight), a frame's step is the flight step it was
//! captured at, and the dataset's metadata names every flight
//! ([`skylane_dataset::provenance`]).
//!
//! The tracker replays every logged pose of the flight in order, so "the next waypoint" of
//! a frame is decided by where that flight had been, exactly as on an envelope path.

use crate::flights::{read_flight_frames, FlightFrames};
use crate::FlywheelError;
use skylane_core::{Route, WaypointTracker};
use skylane_dataset::provenance::{
    FlightSource, PoseSource, META_EXTRA_FLIGHTS, META_EXTRA_SOURCE,
};
use skylane_dataset::{CameraInfo, DatasetMeta, DatasetSummary, DatasetWriter, Frame, FrameLabel};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Clocks of flights flown in simulation, whose logged poses are the simulator's truth.
pub const SIMULATED_CLOCKS: [&str; 2] = ["eval", "lock-step"];

/// What [`dataset_from_flights`] wrote.
#[derive(Debug, Clone)]
pub struct FromFlights {
    /// The dataset's summary.
    pub summary: DatasetSummary,
    /// The flights, as the metadata names them.
    pub flights: Vec<FlightSource>,
    /// Flights given that kept no frame (their logs hold no images), by file.
    pub skipped: Vec<PathBuf>,
}

/// Where a flight's poses came from, by the clock it flew on.
pub fn pose_source(clock: &str) -> PoseSource {
    if SIMULATED_CLOCKS.contains(&clock) {
        PoseSource::SimulatorTruth
    } else {
        PoseSource::AutopilotEstimate
    }
}

/// The labelled frames of one flight (dataset path `path`).
pub fn label_flight(route: &Route, flight: &FlightFrames, path: u32) -> Vec<Frame> {
    let mut tracker = WaypointTracker::default();
    let mut frames = Vec::with_capacity(flight.frames.len());
    let mut kept = flight.frames.iter().peekable();
    for (t, pose) in &flight.poses {
        let yaw = tracker.label(&route.waypoints, pose);
        while let Some(f) = kept.peek() {
            // Frames are captured at the poses logged at their time (see `flights`).
            if f.time_s > *t + 1e-6 {
                break;
            }
            if (f.time_s - *t).abs() <= 1e-6 && f.pose == *pose {
                frames.push(Frame {
                    path,
                    step: f.step,
                    time_s: f.time_s,
                    pose: f.pose,
                    label: FrameLabel {
                        yaw_rad: yaw,
                        next_waypoint: tracker.next() as u32,
                    },
                    image: f.image.clone(),
                });
            }
            kept.next();
        }
    }
    frames
}

/// Builds a dataset of `route` from flight logs (see the module doc). Every flight must be
/// of `route` (same name and waypoints), and their frames of one size; a flight that kept no
/// frame is skipped and reported. Refuses to write an empty dataset.
pub fn dataset_from_flights(
    route: &Route,
    logs: &[PathBuf],
    out: &Path,
) -> Result<FromFlights, FlywheelError> {
    if logs.is_empty() {
        return Err(FlywheelError::Config("no flight logs given".into()));
    }
    let mut size: Option<(u32, u32, PathBuf)> = None;
    let mut time_step_s = None;
    let mut skipped = Vec::new();
    let mut labelled: Vec<(FlightSource, Vec<Frame>)> = Vec::new();
    for (i, log) in logs.iter().enumerate() {
        let f = read_flight_frames(log)?;
        let flown = Route::from_toml_str(&f.info.route_toml, log).map_err(|e| {
            FlywheelError::FlightLog {
                path: log.clone(),
                message: format!("the route in its /flight/info: {e}"),
            }
        })?;
        if flown.name != route.name || flown.waypoints != route.waypoints {
            return Err(FlywheelError::FlightLog {
                path: log.clone(),
                message: format!(
                    "flown on route `{}`, not on `{}` (or on other waypoints)",
                    flown.name, route.name
                ),
            });
        }
        if f.frames.is_empty() {
            tracing::warn!(file = %log.display(), "the flight kept no frame: skipped");
            skipped.push(log.clone());
            continue;
        }
        let path = i as u32 + 1;
        let frames = label_flight(route, &f, path);
        for fr in &frames {
            let (w, h) = fr.image.dimensions();
            if let Some((sw, sh, first)) = &size {
                if (*sw, *sh) != (w, h) {
                    return Err(FlywheelError::FlightLog {
                        path: log.clone(),
                        message: format!(
                            "its frames are {w}x{h}, those of {} are {sw}x{sh}: one dataset has one camera",
                            first.display()
                        ),
                    });
                }
            } else {
                size = Some((w, h, log.clone()));
            }
        }
        time_step_s.get_or_insert(f.info.time_step_s);
        let src = FlightSource {
            path,
            drone_id: f.info.drone_id.clone(),
            flight_id: f.info.flight_id.clone(),
            log_file: log
                .file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
            log_sha256: f.sha256.clone(),
            model_sha256: f.model_sha256.clone(),
            frames: frames.len() as u64,
            pose_source: pose_source(&f.info.clock),
            truncated: f.truncated,
        };
        if src.pose_source == PoseSource::AutopilotEstimate {
            tracing::warn!(file = %log.display(), clock = %f.info.clock, "labels from the drone's estimated pose (no quality figure in the log)");
        }
        labelled.push((src, frames));
    }
    let (Some((w, h, _)), Some(time_step_s)) = (size, time_step_s) else {
        return Err(FlywheelError::Config(format!(
            "none of the {} flight logs kept a frame (flown with images off?)",
            logs.len()
        )));
    };
    let sources: Vec<FlightSource> = labelled.iter().map(|(s, _)| s.clone()).collect();
    let mut extra = BTreeMap::new();
    extra.insert(META_EXTRA_SOURCE.to_string(), "flights".to_string());
    extra.insert(
        META_EXTRA_FLIGHTS.to_string(),
        serde_json::to_string(&sources).map_err(|e| FlywheelError::Config(e.to_string()))?,
    );
    extra.insert("world_kind".into(), route.world.kind.to_string());
    extra.insert("world_seed".into(), route.world.seed.to_string());
    let meta = DatasetMeta {
        format_version: skylane_dataset::DATASET_FORMAT_VERSION,
        route_toml: route.to_toml(),
        route_name: route.name.clone(),
        camera: CameraInfo {
            width: w,
            height: h,
            hfov_deg: skylane_sim::RenderConfig::default().hfov_deg,
        },
        aux_paths: 0,
        seed: 0,
        time_step_s,
        sim_version: format!("flight logs (skylane-sim {})", skylane_sim::SIM_VERSION),
        extra,
    };
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| FlywheelError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
    }
    let mut writer = DatasetWriter::create(out, &meta)?;
    for (_, frames) in &labelled {
        for f in frames {
            writer.write(f)?;
        }
    }
    let summary = writer.finish()?;
    Ok(FromFlights {
        summary,
        flights: sources,
        skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;
    use skylane_core::wire::{YawCommand, YAW_COMMAND_VERSION};
    use skylane_core::{relative_yaw, Pose, WorldKind, WorldSpec};
    use skylane_dataset::DatasetReader;
    use skylane_flight::log::{FlightInfo, FlightLogConfig, FlightLogWriter, FLIGHT_LOG_VERSION};

    fn route(name: &str) -> Route {
        Route::new(
            name,
            WorldSpec {
                kind: WorldKind::Blocks,
                seed: 2,
            },
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(0.0, 10.0),
                Point2::new(10.0, 10.0),
            ],
        )
        .expect("route")
    }

    /// A flight log as the flight loop writes it: the pose at each step's start, the
    /// command, and every `every`-th frame at that time. The drone flies 1 m east of the
    /// first leg, north, then east along the second leg.
    fn write_log(path: &Path, r: &Route, every: u64, w: u32, h: u32) -> Vec<Pose> {
        let info = FlightInfo {
            log_version: FLIGHT_LOG_VERSION,
            drone_id: "d1".into(),
            flight_id: "f1".into(),
            route_toml: r.to_toml(),
            clock: "eval".into(),
            time_step_s: 0.25,
            start: Pose::new(1.0, 0.0, 5.0, 0.0),
            start_unix_ns: 1_700_000_000_000_000_000,
        };
        let mut log =
            FlightLogWriter::create(path, &info, FlightLogConfig::default()).expect("create");
        let mut poses = Vec::new();
        for k in 0..60u64 {
            let t = k as f64 * 0.25;
            let pose = if k < 40 {
                Pose::new(1.0, k as f64 * 0.25, 5.0, 0.05)
            } else {
                Pose::new(
                    1.0 + (k - 40) as f64 * 0.25,
                    10.5,
                    5.0,
                    std::f64::consts::FRAC_PI_2,
                )
            };
            poses.push(pose);
            log.write_pose(t, &pose).expect("pose");
            log.write_command(
                t,
                &YawCommand {
                    format_version: YAW_COMMAND_VERSION,
                    frame_seq: k,
                    yaw_rad: 0.01 * k as f64,
                    model_sha256: "ee".repeat(32),
                    compute_us: 1,
                },
            )
            .expect("command");
            if k % every == 0 {
                let px = vec![(k * 4) as u8; (w * h * 3) as usize];
                log.write_image(t, w, h, &px).expect("image");
            }
            if (k + 1) % 4 == 0 {
                log.checkpoint().expect("checkpoint");
            }
        }
        log.finish().expect("finish");
        poses
    }

    #[test]
    fn every_kept_frame_is_labelled_from_its_pose_and_named_by_its_flight() {
        let dir = tempfile::tempdir().expect("tmp");
        let r = route("ff");
        let a = dir.path().join("a.mcap");
        let b = dir.path().join("b.mcap");
        let poses = write_log(&a, &r, 2, 16, 8);
        write_log(&b, &r, 5, 16, 8);
        let f = read_flight_frames(&a).expect("read");
        assert_eq!(f.frames.len(), 30);
        assert_eq!(f.frames[3].step, 6);
        assert_eq!(
            (f.frames[3].pose.x, f.frames[3].pose.y),
            (poses[6].x, poses[6].y)
        );
        assert!((f.frames[3].command_rad - 0.06).abs() < 1e-12);
        assert_eq!(f.model_sha256, "ee".repeat(32));
        assert!(!f.truncated);
        let out = dir.path().join("ds.mcap");
        let built = dataset_from_flights(&r, &[a.clone(), b.clone()], &out).expect("build");
        assert_eq!(built.summary.frames, 30 + 12);
        assert_eq!(built.flights.len(), 2);
        assert_eq!(built.flights[1].path, 2);
        assert_eq!(built.flights[1].frames, 12);
        assert_eq!(built.flights[0].pose_source, PoseSource::SimulatorTruth);
        let reader = DatasetReader::open(&out).expect("open");
        assert_eq!(
            skylane_dataset::provenance::flight_sources(reader.meta()).expect("sources"),
            built.flights
        );
        assert_eq!(reader.meta().camera.width, 16);
        let frames: Vec<_> = reader.frames().collect::<Result<_, _>>().expect("frames");
        for fr in frames.iter().filter(|f| f.path == 1) {
            let p = poses[fr.step as usize];
            assert_eq!((fr.pose.x, fr.pose.y), (p.x, p.y));
            assert!((fr.pose.yaw - p.yaw).abs() < 1e-12);
            // On the first leg (before its waypoint is reached or its line crossed) the
            // label points at waypoint 1; on the second leg at waypoint 2.
            let k = if fr.step < 40 { 1 } else { 2 };
            if fr.step < 30 || fr.step >= 40 {
                assert_eq!(fr.label.next_waypoint, k, "step {}", fr.step);
                let want = relative_yaw(&p.xy(), p.yaw, &r.waypoints[k as usize]);
                assert!((fr.label.yaw_rad - want).abs() < 1e-12, "step {}", fr.step);
            }
            // The image is the flight's (JPEG of a flat grey: close to its value).
            let v = f64::from(fr.image.get_pixel(3, 3)[0]);
            assert!(
                (v - f64::from((fr.step * 4) as u8)).abs() <= 3.0,
                "step {}",
                fr.step
            );
        }
        assert!(frames.iter().any(|f| f.path == 2 && f.step == 55));
    }

    #[test]
    fn flights_of_another_route_or_camera_are_refused_by_name() {
        let dir = tempfile::tempdir().expect("tmp");
        let r = route("ff");
        let a = dir.path().join("a.mcap");
        write_log(&a, &r, 2, 16, 8);
        let other = dir.path().join("other.mcap");
        write_log(&other, &route("elsewhere"), 2, 16, 8);
        let out = dir.path().join("ds.mcap");
        let e = dataset_from_flights(&r, &[a.clone(), other.clone()], &out).expect_err("route");
        assert!(
            e.to_string().contains("elsewhere") && e.to_string().contains("other.mcap"),
            "{e}"
        );
        let big = dir.path().join("big.mcap");
        write_log(&big, &r, 2, 32, 8);
        let e = dataset_from_flights(&r, &[a.clone(), big], &out).expect_err("size");
        assert!(e.to_string().contains("32x8"), "{e}");
        assert!(!out.exists(), "no dataset written");
        // A flight without frames is skipped; only such flights: refused.
        let none = dir.path().join("none.mcap");
        write_log(&none, &r, 1_000, 16, 8);
        // (every 1000th step of 60 keeps step 0 only)
        let built = dataset_from_flights(&r, std::slice::from_ref(&none), &out).expect("one frame");
        assert_eq!(built.summary.frames, 1);
        let e = dataset_from_flights(&r, &[], &out).expect_err("none");
        assert!(e.to_string().contains("no flight logs"), "{e}");
        // Not a flight log at all.
        let junk = dir.path().join("junk.mcap");
        std::fs::write(&junk, b"not mcap").expect("w");
        let e = dataset_from_flights(&r, &[junk], &out).expect_err("junk");
        assert!(e.to_string().contains("junk.mcap"), "{e}");
    }

    #[test]
    fn a_log_cut_short_keeps_its_complete_chunks() {
        let dir = tempfile::tempdir().expect("tmp");
        let r = route("ff");
        let a = dir.path().join("a.mcap");
        write_log(&a, &r, 1, 16, 8);
        let bytes = std::fs::read(&a).expect("read");
        let cut = dir.path().join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).expect("w");
        let f = read_flight_frames(&cut).expect("cut log reads");
        assert!(f.truncated);
        assert!(
            !f.frames.is_empty() && f.frames.len() < 60,
            "{}",
            f.frames.len()
        );
        let built = dataset_from_flights(&r, &[cut], &dir.path().join("d.mcap")).expect("build");
        assert!(built.flights[0].truncated);
    }
}
