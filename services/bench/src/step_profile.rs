//! Where each millisecond of a lock-step drone step goes (`skylane bench drone --model`).
//!
//! The step is timed from both sides of the iceoryx2 link, with no profiler attached:
//!
//! ```text
//! controller: [loan] [render into it] ── send, frame ──▶ ......... ◀── command ── [decide, move, loop]
//!                                    │◀──── command latency (frame complete → command received) ────▶│
//! inference:                               [wake] [convert] [backbone] [head] [message] [send, wake]
//!                                                 │◀──── answer (frame in hand → ready to send) ──▶│
//! ```
//!
//! render = the camera's `capture` ([`TimedCamera`]); the answer and its split (conversion,
//! backbone, head) are the inference service's own counters
//! ([`skylane_inference::AnswerTime`]); the hand-offs both ways, wake-ups included, are the
//! latency less the answer; the rest of the controller's step is the step less render and
//! latency. Each figure is a mean over every timed step of every round, so the rows add up
//! to the step.

use skylane_core::Pose;
use skylane_flight::{Camera, PlatformError};
use skylane_inference::AnswerTime;

/// A camera that sums the time its `capture` takes.
pub(crate) struct TimedCamera<'a, C: Camera> {
    inner: &'a mut C,
    /// Seconds spent in `capture`, summed.
    pub(crate) capture_s: f64,
    /// Captures.
    pub(crate) captures: u64,
}

impl<'a, C: Camera> TimedCamera<'a, C> {
    /// Times `inner`'s captures from now on.
    pub(crate) fn new(inner: &'a mut C) -> Self {
        Self {
            inner,
            capture_s: 0.0,
            captures: 0,
        }
    }
}

impl<C: Camera> Camera for TimedCamera<'_, C> {
    fn width(&self) -> u32 {
        self.inner.width()
    }
    fn height(&self) -> u32 {
        self.inner.height()
    }
    fn frame_len(&self) -> usize {
        self.inner.frame_len()
    }
    fn capture(&mut self, pose: &Pose, out: &mut [u8]) -> Result<(), PlatformError> {
        let t = std::time::Instant::now();
        let r = self.inner.capture(pose, out);
        self.capture_s += t.elapsed().as_secs_f64();
        self.captures += 1;
        r
    }
}

/// What one side measured over a lock-step round (sums, to be added over rounds).
#[derive(Debug, Clone, Default)]
pub(crate) struct RoundTimes {
    /// Steps flown.
    pub(crate) steps: u64,
    /// Wall seconds of the flight.
    pub(crate) flight_s: f64,
    /// Seconds in the camera's capture.
    pub(crate) render_s: f64,
    /// Command latencies, µs (one per step: a lock-step round has no failsafe step).
    pub(crate) latency_us: Vec<f64>,
    /// The inference's answers during the round.
    pub(crate) answer: AnswerTime,
    /// Answers during the round.
    pub(crate) answered: u64,
}

impl RoundTimes {
    /// Adds `other` to these sums.
    pub(crate) fn add(&mut self, other: &RoundTimes) {
        self.steps += other.steps;
        self.flight_s += other.flight_s;
        self.render_s += other.render_s;
        self.latency_us.extend_from_slice(&other.latency_us);
        self.answered += other.answered;
        self.answer += other.answer;
    }
}

/// The mean step, split: milliseconds per step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StepProfile {
    /// The whole step.
    pub(crate) step: f64,
    /// The camera rendering into the shared-memory loan.
    pub(crate) render: f64,
    /// Frame out and command back: the sends and the wake-ups of both sides.
    pub(crate) hand_offs: f64,
    /// The frame into the backbone's f32 input.
    pub(crate) convert: f64,
    /// The backbone's graph, inside the step.
    pub(crate) backbone: f64,
    /// The head.
    pub(crate) head: f64,
    /// The rest of the inference's answer: validation, the command message.
    pub(crate) answer_rest: f64,
    /// The rest of the controller's step: the loan, the decision, the motion, the flight
    /// loop.
    pub(crate) controller_rest: f64,
    /// The backbone alone on pre-rendered frames (conversion included): the baseline.
    pub(crate) backbone_alone: f64,
}

impl StepProfile {
    /// The profile of the summed rounds `t`, against `backbone_alone_ms`; `None` when a
    /// figure is missing (no step, or a model that gives no split).
    pub(crate) fn of(t: &RoundTimes, backbone_alone_ms: f64) -> Option<Self> {
        if t.steps == 0 || t.latency_us.is_empty() || t.answer.split_frames == 0 {
            return None;
        }
        let per_step = |s: f64| s * 1e3 / t.steps as f64;
        let per_answer = |us: u64| us as f64 * 1e-3 / t.answered.max(1) as f64;
        let per_split = |us: u64| us as f64 * 1e-3 / t.answer.split_frames as f64;
        let latency = t.latency_us.iter().sum::<f64>() * 1e-3 / t.latency_us.len() as f64;
        let step = per_step(t.flight_s);
        let render = per_step(t.render_s);
        let answer = per_answer(t.answer.answer_us);
        let (convert, backbone, head) = (
            per_split(t.answer.split.convert_us),
            per_split(t.answer.split.backbone_us),
            per_split(t.answer.split.head_us),
        );
        Some(Self {
            step,
            render,
            hand_offs: latency - answer,
            convert,
            backbone,
            head,
            answer_rest: answer - convert - backbone - head,
            controller_rest: step - render - latency,
            backbone_alone: backbone_alone_ms,
        })
    }

    /// The rows of the table: (what, ms per step), adding up to the step.
    pub(crate) fn rows(&self) -> [(&'static str, f64); 7] {
        [
            ("render into the shared-memory loan", self.render),
            ("hand-offs both ways, sends, wake-ups", self.hand_offs),
            ("conversion u8 -> f32", self.convert),
            ("backbone", self.backbone),
            ("head", self.head),
            ("answer: validation, command message", self.answer_rest),
            ("controller: loan, decide, move, loop", self.controller_rest),
        ]
    }

    /// The table, one line per row, then the step against the backbone alone.
    pub(crate) fn lines(&self) -> Vec<String> {
        let mut out = vec![format!(
            "  {:<40} {:>9} {:>8}",
            "where the lock-step step goes", "ms/step", "share"
        )];
        for (what, ms) in self.rows() {
            out.push(format!(
                "  {what:<40} {ms:>9.2} {:>7.1}%",
                100.0 * ms / self.step
            ));
        }
        out.push(format!(
            "  {:<40} {:>9.2} {:>7.1}%",
            "step", self.step, 100.0
        ));
        out.push(format!(
            "  backbone alone {:.2} ms (conversion included): the step is {:+.1} % over it, the backbone inside the step {:+.1} %",
            self.backbone_alone,
            100.0 * (self.step / self.backbone_alone - 1.0),
            100.0 * ((self.convert + self.backbone) / self.backbone_alone - 1.0),
        ));
        out
    }

    /// The JSON object: `{render, hand_offs, convert, backbone, head, answer_rest,
    /// controller_rest, step, backbone_alone}` in ms per step.
    pub(crate) fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "render": self.render, "hand_offs": self.hand_offs, "convert": self.convert,
            "backbone": self.backbone, "head": self.head, "answer_rest": self.answer_rest,
            "controller_rest": self.controller_rest, "step": self.step,
            "backbone_alone": self.backbone_alone,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_inference::InferSplit;

    #[test]
    fn the_profiles_rows_add_up_to_the_step() {
        let t = RoundTimes {
            steps: 4,
            flight_s: 0.8,                  // 200 ms a step
            render_s: 0.04,                 // 10 ms
            latency_us: vec![170_000.0; 4], // 170 ms
            answer: AnswerTime {
                answer_us: 4 * 160_000, // 160 ms
                split: InferSplit {
                    convert_us: 4 * 1_000,
                    backbone_us: 4 * 150_000,
                    head_us: 4 * 500,
                },
                split_frames: 4,
            },
            answered: 4,
        };
        let p = StepProfile::of(&t, 149.0).expect("a profile");
        let sum: f64 = p.rows().iter().map(|r| r.1).sum();
        assert!((sum - p.step).abs() < 1e-9, "{sum} against {}", p.step);
        assert!((p.render - 10.0).abs() < 1e-9);
        assert!((p.hand_offs - 10.0).abs() < 1e-9);
        assert!((p.answer_rest - 8.5).abs() < 1e-9);
        assert!((p.controller_rest - 20.0).abs() < 1e-9);
        assert_eq!(p.lines().len(), 10);
        assert_eq!(p.json()["backbone"], 150.0);
        // No split from the model: no profile rather than a made-up one.
        let none = RoundTimes {
            answer: AnswerTime {
                split_frames: 0,
                ..t.answer
            },
            ..t.clone()
        };
        assert!(StepProfile::of(&none, 149.0).is_none());
    }

    #[test]
    fn a_rounds_delta_is_what_it_added() {
        let before = AnswerTime {
            answer_us: 10,
            split: InferSplit {
                convert_us: 1,
                backbone_us: 7,
                head_us: 1,
            },
            split_frames: 1,
        };
        let after = AnswerTime {
            answer_us: 30,
            split: InferSplit {
                convert_us: 3,
                backbone_us: 21,
                head_us: 2,
            },
            split_frames: 3,
        };
        let d = after.since(&before);
        assert_eq!(
            (d.answer_us, d.split_frames, d.split.backbone_us),
            (20, 2, 14)
        );
        let mut sum = RoundTimes::default();
        let r = RoundTimes {
            steps: 2,
            answer: d,
            latency_us: vec![1.0, 2.0],
            ..Default::default()
        };
        sum.add(&r);
        sum.add(&r);
        assert_eq!(
            (sum.steps, sum.answer.answer_us, sum.latency_us.len()),
            (4, 40, 4)
        );
    }
}
