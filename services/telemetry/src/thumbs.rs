//! The latest camera thumbnail of every drone (a small JPEG each drone publishes on
//! `keys::thumbnail(id)` about once a second), for the dashboard and the Foxglove feed.
//!
//! Nothing a peer sends is trusted: a thumbnail must fit in
//! [`wire::THUMBNAIL_MAX_BYTES`](skylane_core::wire::THUMBNAIL_MAX_BYTES), be framed as a
//! JPEG and have a header that decodes to a sane size; at most
//! [`MAX_THUMBNAIL_DRONES`](crate::defaults::MAX_THUMBNAIL_DRONES) drones are kept.

use crate::defaults::MAX_THUMBNAIL_DRONES;
use skylane_core::wire::{is_jpeg, THUMBNAIL_MAX_BYTES};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Largest thumbnail side accepted, pixels.
pub const MAX_SIDE_PX: u32 = 1024;

/// One thumbnail.
#[derive(Debug, Clone, PartialEq)]
pub struct Thumbnail {
    /// The JPEG bytes, as received.
    pub jpeg: Arc<[u8]>,
    /// Width, pixels (from the JPEG header).
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// When it arrived, milliseconds since the Unix epoch.
    pub arrival_ms: u64,
    /// Counts up with every thumbnail of this drone (the page asks for it by version).
    pub version: u64,
}

/// Why a thumbnail was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ThumbnailError {
    /// Larger than the wire's limit.
    #[error("thumbnail of {0} bytes is larger than {THUMBNAIL_MAX_BYTES}")]
    TooLarge(usize),
    /// Not a JPEG, or its header does not decode.
    #[error("thumbnail is not a JPEG: {0}")]
    NotJpeg(String),
    /// A side is zero or larger than [`MAX_SIDE_PX`].
    #[error("thumbnail of {0}x{1} pixels")]
    BadSize(u32, u32),
    /// Already [`MAX_THUMBNAIL_DRONES`] drones and this is a new one.
    #[error("thumbnails of {MAX_THUMBNAIL_DRONES} drones already kept")]
    TooManyDrones,
}

/// Checks a thumbnail and returns its size (width, height).
pub fn check(jpeg: &[u8]) -> Result<(u32, u32), ThumbnailError> {
    if jpeg.len() > THUMBNAIL_MAX_BYTES {
        return Err(ThumbnailError::TooLarge(jpeg.len()));
    }
    if !is_jpeg(jpeg) {
        return Err(ThumbnailError::NotJpeg("no JPEG start/end markers".into()));
    }
    let (w, h) =
        image::ImageReader::with_format(std::io::Cursor::new(jpeg), image::ImageFormat::Jpeg)
            .into_dimensions()
            .map_err(|e| ThumbnailError::NotJpeg(e.to_string()))?;
    if w == 0 || h == 0 || w > MAX_SIDE_PX || h > MAX_SIDE_PX {
        return Err(ThumbnailError::BadSize(w, h));
    }
    Ok((w, h))
}

/// The latest thumbnail per drone; shared by the Zenoh subscriber, the dashboard and the
/// Foxglove feed.
#[derive(Debug, Default)]
pub struct Thumbnails {
    latest: Mutex<HashMap<String, Thumbnail>>,
}

impl Thumbnails {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Thumbnail>> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Takes a thumbnail of `drone_id` that arrived at `arrival_ms`.
    pub fn insert(
        &self,
        drone_id: &str,
        jpeg: &[u8],
        arrival_ms: u64,
    ) -> Result<(), ThumbnailError> {
        let (width, height) = check(jpeg)?;
        let mut g = self.lock();
        let version = match g.get(drone_id) {
            Some(t) => t.version + 1,
            None if g.len() >= MAX_THUMBNAIL_DRONES => return Err(ThumbnailError::TooManyDrones),
            None => 1,
        };
        g.insert(
            drone_id.to_string(),
            Thumbnail {
                jpeg: Arc::from(jpeg),
                width,
                height,
                arrival_ms,
                version,
            },
        );
        Ok(())
    }

    /// The latest thumbnail of a drone.
    pub fn get(&self, drone_id: &str) -> Option<Thumbnail> {
        self.lock().get(drone_id).cloned()
    }

    /// Every drone's latest version.
    pub fn versions(&self) -> Vec<(String, u64)> {
        self.lock()
            .iter()
            .map(|(d, t)| (d.clone(), t.version))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb([10, 200, 30]));
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 70)
            .encode(img.as_raw(), w, h, image::ExtendedColorType::Rgb8)
            .expect("encode");
        out
    }

    #[test]
    fn keeps_the_latest_valid_thumbnail_and_refuses_the_rest() {
        let t = Thumbnails::default();
        t.insert("d1", &jpeg(160, 90), 5).expect("valid");
        t.insert("d1", &jpeg(80, 45), 6).expect("valid");
        let got = t.get("d1").expect("kept");
        assert_eq!(
            (got.width, got.height, got.version, got.arrival_ms),
            (80, 45, 2, 6)
        );
        assert!(matches!(
            t.insert("d1", b"not a jpeg", 7),
            Err(ThumbnailError::NotJpeg(_))
        ));
        // Framed like a JPEG, but the header is garbage.
        assert!(matches!(
            t.insert("d1", &[0xFF, 0xD8, 1, 2, 3, 0xFF, 0xD9], 7),
            Err(ThumbnailError::NotJpeg(_))
        ));
        let mut big = jpeg(16, 16);
        big.splice(2..2, vec![0u8; THUMBNAIL_MAX_BYTES]);
        assert!(matches!(
            t.insert("d1", &big, 7),
            Err(ThumbnailError::TooLarge(_))
        ));
        assert!(matches!(
            t.insert("d2", &jpeg(2000, 8), 7),
            Err(ThumbnailError::BadSize(2000, 8))
        ));
        assert_eq!(t.get("d1").expect("still").version, 2);
        assert_eq!(t.versions(), vec![("d1".to_string(), 2)]);
    }
}
