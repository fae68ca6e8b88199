//! The INT8 backbone: VGG-16's 13 convolutions with per-channel symmetric int8 weights and
//! per-tensor 8-bit activations, written as an ONNX QDQ graph that ONNX Runtime fuses into
//! its integer kernels (`QLinearConv`, int8 `MaxPool`).
//!
//! ```text
//! fp32 backbone (store) ─▶ per output channel: scale = max|w|/127 (the stem's /63, see
//!     STEM_WEIGHT_QMAX), w_q = round(w/scale)
//! dataset frames ─▶ crate::calibrate (fp32 graph with taps, histograms) ─▶ 14 activation
//!     scales (the normalised input and each ReLU output)
//!   ─▶ Int8Weights ─▶ backbones/<sha256>.safetensors + <sha256>.int8.json (manifest)
//! Int8Weights ─▶ qdq_graph: normalise, Q/DQ(input), 13 x [DQ(w), DQ(bias int32) ─▶ Conv ─▶
//!     Relu ─▶ Q/DQ], MaxPool between Q/DQ pairs of one scale, grid pool in float
//! ```
//!
//! **Why this placement.** ONNX Runtime's QDQ fusion turns `DQ(x), DQ(w), DQ(b) → Conv → Q`
//! into one `QLinearConv` only when the bias is int32 with scale `x_scale · w_scale` and the
//! Q directly follows the Conv: a `Relu` before the Q is dropped when the Q's zero point is
//! the type's minimum (0 for u8, −128 for s8), which a post-ReLU tensor's range gives. A
//! `MaxPool` between a DQ and a Q of the same scale and zero point runs on the 8-bit tensor.
//! With its layout transformer (optimisation level 3) the convolutions then run NHWC on
//! MLAS's integer kernels.
//!
//! **u8 or s8 activations.** Both are written ([`ActivationType`]). Measured with ONNX
//! Runtime 1.32 on the development machine (AMD EPYC, AVX2, no VNNI): both graphs fuse into
//! the same 13 `QLinearConv` and 5 `NhwcMaxPool` and run equally fast (within the noise of a
//! shared machine), with the same features. u8 is the default: post-ReLU tensors take zero
//! point 0 (all 256 codes for values ≥ 0), and u8 x s8 is the pairing MLAS's x86 integer
//! kernels are built around (`vpmaddubsw`), whereas ONNX Runtime before 1.32 left s8 QDQ
//! convolutions unfused on x86. The figures are in the crate's `BENCHMARK.md`.
//!
//! **Identity.** The stored file holds the int8 weights, their scales, the float biases,
//! the activation scales and zero points, and metadata recording only the id, the input
//! normalisation, the activation type and the parent fp32 backbone's sha256: its sha256
//! depends on the graph's numbers and preprocessing, never on file names or times. The
//! manifest beside it records the calibration (dataset, frames, method, the command, when)
//! and must agree with the file: [`verify_stored`] refuses a file whose bytes changed, a
//! manifest naming another parent or other scales, and weights that are not the parent's
//! quantized.

use crate::backbone::{
    conv_attrs, finish_graph, pool_attrs, write_normalise, BackboneConfig, Precision,
};
use crate::calibrate::CalibrationMethod;
use crate::error::ModelError;
use crate::onnx::{Attr, GraphBuilder};
use crate::store::{load_stored, write_atomic, Store, StoredBackbone};
use crate::weights::{
    conv_macs, f32_bytes, f32_tensor, torchvision_names, BackboneWeights, ConvLayer, KERNEL,
    METADATA_KEY, VGG16_BLOCKS, VGG16_CONVS,
};
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use skylane_core::wire::Normalisation;
use std::path::{Path, PathBuf};

/// The `format` an INT8 backbone's metadata declares.
pub const INT8_FORMAT: &str = "int8-qdq";
/// Added to the parent's id (before an `-unverified` label, which is kept).
pub const INT8_ID_SUFFIX: &str = "-int8";
/// Largest magnitude of a symmetric int8 weight (−127..=127; −128 is not used, so the
/// range is symmetric and zero is exact).
pub const WEIGHT_QMAX: i32 = 127;
/// Largest weight code of the stem (the first convolution), 7 bits. Its input is the
/// normalised image, not a ReLU output: its u8 codes sit around the zero point (≈114 for
/// VGG-16's Caffe normalisation) and reach 255, and on x86 without VNNI ONNX Runtime's
/// u8 x s8 kernels add pairs of products in int16 (`vpmaddubsw`), which saturates above
/// 32767. With codes of at most 63, `2 · 255 · 63 = 32130` cannot. Measured on the real
/// VGG-16 (blocks-1 calibration, held-out frames, 128x72): full-range stem weights give
/// features at cosine 0.70–0.84 to fp32 once the kernels are fused, against 0.9993 for the
/// same graph run unfused; 7-bit stem weights give 0.9993–0.9995 fused. Every other layer
/// takes ReLU outputs (zero point 0, mostly small codes) and kept full 8-bit weights at no
/// measurable loss (7 bits everywhere: 0.998–0.999). The stem is 0.6 % of the MACs.
pub const STEM_WEIGHT_QMAX: i32 = 63;
/// What an INT8 manifest's file name adds to the backbone's sha256.
pub const MANIFEST_EXTENSION: &str = "int8.json";
/// Format version of the INT8 manifest.
pub const INT8_MANIFEST_VERSION: u32 = 1;
/// Number of activation tensors an INT8 VGG-16 quantizes: the normalised input and the
/// output of each convolution's ReLU.
pub const ACTIVATIONS: usize = VGG16_CONVS + 1;
/// Smallest activation scale written (a layer that never fired still gets a valid scale).
pub const MIN_SCALE: f32 = 1e-8;
/// How the weights are quantized, in words (recorded in the manifest).
pub const WEIGHT_SCHEME: &str = "per-channel symmetric int8 (axis 0, output channels), zero \
    point 0, scale max|w|/127; the stem (first convolution) max|w|/63 (7 bits: no int16 \
    saturation in u8 x s8 kernels without VNNI)";

/// Largest weight code of convolution `i`: [`STEM_WEIGHT_QMAX`] for the first,
/// [`WEIGHT_QMAX`] for the others.
pub fn weight_qmax(i: usize) -> i32 {
    if i == 0 {
        STEM_WEIGHT_QMAX
    } else {
        WEIGHT_QMAX
    }
}

/// The 8-bit type of the activations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActivationType {
    /// uint8, 0..=255 (post-ReLU tensors: zero point 0).
    U8,
    /// int8, −128..=127 (post-ReLU tensors: zero point −128).
    S8,
}

impl ActivationType {
    /// Smallest code.
    pub fn qmin(self) -> i32 {
        match self {
            ActivationType::U8 => 0,
            ActivationType::S8 => -128,
        }
    }

    /// Largest code.
    pub fn qmax(self) -> i32 {
        match self {
            ActivationType::U8 => 255,
            ActivationType::S8 => 127,
        }
    }

    /// Quantization of a tensor known to lie in `[lo, hi]` (asymmetric; `lo ≤ 0 ≤ hi`):
    /// scale `(hi − lo)/255` and the zero point that puts `lo` at [`Self::qmin`].
    pub fn range(self, lo: f32, hi: f32) -> ActQuant {
        let (lo, hi) = (lo.min(0.0), hi.max(0.0));
        let scale = ((hi - lo) / (self.qmax() - self.qmin()) as f32).max(MIN_SCALE);
        let zp = (self.qmin() as f32 - lo / scale).round() as i32;
        ActQuant {
            scale,
            zero_point: zp.clamp(self.qmin(), self.qmax()),
        }
    }

    /// Quantization of a non-negative (post-ReLU) tensor clipped at `threshold`: zero at
    /// [`Self::qmin`], so all 256 codes cover `[0, threshold]` and ONNX Runtime drops the
    /// ReLU into the convolution.
    pub fn relu(self, threshold: f32) -> ActQuant {
        ActQuant {
            scale: (threshold / (self.qmax() - self.qmin()) as f32).max(MIN_SCALE),
            zero_point: self.qmin(),
        }
    }
}

impl std::fmt::Display for ActivationType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ActivationType::U8 => "u8",
            ActivationType::S8 => "s8",
        })
    }
}

impl std::str::FromStr for ActivationType {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "u8" => Ok(ActivationType::U8),
            "s8" => Ok(ActivationType::S8),
            _ => Err(format!("`{s}`: expected u8 or s8")),
        }
    }
}

/// One activation tensor's quantization: `real = (code − zero_point) · scale`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ActQuant {
    /// Step between codes.
    pub scale: f32,
    /// The code of 0.0.
    pub zero_point: i32,
}

/// What an INT8 backbone's safetensors metadata records: what defines its graph besides
/// the numbers, and nothing else (so its sha256 depends on nothing else).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Int8Meta {
    /// Always [`INT8_FORMAT`].
    pub format: String,
    /// Human-readable id, e.g. `vgg16-imagenet-int8`.
    pub id: String,
    /// Input normalisation (the parent's).
    pub normalisation: Normalisation,
    /// sha256 of the fp32 backbone it was quantized from.
    pub parent_sha256: String,
    /// 8-bit type of the activations.
    pub activations: ActivationType,
}

/// One quantized 3x3 convolution.
#[derive(Debug, Clone, PartialEq)]
pub struct QuantConv {
    /// Output channels.
    pub out_ch: usize,
    /// Input channels.
    pub in_ch: usize,
    /// Kernel, `[out_ch, in_ch, 3, 3]`, int8 codes in −127..=127.
    pub weight: Vec<i8>,
    /// Per-output-channel weight scale.
    pub weight_scale: Vec<f32>,
    /// Bias, float (quantized to int32 with the input's scale when the graph is written).
    pub bias: Vec<f32>,
}

/// An INT8 VGG-16-shaped backbone: quantized convolutions and the activation
/// quantization, `activations[0]` for the normalised input, `activations[i + 1]` for
/// convolution `i`'s ReLU output (and the max-pool after it).
#[derive(Debug, Clone, PartialEq)]
pub struct Int8Weights {
    /// Metadata.
    pub meta: Int8Meta,
    /// The 13 convolutions.
    pub convs: Vec<QuantConv>,
    /// The 14 activation tensors' quantization.
    pub activations: Vec<ActQuant>,
}

/// Quantizes one convolution's kernel per output channel, symmetric: `scale = max|w|/qmax`
/// (1 for an all-zero channel), codes `round(w/scale)` clamped to ±`qmax`.
pub fn quantize_conv(c: &ConvLayer, qmax: i32) -> QuantConv {
    let per = c.in_ch * KERNEL * KERNEL;
    let q = qmax as f32;
    let mut weight = Vec::with_capacity(c.weight.len());
    let mut weight_scale = Vec::with_capacity(c.out_ch);
    for ch in c.weight.chunks(per.max(1)) {
        let m = ch.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let s = if m > 0.0 { m / q } else { 1.0 };
        weight_scale.push(s);
        weight.extend(ch.iter().map(|v| (v / s).round().clamp(-q, q) as i8));
    }
    QuantConv {
        out_ch: c.out_ch,
        in_ch: c.in_ch,
        weight,
        weight_scale,
        bias: c.bias.clone(),
    }
}

/// The id of the INT8 backbone of a parent: `vgg16-imagenet` → `vgg16-imagenet-int8`;
/// an unverified parent keeps its label: `x-unverified` → `x-int8-unverified`.
pub fn int8_id(parent_id: &str) -> String {
    let suffix = crate::verify::UNVERIFIED_SUFFIX;
    match parent_id.strip_suffix(suffix) {
        Some(base) => format!("{base}{INT8_ID_SUFFIX}{suffix}"),
        None => format!("{parent_id}{INT8_ID_SUFFIX}"),
    }
}

/// Whether the bytes of a stored backbone are an INT8 backbone (by its metadata).
pub fn is_int8_file(bytes: &[u8]) -> bool {
    let Ok((_, header)) = SafeTensors::read_metadata(bytes) else {
        return false;
    };
    header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(METADATA_KEY))
        .and_then(|j| serde_json::from_str::<serde_json::Value>(j).ok())
        .is_some_and(|v| v.get("format").and_then(|f| f.as_str()) == Some(INT8_FORMAT))
}

fn scale_name(i: usize) -> String {
    let (w, _) = torchvision_names(i);
    format!("{w}_scale")
}

const ACT_SCALE: &str = "activations.scale";
const ACT_ZERO_POINT: &str = "activations.zero_point";

impl Int8Weights {
    /// Quantizes `parent`'s weights (stored as `parent_sha256`) and pairs them with the
    /// calibrated activation quantization `activations`.
    pub fn from_parent(
        parent: &BackboneWeights,
        parent_sha256: &str,
        activations: Vec<ActQuant>,
        ty: ActivationType,
    ) -> Result<Self, ModelError> {
        parent.validate()?;
        let q = Int8Weights {
            meta: Int8Meta {
                format: INT8_FORMAT.to_string(),
                id: int8_id(&parent.meta.id),
                normalisation: parent.meta.normalisation.clone(),
                parent_sha256: parent_sha256.to_string(),
                activations: ty,
            },
            convs: parent
                .convs
                .iter()
                .enumerate()
                .map(|(i, c)| quantize_conv(c, weight_qmax(i)))
                .collect(),
            activations,
        };
        q.validate()?;
        Ok(q)
    }

    /// Checks the structure and the numbers: 13 chained convolutions, finite positive
    /// scales, codes in range, zero points of the activation type, 14 activations.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |what: &'static str, message: String| Err(ModelError::Invalid { what, message });
        if self.meta.format != INT8_FORMAT {
            return bad(
                "INT8 backbone",
                format!("format `{}`, expected {INT8_FORMAT}", self.meta.format),
            );
        }
        if self.convs.len() != VGG16_CONVS {
            return bad(
                "INT8 backbone",
                format!(
                    "{} convolutions, VGG-16 has {VGG16_CONVS}",
                    self.convs.len()
                ),
            );
        }
        let mut prev = 3;
        for (i, c) in self.convs.iter().enumerate() {
            let (wn, bn) = torchvision_names(i);
            if c.in_ch != prev || c.weight.len() != c.out_ch * c.in_ch * KERNEL * KERNEL {
                return Err(ModelError::Shape {
                    name: wn,
                    found: vec![c.out_ch, c.in_ch, KERNEL, KERNEL],
                    expected: format!("[_, {prev}, 3, 3] with matching data"),
                });
            }
            let qmax = weight_qmax(i);
            if let Some(v) = c.weight.iter().find(|&&v| i32::from(v).abs() > qmax) {
                return bad(
                    "INT8 weights",
                    format!("tensor `{wn}` holds the code {v} (codes are −{qmax}..={qmax})"),
                );
            }
            if c.bias.len() != c.out_ch || c.weight_scale.len() != c.out_ch {
                return Err(ModelError::Shape {
                    name: bn,
                    found: vec![c.bias.len(), c.weight_scale.len()],
                    expected: format!("[{}] bias and weight scales", c.out_ch),
                });
            }
            if let Some(s) = c
                .weight_scale
                .iter()
                .find(|s| !(s.is_finite() && **s > 0.0))
            {
                return bad(
                    "INT8 weights",
                    format!("tensor `{}` holds the scale {s}", scale_name(i)),
                );
            }
            if let Some(b) = c.bias.iter().find(|b| !b.is_finite()) {
                return bad("INT8 weights", format!("tensor `{bn}` holds {b}"));
            }
            prev = c.out_ch;
        }
        if self.activations.len() != ACTIVATIONS {
            return bad(
                "INT8 activations",
                format!(
                    "{} activation scales, VGG-16 quantizes {ACTIVATIONS}",
                    self.activations.len()
                ),
            );
        }
        let ty = self.meta.activations;
        for (k, a) in self.activations.iter().enumerate() {
            if !(a.scale.is_finite() && a.scale > 0.0)
                || a.zero_point < ty.qmin()
                || a.zero_point > ty.qmax()
            {
                return bad(
                    "INT8 activations",
                    format!(
                        "activation {k}: scale {} zero point {} is not a valid {ty} quantization",
                        a.scale, a.zero_point
                    ),
                );
            }
        }
        Ok(())
    }

    /// Output channels of the last convolution.
    pub fn out_channels(&self) -> usize {
        self.convs.last().map_or(0, |c| c.out_ch)
    }

    /// Multiply-accumulates of the convolutions for one `width` x `height` frame.
    pub fn conv_macs(&self, width: u32, height: u32) -> u64 {
        let shapes: Vec<(usize, usize)> = self.convs.iter().map(|c| (c.out_ch, c.in_ch)).collect();
        conv_macs(&shapes, width, height)
    }

    /// The precision (always INT8).
    pub fn precision(&self) -> Precision {
        Precision::Int8
    }

    /// sha256 over the activation quantization: each tensor's scale (f32 LE) and zero
    /// point (i32 LE), in order. The manifest records it.
    pub fn scales_digest(&self) -> String {
        let mut h = Sha256::new();
        for a in &self.activations {
            h.update(a.scale.to_le_bytes());
            h.update(a.zero_point.to_le_bytes());
        }
        hex::encode(h.finalize())
    }

    /// Serialises to safetensors: `features.{k}.weight` (I8), `features.{k}.weight_scale`
    /// and `features.{k}.bias` (F32), `activations.scale` (F32) and
    /// `activations.zero_point` (I32), and the [`Int8Meta`] under one metadata key.
    /// Deterministic bytes, so their sha256 identifies the network.
    pub fn to_safetensors(&self) -> Result<Vec<u8>, ModelError> {
        self.validate()?;
        let mut bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        for (i, c) in self.convs.iter().enumerate() {
            let (wn, bn) = torchvision_names(i);
            bytes.push((
                wn,
                Dtype::I8,
                vec![c.out_ch, c.in_ch, KERNEL, KERNEL],
                c.weight.iter().map(|&v| v as u8).collect(),
            ));
            bytes.push((
                scale_name(i),
                Dtype::F32,
                vec![c.out_ch],
                f32_bytes(&c.weight_scale),
            ));
            bytes.push((bn, Dtype::F32, vec![c.out_ch], f32_bytes(&c.bias)));
        }
        let scales: Vec<f32> = self.activations.iter().map(|a| a.scale).collect();
        let zps: Vec<u8> = self
            .activations
            .iter()
            .flat_map(|a| a.zero_point.to_le_bytes())
            .collect();
        bytes.push((
            ACT_SCALE.into(),
            Dtype::F32,
            vec![scales.len()],
            f32_bytes(&scales),
        ));
        bytes.push((ACT_ZERO_POINT.into(), Dtype::I32, vec![scales.len()], zps));
        crate::tensorfile::to_safetensors_with(&bytes, METADATA_KEY, &self.meta)
    }

    /// Reads an INT8 backbone's safetensors (`path` names the file in errors) and
    /// validates it.
    pub fn from_safetensors(bytes: &[u8], path: &Path) -> Result<Self, ModelError> {
        let bad = |message: String| ModelError::Safetensors {
            path: path.to_path_buf(),
            message,
        };
        let st = SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
        let meta: Int8Meta = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(METADATA_KEY))
            .ok_or_else(|| bad(format!("no `{METADATA_KEY}` metadata")))
            .and_then(|j| {
                serde_json::from_str(j).map_err(|e| bad(format!("metadata `{METADATA_KEY}`: {e}")))
            })?;
        let raw =
            |name: &str, want: Dtype, width: usize| -> Result<(Vec<usize>, &[u8]), ModelError> {
                let t = st
                    .tensor(name)
                    .map_err(|_| ModelError::MissingTensor(name.to_string()))?;
                if t.dtype() != want {
                    return Err(bad(format!(
                        "tensor `{name}` has dtype {:?}, expected {want:?}",
                        t.dtype()
                    )));
                }
                let expected = t.shape().iter().product::<usize>() * width;
                if t.data().len() != expected {
                    return Err(ModelError::Truncated {
                        name: name.to_string(),
                        found: t.data().len(),
                        expected,
                    });
                }
                Ok((t.shape().to_vec(), t.data()))
            };
        let mut convs = Vec::with_capacity(VGG16_CONVS);
        for i in 0..VGG16_CONVS {
            let (wn, bn) = torchvision_names(i);
            let (ws, wd) = raw(&wn, Dtype::I8, 1)?;
            if ws.len() != 4 || ws[2] != KERNEL || ws[3] != KERNEL {
                return Err(ModelError::Shape {
                    name: wn,
                    found: ws,
                    expected: "[out, in, 3, 3]".into(),
                });
            }
            let (_, scale) = f32_tensor(&st, &scale_name(i))?;
            let (_, bias) = f32_tensor(&st, &bn)?;
            convs.push(QuantConv {
                out_ch: ws[0],
                in_ch: ws[1],
                weight: wd.iter().map(|&b| b as i8).collect(),
                weight_scale: scale,
                bias,
            });
        }
        let (_, scales) = f32_tensor(&st, ACT_SCALE)?;
        let (_, zp) = raw(ACT_ZERO_POINT, Dtype::I32, 4)?;
        let zps: Vec<i32> = zp
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if zps.len() != scales.len() {
            return Err(bad(format!(
                "{} activation scales but {} zero points",
                scales.len(),
                zps.len()
            )));
        }
        let q = Int8Weights {
            meta,
            convs,
            activations: scales
                .into_iter()
                .zip(zps)
                .map(|(scale, zero_point)| ActQuant { scale, zero_point })
                .collect(),
        };
        q.validate().map_err(|e| bad(e.to_string()))?;
        Ok(q)
    }
}

/// The int32 code of a bias `b` at scale `s` (`x_scale · w_scale`), saturated.
fn quantize_bias(b: f32, s: f32) -> i32 {
    (f64::from(b) / f64::from(s))
        .round()
        .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
}

/// Writes the INT8 backbone's QDQ ONNX graph for this configuration: the same input and
/// output as the fp32 graph ([`crate::backbone::backbone_graph`]): float32 NHWC 0–255 in,
/// float32 features out.
pub fn qdq_graph(q: &Int8Weights, cfg: &BackboneConfig) -> Result<Vec<u8>, ModelError> {
    q.validate()?;
    cfg.validate()?;
    let ty = q.meta.activations;
    let mut g = GraphBuilder::new();
    let x0 = write_normalise(&mut g, &q.meta.normalisation);
    for (k, a) in q.activations.iter().enumerate() {
        g.init_f32(&format!("a{k}.scale"), &[], &[a.scale]);
        let zp = format!("a{k}.zero_point");
        match ty {
            ActivationType::U8 => g.init_u8(&zp, &[], &[a.zero_point as u8]),
            ActivationType::S8 => g.init_i8(&zp, &[], &[a.zero_point as i8]),
        }
    }
    // Quantize and dequantize `x` with activation `k`'s parameters: the pair ONNX Runtime
    // folds into the integer kernels around it.
    let qdq = |g: &mut GraphBuilder, x: &str, k: usize| -> String {
        let (s, z) = (format!("a{k}.scale"), format!("a{k}.zero_point"));
        let qn = g.fresh("q");
        g.node("QuantizeLinear", &[x, &s, &z], &[&qn], &[]);
        let dn = g.fresh("dq");
        g.node("DequantizeLinear", &[&qn, &s, &z], &[&dn], &[]);
        dn
    };
    let axis0 = [("axis", Attr::Int(0))];
    let mut x = qdq(&mut g, &x0, 0);
    let mut k = 0;
    let mut i = 0;
    for &convs in &VGG16_BLOCKS {
        for _ in 0..convs {
            let c = &q.convs[i];
            let sx = q.activations[k].scale;
            let n = |what: &str| format!("conv{i}.{what}");
            let o = c.out_ch;
            g.init_i8(&n("weight_q"), &[o, c.in_ch, 3, 3], &c.weight);
            g.init_f32(&n("weight_scale"), &[o], &c.weight_scale);
            g.init_i8(&n("weight_zero_point"), &[o], &vec![0; o]);
            let bias_scale: Vec<f32> = c.weight_scale.iter().map(|s| sx * s).collect();
            let bias_q: Vec<i32> = c
                .bias
                .iter()
                .zip(&bias_scale)
                .map(|(&b, &s)| quantize_bias(b, s))
                .collect();
            g.init_i32(&n("bias_q"), &[o], &bias_q);
            g.init_f32(&n("bias_scale"), &[o], &bias_scale);
            g.init_i32(&n("bias_zero_point"), &[o], &vec![0; o]);
            let (wd, bd) = (n("weight"), n("bias"));
            g.node(
                "DequantizeLinear",
                &[&n("weight_q"), &n("weight_scale"), &n("weight_zero_point")],
                &[&wd],
                &axis0,
            );
            g.node(
                "DequantizeLinear",
                &[&n("bias_q"), &n("bias_scale"), &n("bias_zero_point")],
                &[&bd],
                &axis0,
            );
            let y = g.fresh("conv");
            g.node("Conv", &[&x, &wd, &bd], &[&y], &conv_attrs());
            let r = g.fresh("relu");
            g.node("Relu", &[&y], &[&r], &[]);
            k = i + 1;
            x = qdq(&mut g, &r, k);
            i += 1;
        }
        let p = g.fresh("pool");
        g.node("MaxPool", &[&x], &[&p], &pool_attrs());
        x = qdq(&mut g, &p, k);
    }
    Ok(finish_graph(g, &x, q.out_channels(), cfg, &[]))
}

/// How the activation scales were calibrated (recorded in the manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRecord {
    /// The dataset file as given.
    pub dataset: String,
    /// sha256 of the dataset file.
    pub dataset_sha256: String,
    /// The route it was collected on.
    pub route: String,
    /// Frames used.
    pub frames: usize,
    /// Frames in the dataset.
    pub frames_in_dataset: usize,
    /// Backbone input size of the calibration runs, [width, height].
    pub input_size: [u32; 2],
    /// Percentile or entropy, with its parameter.
    pub method: CalibrationMethod,
    /// Bins of each activation's histogram.
    pub histogram_bins: usize,
    /// Seconds the calibration took.
    pub seconds: f64,
}

/// The manifest stored beside an INT8 backbone (`<sha256>.int8.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Int8Manifest {
    /// Always [`INT8_MANIFEST_VERSION`] when written by this build.
    pub format_version: u32,
    /// sha256 of the INT8 backbone's file.
    pub sha256: String,
    /// Its id.
    pub id: String,
    /// sha256 of the fp32 backbone it was quantized from.
    pub parent_sha256: String,
    /// The parent's id.
    pub parent_id: String,
    /// 8-bit type of the activations.
    pub activations: ActivationType,
    /// How the weights are quantized ([`WEIGHT_SCHEME`]).
    pub weights: String,
    /// How the activation scales were calibrated.
    pub calibration: CalibrationRecord,
    /// The activation scales, in graph order (input, then each convolution's ReLU).
    pub activation_scales: Vec<f32>,
    /// Their zero points.
    pub activation_zero_points: Vec<i32>,
    /// [`Int8Weights::scales_digest`].
    pub scales_sha256: String,
    /// The command that made it.
    pub command: String,
    /// Creation time, seconds since the Unix epoch.
    pub created_unix_s: u64,
}

/// Where the manifest of stored backbone `b` is.
pub fn manifest_path(b: &StoredBackbone) -> PathBuf {
    b.path.with_extension(MANIFEST_EXTENSION)
}

/// Writes the manifest of stored backbone `b`.
pub fn write_manifest(b: &StoredBackbone, m: &Int8Manifest) -> Result<(), ModelError> {
    let p = manifest_path(b);
    let json = serde_json::to_vec_pretty(m).map_err(|e| ModelError::Manifest {
        path: p.clone(),
        message: e.to_string(),
    })?;
    write_atomic(&p, &json)
}

/// Reads the manifest of stored backbone `b`.
pub fn read_manifest(b: &StoredBackbone) -> Result<Int8Manifest, ModelError> {
    read_manifest_file(&manifest_path(b))
}

/// Reads an INT8 manifest from a file (one in the store, or one kept elsewhere for
/// [`restore`]), refusing an unreadable file, bad JSON or another format version.
pub fn read_manifest_file(p: &Path) -> Result<Int8Manifest, ModelError> {
    let bytes = std::fs::read(p).map_err(|e| ModelError::Manifest {
        path: p.to_path_buf(),
        message: format!(
            "cannot read the INT8 backbone's manifest ({e}); an INT8 backbone is stored with the \
             record of its calibration"
        ),
    })?;
    let m: Int8Manifest = serde_json::from_slice(&bytes).map_err(|e| ModelError::Manifest {
        path: p.to_path_buf(),
        message: e.to_string(),
    })?;
    skylane_core::wire::check_version("INT8 manifest", m.format_version, INT8_MANIFEST_VERSION)?;
    Ok(m)
}

/// Stores an INT8 backbone's file and manifest and, when its parent is the store's default
/// backbone, makes it the one `int8` selects; returns the stored backbone and whether it is.
pub fn store_int8(
    store: &Store,
    bytes: &[u8],
    m: &Int8Manifest,
) -> Result<(StoredBackbone, bool), ModelError> {
    let stored = store.put_backbone(bytes)?;
    write_manifest(&stored, m)?;
    let selected = store
        .default_backbone()
        .is_ok_and(|d| d.sha256 == m.parent_sha256);
    if selected {
        store.set_int8(&stored.sha256)?;
    }
    Ok((stored, selected))
}

/// Checks a loaded INT8 backbone `q` (stored as `b`, whose sha256 [`crate::store::load_net`]
/// already checked) against its manifest and, when the store has it, its parent: the
/// manifest must name this file's sha256, its parent, id, activation type and scales; the
/// weights must be the parent's quantized. Any difference is refused, naming the file.
pub fn verify_stored(store: &Store, b: &StoredBackbone, q: &Int8Weights) -> Result<(), ModelError> {
    let m = read_manifest(b)?;
    let path = manifest_path(b);
    let refuse = |message: String| {
        Err(ModelError::Manifest {
            path: path.clone(),
            message,
        })
    };
    if m.sha256 != b.sha256 {
        return refuse(format!(
            "records the INT8 backbone {}, not {} ({})",
            m.sha256,
            b.sha256,
            b.path.display()
        ));
    }
    if m.parent_sha256 != q.meta.parent_sha256 {
        return refuse(format!(
            "names the parent {}, but {} was quantized from {}",
            m.parent_sha256,
            b.path.display(),
            q.meta.parent_sha256
        ));
    }
    if m.id != q.meta.id || m.activations != q.meta.activations {
        return refuse(format!(
            "records {} ({}), the file is {} ({})",
            m.id, m.activations, q.meta.id, q.meta.activations
        ));
    }
    let scales: Vec<f32> = q.activations.iter().map(|a| a.scale).collect();
    let zps: Vec<i32> = q.activations.iter().map(|a| a.zero_point).collect();
    if m.scales_sha256 != q.scales_digest()
        || m.activation_scales != scales
        || m.activation_zero_points != zps
    {
        return refuse(format!(
            "its activation scales (digest {}) are not those of {} (digest {})",
            m.scales_sha256,
            b.path.display(),
            q.scales_digest()
        ));
    }
    match store.backbone(&q.meta.parent_sha256) {
        Ok(parent) => {
            let w = load_stored(&parent)?;
            if w.meta.normalisation != q.meta.normalisation {
                return Err(ModelError::Invalid {
                    what: "INT8 backbone",
                    message: format!(
                        "{}: its normalisation is not its parent's ({})",
                        b.path.display(),
                        parent.path.display()
                    ),
                });
            }
            let same = w.convs.len() == q.convs.len()
                && w.convs
                    .iter()
                    .zip(&q.convs)
                    .enumerate()
                    .all(|(i, (c, qc))| quantize_conv(c, weight_qmax(i)) == *qc);
            if !same {
                return Err(ModelError::Invalid {
                    what: "INT8 backbone",
                    message: format!(
                        "{}: its weights are not its parent's {} quantized",
                        b.path.display(),
                        parent.path.display()
                    ),
                });
            }
        }
        Err(_) => tracing::warn!(
            int8 = %b.sha256,
            parent = %q.meta.parent_sha256,
            "the INT8 backbone's parent is not in the store: its weights are checked by sha256 only"
        ),
    }
    Ok(())
}

/// Rebuilds the INT8 backbone a manifest records, on any machine: the weights' quantization
/// is a function of the parent alone, and the manifest holds the calibrated activation
/// scales and zero points, so the same file (the manifest's sha256) comes out without
/// calibrating again (which may round differently on another CPU). Refuses, storing
/// nothing, when the parent is not in `store`, the manifest's scales disagree with its
/// digest, or the rebuilt file is not the manifest's sha256. Stores the file and the
/// manifest; returns the stored backbone and whether `int8` now selects it.
pub fn restore(store: &Store, m: &Int8Manifest) -> Result<(StoredBackbone, bool), ModelError> {
    let refuse = |message: String| ModelError::Invalid {
        what: "INT8 manifest",
        message,
    };
    let parent = store.backbone(&m.parent_sha256).map_err(|e| {
        refuse(format!(
            "its parent fp32 backbone {} ({}) is not in the store: {e}",
            m.parent_sha256, m.parent_id
        ))
    })?;
    if m.activation_scales.len() != m.activation_zero_points.len() {
        return Err(refuse(format!(
            "{} activation scales but {} zero points",
            m.activation_scales.len(),
            m.activation_zero_points.len()
        )));
    }
    let acts = m
        .activation_scales
        .iter()
        .zip(&m.activation_zero_points)
        .map(|(&scale, &zero_point)| ActQuant { scale, zero_point })
        .collect();
    let w = load_stored(&parent)?;
    let q = Int8Weights::from_parent(&w, &parent.sha256, acts, m.activations)?;
    if q.scales_digest() != m.scales_sha256 {
        return Err(refuse(format!(
            "its activation scales have the digest {}, the manifest says {}",
            q.scales_digest(),
            m.scales_sha256
        )));
    }
    let bytes = q.to_safetensors()?;
    let sha = crate::weights::sha256_hex(&bytes);
    if sha != m.sha256 {
        return Err(refuse(format!(
            "rebuilt from parent {} it is {sha}, not the manifest's {}",
            parent.sha256, m.sha256
        )));
    }
    store_int8(store, &bytes, m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backbone::tests::test_store;
    use crate::backbone::{optimized_ops, Backbone};
    use crate::calibrate::tests::{scene, scene_dataset};
    use crate::calibrate::{quantize, QuantizeReport, QuantizeRequest, DEFAULT_HISTOGRAM_BINS};
    use crate::weights::tests::tiny_weights;

    /// Features of INT8 graphs against fp32 on frames neither was calibrated on: the mean
    /// cosine must be at least this (issue 18's target) ...
    const COSINE_TOLERANCE: f64 = 0.99;
    /// ... and no frame's below this.
    const COSINE_MIN_TOLERANCE: f64 = 0.98;

    fn cfg(w: u32, h: u32) -> BackboneConfig {
        BackboneConfig {
            input_width: w,
            input_height: h,
            grid: [1, 2],
            threads: 1,
        }
    }

    fn request(dataset: &Path, frames: usize) -> QuantizeRequest {
        request_of(dataset, frames, ActivationType::U8)
    }

    fn request_of(dataset: &Path, frames: usize, ty: ActivationType) -> QuantizeRequest {
        QuantizeRequest {
            dataset: dataset.to_path_buf(),
            frames,
            method: CalibrationMethod::default(),
            bins: DEFAULT_HISTOGRAM_BINS,
            activations: ty,
            input: None,
            threads: 1,
            command: "test".into(),
            progress: false,
        }
    }

    /// A store with a tiny random VGG-shaped backbone as its default and its INT8 backbone
    /// calibrated on a scene dataset of `w` x `h`.
    fn tiny_int8(
        widths: [usize; 5],
        w: u32,
        h: u32,
    ) -> (tempfile::TempDir, Store, StoredBackbone, QuantizeReport) {
        tiny_int8_of(widths, w, h, ActivationType::U8)
    }

    fn tiny_int8_of(
        widths: [usize; 5],
        w: u32,
        h: u32,
        ty: ActivationType,
    ) -> (tempfile::TempDir, Store, StoredBackbone, QuantizeReport) {
        let (dir, store) = test_store();
        let f = dir.path().join("tiny.safetensors");
        std::fs::write(&f, tiny_weights(widths, 7).to_safetensors().expect("st")).expect("w");
        let parent = store.import_backbone(&f, true).expect("import").stored;
        let ds = dir.path().join("calibration.mcap");
        scene_dataset(&ds, 24, w, h, 1);
        let r = quantize(&store, &parent, &request_of(&ds, 16, ty)).expect("quantize");
        (dir, store, parent, r)
    }

    fn cosine(a: &[f32], b: &[f32]) -> f64 {
        let dot: f64 = a
            .iter()
            .zip(b)
            .map(|(x, y)| f64::from(*x) * f64::from(*y))
            .sum();
        let na: f64 = a.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
        let nb: f64 = b.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt();
        dot / (na * nb)
    }

    /// Cosines of INT8 to fp32 features on scenes of another seed than the calibration's.
    fn held_out_cosines(fp: &Backbone, q: &Backbone, w: u32, h: u32) -> Vec<f64> {
        let imgs: Vec<RgbImage> = (0..6).map(|i| scene(900 + i, w, h)).collect();
        let refs: Vec<&RgbImage> = imgs.iter().collect();
        let a = fp.features_batch(&refs).expect("fp32");
        let b = q.features_batch(&refs).expect("int8");
        a.iter().zip(&b).map(|(x, y)| cosine(x, y)).collect()
    }

    use image::RgbImage;

    #[test]
    fn weights_are_per_channel_symmetric_and_the_stem_has_seven_bits() {
        let w = tiny_weights([4, 4, 8, 8, 8], 3);
        for (i, c) in w.convs.iter().enumerate() {
            let q = quantize_conv(c, weight_qmax(i));
            let per = c.in_ch * 9;
            for (o, (wc, qc)) in c.weight.chunks(per).zip(q.weight.chunks(per)).enumerate() {
                let s = q.weight_scale[o];
                // The channel's largest weight takes the largest code.
                let top = qc.iter().map(|v| i32::from(*v).abs()).max().expect("codes");
                assert_eq!(top, weight_qmax(i), "conv {i} channel {o}");
                for (x, &k) in wc.iter().zip(qc) {
                    assert!((x - f32::from(k) * s).abs() <= s / 2.0 + 1e-7);
                }
            }
        }
        assert_eq!(weight_qmax(0), 63);
        assert_eq!(weight_qmax(1), 127);
        // No pair of u8 x stem products can saturate an int16 sum.
        assert!(2 * 255 * STEM_WEIGHT_QMAX <= i32::from(i16::MAX));
        assert_eq!(int8_id("vgg16-imagenet"), "vgg16-imagenet-int8");
        assert_eq!(
            int8_id("vgg16-imagenet-unverified"),
            "vgg16-imagenet-int8-unverified"
        );
    }

    /// The QDQ graph of a tiny random network, calibrated on one set of scenes, against the
    /// fp32 graph on scenes of another seed, at the calibration size and at another (the
    /// graph works at any size): cosine ≥ [`COSINE_TOLERANCE`] on average and
    /// ≥ [`COSINE_MIN_TOLERANCE`] on every frame. ONNX Runtime fuses it into 13
    /// `QLinearConv` and runs no float convolution.
    #[test]
    fn tiny_qdq_graph_matches_fp32_and_is_fused() {
        for ty in [ActivationType::U8, ActivationType::S8] {
            tiny_qdq_graph_of(ty);
        }
    }

    fn tiny_qdq_graph_of(ty: ActivationType) {
        let (dir, store, parent, r) = tiny_int8_of([8, 8, 16, 16, 16], 96, 64, ty);
        assert_eq!(r.weights.meta.id, "vgg16-int8-unverified");
        assert_eq!(r.weights.meta.activations, ty);
        assert!(r.weights.activations[1..]
            .iter()
            .all(|a| a.zero_point == ty.qmin()));
        assert!(r.selected_as_int8);
        for (w, h) in [(96, 64), (128, 96)] {
            let fp = Backbone::from_store(&store, &parent, cfg(w, h)).expect("fp32");
            let q = Backbone::from_store(&store, &r.stored, cfg(w, h)).expect("int8");
            assert_eq!(q.precision(), Precision::Int8);
            assert_eq!(fp.precision(), Precision::Fp32);
            assert_eq!(q.feature_dim(), fp.feature_dim());
            assert_eq!(q.spec().normalisation, fp.spec().normalisation);
            let cs = held_out_cosines(&fp, &q, w, h);
            let mean = cs.iter().sum::<f64>() / cs.len() as f64;
            assert!(mean >= COSINE_TOLERANCE, "{ty} {w}x{h}: {cs:?}");
            assert!(
                cs.iter().all(|c| *c >= COSINE_MIN_TOLERANCE),
                "{ty} {w}x{h}: {cs:?}"
            );
        }
        let graph = qdq_graph(&r.weights, &cfg(96, 64)).expect("graph");
        let ops = optimized_ops(&store, &graph, dir.path()).expect("ops");
        let count = |name: &str| ops.iter().filter(|o| o.op_type == name).count();
        assert_eq!(count("QLinearConv"), 13, "{ty}: {ops:?}");
        assert_eq!(count("Conv"), 0, "a convolution left in float: {ops:?}");
        assert_eq!(count("QuantizeLinear"), 1, "{ops:?}");
        assert_eq!(count("DequantizeLinear"), 1, "{ops:?}");
        assert_eq!(count("Relu"), 0, "{ops:?}");
    }

    /// The real VGG-16 (when present), calibrated on synthetic scenes, on scenes it has not
    /// seen: the same tolerance, through the fused integer kernels (this is the test that
    /// catches int16 saturation in the stem).
    #[test]
    fn real_vgg16_int8_matches_fp32() {
        let Some(onnx) = crate::store::real_vgg16_onnx() else {
            eprintln!("skipping: VGG-16 ONNX file not found (set SKYLANE_VGG16_ONNX)");
            return;
        };
        let (dir, store) = test_store();
        let parent = store.import_backbone(&onnx, false).expect("import").stored;
        let ds = dir.path().join("calibration.mcap");
        scene_dataset(&ds, 16, 128, 72, 2);
        let r = quantize(&store, &parent, &request(&ds, 16)).expect("quantize");
        assert_eq!(r.weights.meta.id, "vgg16-imagenet-int8");
        let c = BackboneConfig {
            threads: 0,
            ..cfg(128, 72)
        };
        let fp = Backbone::from_store(&store, &parent, c).expect("fp32");
        let q = Backbone::from_store(&store, &r.stored, c).expect("int8");
        let cs = held_out_cosines(&fp, &q, 128, 72);
        let mean = cs.iter().sum::<f64>() / cs.len() as f64;
        assert!(mean >= COSINE_TOLERANCE, "{cs:?}");
        assert!(cs.iter().all(|c| *c >= COSINE_MIN_TOLERANCE), "{cs:?}");
    }

    /// A manifest carries the INT8 backbone to another store (machine): rebuilt from the
    /// same parent and the recorded scales it is the same file, bit for bit; a manifest whose
    /// scales were changed, or whose parent the store lacks, is refused and nothing stored.
    #[test]
    fn a_manifest_rebuilds_the_same_int8_backbone_in_another_store() {
        let (dir, _store, parent, r) = tiny_int8([4, 4, 8, 8, 8], 64, 48);
        let (_other_dir, other) = test_store();
        let m = &r.manifest;
        let missing = restore(&other, m).expect_err("no parent yet");
        assert!(missing.to_string().contains(&parent.sha256), "{missing}");
        let f = dir.path().join("tiny.safetensors");
        assert_eq!(
            other
                .import_backbone(&f, true)
                .expect("import")
                .stored
                .sha256,
            parent.sha256
        );
        let mut changed = m.clone();
        changed.activation_scales[2] *= 1.5;
        let e = restore(&other, &changed).expect_err("changed scales");
        assert!(e.to_string().contains("digest"), "{e}");
        assert!(other.backbone(&m.sha256).is_err(), "nothing stored");
        let (stored, _) = restore(&other, m).expect("restore");
        assert_eq!(stored.sha256, r.stored.sha256);
        assert_eq!(
            std::fs::read(&stored.path).expect("rebuilt"),
            std::fs::read(&r.stored.path).expect("original")
        );
        assert_eq!(read_manifest(&stored).expect("manifest"), *m);
    }

    /// The stored sha256 depends on the numbers and preprocessing only: calibrating again
    /// with another command line gives the same file; the manifest records the calibration.
    #[test]
    fn int8_backbone_is_content_addressed_with_its_calibration_manifest() {
        let (dir, store, parent, r) = tiny_int8([4, 4, 8, 8, 8], 64, 48);
        let m = &r.manifest;
        assert_eq!(m.parent_sha256, parent.sha256);
        assert_eq!(m.sha256, r.stored.sha256);
        assert_eq!(m.calibration.frames, 16);
        assert_eq!(m.calibration.frames_in_dataset, 24);
        assert_eq!(m.calibration.input_size, [64, 48]);
        assert_eq!(m.calibration.route, "synthetic-1");
        assert_eq!(m.scales_sha256, r.weights.scales_digest());
        let ds = dir.path().join("calibration.mcap");
        let again = quantize(
            &store,
            &parent,
            &QuantizeRequest {
                command: "another command".into(),
                ..request(&ds, 16)
            },
        )
        .expect("again");
        assert_eq!(again.stored.sha256, r.stored.sha256);
        assert_eq!(
            read_manifest(&again.stored).expect("m").command,
            "another command"
        );
        // Round trip of the file.
        let bytes = std::fs::read(&r.stored.path).expect("read");
        assert!(is_int8_file(&bytes));
        let back = Int8Weights::from_safetensors(&bytes, &r.stored.path).expect("parse");
        assert_eq!(back, r.weights);
        // Another calibration (fewer frames) is another backbone with the same id.
        let other = quantize(&store, &parent, &request(&ds, 3)).expect("other");
        assert_ne!(other.stored.sha256, r.stored.sha256);
    }

    /// Backbones are chosen by sha256, id, `int8` or `fp32`; an unknown or ambiguous name
    /// is refused by name.
    #[test]
    fn backbone_selectors_resolve() {
        let (dir, store, parent, r) = tiny_int8([4, 4, 8, 8, 8], 64, 48);
        let sha = |s: &str| store.resolve_backbone(s).expect(s).sha256;
        assert_eq!(sha("fp32"), parent.sha256);
        assert_eq!(sha("int8"), r.stored.sha256);
        assert_eq!(sha(&r.stored.sha256), r.stored.sha256);
        assert_eq!(sha("vgg16-unverified"), parent.sha256);
        assert_eq!(sha("vgg16-int8-unverified"), r.stored.sha256);
        let e = store.resolve_backbone("vgg99").expect_err("unknown");
        assert!(
            e.to_string().contains("`vgg99`") && e.to_string().contains("vgg16-int8-unverified"),
            "{e}"
        );
        let e = store
            .resolve_backbone(&"ab".repeat(32))
            .expect_err("absent");
        assert!(e.to_string().contains("not in the store"), "{e}");
        let info = store.backbone_info(&r.stored).expect("info");
        assert_eq!(info.precision, Precision::Int8);
        assert_eq!(info.parent_sha256.as_deref(), Some(parent.sha256.as_str()));
        // A second calibration of the same parent: its id is now ambiguous, `int8` selects
        // the last one made.
        let ds = dir.path().join("calibration.mcap");
        let second = quantize(&store, &parent, &request(&ds, 5)).expect("second");
        let e = store
            .resolve_backbone("vgg16-int8-unverified")
            .expect_err("ambiguous");
        assert!(e.to_string().contains("ambiguous"), "{e}");
        assert_eq!(sha("int8"), second.stored.sha256);
        // An fp32 loader refuses an INT8 file, naming it.
        let e = load_stored(&r.stored).expect_err("int8 as fp32");
        assert!(e.to_string().contains(&r.stored.sha256), "{e}");
    }

    /// A corrupted or mismatched INT8 backbone is refused, naming the file.
    #[test]
    fn corrupted_or_mismatched_int8_backbones_are_refused() {
        let (dir, store, parent, r) = tiny_int8([4, 4, 8, 8, 8], 64, 48);
        let c = cfg(64, 48);
        let load = |b: &StoredBackbone| Backbone::from_store(&store, b, c).map(|_| ());
        load(&r.stored).expect("genuine");
        let good_file = std::fs::read(&r.stored.path).expect("read");
        let good_manifest = read_manifest(&r.stored).expect("manifest");

        // File bytes changed.
        let mut bad = good_file.clone();
        let last = bad.len() - 1;
        bad[last] ^= 1;
        std::fs::write(&r.stored.path, &bad).expect("w");
        let e = load(&r.stored).expect_err("flipped");
        assert!(
            matches!(e, ModelError::Checksum { .. })
                && e.to_string().contains(&r.stored.path.display().to_string()),
            "{e}"
        );
        std::fs::write(&r.stored.path, &good_file).expect("w");

        // Manifest of another parent.
        let put = |m: &Int8Manifest| write_manifest(&r.stored, m).expect("manifest");
        put(&Int8Manifest {
            parent_sha256: "cd".repeat(32),
            ..good_manifest.clone()
        });
        let e = load(&r.stored).expect_err("other parent");
        assert!(
            e.to_string().contains("parent") && e.to_string().contains("int8.json"),
            "{e}"
        );
        // Scales edited in the manifest.
        let mut scales = good_manifest.clone();
        scales.activation_scales[3] *= 2.0;
        put(&scales);
        let e = load(&r.stored).expect_err("scales");
        assert!(e.to_string().contains("activation scales"), "{e}");
        // Missing manifest.
        std::fs::remove_file(manifest_path(&r.stored)).expect("rm");
        let e = load(&r.stored).expect_err("no manifest");
        assert!(e.to_string().contains("manifest"), "{e}");
        put(&good_manifest);
        load(&r.stored).expect("restored");

        // A forged file (one weight code changed: a new sha256) with a manifest that agrees
        // with it: the parent check refuses it.
        let mut q = r.weights.clone();
        q.convs[5].weight[3] = if q.convs[5].weight[3] == 1 { 2 } else { 1 };
        let forged = store
            .put_backbone(&q.to_safetensors().expect("st"))
            .expect("put");
        put_manifest_for(&forged, &q, &good_manifest);
        let e = load(&forged).expect_err("forged weights");
        assert!(
            e.to_string().contains("not its parent's")
                && e.to_string().contains(&forged.path.display().to_string()),
            "{e}"
        );
        // The same forgery with its parent absent: the file and manifest agree, so it is
        // accepted with a warning (its sha256 is all that identifies it).
        let lone = crate::Store::at(dir.path().join("lone"));
        let lone_b = lone
            .put_backbone(&q.to_safetensors().expect("st"))
            .expect("put");
        put_manifest_for(&lone_b, &q, &good_manifest);
        Backbone::from_store(&lone, &lone_b, c).expect("no parent to compare with");
        let _ = parent;
    }

    fn put_manifest_for(b: &StoredBackbone, q: &Int8Weights, like: &Int8Manifest) {
        write_manifest(
            b,
            &Int8Manifest {
                sha256: b.sha256.clone(),
                activation_scales: q.activations.iter().map(|a| a.scale).collect(),
                activation_zero_points: q.activations.iter().map(|a| a.zero_point).collect(),
                scales_sha256: q.scales_digest(),
                ..like.clone()
            },
        )
        .expect("manifest");
    }

    /// A model trained on the INT8 backbone loads with the INT8 graph (as `skylane eval`
    /// loads it), its features cached apart from fp32's; a model trained on fp32 is refused
    /// on the INT8 backbone and the reverse.
    #[test]
    fn models_keep_to_the_backbone_they_were_trained_on() {
        use crate::pipeline::{train_dataset, TrainRequest};
        use crate::train::TrainConfig;
        use skylane_core::wire::HeadKind;
        let (dir, store, parent, r) = tiny_int8([4, 4, 8, 8, 8], 64, 48);
        let ds = dir.path().join("calibration.mcap");
        let req = |backbone: &str, out: &str| TrainRequest {
            dataset: ds.clone(),
            head: HeadKind::Fcnn,
            hidden: Some(vec![8]),
            dropout: None,
            out: dir.path().join(out),
            backbone: cfg(64, 48),
            backbone_sha256: Some(backbone.to_string()),
            frame_stride: 1,
            train: TrainConfig {
                epochs: 2,
                progress: false,
                ..TrainConfig::default()
            },
        };
        let fp = train_dataset(&store, &req("fp32", "m-fp32")).expect("train fp32");
        let q = train_dataset(&store, &req("int8", "m-int8")).expect("train int8");
        assert!(!q.features_cached, "INT8 features are not fp32's cache");
        assert_eq!(fp.manifest.backbone.sha256, parent.sha256);
        assert_eq!(q.manifest.backbone.sha256, r.stored.sha256);
        assert_eq!(q.manifest.backbone.id, "vgg16-int8-unverified");
        let mq = crate::Model::load_with_store(&q.dir, &store).expect("load int8 model");
        assert_eq!(mq.backbone().precision(), Precision::Int8);
        let mf = crate::Model::load_with_store(&fp.dir, &store).expect("load fp32 model");
        assert_eq!(mf.backbone().precision(), Precision::Fp32);
        let e = crate::Model::load_with_backbone(&fp.dir, mq.backbone().clone())
            .expect_err("fp32 model on int8");
        assert!(matches!(e, ModelError::BackboneMismatch { .. }), "{e}");
        let e = crate::Model::load_with_backbone(&q.dir, mf.backbone().clone())
            .expect_err("int8 model on fp32");
        assert!(matches!(e, ModelError::BackboneMismatch { .. }), "{e}");
        // The feature caches of the two backbones are two files.
        let reader = skylane_dataset::DatasetReader::open(&ds).expect("open");
        let kf = crate::features::CacheKey::new(reader.sha256(), mf.backbone());
        let kq = crate::features::CacheKey::new(reader.sha256(), mq.backbone());
        assert_ne!(kf.file_name(), kq.file_name());
        assert!(store.features_dir().join(kq.file_name()).is_file());
    }
}
