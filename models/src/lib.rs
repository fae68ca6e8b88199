//! # skylane-models
//!
//! The networks of skylane (paper section 3.1): a frozen ImageNet VGG-16 turns each camera
//! frame into a feature vector, and a small trained regressor — a fully connected net
//! (FCNN) or a GRU over the last 2 or 4 frames — turns features into the relative yaw.
//!
//! The split is kept visible: **frozen work runs in ONNX Runtime** ([`backbone`]: skylane
//! writes the backbone's ONNX graph itself from imported weights, [`onnx`]) and **trainable
//! work runs in candle** ([`heads`], [`train`]). The backbone comes in two precisions: the
//! imported fp32 weights, and an INT8 QDQ graph quantized from them ([`int8`], calibrated on
//! a dataset's frames by [`calibrate`]); each is its own stored backbone with its own
//! sha256, and a head trained on one refuses the other.
//!
//! Data flow:
//! ```text
//! weights file (.onnx / .safetensors) ─ weights ─▶ store (backbones/<sha256>.safetensors)
//! fp32 backbone + dataset frames ─ calibrate ─▶ INT8 backbone (store: <sha256>.safetensors
//!     + <sha256>.int8.json, the calibration's record)
//! store ─▶ Backbone (ONNX graph: normalise, 13 conv+ReLU, 5 max-pools, grid pool, flatten;
//!     fp32, or INT8 with Q/DQ pairs ONNX Runtime fuses into QLinearConv)
//! dataset frames ─▶ Backbone ─▶ cache (per dataset, backbone sha256, input size, grid)
//! cached features + labels ─▶ train (candle: FCNN / GRU-T, Adam, MSE) ─▶ artifact
//!     (head.safetensors + manifest.json, identified by sha256)
//! artifact ─▶ Model::load ─▶ Policy (per flight): frame ─▶ yaw
//! ```

pub mod adam;
pub mod artifact;
pub mod backbone;
pub mod calibrate;
pub mod error;
pub mod features;
pub mod heads;
pub mod int8;
pub mod model;
pub mod onnx;
pub mod pipeline;
mod proto;
pub mod store;
pub mod tensorfile;
pub mod train;
pub mod verify;
pub mod weights;

pub use backbone::{Backbone, BackboneConfig, Precision};
pub use error::ModelError;
pub use heads::HeadSpec;
pub use model::{Model, Policy};
pub use store::Store;
pub use weights::BackboneWeights;
