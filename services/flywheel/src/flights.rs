//! The frames a flight kept: its flight log's camera images (`/camera/image`, JPEG, every
//! `image_every`-th step at the camera's size, which is the model's input size), each with
//! the pose the drone had when it was captured and the command the pilot answered with.
//!
//! The flight loop logs the frame of step `k` at the step's start time, the pose after step
//! `k - 1` (the start pose for `k = 0`) at that same time, and the command of step `k` at
//! that time too; so a frame, its pose and its command share one log time.

use crate::FlywheelError;
use skylane_core::Pose;
use skylane_flight::log::{FlightInfo, TOPIC_COMMAND, TOPIC_IMAGE, TOPIC_INFO, TOPIC_POSE};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One kept frame of a flight.
#[derive(Debug, Clone)]
pub struct KeptFrame {
    /// The flight step it was captured at (the frame's sequence number).
    pub step: u32,
    /// Flight time, seconds.
    pub time_s: f64,
    /// Where the drone was when it was captured.
    pub pose: Pose,
    /// The yaw the pilot answered with (NaN: refused or none logged).
    pub command_rad: f64,
    /// The image, RGB8.
    pub image: image::RgbImage,
}

/// A flight log read for learning: its description, every pose in order, and its kept
/// frames.
#[derive(Debug, Clone)]
pub struct FlightFrames {
    /// The log file.
    pub path: PathBuf,
    /// sha256 of the log's bytes (hex).
    pub sha256: String,
    /// The flight's description.
    pub info: FlightInfo,
    /// Every pose, in log order: (flight time s, pose).
    pub poses: Vec<(f64, Pose)>,
    /// The kept frames, in flight order.
    pub frames: Vec<KeptFrame>,
    /// sha256 of the model that flew it (the last one its commands name; empty if none).
    pub model_sha256: String,
    /// The file ended before its footer; what is here was read from complete chunks.
    pub truncated: bool,
}

/// Reads a flight log's kept frames. A log cut short keeps its complete chunks; a frame
/// whose pose is not in the log is an error naming the file and the time.
pub fn read_flight_frames(path: &Path) -> Result<FlightFrames, FlywheelError> {
    let bytes = std::fs::read(path).map_err(|source| FlywheelError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |what: String| FlywheelError::FlightLog {
        path: path.to_path_buf(),
        message: what,
    };
    let opts = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    let stream = mcap::MessageStream::new_with_options(&bytes, opts)
        .map_err(|e| bad(format!("not an MCAP file: {e}")))?;
    let mut info: Option<FlightInfo> = None;
    let mut poses_ns: Vec<(u64, Pose)> = Vec::new();
    let mut commands: BTreeMap<u64, (f64, String)> = BTreeMap::new();
    let mut images: Vec<(u64, Vec<u8>)> = Vec::new();
    let mut truncated = !bytes.ends_with(mcap::MAGIC);
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                tracing::debug!(error = %e, file = %path.display(), "flight log ends early");
                truncated = true;
                break;
            }
        };
        match m.channel.topic.as_str() {
            TOPIC_INFO => {
                info = Some(
                    serde_json::from_slice(&m.data)
                        .map_err(|e| bad(format!("{TOPIC_INFO}: {e}")))?,
                )
            }
            TOPIC_POSE => {
                let p = skylane_dataset::msgs::decode_pose(&m.data)
                    .map_err(|e| bad(format!("{TOPIC_POSE}: {e}")))?;
                poses_ns.push((m.log_time, p));
            }
            TOPIC_COMMAND => {
                let v: serde_json::Value = serde_json::from_slice(&m.data)
                    .map_err(|e| bad(format!("{TOPIC_COMMAND}: {e}")))?;
                let yaw = v
                    .get("yaw_rad")
                    .and_then(serde_json::Value::as_f64)
                    .unwrap_or(f64::NAN);
                let sha = v
                    .get("model_sha256")
                    .and_then(serde_json::Value::as_str)
                    .unwrap_or_default()
                    .to_string();
                commands.insert(m.log_time, (yaw, sha));
            }
            TOPIC_IMAGE => {
                let msg: foxglove::messages::CompressedImage =
                    foxglove::Decode::decode(&m.data[..])
                        .map_err(|e| bad(format!("{TOPIC_IMAGE}: {e}")))?;
                if msg.format != "jpeg" {
                    return Err(bad(format!(
                        "{TOPIC_IMAGE}: image format `{}` (the flight log writes jpeg)",
                        msg.format
                    )));
                }
                images.push((m.log_time, msg.data.to_vec()));
            }
            _ => {}
        }
    }
    let info = info.ok_or_else(|| bad(format!("no {TOPIC_INFO} message")))?;
    let start = info.start_unix_ns;
    let secs = |t: u64| t.saturating_sub(start) as f64 * 1e-9;
    let by_time: BTreeMap<u64, Pose> = poses_ns.iter().copied().collect();
    // A frame's pose shares its log time; allow a nanosecond of rounding either way.
    let pose_at = |t: u64| {
        by_time
            .range(t.saturating_sub(1)..=t.saturating_add(1))
            .next()
            .map(|(_, p)| *p)
    };
    let step_ns = (info.time_step_s * 1e9).round();
    if !(step_ns.is_finite() && step_ns >= 1.0) {
        return Err(bad(format!("time step {} s", info.time_step_s)));
    }
    let mut frames = Vec::with_capacity(images.len());
    for (t, jpeg) in images {
        let img = image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg)
            .map_err(|e| bad(format!("image at {:.2} s: {e}", secs(t))))?
            .to_rgb8();
        let pose = pose_at(t)
            .ok_or_else(|| bad(format!("no pose logged at the frame of {:.2} s", secs(t))))?;
        let step = (t.saturating_sub(start) as f64 / step_ns).round();
        frames.push(KeptFrame {
            step: step.min(f64::from(u32::MAX)) as u32,
            time_s: secs(t),
            pose,
            command_rad: commands.get(&t).map_or(f64::NAN, |c| c.0),
            image: img,
        });
    }
    frames.sort_by_key(|f| f.step);
    let model_sha256 = commands
        .values()
        .rev()
        .map(|c| c.1.as_str())
        .find(|s| !s.is_empty())
        .unwrap_or_default()
        .to_string();
    Ok(FlightFrames {
        path: path.to_path_buf(),
        sha256: skylane_dataset::sha256_file(path)?,
        info,
        poses: poses_ns.into_iter().map(|(t, p)| (secs(t), p)).collect(),
        frames,
        model_sha256,
        truncated,
    })
}
