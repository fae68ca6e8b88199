//! The camera: a GStreamer pipeline ending in an appsink.

use crate::{defaults, init, missing_element_hint, CameraError};
use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use skylane_core::Pose;
use skylane_flight::{Camera, PlatformError};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// How frames are taken.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraConfig {
    /// Width of the frames handed out (the backbone's input), pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// No new frame for this long: the camera has stalled.
    pub stall_timeout: Duration,
    /// A frame must arrive at least this long after `capture` was called to count (0: any
    /// frame newer than the last one handed out). The lock-step clock sets it to a frame
    /// period so that the frame shows where the vehicle is after the step, not before.
    pub settle: Duration,
    /// Wait for the very first frame.
    pub first_frame_timeout: Duration,
}

impl CameraConfig {
    /// Frames of `width` x `height`, the default stall and first-frame limits, no settle.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            stall_timeout: defaults::STALL_TIMEOUT,
            settle: Duration::ZERO,
            first_frame_timeout: defaults::FIRST_FRAME_TIMEOUT,
        }
    }
}

/// The last frame handed out: when it arrived, its timestamp, its size as captured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameInfo {
    /// Its number in the stream, from 1.
    pub seq: u64,
    /// When the appsink received it.
    pub arrived: Instant,
    /// Its buffer timestamp (PTS), if the pipeline set one.
    pub pts: Option<Duration>,
    /// Width as the pipeline delivered it.
    pub width: u32,
    /// Height as the pipeline delivered it.
    pub height: u32,
}

#[derive(Default)]
struct Newest {
    frame: Option<(FrameInfo, Vec<u8>)>,
    failed: Option<String>,
    seq: u64,
}

struct Shared {
    newest: Mutex<Newest>,
    arrived: Condvar,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Newest> {
        self.newest.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A camera behind a GStreamer pipeline.
pub struct GstCamera {
    cfg: CameraConfig,
    pipeline: gst::Pipeline,
    shared: Arc<Shared>,
    handed: u64,
    last: Option<FrameInfo>,
    bus_thread: Option<std::thread::JoinHandle<()>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
}

impl std::fmt::Debug for GstCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GstCamera")
            .field("cfg", &self.cfg)
            .field("handed", &self.handed)
            .finish_non_exhaustive()
    }
}

/// Packs RGB rows of `stride` bytes into `w * 3`-byte rows.
fn unpad(data: &[u8], w: usize, h: usize, stride: usize) -> Option<Vec<u8>> {
    let row = w * 3;
    if stride < row || data.len() < stride * (h.saturating_sub(1)) + row {
        return None;
    }
    if stride == row {
        return Some(data[..row * h].to_vec());
    }
    let mut out = Vec::with_capacity(row * h);
    for y in 0..h {
        out.extend_from_slice(&data[y * stride..y * stride + row]);
    }
    Some(out)
}

impl GstCamera {
    /// Starts `pipeline` (a `gst-launch-1.0` description ending in an appsink) and waits
    /// for its first frame. Missing elements and pipelines without an appsink are errors
    /// naming the problem (and the Debian package to install).
    pub fn start(pipeline: &str, cfg: CameraConfig) -> Result<Self, CameraError> {
        init()?;
        let el = gst::parse::launch(pipeline).map_err(|e| CameraError::Pipeline {
            pipeline: pipeline.to_string(),
            hint: missing_element_hint(&e.to_string()),
            message: e.to_string(),
        })?;
        let bin = el
            .downcast::<gst::Pipeline>()
            .map_err(|_| CameraError::NoAppsink(pipeline.to_string()))?;
        let sink = bin
            .iterate_sinks()
            .into_iter()
            .filter_map(Result::ok)
            .find_map(|e| e.downcast::<gst_app::AppSink>().ok())
            .ok_or_else(|| CameraError::NoAppsink(pipeline.to_string()))?;
        sink.set_caps(Some(
            &gst::Caps::builder("video/x-raw")
                .field("format", "RGB")
                .build(),
        ));
        sink.set_max_buffers(1);
        sink.set_drop(true);
        sink.set_property("sync", false);
        let shared = Arc::new(Shared {
            newest: Mutex::new(Newest::default()),
            arrived: Condvar::new(),
        });
        let sh = shared.clone();
        sink.set_callbacks(
            gst_app::AppSinkCallbacks::builder()
                .new_sample(move |s| {
                    let sample = s.pull_sample().map_err(|_| gst::FlowError::Eos)?;
                    let arrived = Instant::now();
                    let (Some(buffer), Some(caps)) = (sample.buffer(), sample.caps()) else {
                        return Err(gst::FlowError::Error);
                    };
                    let st = caps.structure(0).ok_or(gst::FlowError::NotNegotiated)?;
                    let w = st
                        .get::<i32>("width")
                        .map_err(|_| gst::FlowError::NotNegotiated)?;
                    let h = st
                        .get::<i32>("height")
                        .map_err(|_| gst::FlowError::NotNegotiated)?;
                    let (w, h) = (w.max(0) as usize, h.max(0) as usize);
                    let map = buffer.map_readable().map_err(|_| gst::FlowError::Error)?;
                    // GStreamer pads RGB rows to 4 bytes.
                    let stride = (w * 3).div_ceil(4) * 4;
                    let stride = if map.len() == w * 3 * h {
                        w * 3
                    } else {
                        stride
                    };
                    let Some(pixels) = unpad(map.as_slice(), w, h, stride) else {
                        return Err(gst::FlowError::Error);
                    };
                    let pts = buffer.pts().map(|t| Duration::from_nanos(t.nseconds()));
                    let mut n = sh.lock();
                    n.seq += 1;
                    n.frame = Some((
                        FrameInfo {
                            seq: n.seq,
                            arrived,
                            pts,
                            width: w as u32,
                            height: h as u32,
                        },
                        pixels,
                    ));
                    drop(n);
                    sh.arrived.notify_all();
                    Ok(gst::FlowSuccess::Ok)
                })
                .build(),
        );
        let bus = bin.bus().ok_or_else(|| CameraError::Start {
            pipeline: pipeline.to_string(),
            message: "the pipeline has no bus".into(),
        })?;
        bin.set_state(gst::State::Playing)
            .map_err(|e| CameraError::Start {
                pipeline: pipeline.to_string(),
                message: bus
                    .timed_pop_filtered(
                        gst::ClockTime::from_mseconds(500),
                        &[gst::MessageType::Error],
                    )
                    .and_then(|m| match m.view() {
                        gst::MessageView::Error(err) => Some(err.error().to_string()),
                        _ => None,
                    })
                    .unwrap_or_else(|| e.to_string()),
            })?;
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (sh, st) = (shared.clone(), stop.clone());
        // The bus: an error or the end of the stream fails every capture from then on.
        let bus_thread = std::thread::Builder::new()
            .name("camera-bus".into())
            .spawn(move || {
                while !st.load(std::sync::atomic::Ordering::Relaxed) {
                    let Some(msg) = bus.timed_pop_filtered(
                        gst::ClockTime::from_mseconds(100),
                        &[gst::MessageType::Error, gst::MessageType::Eos],
                    ) else {
                        continue;
                    };
                    let why = match msg.view() {
                        gst::MessageView::Error(e) => format!(
                            "pipeline error from {}: {} ({})",
                            e.src().map(|s| s.name().to_string()).unwrap_or_default(),
                            e.error(),
                            e.debug().map(|d| d.to_string()).unwrap_or_default()
                        ),
                        _ => "the pipeline's stream ended".to_string(),
                    };
                    tracing::warn!("camera: {why}");
                    sh.lock().failed = Some(why);
                    sh.arrived.notify_all();
                    break;
                }
            })
            .map_err(|e| CameraError::Start {
                pipeline: pipeline.to_string(),
                message: e.to_string(),
            })?;
        let mut cam = Self {
            cfg,
            pipeline: bin,
            shared,
            handed: 0,
            last: None,
            bus_thread: Some(bus_thread),
            stop,
        };
        // The first frame shows the pipeline works (or says why not).
        let first = cam.wait_frame(Instant::now(), cfg.first_frame_timeout);
        if let Err(e) = first {
            return Err(CameraError::Start {
                pipeline: pipeline.to_string(),
                message: e,
            });
        }
        Ok(cam)
    }

    /// The last frame handed out.
    pub fn last_frame(&self) -> Option<FrameInfo> {
        self.last
    }

    /// Frames handed out.
    pub fn frames(&self) -> u64 {
        self.handed
    }

    /// Waits for a frame newer than the last one handed out that arrived at or after
    /// `not_before`; returns its info and pixels (as delivered), and marks it handed out.
    fn wait_frame(
        &mut self,
        not_before: Instant,
        timeout: Duration,
    ) -> Result<(FrameInfo, Vec<u8>), String> {
        let deadline = Instant::now() + timeout;
        let last_seq = self.last.map_or(0, |f| f.seq);
        let mut n = self.shared.lock();
        loop {
            if let Some(why) = &n.failed {
                return Err(why.clone());
            }
            if let Some((info, px)) = &n.frame {
                if info.seq > last_seq && info.arrived >= not_before {
                    let got = (*info, px.clone());
                    drop(n);
                    self.last = Some(got.0);
                    self.handed += 1;
                    return Ok(got);
                }
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(match self.last {
                    Some(f) => format!(
                        "camera stalled: no new frame for {:.0} ms (last frame {} arrived {:.0} ms ago)",
                        timeout.as_secs_f64() * 1e3,
                        f.seq,
                        f.arrived.elapsed().as_secs_f64() * 1e3
                    ),
                    None => format!("no frame from the pipeline within {:.1} s", timeout.as_secs_f64()),
                });
            }
            n = self
                .shared
                .arrived
                .wait_timeout(n, left)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }
}

impl Camera for GstCamera {
    fn width(&self) -> u32 {
        self.cfg.width
    }
    fn height(&self) -> u32 {
        self.cfg.height
    }
    fn capture(&mut self, _pose: &Pose, out: &mut [u8]) -> Result<(), PlatformError> {
        if out.len() != self.frame_len() {
            return Err(PlatformError::BufferSize {
                got: out.len(),
                want: self.frame_len(),
            });
        }
        let not_before = Instant::now() + self.cfg.settle;
        let (info, px) = self
            .wait_frame(not_before, self.cfg.settle + self.cfg.stall_timeout)
            .map_err(PlatformError::Camera)?;
        if (info.width, info.height) == (self.cfg.width, self.cfg.height) {
            out.copy_from_slice(&px);
            return Ok(());
        }
        let img = image::RgbImage::from_raw(info.width, info.height, px)
            .ok_or_else(|| PlatformError::Camera("frame smaller than its caps".into()))?;
        let small = image::imageops::resize(
            &img,
            self.cfg.width,
            self.cfg.height,
            image::imageops::FilterType::Triangle,
        );
        out.copy_from_slice(small.as_raw());
        Ok(())
    }
}

impl Drop for GstCamera {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = self.pipeline.set_state(gst::State::Null);
        if let Some(t) = self.bus_thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padded_rows_are_packed() {
        // 2x2 RGB, rows padded from 6 to 8 bytes.
        let data = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0];
        assert_eq!(
            unpad(&data, 2, 2, 8).expect("unpad"),
            vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]
        );
        assert!(unpad(&data[..10], 2, 2, 8).is_none());
    }

    #[test]
    fn a_test_source_gives_fresh_resized_frames_and_a_stopped_one_stalls() {
        // videotestsrc from gstreamer1.0-plugins-base: 30 frames at 30 Hz, then the stream
        // ends (EOS), which fails the camera.
        let mut cam = GstCamera::start(
            "videotestsrc num-buffers=30 is-live=true ! video/x-raw,width=128,height=72,framerate=30/1 ! videoconvert ! appsink",
            CameraConfig::new(64, 36),
        )
        .expect("camera");
        let mut buf = vec![0u8; cam.frame_len()];
        let pose = Pose::new(0.0, 0.0, 0.0, 0.0);
        cam.capture(&pose, &mut buf).expect("frame");
        let a = cam.last_frame().expect("info");
        assert_eq!((a.width, a.height), (128, 72));
        cam.capture(&pose, &mut buf).expect("frame");
        let b = cam.last_frame().expect("info");
        assert!(b.seq > a.seq, "a new frame each capture");
        std::thread::sleep(Duration::from_millis(1500));
        let mut err = None;
        for _ in 0..3 {
            if let Err(e) = cam.capture(&pose, &mut buf) {
                err = Some(e);
                break;
            }
        }
        let e = err.expect("the ended stream must fail the capture");
        assert!(
            e.to_string().contains("ended") || e.to_string().contains("stalled"),
            "{e}"
        );
    }

    #[test]
    fn a_missing_element_is_a_clear_error() {
        let e = GstCamera::start("nosuchsrc ! appsink", CameraConfig::new(64, 36))
            .expect_err("must fail");
        assert!(e.to_string().contains("nosuchsrc"), "{e}");
        let e = GstCamera::start("videotestsrc ! fakesink", CameraConfig::new(64, 36))
            .expect_err("must fail");
        assert!(e.to_string().contains("no appsink"), "{e}");
    }
}
