//! # skylane-dataset
//!
//! MCAP files for skylane: training datasets and flight logs, with Foxglove's well-known
//! protobuf schemas so they open in Foxglove Studio and in the official `mcap` readers.
//!
//! ```text
//! simulator ──Frame──▶ DatasetWriter ──▶ <out>.mcap.partial ──finish: fsync+rename──▶ <out>.mcap
//!                                                                                     │
//! models (feature cache, training) ◀──Frame── DatasetReader (mmap, chunk by chunk) ◀──┘
//! drone controller ──▶ LogWriter (small chunks: a power cut loses at most the last one)
//! ```
//!
//! Topics of a dataset:
//! - `/camera/image`: `foxglove.RawImage` (`rgb8`, frame `camera`)
//! - `/drone/pose`: `foxglove.PoseInFrame` (frame `world`: x east, y north, z up, metres;
//!   orientation a quaternion about z, body x along the heading)
//! - `/label`: JSON [`LabelRecord`] (relative yaw, next waypoint, envelope path, frame index)
//!
//! and one metadata record, `skylane.dataset`, holding [`DatasetMeta`] (the route file,
//! camera intrinsics, simulator version, envelope settings).

pub mod log;
pub mod msgs;
pub mod provenance;

pub use log::{LogWriter, TopicKind};

use serde::{Deserialize, Serialize};
use skylane_core::Pose;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Topic of camera frames.
pub const TOPIC_IMAGE: &str = "/camera/image";
/// Topic of drone poses.
pub const TOPIC_POSE: &str = "/drone/pose";
/// Topic of training labels.
pub const TOPIC_LABEL: &str = "/label";
/// Name of the metadata record that describes a dataset.
pub const META_RECORD: &str = "skylane.dataset";
/// Format version of [`DatasetMeta`] and [`LabelRecord`].
pub const DATASET_FORMAT_VERSION: u32 = 1;
/// Uncompressed bytes per MCAP chunk in datasets (several frames per chunk).
pub const DATASET_CHUNK_BYTES: u64 = 4 << 20;

/// Errors reading or writing MCAP files.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// File-system error on a named file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The MCAP layer refused the file or a record.
    #[error("{path}: MCAP error: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// The MCAP error.
        source: mcap::McapError,
    },
    /// The file is MCAP but not a skylane dataset, or a record in it is malformed.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A frame handed to the writer does not fit the dataset (wrong size, non-finite pose).
    #[error("frame {frame}: {reason}")]
    BadFrame {
        /// Index of the frame in the dataset.
        frame: u64,
        /// What is wrong.
        reason: String,
    },
}

impl DatasetError {
    fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    fn mcap(path: &Path, source: mcap::McapError) -> Self {
        Self::Mcap {
            path: path.to_path_buf(),
            source,
        }
    }
    fn format(path: &Path, reason: impl Into<String>) -> Self {
        Self::Format {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}

/// Pinhole camera of the frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
}

/// What a dataset is: stored as the `skylane.dataset` metadata record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    /// Always [`DATASET_FORMAT_VERSION`] when written by this build.
    pub format_version: u32,
    /// The route file the data were collected on (`Route::to_toml`).
    pub route_toml: String,
    /// The route's name.
    pub route_name: String,
    /// The camera.
    pub camera: CameraInfo,
    /// Envelope paths besides the optimal one.
    pub aux_paths: u32,
    /// Seed of the envelope.
    pub seed: u64,
    /// Simulation time step, seconds.
    pub time_step_s: f64,
    /// Simulator and renderer version.
    pub sim_version: String,
    /// Anything else worth keeping (world generator parameters, ...).
    pub extra: BTreeMap<String, String>,
}

/// A frame's training label.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrameLabel {
    /// Relative yaw to the route's true next waypoint, radians, (-π, π].
    pub yaw_rad: f64,
    /// Index of that waypoint.
    pub next_waypoint: u32,
}

/// The JSON payload of `/label`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LabelRecord {
    /// Relative yaw to the true next waypoint, radians.
    pub yaw_rad: f64,
    /// Index of the next waypoint.
    pub next_waypoint: u32,
    /// Envelope path: 0 is the optimal path, 1..=K the auxiliary ones.
    pub path: u32,
    /// Frame index within the path.
    pub step: u32,
    /// Frame index within the dataset.
    pub frame: u64,
    /// Seconds since the path's start.
    pub time_s: f64,
}

/// One labelled camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Envelope path: 0 is the optimal path, 1..=K the auxiliary ones.
    pub path: u32,
    /// Frame index within the path.
    pub step: u32,
    /// Seconds since the path's start.
    pub time_s: f64,
    /// Where the drone was.
    pub pose: Pose,
    /// The label.
    pub label: FrameLabel,
    /// The camera image, RGB8.
    pub image: image::RgbImage,
}

/// A frame's label and pose, without the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LabelEntry {
    /// Envelope path.
    pub path: u32,
    /// Frame index within the path.
    pub step: u32,
    /// The label.
    pub label: FrameLabel,
    /// Where the drone was.
    pub pose: Pose,
}

/// What [`DatasetWriter::finish`] wrote.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatasetSummary {
    /// Frames written.
    pub frames: u64,
    /// Distinct envelope paths (optimal included).
    pub paths: u32,
    /// File size, bytes.
    pub bytes: u64,
    /// sha256 of the file (hex).
    pub sha256: String,
}

/// Nanoseconds in the dataset's time base for a frame: each path starts one hour after the
/// previous one, so log times are unique and ordered.
fn log_time_ns(path: u32, time_s: f64) -> u64 {
    u64::from(path) * 3_600_000_000_000 + (time_s.max(0.0) * 1e9) as u64
}

/// Writes a dataset to `<path>.partial` and renames it to `path` when finished, so no half
/// written file ever looks like a dataset.
pub struct DatasetWriter {
    log: Option<LogWriter<BufWriter<File>>>,
    path: PathBuf,
    partial: PathBuf,
    camera: CameraInfo,
    image_ch: u16,
    pose_ch: u16,
    label_ch: u16,
    frames: u64,
    paths: std::collections::BTreeSet<u32>,
    finished: bool,
}

impl DatasetWriter {
    /// Creates the dataset file (as `<path>.partial` until [`finish`](Self::finish)).
    pub fn create(path: &Path, meta: &DatasetMeta) -> Result<Self, DatasetError> {
        let partial = partial_path(path);
        let file = File::create(&partial).map_err(|e| DatasetError::io(&partial, e))?;
        let mut log = LogWriter::new(BufWriter::new(file), &partial, DATASET_CHUNK_BYTES)?;
        let image_ch = log.add_topic(TOPIC_IMAGE, TopicKind::RawImage)?;
        let pose_ch = log.add_topic(TOPIC_POSE, TopicKind::PoseInFrame)?;
        let label_ch = log.add_topic(TOPIC_LABEL, TopicKind::Json("skylane.Label"))?;
        let meta_json =
            serde_json::to_string(meta).map_err(|e| DatasetError::format(path, e.to_string()))?;
        let mut m = BTreeMap::new();
        m.insert("json".to_string(), meta_json);
        m.insert("route".to_string(), meta.route_name.clone());
        log.write_metadata(META_RECORD, m)?;
        Ok(Self {
            log: Some(log),
            path: path.to_path_buf(),
            partial,
            camera: meta.camera,
            image_ch,
            pose_ch,
            label_ch,
            frames: 0,
            paths: Default::default(),
            finished: false,
        })
    }

    /// Appends one frame.
    pub fn write(&mut self, frame: &Frame) -> Result<(), DatasetError> {
        let idx = self.frames;
        let (w, h) = frame.image.dimensions();
        if (w, h) != (self.camera.width, self.camera.height) {
            return Err(DatasetError::BadFrame {
                frame: idx,
                reason: format!(
                    "image is {w}x{h}, the dataset's camera is {}x{}",
                    self.camera.width, self.camera.height
                ),
            });
        }
        if !frame.pose.is_finite() || !frame.label.yaw_rad.is_finite() {
            return Err(DatasetError::BadFrame {
                frame: idx,
                reason: "pose or label is not finite".into(),
            });
        }
        let t = log_time_ns(frame.path, frame.time_s);
        let seq = idx as u32;
        let Some(log) = self.log.as_mut() else {
            return Err(DatasetError::format(&self.path, "dataset already finished"));
        };
        log.write_image(self.image_ch, seq, t, &frame.image)?;
        log.write_pose(self.pose_ch, seq, t, &frame.pose)?;
        let rec = LabelRecord {
            yaw_rad: frame.label.yaw_rad,
            next_waypoint: frame.label.next_waypoint,
            path: frame.path,
            step: frame.step,
            frame: idx,
            time_s: frame.time_s,
        };
        log.write_json(self.label_ch, seq, t, &rec)?;
        self.frames += 1;
        self.paths.insert(frame.path);
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Finishes the file (summary, fsync), renames it into place and returns its summary.
    pub fn finish(mut self) -> Result<DatasetSummary, DatasetError> {
        if self.frames == 0 {
            return Err(DatasetError::format(
                &self.path,
                "refusing to write an empty dataset",
            ));
        }
        let Some(log) = self.log.take() else {
            return Err(DatasetError::format(&self.path, "dataset already finished"));
        };
        let writer = log.finish()?;
        let file = writer
            .into_inner()
            .map_err(|e| DatasetError::io(&self.partial, e.into_error()))?;
        file.sync_all()
            .map_err(|e| DatasetError::io(&self.partial, e))?;
        drop(file);
        std::fs::rename(&self.partial, &self.path).map_err(|e| DatasetError::io(&self.path, e))?;
        self.finished = true;
        let bytes = std::fs::metadata(&self.path)
            .map_err(|e| DatasetError::io(&self.path, e))?
            .len();
        Ok(DatasetSummary {
            frames: self.frames,
            paths: self.paths.len() as u32,
            bytes,
            sha256: sha256_file(&self.path)?,
        })
    }
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        if !self.finished {
            // An unfinished dataset must not linger looking almost valid.
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

/// sha256 of a file's bytes, hex.
pub fn sha256_file(path: &Path) -> Result<String, DatasetError> {
    use sha2::{Digest, Sha256};
    let mut f = File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| DatasetError::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// Reads a dataset written by [`DatasetWriter`].
pub struct DatasetReader {
    path: PathBuf,
    map: memmap2::Mmap,
    meta: DatasetMeta,
    frames: usize,
    sha: OnceLock<String>,
}

impl std::fmt::Debug for DatasetReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetReader")
            .field("path", &self.path)
            .field("frames", &self.frames)
            .finish()
    }
}

impl DatasetReader {
    /// Opens a dataset and reads its summary and metadata.
    pub fn open(path: &Path) -> Result<Self, DatasetError> {
        let file = File::open(path).map_err(|e| DatasetError::io(path, e))?;
        let map = map_file(&file).map_err(|e| DatasetError::io(path, e))?;
        let summary = mcap::Summary::read(&map)
            .map_err(|e| DatasetError::mcap(path, e))?
            .ok_or_else(|| {
                DatasetError::format(path, "MCAP file has no summary section (was it finished?)")
            })?;
        let index = summary
            .metadata_indexes
            .iter()
            .find(|m| m.name == META_RECORD)
            .ok_or_else(|| {
                DatasetError::format(
                    path,
                    format!("no `{META_RECORD}` metadata: not a skylane dataset"),
                )
            })?;
        let record = mcap::read::metadata(&map, index).map_err(|e| DatasetError::mcap(path, e))?;
        let json = record
            .metadata
            .get("json")
            .ok_or_else(|| DatasetError::format(path, "dataset metadata has no `json` entry"))?;
        let meta: DatasetMeta = serde_json::from_str(json)
            .map_err(|e| DatasetError::format(path, format!("dataset metadata: {e}")))?;
        skylane_core::wire::check_version("dataset", meta.format_version, DATASET_FORMAT_VERSION)
            .map_err(|e| DatasetError::format(path, e.to_string()))?;
        let label_ids: Vec<u16> = summary
            .channels
            .values()
            .filter(|c| c.topic == TOPIC_LABEL)
            .map(|c| c.id)
            .collect();
        let frames = summary
            .stats
            .as_ref()
            .map(|s| {
                label_ids
                    .iter()
                    .map(|id| s.channel_message_counts.get(id).copied().unwrap_or(0))
                    .sum::<u64>() as usize
            })
            .unwrap_or(0);
        Ok(Self {
            path: path.to_path_buf(),
            map,
            meta,
            frames,
            sha: OnceLock::new(),
        })
    }

    /// The dataset's description.
    pub fn meta(&self) -> &DatasetMeta {
        &self.meta
    }

    /// The route the dataset was collected on.
    pub fn route(&self) -> Result<skylane_core::Route, DatasetError> {
        skylane_core::Route::from_toml_str(&self.meta.route_toml, &self.path)
            .map_err(|e| DatasetError::format(&self.path, format!("embedded route: {e}")))
    }

    /// Frames in the dataset.
    pub fn len(&self) -> usize {
        self.frames
    }

    /// Whether the dataset has no frames.
    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// sha256 of the file (hex), computed on first use.
    pub fn sha256(&self) -> &str {
        self.sha.get_or_init(|| {
            use sha2::{Digest, Sha256};
            hex::encode(Sha256::digest(&self.map[..]))
        })
    }

    /// Every frame, in file order.
    pub fn frames(&self) -> impl Iterator<Item = Result<Frame, DatasetError>> + '_ {
        FrameIter::new(self, true).map(|r| {
            r.map(|(e, img, time_s)| Frame {
                path: e.path,
                step: e.step,
                time_s,
                pose: e.pose,
                label: e.label,
                image: img.unwrap_or_default(),
            })
        })
    }

    /// Every frame's label and pose, without decoding images.
    pub fn labels(&self) -> Result<Vec<LabelEntry>, DatasetError> {
        FrameIter::new(self, false)
            .map(|r| r.map(|(e, _, _)| e))
            .collect()
    }
}

#[allow(unsafe_code)]
fn map_file(file: &File) -> std::io::Result<memmap2::Mmap> {
    // SAFETY: datasets are written once to a temporary name and renamed into place; nothing
    // writes to a finished dataset, so the mapped bytes do not change under us.
    unsafe { memmap2::Mmap::map(file) }
}

#[derive(Default)]
struct Pending {
    image: Option<image::RgbImage>,
    pose: Option<Pose>,
    label: Option<LabelRecord>,
}

type FrameParts = (LabelEntry, Option<image::RgbImage>, f64);

/// Joins the image, pose and label messages of each frame (they share a sequence number).
struct FrameIter<'a> {
    reader: &'a DatasetReader,
    stream: Option<mcap::MessageStream<'a>>,
    pending: HashMap<u32, Pending>,
    images: bool,
    failed: bool,
}

impl<'a> FrameIter<'a> {
    fn new(reader: &'a DatasetReader, images: bool) -> Self {
        let stream = mcap::MessageStream::new(&reader.map).ok();
        Self {
            reader,
            stream,
            pending: HashMap::new(),
            images,
            failed: false,
        }
    }

    fn fail(&mut self, reason: String) -> Option<Result<FrameParts, DatasetError>> {
        self.failed = true;
        Some(Err(DatasetError::format(&self.reader.path, reason)))
    }
}

impl Iterator for FrameIter<'_> {
    type Item = Result<FrameParts, DatasetError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let Some(stream) = self.stream.as_mut() else {
            return self.fail("not an MCAP file".into());
        };
        loop {
            let msg = match stream.next() {
                None => {
                    if self.pending.is_empty() {
                        return None;
                    }
                    let n = self.pending.len();
                    return self.fail(format!("{n} frame(s) lack their image, pose or label"));
                }
                Some(Err(e)) => {
                    self.failed = true;
                    return Some(Err(DatasetError::mcap(&self.reader.path, e)));
                }
                Some(Ok(m)) => m,
            };
            let seq = msg.sequence;
            let topic = msg.channel.topic.as_str();
            let entry = self.pending.entry(seq).or_default();
            match topic {
                TOPIC_IMAGE => {
                    if self.images {
                        match msgs::decode_raw_image(&msg.data) {
                            Ok(img) => entry.image = Some(img),
                            Err(e) => return self.fail(format!("frame {seq}: image: {e}")),
                        }
                    } else {
                        entry.image = Some(image::RgbImage::default());
                    }
                }
                TOPIC_POSE => match msgs::decode_pose(&msg.data) {
                    Ok(p) => entry.pose = Some(p),
                    Err(e) => return self.fail(format!("frame {seq}: pose: {e}")),
                },
                TOPIC_LABEL => match serde_json::from_slice::<LabelRecord>(&msg.data) {
                    Ok(l) => entry.label = Some(l),
                    Err(e) => return self.fail(format!("frame {seq}: label: {e}")),
                },
                _ => continue,
            }
            let done = entry.image.is_some() && entry.pose.is_some() && entry.label.is_some();
            if done {
                let Some(p) = self.pending.remove(&seq) else {
                    continue;
                };
                let (Some(label), Some(pose)) = (p.label, p.pose) else {
                    continue;
                };
                let img = if self.images { p.image } else { None };
                return Some(Ok((
                    LabelEntry {
                        path: label.path,
                        step: label.step,
                        label: FrameLabel {
                            yaw_rad: label.yaw_rad,
                            next_waypoint: label.next_waypoint,
                        },
                        pose,
                    },
                    img,
                    label.time_s,
                )));
            }
        }
    }
}

#[cfg(test)]
mod tests;
