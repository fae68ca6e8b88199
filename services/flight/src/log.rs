//! The flight log: an MCAP file with Foxglove schemas, written as the flight goes. The one
//! layout of every flight, flown by `skylane eval` or by a drone's controller.
//!
//! Poses are encoded by `skylane-dataset`'s helpers, exactly as in training datasets.
//!
//! | topic | schema | encoding | what |
//! |---|---|---|---|
//! | `/flight/info` | `skylane.FlightInfo` | json | one message at the start: drone, flight, route, clock, model |
//! | `/drone/pose` | `foxglove.PoseInFrame` | protobuf | the start pose and the pose after every step (frame `world`) |
//! | `/drone/command` | `skylane.YawCommand` | json | each command applied (or refused) |
//! | `/drone/telemetry` | `skylane.TelemetrySample` | json | the telemetry sample of every step: state, pose, model |
//! | `/camera/image` | `foxglove.CompressedImage` | protobuf | every `image_every`-th frame, JPEG |
//!
//! ## Power cuts
//! The writer keeps one chunk in memory (MCAP's buffered chunk mode: no seeking, nothing
//! half-written on disk) and writes it whole when it exceeds [`FlightLogConfig::chunk_bytes`]
//! or when the controller calls [`FlightLogWriter::checkpoint`] (every
//! `checkpoint_every_steps` steps), which also `fsync`s the file. A power cut therefore loses
//! at most the chunk in memory; what is on disk is a sequence of complete chunks that
//! [`read_flight_log`] (and Foxglove, and `mcap recover`) reads without the summary section.
//! The test `truncated_log_keeps_every_complete_chunk` cuts a log at every byte offset of
//! its tail and checks exactly that.

use mcap::write::{NoSeek, WriteOptions, Writer};
use mcap::Compression;
use serde::{Deserialize, Serialize};
use skylane_core::wire::{TelemetrySample, YawCommand};
use skylane_core::Pose;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Topic of the flight description.
pub const TOPIC_INFO: &str = "/flight/info";
/// Topic of the poses.
pub const TOPIC_POSE: &str = "/drone/pose";
/// Topic of the yaw commands.
pub const TOPIC_COMMAND: &str = "/drone/command";
/// Topic of the telemetry samples (state).
pub const TOPIC_TELEMETRY: &str = "/drone/telemetry";
/// Topic of the thinned camera stream.
pub const TOPIC_IMAGE: &str = "/camera/image";
/// Coordinate frame of the poses.
pub const WORLD_FRAME: &str = skylane_dataset::msgs::WORLD_FRAME;
/// Version of the flight-log layout (topics and payloads above), in the MCAP metadata
/// (2: telemetry samples of `TELEMETRY_VERSION` 2, written by eval and drones alike).
pub const FLIGHT_LOG_VERSION: u32 = 2;

/// Nanoseconds since the Unix epoch, now (0 if the clock is before 1970).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Default target size of one chunk, bytes (small, so a power cut loses little).
pub const DEFAULT_CHUNK_BYTES: u64 = 64 * 1024;
/// Default number of steps between checkpoints (chunk written and fsynced): 1 s of flight at
/// the paper's 0.25 s step.
pub const DEFAULT_CHECKPOINT_EVERY_STEPS: u64 = 4;
/// Default thinning of the image stream: one frame in this many is logged (2 s of flight).
pub const DEFAULT_IMAGE_EVERY: u64 = 8;
/// JPEG quality of logged images.
pub const JPEG_QUALITY: u8 = 80;

/// How the flight log is written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightLogConfig {
    /// Target uncompressed size of a chunk, bytes.
    pub chunk_bytes: u64,
    /// Steps between checkpoints.
    pub checkpoint_every_steps: u64,
    /// Log one camera frame in this many (0: no images).
    pub image_every: u64,
}

impl Default for FlightLogConfig {
    fn default() -> Self {
        Self {
            chunk_bytes: DEFAULT_CHUNK_BYTES,
            checkpoint_every_steps: DEFAULT_CHECKPOINT_EVERY_STEPS,
            image_every: DEFAULT_IMAGE_EVERY,
        }
    }
}

/// The description of a flight, first message of its log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightInfo {
    /// [`FLIGHT_LOG_VERSION`].
    pub log_version: u32,
    /// The drone.
    pub drone_id: String,
    /// The flight.
    pub flight_id: String,
    /// The route, as TOML in the route-file schema.
    pub route_toml: String,
    /// "eval" (simulated, in one process), "lock-step" or "real-time" (a drone's clocks).
    pub clock: String,
    /// Simulation step, seconds.
    pub time_step_s: f64,
    /// The start pose.
    pub start: Pose,
    /// Wall-clock start, nanoseconds since the Unix epoch.
    pub start_unix_ns: u64,
}

/// Errors of the flight log.
#[derive(Debug, thiserror::Error)]
pub enum FlightLogError {
    /// File system.
    #[error("flight log {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// MCAP writer or reader.
    #[error("flight log {path}: mcap: {message}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The cause.
        message: String,
    },
    /// A message that does not decode.
    #[error("flight log {path}: bad {topic} message: {message}")]
    Decode {
        /// The file.
        path: PathBuf,
        /// The topic.
        topic: String,
        /// The cause.
        message: String,
    },
    /// Image encoding.
    #[error("flight log image: {0}")]
    Image(String),
}

/// A file whose `flush` also `fsync`s its data, so a checkpoint survives a power cut.
#[derive(Debug)]
struct SyncFile(File);

impl Drop for SyncFile {
    fn drop(&mut self) {
        if let Err(e) = self.0.sync_data() {
            tracing::warn!(error = %e, "flight log not synced on close");
        }
    }
}

impl Write for SyncFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush()?;
        self.0.sync_data()
    }
}

struct Channels {
    info: u16,
    pose: u16,
    command: u16,
    telemetry: u16,
    image: u16,
}

/// Writes one flight's MCAP log.
pub struct FlightLogWriter {
    path: PathBuf,
    /// `None` once finished.
    writer: Option<Writer<NoSeek<SyncFile>>>,
    ch: Channels,
    seq: u32,
    start_unix_ns: u64,
    cfg: FlightLogConfig,
}

impl std::fmt::Debug for FlightLogWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FlightLogWriter")
            .field("path", &self.path)
            .field("seq", &self.seq)
            .finish_non_exhaustive()
    }
}

fn json_schema(title: &str) -> Vec<u8> {
    // A permissive JSON schema: Foxglove only needs the name to pick a panel for the
    // well-known `foxglove.*` types; our own types are documented in docs/wire.md.
    format!(r#"{{"title":"{title}","type":"object"}}"#).into_bytes()
}

fn fox_time(unix_ns: u64) -> foxglove::messages::Timestamp {
    foxglove::messages::Timestamp::new(
        (unix_ns / 1_000_000_000) as u32,
        (unix_ns % 1_000_000_000) as u32,
    )
}

impl FlightLogWriter {
    /// Creates the log at `path` (parent directories too) and writes the flight info.
    pub fn create(
        path: &Path,
        info: &FlightInfo,
        cfg: FlightLogConfig,
    ) -> Result<Self, FlightLogError> {
        let io = |source| FlightLogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mc = |e: mcap::McapError| FlightLogError::Mcap {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let file = File::create(path).map_err(io)?;
        let mut writer = WriteOptions::new()
            .profile("")
            .library(concat!("skylane-flight ", env!("CARGO_PKG_VERSION")))
            .compression(None::<Compression>)
            .chunk_size(Some(cfg.chunk_bytes))
            .disable_seeking(true)
            .create(NoSeek::new(SyncFile(file)))
            .map_err(mc)?;
        let none = BTreeMap::new();
        let chan = |w: &mut Writer<NoSeek<SyncFile>>, schema: &str, topic: &str| {
            let sid = w.add_schema(schema, "jsonschema", &json_schema(schema))?;
            w.add_channel(sid, topic, "json", &none)
        };
        let proto =
            |w: &mut Writer<NoSeek<SyncFile>>, schema: (String, String, Vec<u8>), topic: &str| {
                let sid = w.add_schema(&schema.0, &schema.1, &schema.2)?;
                w.add_channel(sid, topic, "protobuf", &none)
            };
        let ch = Channels {
            info: chan(&mut writer, "skylane.FlightInfo", TOPIC_INFO).map_err(mc)?,
            pose: proto(
                &mut writer,
                skylane_dataset::msgs::pose_schema(),
                TOPIC_POSE,
            )
            .map_err(mc)?,
            command: chan(&mut writer, "skylane.YawCommand", TOPIC_COMMAND).map_err(mc)?,
            telemetry: chan(&mut writer, "skylane.TelemetrySample", TOPIC_TELEMETRY).map_err(mc)?,
            image: proto(
                &mut writer,
                skylane_dataset::msgs::schema_of::<foxglove::messages::CompressedImage>(),
                TOPIC_IMAGE,
            )
            .map_err(mc)?,
        };
        let mut meta = BTreeMap::new();
        meta.insert("log_version".to_string(), FLIGHT_LOG_VERSION.to_string());
        meta.insert("drone_id".to_string(), info.drone_id.clone());
        meta.insert("flight_id".to_string(), info.flight_id.clone());
        meta.insert("clock".to_string(), info.clock.clone());
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "skylane.flight".to_string(),
                metadata: meta,
            })
            .map_err(mc)?;
        let mut me = Self {
            path: path.to_path_buf(),
            writer: Some(writer),
            ch,
            seq: 0,
            start_unix_ns: info.start_unix_ns,
            cfg,
        };
        let body = serde_json::to_vec(info).map_err(|e| me.decode_err(TOPIC_INFO, e))?;
        me.write(me.ch.info, 0.0, &body)?;
        me.checkpoint()?;
        Ok(me)
    }

    /// The log's configuration.
    pub fn config(&self) -> &FlightLogConfig {
        &self.cfg
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn decode_err(&self, topic: &str, e: impl std::fmt::Display) -> FlightLogError {
        FlightLogError::Decode {
            path: self.path.clone(),
            topic: topic.to_string(),
            message: e.to_string(),
        }
    }

    fn writer(&mut self) -> Result<&mut Writer<NoSeek<SyncFile>>, FlightLogError> {
        let path = self.path.clone();
        self.writer.as_mut().ok_or(FlightLogError::Mcap {
            path,
            message: "the log is finished".into(),
        })
    }

    fn write(&mut self, channel_id: u16, time_s: f64, data: &[u8]) -> Result<(), FlightLogError> {
        let t = self.start_unix_ns + (time_s.max(0.0) * 1e9) as u64;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time: t,
            publish_time: unix_ns(),
        };
        self.seq = self.seq.wrapping_add(1);
        self.writer()?
            .write_to_known_channel(&header, data)
            .map_err(|e| FlightLogError::Mcap {
                path: self.path.clone(),
                message: e.to_string(),
            })
    }

    /// Logs a pose at flight time `time_s`.
    pub fn write_pose(&mut self, time_s: f64, pose: &Pose) -> Result<(), FlightLogError> {
        let t = self.start_unix_ns + (time_s.max(0.0) * 1e9) as u64;
        let body = skylane_dataset::msgs::encode_pose(t, pose);
        self.write(self.ch.pose, time_s, &body)
    }

    /// Logs a yaw command received at flight time `time_s`.
    pub fn write_command(&mut self, time_s: f64, cmd: &YawCommand) -> Result<(), FlightLogError> {
        // serde_json writes NaN/inf as null: a refused non-finite command stays visible.
        let body = serde_json::to_vec(cmd).map_err(|e| self.decode_err(TOPIC_COMMAND, e))?;
        self.write(self.ch.command, time_s, &body)
    }

    /// Logs a telemetry sample (the flight state of one step).
    pub fn write_telemetry(&mut self, s: &TelemetrySample) -> Result<(), FlightLogError> {
        let body = serde_json::to_vec(s).map_err(|e| self.decode_err(TOPIC_TELEMETRY, e))?;
        self.write(self.ch.telemetry, s.time_s, &body)
    }

    /// Logs an RGB8 frame as JPEG.
    pub fn write_image(
        &mut self,
        time_s: f64,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<(), FlightLogError> {
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, JPEG_QUALITY)
            .encode(rgb, width, height, image::ExtendedColorType::Rgb8)
            .map_err(|e| FlightLogError::Image(e.to_string()))?;
        let msg = foxglove::messages::CompressedImage {
            timestamp: Some(fox_time(
                self.start_unix_ns + (time_s.max(0.0) * 1e9) as u64,
            )),
            frame_id: skylane_dataset::msgs::CAMERA_FRAME.to_string(),
            data: foxglove::bytes::Bytes::from(jpeg),
            format: "jpeg".to_string(),
        };
        let mut body = Vec::with_capacity(foxglove::Encode::encoded_len(&msg).unwrap_or(0));
        foxglove::Encode::encode(&msg, &mut body)
            .map_err(|e| FlightLogError::Image(e.to_string()))?;
        self.write(self.ch.image, time_s, &body)
    }

    /// Writes the chunk in memory to the file and `fsync`s it.
    pub fn checkpoint(&mut self) -> Result<(), FlightLogError> {
        self.writer()?.flush().map_err(|e| FlightLogError::Mcap {
            path: self.path.clone(),
            message: e.to_string(),
        })
    }

    /// Writes the last chunk and the summary section, and syncs the file.
    pub fn finish(mut self) -> Result<PathBuf, FlightLogError> {
        self.finish_in_place()?;
        Ok(self.path.clone())
    }

    fn finish_in_place(&mut self) -> Result<(), FlightLogError> {
        let Some(mut w) = self.writer.take() else {
            return Ok(());
        };
        let r = w.finish().map(|_| ()).map_err(|e| FlightLogError::Mcap {
            path: self.path.clone(),
            message: e.to_string(),
        });
        // Dropping the writer closes the file, which `fsync`s it (SyncFile).
        drop(w);
        r
    }
}

impl Drop for FlightLogWriter {
    fn drop(&mut self) {
        if let Err(e) = self.finish_in_place() {
            tracing::warn!(error = %e, "flight log not finished cleanly");
        }
    }
}

/// A flight log read back.
#[derive(Debug, Clone, Default)]
pub struct FlightLog {
    /// The flight description (absent only if the file was cut before it).
    pub info: Option<FlightInfo>,
    /// Poses in order: (flight time s, pose).
    pub poses: Vec<(f64, Pose)>,
    /// Commands in order: (flight time s, command; a non-finite yaw reads back as NaN).
    pub commands: Vec<(f64, YawCommand)>,
    /// Telemetry samples in order.
    pub telemetry: Vec<TelemetrySample>,
    /// Images logged.
    pub images: u64,
    /// The file ended before its footer (a cut or a crash); everything listed was read from
    /// complete chunks.
    pub truncated: bool,
}

impl FlightLog {
    /// The horizontal positions of `/drone/pose`, for MWMD and MCTD.
    pub fn positions(&self) -> Vec<nalgebra::Point2<f64>> {
        self.poses.iter().map(|(_, p)| p.xy()).collect()
    }
}

#[derive(Deserialize)]
struct CommandJson {
    format_version: u32,
    frame_seq: u64,
    yaw_rad: Option<f64>,
    model_sha256: String,
    compute_us: u64,
}

/// Reads a flight log, also one cut short by a crash or a power cut: messages of every
/// complete chunk are returned and [`FlightLog::truncated`] is set.
pub fn read_flight_log(path: &Path) -> Result<FlightLog, FlightLogError> {
    let bytes = std::fs::read(path).map_err(|source| FlightLogError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let dec = |topic: &str, e: &dyn std::fmt::Display| FlightLogError::Decode {
        path: path.to_path_buf(),
        topic: topic.to_string(),
        message: e.to_string(),
    };
    let mut out = FlightLog::default();
    let opts = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    let stream =
        mcap::MessageStream::new_with_options(&bytes, opts).map_err(|e| FlightLogError::Mcap {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    let start_ns = |info: &Option<FlightInfo>| info.as_ref().map_or(0, |i| i.start_unix_ns);
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                tracing::debug!(error = %e, "flight log ends early");
                out.truncated = true;
                break;
            }
        };
        let t = m.log_time.saturating_sub(start_ns(&out.info)) as f64 * 1e-9;
        match m.channel.topic.as_str() {
            TOPIC_INFO => {
                out.info = Some(serde_json::from_slice(&m.data).map_err(|e| dec(TOPIC_INFO, &e))?)
            }
            TOPIC_POSE => {
                let p =
                    skylane_dataset::msgs::decode_pose(&m.data).map_err(|e| dec(TOPIC_POSE, &e))?;
                out.poses.push((t, p));
            }
            TOPIC_COMMAND => {
                let c: CommandJson =
                    serde_json::from_slice(&m.data).map_err(|e| dec(TOPIC_COMMAND, &e))?;
                out.commands.push((
                    t,
                    YawCommand {
                        format_version: c.format_version,
                        frame_seq: c.frame_seq,
                        yaw_rad: c.yaw_rad.unwrap_or(f64::NAN),
                        model_sha256: c.model_sha256,
                        compute_us: c.compute_us,
                    },
                ));
            }
            TOPIC_TELEMETRY => out
                .telemetry
                .push(serde_json::from_slice(&m.data).map_err(|e| dec(TOPIC_TELEMETRY, &e))?),
            TOPIC_IMAGE => out.images += 1,
            _ => {}
        }
    }
    // A file that reached its footer ends with the magic; anything else was cut.
    if !bytes.ends_with(mcap::MAGIC) {
        out.truncated = true;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_core::wire::{FlightState, TELEMETRY_VERSION, YAW_COMMAND_VERSION};

    fn info() -> FlightInfo {
        FlightInfo {
            log_version: FLIGHT_LOG_VERSION,
            drone_id: "d1".into(),
            flight_id: "f1".into(),
            route_toml: String::new(),
            clock: "lock-step".into(),
            time_step_s: 0.25,
            start: Pose::new(0.0, 0.0, 5.0, 0.0),
            start_unix_ns: 1_700_000_000_000_000_000,
        }
    }

    fn write_flight(path: &Path, steps: u64) -> Vec<Pose> {
        let cfg = FlightLogConfig {
            chunk_bytes: 2048,
            checkpoint_every_steps: 4,
            image_every: 8,
        };
        let mut w = FlightLogWriter::create(path, &info(), cfg).expect("create");
        let mut poses = vec![];
        for i in 0..steps {
            let t = i as f64 * 0.25;
            let p = Pose::new(0.1 * i as f64, 0.25 * i as f64 + 1e-9, 5.0, 0.01 * i as f64);
            w.write_pose(t, &p).expect("pose");
            poses.push(p);
            w.write_command(
                t,
                &YawCommand {
                    format_version: YAW_COMMAND_VERSION,
                    frame_seq: i,
                    yaw_rad: if i == 3 { f64::NAN } else { 0.01 },
                    model_sha256: "00".repeat(32),
                    compute_us: 5,
                },
            )
            .expect("cmd");
            w.write_telemetry(&TelemetrySample {
                format_version: TELEMETRY_VERSION,
                drone_id: "d1".into(),
                flight_id: "f1".into(),
                route: "r".into(),
                seq: i,
                time_s: t,
                pose: p,
                last_command_rad: Some(0.01),
                model_sha256: None,
                model_version: None,
                model_status: Default::default(),
                state: FlightState::Flying,
                outcome: None,
            })
            .expect("tel");
            if i % 8 == 0 {
                w.write_image(t, 8, 4, &[128u8; 8 * 4 * 3]).expect("img");
            }
            if (i + 1) % 4 == 0 {
                w.checkpoint().expect("ckpt");
            }
        }
        w.finish().expect("finish");
        poses
    }

    #[test]
    fn round_trip_keeps_positions_exactly() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("f.mcap");
        let poses = write_flight(&path, 20);
        let log = read_flight_log(&path).expect("read");
        assert!(!log.truncated);
        assert_eq!(log.info.as_ref().map(|i| i.drone_id.as_str()), Some("d1"));
        assert_eq!(log.poses.len(), 20);
        for ((t, got), want) in log.poses.iter().zip(&poses) {
            assert_eq!(got.x, want.x);
            assert_eq!(got.y, want.y);
            assert!(
                (got.yaw - want.yaw).abs() < 1e-9,
                "{} vs {}",
                got.yaw,
                want.yaw
            );
            assert!(t.is_finite());
        }
        assert!((log.poses[4].0 - 1.0).abs() < 1e-9);
        assert_eq!(log.commands.len(), 20);
        assert!(log.commands[3].1.yaw_rad.is_nan());
        assert_eq!(log.telemetry.len(), 20);
        assert_eq!(log.images, 3);
    }

    /// A power cut at any byte: the file still opens and holds every complete chunk.
    #[test]
    fn truncated_log_keeps_every_complete_chunk() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("f.mcap");
        let poses = write_flight(&path, 40);
        let full = std::fs::read(&path).expect("read");
        let whole = read_flight_log(&path).expect("read").poses.len();
        // Where each pose message ends in the file (no compression: its bytes are verbatim).
        let ends: Vec<usize> = (0..40u64)
            .map(|i| {
                let t = info().start_unix_ns + i * 250_000_000;
                let needle = skylane_dataset::msgs::encode_pose(t, &poses[i as usize]);
                let at = full
                    .windows(needle.len())
                    .position(|w| w == needle.as_slice())
                    .expect("pose bytes in file");
                at + needle.len()
            })
            .collect();
        let cut_path = dir.path().join("cut.mcap");
        let mut seen = std::collections::BTreeSet::new();
        // Cut points from just after the header to the end, every 61 bytes.
        for cut in (16..full.len()).step_by(61) {
            std::fs::write(&cut_path, &full[..cut]).expect("write");
            let log = read_flight_log(&cut_path).expect("a cut log still opens");
            assert!(log.truncated);
            let n = log.poses.len();
            let on_disk = ends.iter().filter(|&&e| e <= cut).count();
            // Never a half message; at most the last chunk (<= one checkpoint of 4 steps) lost.
            assert!(n <= on_disk, "cut {cut}: {n} > {on_disk}");
            assert!(on_disk - n <= 4, "cut {cut}: lost {} poses", on_disk - n);
            for (i, (_, p)) in log.poses.iter().enumerate() {
                assert_eq!(p.x, 0.1 * i as f64);
            }
            seen.insert(n);
        }
        assert_eq!(whole, 40);
        assert!(seen.len() > 5, "cuts fall into many chunks: {seen:?}");
    }
}
