//! Encoding and decoding of the Foxglove messages skylane writes, using the `foxglove`
//! crate's generated protobuf types (the exact schemas Foxglove Studio knows).

use foxglove::messages::{Pose as FgPose, PoseInFrame, Quaternion, RawImage, Timestamp, Vector3};
use foxglove::{Decode, Encode};
use skylane_core::{wrap_angle, Pose};

/// Frame id of poses: the route's world frame.
pub const WORLD_FRAME: &str = "world";
/// Frame id of camera images.
pub const CAMERA_FRAME: &str = "camera";

/// Why a message could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum MsgError {
    /// Not valid protobuf for the schema.
    #[error("protobuf: {0}")]
    Protobuf(String),
    /// Valid protobuf, but not what skylane writes.
    #[error("{0}")]
    Content(String),
}

fn timestamp(t_ns: u64) -> Timestamp {
    Timestamp::new((t_ns / 1_000_000_000) as u32, (t_ns % 1_000_000_000) as u32)
}

fn encode<T: Encode>(m: &T) -> Vec<u8> {
    let mut buf = Vec::with_capacity(m.encoded_len().unwrap_or(256));
    // Encoding into a growable Vec cannot run out of space.
    let _ = m.encode(&mut buf);
    buf
}

/// A pose as `foxglove.PoseInFrame` bytes.
pub fn encode_pose(t_ns: u64, pose: &Pose) -> Vec<u8> {
    let q = pose.orientation();
    encode(&PoseInFrame {
        timestamp: Some(timestamp(t_ns)),
        frame_id: WORLD_FRAME.to_string(),
        pose: Some(FgPose {
            position: Some(Vector3 {
                x: pose.x,
                y: pose.y,
                z: pose.z,
            }),
            orientation: Some(Quaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            }),
        }),
    })
}

/// A pose from `foxglove.PoseInFrame` bytes (the heading from the quaternion's rotation
/// about z).
pub fn decode_pose(bytes: &[u8]) -> Result<Pose, MsgError> {
    let m = PoseInFrame::decode(bytes).map_err(|e| MsgError::Protobuf(e.to_string()))?;
    let p = m
        .pose
        .ok_or_else(|| MsgError::Content("PoseInFrame without a pose".into()))?;
    let pos = p
        .position
        .ok_or_else(|| MsgError::Content("pose without a position".into()))?;
    let q = p
        .orientation
        .ok_or_else(|| MsgError::Content("pose without an orientation".into()))?;
    // Yaw about +z, counter-clockwise from +x, of the quaternion's rotation.
    let ccw = (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z));
    Ok(Pose {
        x: pos.x,
        y: pos.y,
        z: pos.z,
        yaw: wrap_angle(std::f64::consts::FRAC_PI_2 - ccw),
    })
}

/// An RGB8 image as `foxglove.RawImage` bytes.
pub fn encode_raw_image(t_ns: u64, img: &image::RgbImage) -> Vec<u8> {
    let (w, h) = img.dimensions();
    encode(&RawImage {
        timestamp: Some(timestamp(t_ns)),
        frame_id: CAMERA_FRAME.to_string(),
        width: w,
        height: h,
        encoding: "rgb8".to_string(),
        step: w * 3,
        data: foxglove::bytes::Bytes::copy_from_slice(img.as_raw()),
    })
}

/// An RGB8 image from `foxglove.RawImage` bytes (`rgb8`, any row padding).
pub fn decode_raw_image(bytes: &[u8]) -> Result<image::RgbImage, MsgError> {
    let m = RawImage::decode(bytes).map_err(|e| MsgError::Protobuf(e.to_string()))?;
    if m.encoding != "rgb8" {
        return Err(MsgError::Content(format!(
            "image encoding `{}` (only rgb8 is read)",
            m.encoding
        )));
    }
    let (w, h, step) = (m.width as usize, m.height as usize, m.step as usize);
    if step < w * 3 || m.data.len() < step * h {
        return Err(MsgError::Content(format!(
            "{w}x{h} image with step {step} needs {} bytes, has {}",
            step * h,
            m.data.len()
        )));
    }
    let mut px = Vec::with_capacity(w * h * 3);
    for row in 0..h {
        px.extend_from_slice(&m.data[row * step..row * step + w * 3]);
    }
    image::RgbImage::from_raw(m.width, m.height, px)
        .ok_or_else(|| MsgError::Content("image buffer size mismatch".into()))
}

/// The schema (name, encoding, data) of a Foxglove message type.
pub fn schema_of<T: Encode>() -> (String, String, Vec<u8>) {
    match T::get_schema() {
        Some(s) => (s.name, s.encoding, s.data.into_owned()),
        None => (String::new(), String::new(), Vec::new()),
    }
}

/// The schemas of the messages skylane writes.
pub fn pose_schema() -> (String, String, Vec<u8>) {
    schema_of::<PoseInFrame>()
}
/// The schema of camera images.
pub fn image_schema() -> (String, String, Vec<u8>) {
    schema_of::<RawImage>()
}
