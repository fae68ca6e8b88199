//! # skylane-camera
//!
//! A camera from GStreamer: any pipeline string that ends in an `appsink` (a V4L2 camera on
//! the companion computer, a CSI camera through the vendor's elements, or the simulator's
//! RTP/UDP stream) behind the flight crate's [`skylane_flight::Camera`] trait, and the
//! [`RtpPublisher`] that streams rendered frames so the same GStreamer path runs end to end.
//!
//! ```text
//!   "<source> ! … ! appsink"  ──gst::parse::launch──▶ pipeline (Playing)
//!        appsink (caps video/x-raw,format=RGB; max-buffers 1, drop) ──new-sample──▶ newest
//!        frame { pixels, width, height, pts, arrival Instant, seq }
//!   GstCamera::capture: waits for a frame newer than the last one handed out (and arrived
//!        at least `settle` after the call), resizes it to the backbone's input; none within
//!        `stall_timeout`, or a pipeline error: PlatformError::Camera (the controller's
//!        failsafe), never the old frame again.
//!
//!   RtpPublisher: appsrc (RGB) ! rtpvrawpay ! udpsink host=… port=…
//! ```

pub mod defaults;
mod gst_camera;
mod publisher;

pub use gst_camera::{CameraConfig, FrameInfo, GstCamera};
pub use publisher::RtpPublisher;

/// Errors of the GStreamer camera and publisher.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// GStreamer itself could not start.
    #[error("GStreamer could not start ({0}); install Debian's libgstreamer1.0-0 and gstreamer1.0-plugins-base")]
    Init(String),
    /// The pipeline string does not parse or names an element that is not installed.
    #[error("camera pipeline {pipeline:?}: {message}{hint}")]
    Pipeline {
        /// The pipeline string.
        pipeline: String,
        /// GStreamer's message.
        message: String,
        /// The Debian package with the missing element, when one is missing.
        hint: String,
    },
    /// The pipeline has no appsink.
    #[error(
        "camera pipeline {0:?} has no appsink: end it in `! video/x-raw,format=RGB ! appsink`"
    )]
    NoAppsink(String),
    /// The pipeline would not play.
    #[error("camera pipeline {pipeline:?} would not start: {message}")]
    Start {
        /// The pipeline string.
        pipeline: String,
        /// Why (the bus's error message when there is one).
        message: String,
    },
    /// A frame could not be pushed.
    #[error("RTP publisher: {0}")]
    Push(String),
}

/// The Debian package that ships a GStreamer element, for error messages.
pub fn package_of(element: &str) -> Option<&'static str> {
    let good = [
        "udpsrc",
        "udpsink",
        "rtpjitterbuffer",
        "rtpvrawpay",
        "rtpvrawdepay",
        "rtpjpegpay",
        "rtpjpegdepay",
        "rtph264depay",
        "rtph264pay",
        "v4l2src",
        "jpegdec",
        "jpegenc",
        "souphttpsrc",
        "rtspsrc",
        "matroskademux",
        "qtdemux",
    ];
    let base = [
        "appsink",
        "appsrc",
        "videoconvert",
        "videoscale",
        "videorate",
        "videotestsrc",
        "decodebin",
        "uridecodebin",
        "playbin",
        "tcpclientsrc",
        "tcpserversrc",
    ];
    let bad = ["h264parse", "nvh264dec", "kmssink", "srtsrc"];
    let core = [
        "fakesink",
        "fakesrc",
        "queue",
        "tee",
        "filesrc",
        "filesink",
        "identity",
        "capsfilter",
    ];
    if good.contains(&element) {
        Some("gstreamer1.0-plugins-good")
    } else if base.contains(&element) {
        Some("gstreamer1.0-plugins-base")
    } else if bad.contains(&element) {
        Some("gstreamer1.0-plugins-bad")
    } else if core.contains(&element) {
        Some("libgstreamer1.0-0")
    } else if element.starts_with("avdec_") || element.starts_with("avenc_") {
        Some("gstreamer1.0-libav")
    } else if element == "x264enc" {
        Some("gstreamer1.0-plugins-ugly")
    } else {
        None
    }
}

/// The hint for a parse error's message: `no element "rtpvrawdepay"` names the package.
pub(crate) fn missing_element_hint(message: &str) -> String {
    let name = message
        .split("no element")
        .nth(1)
        .and_then(|s| s.split('"').nth(1))
        .map(str::to_string);
    match name {
        Some(n) => match package_of(&n) {
            Some(p) => format!(" (the element {n} is not installed: apt-get install {p})"),
            None => format!(" (the element {n} is not installed)"),
        },
        None => String::new(),
    }
}

/// Initialises GStreamer once.
pub(crate) fn init() -> Result<(), CameraError> {
    gstreamer::init().map_err(|e| CameraError::Init(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_element_names_its_package() {
        let h = missing_element_hint("no element \"rtpvrawdepay\"");
        assert!(h.contains("gstreamer1.0-plugins-good"), "{h}");
        assert!(missing_element_hint("syntax error").is_empty());
        assert_eq!(package_of("appsink"), Some("gstreamer1.0-plugins-base"));
        assert_eq!(package_of("avdec_h264"), Some("gstreamer1.0-libav"));
    }
}
