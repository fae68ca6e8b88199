//! # skylane-inference
//!
//! The drone's inference process: images in, yaw out. It never receives the drone's pose.
//!
//! ```text
//! iceoryx2 frames (FrameHeader + RGB8 bytes in shared memory, borrowed, not copied)
//!    │ validate: layout version, pixel format, size = the model's input
//!    ▼
//! FrameModel::infer(&[u8]) ── backbone + head ──▶ yaw (rad)
//!    │
//!    ▼
//! iceoryx2 commands: CommandMsg { frame_seq, yaw, model sha256, compute µs }
//! ```
//!
//! The controller's pre-flight probe frame ([`skylane_shm::PROBE_FRAME_SEQ`]) is answered
//! like any other, and the model is reset after it (nothing of it stays in a GRU's window).
//! The service sleeps in the kernel between frames (iceoryx2 events): with no controller it
//! wakes only every [`skylane_shm::SIGNAL_CHECK_PERIOD`] to check for SIGTERM. A new model
//! can be swapped in between two frames through a [`SwapHandle`]: with [`follow`], the
//! service follows its route's model in the ground registry (signed, checked, cached on
//! disk as the last good model once it loaded and answered a probe frame) and every such
//! model is handed to it that way; each command then carries the follower's model status
//! (stale manifest, last refusal: [`InferenceService::report_status`]) to the controller,
//! which puts it in telemetry.
//! [`cli`] is the `skylane-inference` command line (also run by `skylane service inference`).

// The command line names this crate as its binaries do.
extern crate self as skylane_inference;

pub mod cli;
pub mod follow;
pub mod model;

pub use follow::{FollowConfig, ModelFeed};
pub use model::{load_model, load_model_on, FrameModel, InferSplit, ModelError};

use skylane_core::wire::{YawCommand, YAW_COMMAND_VERSION};
use skylane_shm::{
    ChannelConfig, CommandMsg, CommandSender, FrameReceiver, FrameSample, IpcNode, ShmError,
    FRAME_FORMAT_VERSION, PIXEL_FORMAT_RGB8,
};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Longest single idle wait for a frame; the service loops on it until terminated.
pub const IDLE_WAIT: Duration = Duration::from_secs(3600);

/// Errors of the inference service.
#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    /// Shared memory.
    #[error(transparent)]
    Shm(#[from] ShmError),
    /// The model.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Why a frame was refused (no command is sent for it; the controller's failsafe covers it).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameRejection {
    /// Unknown header layout version.
    #[error("frame layout version {0}, this build reads {FRAME_FORMAT_VERSION}")]
    Version(u32),
    /// Unknown pixel format.
    #[error("pixel format {0} is not RGB8 ({PIXEL_FORMAT_RGB8})")]
    PixelFormat(u32),
    /// The byte count does not match the header.
    #[error("frame of {got} bytes, header says {width}x{height} RGB8 = {want}")]
    Length {
        /// Bytes received.
        got: usize,
        /// Bytes the header implies.
        want: usize,
        /// Header width.
        width: u32,
        /// Header height.
        height: u32,
    },
    /// The size is not the model's input size.
    #[error("frame is {width}x{height}, the model takes {model_width}x{model_height}")]
    Size {
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// Model input width.
        model_width: u32,
        /// Model input height.
        model_height: u32,
    },
}

/// Checks a frame against its header and the model's input size.
pub fn validate_frame(sample: &FrameSample, model_size: (u32, u32)) -> Result<(), FrameRejection> {
    let h = sample.user_header();
    if h.format_version != FRAME_FORMAT_VERSION {
        return Err(FrameRejection::Version(h.format_version));
    }
    if h.pixel_format != PIXEL_FORMAT_RGB8 {
        return Err(FrameRejection::PixelFormat(h.pixel_format));
    }
    let want = h.expected_len().unwrap_or(usize::MAX);
    let got = sample.payload().len();
    if got != want {
        return Err(FrameRejection::Length {
            got,
            want,
            width: h.width,
            height: h.height,
        });
    }
    if (h.width, h.height) != model_size {
        return Err(FrameRejection::Size {
            width: h.width,
            height: h.height,
            model_width: model_size.0,
            model_height: model_size.1,
        });
    }
    Ok(())
}

/// Value of every byte of the probe frame a new model must answer (mid grey).
pub const PROBE_GREY: u8 = 128;

/// Told whether a candidate answered its probe frame (`Err` says why not); returns whether
/// to fly it (the registry follower's verdict: commit, or reject).
pub type Verdict = Box<dyn FnOnce(Result<(), String>) -> bool + Send>;

/// A loaded model that flies only once it has answered a probe frame.
pub struct Candidate {
    /// The model.
    pub model: Box<dyn FrameModel>,
    /// Told the probe's outcome; `None`: fly it if it answers.
    pub verdict: Option<Verdict>,
}

impl std::fmt::Debug for Candidate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Candidate")
            .field("model", &self.model.sha256())
            .field("verdict", &self.verdict.is_some())
            .finish()
    }
}

/// Runs one probe frame (every byte [`PROBE_GREY`], the model's input size) through
/// `model`; `Ok` when it answers with a finite yaw. The model is reset afterwards (a GRU's
/// window does not keep the probe).
pub fn probe(model: &mut dyn FrameModel) -> Result<(), String> {
    let (w, h) = model.input_size();
    let frame = vec![PROBE_GREY; w as usize * h as usize * 3];
    let r = match model.infer(0.0, w, h, &frame) {
        Ok(y) if y.is_finite() => Ok(()),
        Ok(y) => Err(format!("probe frame answered with a non-finite yaw ({y})")),
        Err(e) => Err(format!("probe frame: {e}")),
    };
    model.reset();
    r
}

impl Candidate {
    /// A candidate with a verdict to tell.
    pub fn new(model: Box<dyn FrameModel>, verdict: Option<Verdict>) -> Self {
        Self { model, verdict }
    }

    /// Probes the model, tells the verdict, and returns the model when it may fly.
    pub fn try_fly(self) -> Option<Box<dyn FrameModel>> {
        let mut model = self.model;
        let outcome = probe(model.as_mut());
        let fly = match self.verdict {
            Some(v) => v(outcome.clone()),
            None => outcome.is_ok(),
        };
        (fly && outcome.is_ok()).then_some(model)
    }
}

/// Hands a new model to a running service; it takes over between two frames, once it has
/// answered its probe frame there (on the serving thread, right after a command went out:
/// nothing else runs the model meanwhile).
#[derive(Debug, Clone)]
pub struct SwapHandle(mpsc::Sender<Candidate>);

impl SwapHandle {
    /// Queues `candidate`; returns it back if the service has stopped.
    pub fn swap(&self, candidate: Candidate) -> Result<(), Candidate> {
        self.0.send(candidate).map_err(|e| e.0)
    }
}

/// Counters of a service run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServiceStats {
    /// Frames answered.
    pub answered: u64,
    /// Frames refused (bad header, size, or a model error).
    pub refused: u64,
    /// Model swaps applied.
    pub swaps: u64,
    /// Where the answers' time went, summed over the answered frames.
    pub time: AnswerTime,
}

/// Microseconds summed over answered frames: the whole answer (a frame taken from shared
/// memory → its command ready to send) and the model's split of it, where the model measures one
/// ([`FrameModel::last_split`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AnswerTime {
    /// Frame in hand → command ready to send: validation, the model, the command message.
    pub answer_us: u64,
    /// The model's split, summed: conversion, backbone, head.
    pub split: InferSplit,
    /// Answers whose model gave a split.
    pub split_frames: u64,
}

impl AnswerTime {
    fn add(&mut self, answer_us: u64, split: Option<InferSplit>) {
        *self += AnswerTime {
            answer_us,
            split: split.unwrap_or_default(),
            split_frames: u64::from(split.is_some()),
        };
    }

    /// What these sums added since `earlier` (a snapshot of the same counters).
    pub fn since(&self, earlier: &AnswerTime) -> AnswerTime {
        let d = |a: u64, b: u64| a.saturating_sub(b);
        AnswerTime {
            answer_us: d(self.answer_us, earlier.answer_us),
            split: InferSplit {
                convert_us: d(self.split.convert_us, earlier.split.convert_us),
                backbone_us: d(self.split.backbone_us, earlier.split.backbone_us),
                head_us: d(self.split.head_us, earlier.split.head_us),
            },
            split_frames: d(self.split_frames, earlier.split_frames),
        }
    }
}

impl std::ops::AddAssign for AnswerTime {
    fn add_assign(&mut self, o: AnswerTime) {
        self.answer_us += o.answer_us;
        self.split.convert_us += o.split.convert_us;
        self.split.backbone_us += o.split.backbone_us;
        self.split.head_us += o.split.head_us;
        self.split_frames += o.split_frames;
    }
}

/// The inference service of one drone.
pub struct InferenceService {
    node: IpcNode,
    frames: FrameReceiver,
    commands: CommandSender,
    model: Box<dyn FrameModel>,
    swaps_rx: mpsc::Receiver<Candidate>,
    swaps_tx: mpsc::Sender<Candidate>,
    stats: ServiceStats,
    /// Where the followed model stands (stale, last refusal), sent with every command.
    status: Option<skylane_registry::StatusHandle>,
}

impl std::fmt::Debug for InferenceService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InferenceService")
            .field("model", &self.model.sha256())
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

impl InferenceService {
    /// Opens the frames and commands services of drone `drone_id` (cleaning up shared memory
    /// of dead processes first) with `model` loaded.
    pub fn new(
        drone_id: &str,
        model: Box<dyn FrameModel>,
        channels: &ChannelConfig,
    ) -> Result<Self, InferenceError> {
        let (node, _) = skylane_shm::open_node(&format!("skylane-inference-{drone_id}"))?;
        let frames = FrameReceiver::for_drone(&node, drone_id, channels)?;
        let commands = CommandSender::for_drone(&node, drone_id, channels)?;
        let (swaps_tx, swaps_rx) = mpsc::channel();
        Ok(Self {
            node,
            frames,
            commands,
            model,
            swaps_rx,
            swaps_tx,
            stats: ServiceStats::default(),
            status: None,
        })
    }

    /// Sends the model status `status` reports (the registry follower's: stale manifest,
    /// last refusal) with every command; without it, commands carry none (a fixed model).
    pub fn report_status(&mut self, status: skylane_registry::StatusHandle) {
        self.status = Some(status);
    }

    /// A handle that swaps the model between two frames.
    pub fn swap_handle(&self) -> SwapHandle {
        SwapHandle(self.swaps_tx.clone())
    }

    /// The sha256 of the model answering now.
    pub fn model_sha256(&self) -> &str {
        self.model.sha256()
    }

    /// Counters so far.
    pub fn stats(&self) -> ServiceStats {
        self.stats
    }

    fn apply_swaps(&mut self) {
        while let Ok(c) = self.swaps_rx.try_recv() {
            let to = c.model.sha256().to_string();
            if let Some(m) = c.try_fly() {
                tracing::info!(from = self.model.sha256(), to, "model swapped");
                self.model = m;
                self.stats.swaps += 1;
            }
        }
    }

    /// Answers one frame if one arrives within `timeout`; `Ok(false)` on timeout. New
    /// models queued on the [`SwapHandle`] are probed and swapped in after it.
    pub fn serve_one(&mut self, timeout: Duration) -> Result<bool, InferenceError> {
        let Some(mut sample) = self.frames.wait(&self.node, timeout)? else {
            return Ok(false);
        };
        // Under the real-time clock frames can queue while the model computes: answer the
        // newest, drop the older ones.
        while let Some(newer) = self.frames.try_receive()? {
            sample = newer;
        }
        let r = self.answer(sample);
        self.apply_swaps();
        r.map(|()| true)
    }

    fn answer(&mut self, sample: FrameSample) -> Result<(), InferenceError> {
        let seq = sample.user_header().seq;
        let taken = Instant::now();
        if let Err(why) = validate_frame(&sample, self.model.input_size()) {
            self.stats.refused += 1;
            tracing::warn!(seq, %why, "frame refused");
            return Ok(());
        }
        let t0 = Instant::now();
        let h = *sample.user_header();
        let yaw = match self
            .model
            .infer(h.time_s, h.width, h.height, sample.payload())
        {
            Ok(y) => y,
            Err(e) => {
                self.stats.refused += 1;
                tracing::warn!(seq, error = %e, "model failed on a frame");
                return Ok(());
            }
        };
        drop(sample);
        if seq == skylane_shm::PROBE_FRAME_SEQ {
            // The controller's pre-flight probe: answered, and not kept (a GRU's window
            // starts empty at the first frame of the flight).
            self.model.reset();
            tracing::info!(
                model = self.model.sha256(),
                "pre-flight probe frame answered"
            );
        }
        let cmd = YawCommand {
            format_version: YAW_COMMAND_VERSION,
            frame_seq: seq,
            yaw_rad: yaw,
            model_sha256: self.model.sha256().to_string(),
            compute_us: t0.elapsed().as_micros() as u64,
        };
        let msg = CommandMsg::from_command(&cmd, self.model.version());
        let msg = match &self.status {
            Some(s) => msg.with_status(&s.wire_status()),
            None => msg,
        };
        // The answer's time ends before the send: a send that wakes the controller can be
        // preempted by it, and that wait is the hand-off's, not the answer's.
        let answer_us = taken.elapsed().as_micros() as u64;
        self.commands.send(msg)?;
        self.stats.answered += 1;
        self.stats.time.add(answer_us, self.model.last_split());
        Ok(())
    }

    /// Serves frames until SIGINT/SIGTERM. Returns the counters.
    pub fn run(&mut self) -> Result<ServiceStats, InferenceError> {
        tracing::info!(model = self.model.sha256(), "inference serving");
        loop {
            match self.serve_one(IDLE_WAIT) {
                Ok(_) => {}
                Err(InferenceError::Shm(ShmError::Terminated)) => return Ok(self.stats),
                Err(e) => return Err(e),
            }
        }
    }
}
