//! Versioned serde types that cross process and machine boundaries: the yaw command the
//! inference service answers a frame with, the telemetry sample a drone publishes each
//! step, and the manifest of a model artifact. Each carries `format_version`; a reader
//! refuses a version it does not know with [`check_version`].
//!
//! The transports (iceoryx2 service names, Zenoh key expressions) are documented with the
//! services that use them; these are only the payloads.

use crate::geometry::Pose;
use serde::{Deserialize, Serialize};

/// Format version of [`YawCommand`].
pub const YAW_COMMAND_VERSION: u32 = 1;
/// Format version of [`TelemetrySample`] (2: flight states of the strict judge, the
/// outcome on the last sample, the model's status).
pub const TELEMETRY_VERSION: u32 = 2;
/// Format version of [`ModelManifest`].
pub const MODEL_MANIFEST_VERSION: u32 = 1;
/// Largest telemetry sample a reader takes, bytes of JSON. A sample is well under 1 KiB;
/// the fleet's router drops bigger puts on telemetry keys and the telemetry service drops
/// (and counts) what still comes, so no sender makes the ground parse megabytes.
pub const MAX_TELEMETRY_SAMPLE_BYTES: usize = 16 * 1024;

/// Format version of [`ResendRequest`].
pub const RESEND_VERSION: u32 = 1;
/// Largest resend request a drone reads, bytes of JSON (the telemetry service sends at most
/// [`MAX_RESEND_RANGES`] ranges, well under this).
pub const MAX_RESEND_REQUEST_BYTES: usize = 8 * 1024;
/// Most sequence ranges in one resend request; a drone ignores the ones past it.
pub const MAX_RESEND_RANGES: usize = 64;
/// Most samples a drone puts again for one resend request, all ranges together.
pub const MAX_RESEND_SAMPLES: u64 = 1_024;

/// Largest camera thumbnail (one JPEG on `keys::thumbnail`) a drone sends or the ground
/// accepts, bytes.
pub const THUMBNAIL_MAX_BYTES: usize = 64 * 1024;

/// Whether `bytes` can be one JPEG image: the start-of-image marker first, the end-of-image
/// marker last (the reader still decodes the header before it trusts the size).
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.len() >= 4 && bytes.starts_with(&[0xFF, 0xD8]) && bytes.ends_with(&[0xFF, 0xD9])
}

/// A payload of a format version this build does not read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what}: format version {found} is not supported (this build reads version {supported})")]
pub struct VersionError {
    /// Which payload.
    pub what: &'static str,
    /// The version found.
    pub found: u32,
    /// The version this build reads.
    pub supported: u32,
}

/// Refuses a payload whose version is not `supported`.
pub fn check_version(what: &'static str, found: u32, supported: u32) -> Result<(), VersionError> {
    if found == supported {
        Ok(())
    } else {
        Err(VersionError {
            what,
            found,
            supported,
        })
    }
}

/// The inference service's answer to one camera frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct YawCommand {
    /// Always [`YAW_COMMAND_VERSION`] when written by this build.
    pub format_version: u32,
    /// Sequence number of the frame this answers.
    pub frame_seq: u64,
    /// Relative yaw to turn by, radians, (-π, π].
    pub yaw_rad: f64,
    /// sha256 of the model artifact that computed it (hex).
    pub model_sha256: String,
    /// Time the model took for this frame, microseconds.
    pub compute_us: u64,
}

/// State of a drone's flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlightState {
    /// Following commands.
    Flying,
    /// No finite command within the timeout: holding heading, hovering.
    Failsafe,
    /// The failsafe outlasted its limit: descending to land.
    Landing,
    /// Landed after a failsafe (the flight is over).
    LandedFailsafe,
    /// Hit an object or the ground (the flight is over).
    Crashed,
    /// The flight is over otherwise (completed, missed a waypoint, drifted, timed out, or
    /// stopped); the last sample's `outcome` says which.
    Done,
}

impl FlightState {
    /// The flight is over.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            FlightState::LandedFailsafe | FlightState::Crashed | FlightState::Done
        )
    }
}

/// Why the drone refused a model the registry offered (the wire form of the follower's
/// refusals; [`ModelStatus::refused`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefusalKind {
    /// The manifest does not parse or has an unknown format version.
    Malformed,
    /// The signature does not verify.
    BadSignature,
    /// Signed by a key the drone's signed key list does not hold (or holds no more).
    UnknownKey,
    /// The signed key list is expired, rolled back, or not signed by the root.
    BadKeyList,
    /// For another route.
    WrongRoute,
    /// Trained on another backbone.
    WrongBackbone,
    /// Larger than allowed, or more bytes or chunks than signed.
    TooLarge,
    /// The artifact came short.
    Truncated,
    /// The artifact's bytes do not hash to the signed sha256.
    Sha256Mismatch,
    /// The artifact does not unpack, or its content differs from the signed manifest.
    BadContent,
    /// The manifest's signed expiry has passed.
    Expired,
    /// An older version than one already verified.
    Rollback,
    /// The inference process could not load the model or answer a probe frame with it.
    LoadFailed,
    /// Anything else.
    Other,
}

impl RefusalKind {
    /// Every kind, in code order ([`RefusalKind::code`] is the index + 1).
    pub const ALL: [RefusalKind; 14] = [
        RefusalKind::Malformed,
        RefusalKind::BadSignature,
        RefusalKind::UnknownKey,
        RefusalKind::BadKeyList,
        RefusalKind::WrongRoute,
        RefusalKind::WrongBackbone,
        RefusalKind::TooLarge,
        RefusalKind::Truncated,
        RefusalKind::Sha256Mismatch,
        RefusalKind::BadContent,
        RefusalKind::Expired,
        RefusalKind::Rollback,
        RefusalKind::LoadFailed,
        RefusalKind::Other,
    ];

    /// The fixed-layout code (1-based; 0 means "no refusal" in shared memory).
    pub fn code(self) -> u32 {
        Self::ALL
            .iter()
            .position(|k| *k == self)
            .map_or(0, |i| i as u32 + 1)
    }

    /// The kind of a fixed-layout code; `None` for 0, [`RefusalKind::Other`] for a code
    /// this build does not know.
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => None,
            c => Some(
                Self::ALL
                    .get(c as usize - 1)
                    .copied()
                    .unwrap_or(RefusalKind::Other),
            ),
        }
    }
}

/// A model the drone refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelRefusal {
    /// The refused manifest's registry version, when it could be read.
    pub version: Option<u64>,
    /// Why.
    pub kind: RefusalKind,
}

/// What a drone knows about the model it flies: computed by the inference process, carried
/// to the controller in every command and to the ground in every telemetry sample.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelStatus {
    /// The signed manifest of the model flying has expired and no newer one verified: the
    /// drone flies on (a frozen registry must not ground a fleet) but says so.
    #[serde(default)]
    pub stale: bool,
    /// The last model refused since the current one was installed, if any.
    #[serde(default)]
    pub refused: Option<ModelRefusal>,
}

/// One telemetry sample, published by a drone each step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetrySample {
    /// Always [`TELEMETRY_VERSION`] when written by this build.
    pub format_version: u32,
    /// The drone's id.
    pub drone_id: String,
    /// The flight's id (unique per drone and take-off).
    pub flight_id: String,
    /// The route flown.
    pub route: String,
    /// Sequence number, from 0, one per step, no gaps at the sender.
    pub seq: u64,
    /// Seconds since the flight started.
    pub time_s: f64,
    /// The drone's pose (ground truth in simulation; the estimator's elsewhere).
    pub pose: Pose,
    /// The last yaw command applied, radians, if any.
    pub last_command_rad: Option<f64>,
    /// sha256 of the model that produced the last command, if any.
    pub model_sha256: Option<String>,
    /// Registry version of that model, if known.
    pub model_version: Option<u64>,
    /// The model's status (stale manifest, last refusal), as the inference reported it with
    /// the last command.
    #[serde(default)]
    pub model_status: ModelStatus,
    /// Flight state.
    pub state: FlightState,
    /// How the flight ended, on its last sample only (the drone's own judgement: the ground
    /// recomputes the figures, but only the drone sees a collision).
    #[serde(default)]
    pub outcome: Option<crate::metrics::Completion>,
}

/// The telemetry service's request that a drone put again the samples of one flight the
/// ground is missing (they were put, but never arrived: the transport is reliable hop by
/// hop only). The drone answers from the samples it keeps after sending; what it no longer
/// holds stays missing, and the ground keeps counting it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResendRequest {
    /// Always [`RESEND_VERSION`] when written by this build.
    pub format_version: u32,
    /// The flight the samples belong to.
    pub flight_id: String,
    /// Missing sequence numbers as half-open ranges `[start, end)`, at most
    /// [`MAX_RESEND_RANGES`] of them.
    pub ranges: Vec<[u64; 2]>,
}

/// Why a resend request was not believed.
#[derive(Debug, thiserror::Error)]
pub enum ResendRequestError {
    /// Larger than [`MAX_RESEND_REQUEST_BYTES`].
    #[error("resend request of {0} bytes is over the {MAX_RESEND_REQUEST_BYTES}-byte limit")]
    TooLarge(usize),
    /// Not a request's JSON.
    #[error("resend request: {0}")]
    Json(#[from] serde_json::Error),
    /// A format version this build does not read.
    #[error(transparent)]
    Version(#[from] VersionError),
}

impl ResendRequest {
    /// Refuses a payload of `len` bytes before it is even copied out of the transport.
    pub fn check_size(len: usize) -> Result<(), ResendRequestError> {
        if len > MAX_RESEND_REQUEST_BYTES {
            Err(ResendRequestError::TooLarge(len))
        } else {
            Ok(())
        }
    }

    /// Parses a request as it came on the wire: size, JSON and version checked.
    pub fn parse(payload: &[u8]) -> Result<Self, ResendRequestError> {
        Self::check_size(payload.len())?;
        let r: Self = serde_json::from_slice(payload)?;
        check_version("resend request", r.format_version, RESEND_VERSION)?;
        Ok(r)
    }

    /// The telemetry service's answer to a drone's [`ReceiptQuery`]: the first missing
    /// ranges of `flight_id` below `next_seq` (one past the newest sample it has; 0 for a
    /// flight it never heard of), then everything from `next_seq` on.
    pub fn receipt(flight_id: &str, missing: &[[u64; 2]], next_seq: u64) -> Self {
        let mut ranges: Vec<[u64; 2]> = missing
            .iter()
            .copied()
            .filter(|[s, e]| s < e && *e <= next_seq)
            .take(MAX_RESEND_RANGES - 1)
            .collect();
        ranges.push([next_seq, u64::MAX]);
        Self {
            format_version: RESEND_VERSION,
            flight_id: flight_id.to_string(),
            ranges,
        }
    }

    /// Whether `seq` is in one of the first [`MAX_RESEND_RANGES`] ranges.
    pub fn wants(&self, seq: u64) -> bool {
        self.ranges
            .iter()
            .take(MAX_RESEND_RANGES)
            .any(|[start, end]| *start <= seq && seq < *end)
    }
}

/// A drone's question when its flight's telemetry has all been put: which of the flight's
/// samples the ground lacks (`keys::telemetry_receipt`). The answer is a
/// [`ResendRequest::receipt`]; a sample lost after the newest one the ground has (the
/// flight's last samples) is found only this way, since no later sample shows the gap.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReceiptQuery {
    /// Always [`RESEND_VERSION`] when written by this build.
    pub format_version: u32,
    /// The flight asked about.
    pub flight_id: String,
}

impl ReceiptQuery {
    /// The question about `flight_id`.
    pub fn new(flight_id: &str) -> Self {
        Self {
            format_version: RESEND_VERSION,
            flight_id: flight_id.to_string(),
        }
    }

    /// Parses a query as it came on the wire: size, JSON and version checked (the same
    /// limits as a [`ResendRequest`]).
    pub fn parse(payload: &[u8]) -> Result<Self, ResendRequestError> {
        ResendRequest::check_size(payload.len())?;
        let q: Self = serde_json::from_slice(payload)?;
        check_version("receipt query", q.format_version, RESEND_VERSION)?;
        Ok(q)
    }
}

/// What kind of regressor head a model has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum HeadKind {
    /// Fully connected network on one frame's features.
    Fcnn,
    /// GRU over the last `steps` frames' features.
    Gru {
        /// Frames in the window (2 or 4 in the paper).
        steps: usize,
    },
}

impl std::fmt::Display for HeadKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HeadKind::Fcnn => f.write_str("fcnn"),
            HeadKind::Gru { steps } => write!(f, "gru{steps}"),
        }
    }
}

/// Input normalisation applied before the backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Channel order the network sees: "rgb" or "bgr".
    pub channel_order: String,
    /// Pixel scale before the mean is subtracted (e.g. 255.0 for 0–255 input).
    pub scale: f32,
    /// Per-channel mean, in `channel_order`.
    pub mean: [f32; 3],
    /// Per-channel standard deviation, in `channel_order`.
    pub std: [f32; 3],
}

/// The frozen backbone a head was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackboneSpec {
    /// Human-readable id, e.g. "vgg16-imagenet".
    pub id: String,
    /// sha256 of the backbone weights (hex).
    pub sha256: String,
    /// Input width, pixels.
    pub input_width: u32,
    /// Input height, pixels.
    pub input_height: u32,
    /// Adaptive-average-pool grid applied to pool5: [rows, cols].
    pub feature_grid: [u32; 2],
    /// Length of the feature vector (512 · rows · cols for VGG-16).
    pub feature_dim: usize,
    /// Input normalisation.
    pub normalisation: Normalisation,
}

/// The manifest of a model artifact: everything needed to load it and check that it fits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelManifest {
    /// Always [`MODEL_MANIFEST_VERSION`] when written by this build.
    pub format_version: u32,
    /// The route the model was trained for.
    pub route: String,
    /// The head.
    pub head: HeadKind,
    /// Hidden layer sizes (FCNN) or hidden size (GRU, one entry).
    pub hidden: Vec<usize>,
    /// Dropout probability used in training.
    pub dropout: f32,
    /// The frozen backbone.
    pub backbone: BackboneSpec,
    /// sha256 of the dataset it was trained on (hex).
    pub dataset_sha256: String,
    /// sha256 of the head weights file (hex).
    pub weights_sha256: String,
    /// Final training loss (MSE, rad²).
    pub train_loss: f64,
    /// Final validation loss (MSE, rad²).
    pub val_loss: f64,
    /// Epochs trained.
    pub epochs: usize,
    /// Trained on every N-th frame of each envelope path (1: all). A GRU's window at flight
    /// time spans the same spacing: frames `t, t-N, t-2N, …`. Manifests written before the
    /// field existed read as 1.
    #[serde(default = "one")]
    pub frame_stride: u32,
    /// Trained (and validated) on the samples at every N-th of those frames only (1: every
    /// one): a GRU keeps its window of consecutive frames but learns from a window ending at
    /// every N-th, as many labels as an FCNN at frame stride N. Not written when 1, so
    /// manifests from before the field keep their bytes and their sha256.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub sample_stride: u32,
    /// Creation time, seconds since the Unix epoch.
    pub created_unix_s: u64,
}

fn one() -> u32 {
    1
}

fn is_one(v: &u32) -> bool {
    *v == 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resend_request_is_checked_before_it_is_believed() {
        let r = ResendRequest {
            format_version: RESEND_VERSION,
            flight_id: "f".into(),
            ranges: vec![[3, 5], [9, 10]],
        };
        let back = ResendRequest::parse(&serde_json::to_vec(&r).expect("ser")).expect("parse");
        assert_eq!(back, r);
        assert!(back.wants(3) && back.wants(4) && back.wants(9));
        assert!(!back.wants(5) && !back.wants(2) && !back.wants(10));
        // Another version, garbage and a flood are refused with a reason.
        let v2 = serde_json::to_vec(&ResendRequest {
            format_version: 2,
            ..r.clone()
        })
        .expect("ser");
        assert!(ResendRequest::parse(&v2)
            .expect_err("another version")
            .to_string()
            .contains("format version 2"));
        assert!(ResendRequest::parse(b"{").is_err());
        let big = vec![b' '; MAX_RESEND_REQUEST_BYTES + 1];
        assert!(ResendRequest::parse(&big)
            .expect_err("too big")
            .to_string()
            .contains("limit"));
        assert!(ResendRequest::check_size(MAX_RESEND_REQUEST_BYTES).is_ok());
        // Ranges past the cap are not honoured.
        let many = ResendRequest {
            ranges: (0..100).map(|i| [i * 10, i * 10 + 1]).collect(),
            ..r
        };
        assert!(many.wants(0) && !many.wants(MAX_RESEND_RANGES as u64 * 10));
    }

    #[test]
    fn a_receipt_asks_for_the_gaps_and_everything_past_the_newest() {
        let r = ResendRequest::receipt("f", &[[2, 4], [7, 8]], 10);
        assert_eq!(r.ranges, [[2, 4], [7, 8], [10, u64::MAX]]);
        assert!(r.wants(3) && r.wants(7) && r.wants(10) && r.wants(u64::MAX - 1));
        assert!(!r.wants(4) && !r.wants(9));
        // A flight never heard of: everything. Nonsense ranges are left out.
        let r = ResendRequest::receipt("g", &[[5, 5], [3, 20]], 0);
        assert_eq!(r.ranges, [[0, u64::MAX]]);
        // Many gaps: the open range is kept within the cap.
        let gaps: Vec<[u64; 2]> = (0..100).map(|i| [i * 2, i * 2 + 1]).collect();
        let r = ResendRequest::receipt("f", &gaps, 300);
        assert_eq!(r.ranges.len(), MAX_RESEND_RANGES);
        assert!(r.wants(300));
        // The query round-trips and is checked like a request.
        let q = ReceiptQuery::new("f");
        let back = ReceiptQuery::parse(&serde_json::to_vec(&q).expect("ser")).expect("parse");
        assert_eq!(back, q);
        assert!(ReceiptQuery::parse(br#"{"format_version":9,"flight_id":"f"}"#).is_err());
        assert!(ReceiptQuery::parse(&vec![b' '; MAX_RESEND_REQUEST_BYTES + 1]).is_err());
    }

    #[test]
    fn telemetry_round_trip_and_version_check() {
        let s = TelemetrySample {
            format_version: TELEMETRY_VERSION,
            drone_id: "d1".into(),
            flight_id: "f1".into(),
            route: "blocks-1".into(),
            seq: 7,
            time_s: 1.75,
            pose: Pose::new(1.0, 2.0, 5.0, 0.1),
            last_command_rad: Some(0.01),
            model_sha256: None,
            model_version: Some(3),
            model_status: ModelStatus {
                stale: true,
                refused: Some(ModelRefusal {
                    version: Some(4),
                    kind: RefusalKind::LoadFailed,
                }),
            },
            state: FlightState::Crashed,
            outcome: Some(crate::metrics::Completion::Crashed {
                time_s: 1.75,
                position: [1.0, 2.0, 5.0],
                object: "block 3".into(),
            }),
        };
        let j = serde_json::to_string(&s).expect("ser");
        let back: TelemetrySample = serde_json::from_str(&j).expect("de");
        assert_eq!(back, s);
        assert!(check_version("telemetry", back.format_version, TELEMETRY_VERSION).is_ok());
        let e = check_version("telemetry", 9, TELEMETRY_VERSION).expect_err("v9");
        assert!(e.to_string().contains("version 9"));
    }

    #[test]
    fn refusal_codes_round_trip() {
        for k in RefusalKind::ALL {
            assert_eq!(RefusalKind::from_code(k.code()), Some(k));
        }
        assert_eq!(RefusalKind::from_code(0), None);
        assert_eq!(RefusalKind::from_code(999), Some(RefusalKind::Other));
    }

    #[test]
    fn head_kind_serde() {
        let j = serde_json::to_string(&HeadKind::Gru { steps: 4 }).expect("ser");
        assert_eq!(j, r#"{"kind":"gru","steps":4}"#);
        assert_eq!(HeadKind::Gru { steps: 2 }.to_string(), "gru2");
    }
}
