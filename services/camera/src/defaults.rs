//! Every number that defines the camera's behaviour, in one place.

use std::time::Duration;

/// No new frame for this long: the camera has stalled (the controller's failsafe holds).
/// Four frames of a 10 Hz stream, or two of a slow USB camera's 5 Hz.
pub const STALL_TIMEOUT: Duration = Duration::from_millis(400);
/// Wait for the first frame of a pipeline (negotiation, a camera warming up).
pub const FIRST_FRAME_TIMEOUT: Duration = Duration::from_secs(10);
/// RTP payload size: under a 1500-byte Ethernet MTU with IP/UDP/RTP headers.
pub const RTP_MTU: u32 = 1400;
/// The jitter buffer's latency in the receiving pipelines skylane writes, milliseconds.
pub const JITTER_LATENCY_MS: u32 = 50;
/// The RTP payload type of raw video (a dynamic type).
pub const RTP_PAYLOAD_TYPE: u8 = 96;
