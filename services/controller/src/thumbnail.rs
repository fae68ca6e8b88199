//! Camera thumbnails for the operator's dashboard: a small JPEG of the camera at a low rate
//! ([`DEFAULT_THUMBNAIL_HZ`]), published on `keys::thumbnail(id)` by the telemetry link.
//!
//! Off the control loop's critical path: the flight loop's observer asks for a frame only
//! when a thumbnail is due (wall clock), copies it into a one-slot hand-off (never waits:
//! a frame is dropped when the previous one is still being encoded), and a `thumbnail`
//! thread shrinks it to [`ThumbnailConfig::width`] pixels wide and encodes the JPEG. On the
//! loop that costs one copy of the frame per thumbnail.

use crate::telemetry::ThumbnailSlot;
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Default thumbnail rate, per second.
pub const DEFAULT_THUMBNAIL_HZ: f64 = 1.0;
/// Default thumbnail width, pixels (the height keeps the camera's aspect ratio).
pub const DEFAULT_THUMBNAIL_WIDTH: u32 = 160;
/// JPEG quality of thumbnails.
pub const THUMBNAIL_JPEG_QUALITY: u8 = 70;

/// How thumbnails are made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThumbnailConfig {
    /// Thumbnails per second (0: none).
    pub rate_hz: f64,
    /// Width, pixels.
    pub width: u32,
}

impl Default for ThumbnailConfig {
    fn default() -> Self {
        Self {
            rate_hz: DEFAULT_THUMBNAIL_HZ,
            width: DEFAULT_THUMBNAIL_WIDTH,
        }
    }
}

/// Errors encoding a thumbnail.
#[derive(Debug, thiserror::Error)]
pub enum ThumbnailError {
    /// The frame is not `width * height * 3` bytes.
    #[error("frame of {got} bytes is not {width}x{height} RGB8")]
    BadFrame {
        /// Bytes given.
        got: usize,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// JPEG encoding failed.
    #[error("JPEG: {0}")]
    Jpeg(String),
    /// Even at the lowest quality tried, larger than the wire allows.
    #[error("thumbnail of {0} bytes is over the wire's limit")]
    TooLarge(usize),
}

/// Shrinks an RGB8 frame to `out_width` pixels wide and encodes it as JPEG.
pub fn encode(
    rgb: &[u8],
    width: u32,
    height: u32,
    out_width: u32,
) -> Result<Vec<u8>, ThumbnailError> {
    let img =
        image::RgbImage::from_raw(width, height, rgb.to_vec()).ok_or(ThumbnailError::BadFrame {
            got: rgb.len(),
            width,
            height,
        })?;
    let w = out_width.clamp(1, width.max(1));
    let h = ((u64::from(height) * u64::from(w)) / u64::from(width.max(1))).max(1) as u32;
    let small = if w == width {
        img
    } else {
        image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
    };
    let mut quality = THUMBNAIL_JPEG_QUALITY;
    loop {
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
            .encode(small.as_raw(), w, h, image::ExtendedColorType::Rgb8)
            .map_err(|e| ThumbnailError::Jpeg(e.to_string()))?;
        if out.len() <= skylane_core::wire::THUMBNAIL_MAX_BYTES {
            return Ok(out);
        }
        if quality <= 20 {
            return Err(ThumbnailError::TooLarge(out.len()));
        }
        quality -= 20;
    }
}

/// Hands frames to the encoding thread at the configured rate.
pub struct Thumbnails {
    period: Duration,
    last: Option<Instant>,
    tx: Option<SyncSender<(Vec<u8>, u32, u32)>>,
    thread: Option<JoinHandle<()>>,
    /// Frames handed over.
    pub offered: u64,
    /// Frames dropped because the previous one was still being encoded.
    pub busy: u64,
}

impl std::fmt::Debug for Thumbnails {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Thumbnails")
            .field("period", &self.period)
            .field("offered", &self.offered)
            .finish_non_exhaustive()
    }
}

impl Thumbnails {
    /// Starts the encoding thread, which publishes into `slot`. `None` when the rate is 0.
    pub fn start(cfg: ThumbnailConfig, slot: ThumbnailSlot) -> Option<Self> {
        if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0) {
            return None;
        }
        let (tx, rx) = sync_channel::<(Vec<u8>, u32, u32)>(1);
        let width = cfg.width;
        let thread = std::thread::Builder::new()
            .name("thumbnail".into())
            .spawn(move || {
                for (rgb, w, h) in rx {
                    match encode(&rgb, w, h, width) {
                        Ok(jpeg) => slot.publish(jpeg),
                        Err(e) => tracing::warn!("thumbnail: {e}"),
                    }
                }
            })
            .map_err(|e| tracing::warn!("thumbnail thread did not start: {e}"))
            .ok()?;
        Some(Self {
            period: Duration::from_secs_f64(1.0 / cfg.rate_hz),
            last: None,
            tx: Some(tx),
            thread: Some(thread),
            offered: 0,
            busy: 0,
        })
    }

    /// Whether a thumbnail is due now.
    pub fn due(&self) -> bool {
        self.last.is_none_or(|t| t.elapsed() >= self.period)
    }

    /// Offers a frame (RGB8); never waits.
    pub fn offer(&mut self, rgb: &[u8], width: u32, height: u32) {
        let Some(tx) = &self.tx else { return };
        self.last = Some(Instant::now());
        match tx.try_send((rgb.to_vec(), width, height)) {
            Ok(()) => self.offered += 1,
            Err(TrySendError::Full(_)) => self.busy += 1,
            Err(TrySendError::Disconnected(_)) => self.tx = None,
        }
    }
}

impl Drop for Thumbnails {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_becomes_a_small_jpeg_of_the_same_aspect() {
        let (w, h) = (512u32, 288u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
        let jpeg = encode(&rgb, w, h, 160).expect("encode");
        assert!(skylane_core::wire::is_jpeg(&jpeg));
        assert!(jpeg.len() <= skylane_core::wire::THUMBNAIL_MAX_BYTES);
        let img =
            image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg).expect("decodes");
        assert_eq!((img.width(), img.height()), (160, 90));
        assert!(matches!(
            encode(&rgb[..10], w, h, 160),
            Err(ThumbnailError::BadFrame { .. })
        ));
        // Smaller than the thumbnail width: kept as it is.
        let tiny = encode(&rgb[..64 * 36 * 3], 64, 36, 160).expect("tiny");
        let img = image::load_from_memory(&tiny).expect("decodes");
        assert_eq!((img.width(), img.height()), (64, 36));
    }
}
