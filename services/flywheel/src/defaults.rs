//! The flywheel's numbers, in one place.

/// Steps between the frames a flywheel flight keeps in its log (and so labels): every step,
/// so a GRU's window of consecutive frames (frame stride 1) finds its history in a flight as
/// in the envelope; an FCNN at frame stride 3 takes every third. At 128x72 a kept JPEG frame
/// is a few kilobytes, a 200-step flight under a megabyte.
pub const IMAGE_EVERY: u64 = 1;
/// Flights flown from random starts per iteration to label (the states the model visits).
/// Three flights of the demo route are about 300 labelled frames, as many as two envelope
/// paths, and keep one iteration at 128x72 within a few minutes on 2 cores.
pub const TRAIN_FLIGHTS: usize = 3;
/// Flights from random starts the model (and the oracle, once) is judged on after each
/// iteration: the same starts every iteration, never flown for training.
pub const EVAL_FLIGHTS: usize = 3;
/// Seed of the evaluation starts (run `i` starts from `EVAL_SEED + i`), far from the training
/// starts' seeds so the two never share a start.
pub const EVAL_SEED: u64 = 1_000_000;
/// Seed of iteration `k`'s training starts: `TRAIN_SEED + k * TRAIN_FLIGHTS + i`.
pub const TRAIN_SEED: u64 = 0;
/// Epochs of each retraining (warm-started from the current model, so far fewer than the
/// paper's 100 from scratch).
pub const EPOCHS: usize = 20;
/// Iterations of `skylane flywheel` unless told otherwise.
pub const ITERATIONS: usize = 1;
