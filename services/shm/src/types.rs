//! The fixed-layout types that live in shared memory.
//!
//! iceoryx2's `ZeroCopySend` derive expands to an `unsafe impl`; the workspace denies
//! `unsafe_code`, so this one module allows it.
// SAFETY: the only unsafe code here is what `#[derive(ZeroCopySend)]` generates. The derive
// checks at compile time that every field is itself `ZeroCopySend` (plain integers, floats
// and byte arrays: no pointers, no heap, no process-local handles), and every type is
// `#[repr(C)]`, so its layout is the same in every process that maps the memory.
#![allow(unsafe_code)]

use iceoryx2::prelude::ZeroCopySend;
use skylane_core::wire::{ModelRefusal, ModelStatus, RefusalKind, YawCommand, YAW_COMMAND_VERSION};

/// Version of [`FrameHeader`]'s layout (also in its iceoryx2 type name).
pub const FRAME_FORMAT_VERSION: u32 = 1;
/// Pixel format code: 8-bit RGB, rows top to bottom, no padding (`width * 3` bytes a row).
pub const PIXEL_FORMAT_RGB8: u32 = 1;
/// Sequence number of the pre-flight probe frame: before take-off the controller sends one
/// frame with it and flies only once a finite command answers it (the inference has a
/// verified model loaded and answering). No flight reaches it (one step a nanosecond would
/// take 584 years); the inference resets its model after answering it, so a GRU's window
/// does not keep it.
pub const PROBE_FRAME_SEQ: u64 = u64::MAX;
/// Length of a sha256 in lowercase hex.
pub const SHA256_HEX_LEN: usize = 64;

/// The header in front of every frame's pixel bytes.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("skylane.FrameHeader.v1")]
#[repr(C)]
pub struct FrameHeader {
    /// Always [`FRAME_FORMAT_VERSION`] when written by this build.
    pub format_version: u32,
    /// Pixel format code ([`PIXEL_FORMAT_RGB8`]).
    pub pixel_format: u32,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Frame sequence number, from 0 per flight.
    pub seq: u64,
    /// Flight time at capture, seconds (simulation time under the lock-step clock).
    pub time_s: f64,
    /// Wall-clock capture time, nanoseconds since the Unix epoch (for latency figures).
    pub stamp_unix_ns: u64,
}

impl FrameHeader {
    /// A header for an RGB8 frame.
    pub fn rgb8(seq: u64, time_s: f64, width: u32, height: u32) -> Self {
        Self {
            format_version: FRAME_FORMAT_VERSION,
            pixel_format: PIXEL_FORMAT_RGB8,
            width,
            height,
            seq,
            time_s,
            stamp_unix_ns: unix_ns(),
        }
    }

    /// Bytes the pixels of this header take, if its format is known.
    pub fn expected_len(&self) -> Option<usize> {
        match self.pixel_format {
            PIXEL_FORMAT_RGB8 => (self.width as usize)
                .checked_mul(self.height as usize)
                .and_then(|n| n.checked_mul(3)),
            _ => None,
        }
    }
}

/// Nanoseconds since the Unix epoch, now (0 if the clock is before 1970).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// A yaw command in shared memory: the fixed-layout form of [`YawCommand`], with the
/// registry version and [`ModelStatus`] of the model that computed it.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("skylane.CommandMsg.v2")]
#[repr(C)]
pub struct CommandMsg {
    /// [`YAW_COMMAND_VERSION`] when written by this build.
    pub format_version: u32,
    /// Bytes of `model_sha256` used (64 for a sha256, 0 for none).
    pub sha_len: u32,
    /// Sequence number of the frame this answers.
    pub frame_seq: u64,
    /// Relative yaw, radians.
    pub yaw_rad: f64,
    /// Time the model took, microseconds.
    pub compute_us: u64,
    /// Registry version of the model, 0 when unknown.
    pub model_version: u64,
    /// Wall-clock send time, nanoseconds since the Unix epoch.
    pub stamp_unix_ns: u64,
    /// 1 when the model's signed manifest has expired ([`ModelStatus::stale`]), else 0.
    pub model_stale: u32,
    /// [`RefusalKind::code`] of the last model refused since this one was installed, 0 for
    /// none.
    pub refusal_kind: u32,
    /// Registry version of that refused model, 0 when unknown.
    pub refused_version: u64,
    /// sha256 of the model artifact, lowercase hex ASCII.
    pub model_sha256: [u8; SHA256_HEX_LEN],
}

/// A command that does not decode into a [`YawCommand`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandDecodeError {
    /// Unknown layout version.
    #[error(transparent)]
    Version(#[from] skylane_core::wire::VersionError),
    /// The sha256 field is not ASCII hex.
    #[error("model sha256 field is not hex ASCII")]
    BadSha,
}

impl CommandMsg {
    /// The shared-memory form of `cmd`; `model_version` is the registry version if known
    /// (the model's status is none: see [`CommandMsg::with_status`]).
    pub fn from_command(cmd: &YawCommand, model_version: Option<u64>) -> Self {
        let mut sha = [0u8; SHA256_HEX_LEN];
        let src = cmd.model_sha256.as_bytes();
        let n = src.len().min(SHA256_HEX_LEN);
        sha[..n].copy_from_slice(&src[..n]);
        Self {
            format_version: cmd.format_version,
            sha_len: n as u32,
            frame_seq: cmd.frame_seq,
            yaw_rad: cmd.yaw_rad,
            compute_us: cmd.compute_us,
            model_version: model_version.unwrap_or(0),
            stamp_unix_ns: unix_ns(),
            model_stale: 0,
            refusal_kind: 0,
            refused_version: 0,
            model_sha256: sha,
        }
    }

    /// The same command carrying the model's `status`.
    pub fn with_status(mut self, status: &ModelStatus) -> Self {
        self.model_stale = u32::from(status.stale);
        self.refusal_kind = status.refused.map_or(0, |r| r.kind.code());
        self.refused_version = status.refused.and_then(|r| r.version).unwrap_or(0);
        self
    }

    /// The registry version, if known.
    pub fn model_version(&self) -> Option<u64> {
        (self.model_version != 0).then_some(self.model_version)
    }

    /// The model's status as the inference reported it.
    pub fn model_status(&self) -> ModelStatus {
        ModelStatus {
            stale: self.model_stale != 0,
            refused: RefusalKind::from_code(self.refusal_kind).map(|kind| ModelRefusal {
                version: (self.refused_version != 0).then_some(self.refused_version),
                kind,
            }),
        }
    }

    /// Decodes into the wire type, checking the version.
    pub fn to_command(&self) -> Result<YawCommand, CommandDecodeError> {
        skylane_core::wire::check_version("yaw command", self.format_version, YAW_COMMAND_VERSION)?;
        let n = (self.sha_len as usize).min(SHA256_HEX_LEN);
        let sha = &self.model_sha256[..n];
        if !sha.iter().all(|b| b.is_ascii_hexdigit()) {
            return Err(CommandDecodeError::BadSha);
        }
        Ok(YawCommand {
            format_version: self.format_version,
            frame_seq: self.frame_seq,
            yaw_rad: self.yaw_rad,
            model_sha256: String::from_utf8_lossy(sha).into_owned(),
            compute_us: self.compute_us,
        })
    }
}
