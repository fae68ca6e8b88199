//! Rendered frames out as RTP/UDP: `appsrc ! rtpvrawpay ! udpsink`.

use crate::{defaults, init, missing_element_hint, CameraError};
use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use std::net::SocketAddr;
use std::time::Instant;

/// An RTP/UDP stream of raw RGB frames (RFC 4175, `rtpvrawpay`).
pub struct RtpPublisher {
    pipeline: gst::Pipeline,
    src: gst_app::AppSrc,
    width: u32,
    height: u32,
    t0: Instant,
    pushed: u64,
}

impl std::fmt::Debug for RtpPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RtpPublisher")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("pushed", &self.pushed)
            .finish_non_exhaustive()
    }
}

impl RtpPublisher {
    /// The receiving pipeline for a stream of `width` x `height` frames on `port`, ending in
    /// an appsink: what `skylane drone --camera` takes.
    pub fn receiver_pipeline(port: u16, width: u32, height: u32) -> String {
        format!(
            "udpsrc port={port} caps=\"application/x-rtp,media=video,clock-rate=90000,encoding-name=RAW,sampling=RGB,depth=(string)8,width=(string){width},height=(string){height},payload={pt}\" ! rtpjitterbuffer latency={lat} ! rtpvrawdepay ! videoconvert ! video/x-raw,format=RGB ! appsink",
            pt = defaults::RTP_PAYLOAD_TYPE,
            lat = defaults::JITTER_LATENCY_MS,
        )
    }

    /// Starts a stream of `width` x `height` RGB frames to `dest`.
    pub fn new(dest: SocketAddr, width: u32, height: u32) -> Result<Self, CameraError> {
        init()?;
        let desc = format!(
            "appsrc name=src is-live=true format=time do-timestamp=false caps=video/x-raw,format=RGB,width={width},height={height},framerate=0/1 ! rtpvrawpay mtu={mtu} pt={pt} ! udpsink host={host} port={port} sync=false async=false",
            mtu = defaults::RTP_MTU,
            pt = defaults::RTP_PAYLOAD_TYPE,
            host = dest.ip(),
            port = dest.port(),
        );
        let el = gst::parse::launch(&desc).map_err(|e| CameraError::Pipeline {
            pipeline: desc.clone(),
            hint: missing_element_hint(&e.to_string()),
            message: e.to_string(),
        })?;
        let pipeline = el
            .downcast::<gst::Pipeline>()
            .map_err(|_| CameraError::NoAppsink(desc.clone()))?;
        let src = pipeline
            .by_name("src")
            .and_then(|e| e.downcast::<gst_app::AppSrc>().ok())
            .ok_or_else(|| CameraError::NoAppsink(desc.clone()))?;
        pipeline
            .set_state(gst::State::Playing)
            .map_err(|e| CameraError::Start {
                pipeline: desc.clone(),
                message: e.to_string(),
            })?;
        Ok(Self {
            pipeline,
            src,
            width,
            height,
            t0: Instant::now(),
            pushed: 0,
        })
    }

    /// Sends one frame (`width * height * 3` bytes, RGB rows top to bottom).
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), CameraError> {
        let want = self.width as usize * self.height as usize * 3;
        if rgb.len() != want {
            return Err(CameraError::Push(format!(
                "frame of {} bytes, the stream carries {want}",
                rgb.len()
            )));
        }
        let mut buf = gst::Buffer::from_slice(rgb.to_vec());
        if let Some(b) = buf.get_mut() {
            b.set_pts(gst::ClockTime::from_nseconds(
                self.t0.elapsed().as_nanos() as u64
            ));
        }
        self.src
            .push_buffer(buf)
            .map_err(|e| CameraError::Push(format!("{e:?}")))?;
        self.pushed += 1;
        Ok(())
    }

    /// Frames pushed.
    pub fn pushed(&self) -> u64 {
        self.pushed
    }
}

impl Drop for RtpPublisher {
    fn drop(&mut self) {
        let _ = self.src.end_of_stream();
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}
