//! The trainable regressor heads, in candle: the FCNN (one frame's features) and GRU-T
//! (the last T frames' features of one flight, oldest first). Both output the relative yaw.
//!
//! Each head starts with a fixed per-feature standardisation (`input.mean`, `input.std`,
//! computed on the training set and stored with the weights, never trained): VGG features
//! range over orders of magnitude, and the paper's small learning rate trains poorly on them
//! raw.
//!
//! Tensor names (safetensors): `input.mean`, `input.std` `[D]`; FCNN `fc{i}.weight`
//! `[h_i, h_{i-1}]`, `fc{i}.bias`; GRU `gru.weight_ih_l0` `[3H, D]`, `gru.weight_hh_l0`
//! `[3H, H]`, `gru.bias_ih_l0`, `gru.bias_hh_l0` `[3H]`; both `out.weight` `[1, h_last]`,
//! `out.bias` `[1]`.

use crate::error::ModelError;
use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Module, Shape, Tensor, Var};
use candle_nn::{Linear, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use skylane_core::wire::HeadKind;
use std::collections::HashMap;

/// Default FCNN hidden layer sizes.
pub const DEFAULT_FCNN_HIDDEN: [usize; 2] = [256, 64];
/// Default GRU hidden size.
pub const DEFAULT_GRU_HIDDEN: usize = 128;
/// Default dropout probability (FCNN hidden layers; GRU output).
pub const DEFAULT_DROPOUT: f32 = 0.2;
/// Smallest standard deviation used to standardise a feature (constant features).
pub const MIN_FEATURE_STD: f32 = 1e-3;

/// Each feature is divided by `std + STD_SHRINK · mean(std)` rather than by its own std.
/// A third of VGG's pool5 features are (nearly) always zero on a route's training paths;
/// dividing by their tiny std turned the few frames where they fire into inputs of 10⁴ and
/// the validation MSE into 2.5 rad² (40x worse than predicting 0). Shrinking towards the
/// mean scale keeps such features bounded (measured with ridge regression on blocks-1:
/// held-out MSE 0.041 against 7.6 with the plain std).
pub const STD_SHRINK: f32 = 1.0;

/// The divisor [`init_varmap`] stores for each feature, from the training rows' `std`.
pub fn feature_scale(std: &[f32]) -> Vec<f32> {
    let mean = std.iter().sum::<f32>() / std.len().max(1) as f32;
    std.iter()
        .map(|s| (s + STD_SHRINK * mean).max(MIN_FEATURE_STD))
        .collect()
}

/// What a head is: kind, sizes, dropout and input width.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadSpec {
    /// FCNN or GRU-T.
    pub kind: HeadKind,
    /// FCNN hidden layer sizes, or the GRU's hidden size (one entry).
    pub hidden: Vec<usize>,
    /// Dropout probability in training.
    pub dropout: f32,
    /// Length of one frame's feature vector.
    pub feature_dim: usize,
}

impl HeadSpec {
    /// The paper's head of `kind` with skylane's default sizes.
    pub fn default_for(kind: HeadKind, feature_dim: usize) -> Self {
        let hidden = match kind {
            HeadKind::Fcnn => DEFAULT_FCNN_HIDDEN.to_vec(),
            HeadKind::Gru { .. } => vec![DEFAULT_GRU_HIDDEN],
        };
        HeadSpec {
            kind,
            hidden,
            dropout: DEFAULT_DROPOUT,
            feature_dim,
        }
    }

    /// Frames the head looks at (1 for the FCNN).
    pub fn window(&self) -> usize {
        match self.kind {
            HeadKind::Fcnn => 1,
            HeadKind::Gru { steps } => steps,
        }
    }

    /// Checks sizes.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |m: String| {
            Err(ModelError::Invalid {
                what: "head",
                message: m,
            })
        };
        if self.feature_dim == 0 {
            return bad("feature_dim is 0".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout {} not in [0, 1)", self.dropout));
        }
        if self.hidden.contains(&0) {
            return bad(format!("hidden sizes {:?} contain 0", self.hidden));
        }
        match self.kind {
            HeadKind::Fcnn if self.hidden.is_empty() => bad("FCNN needs hidden layers".into()),
            HeadKind::Gru { steps: 0 } => bad("GRU window of 0 frames".into()),
            HeadKind::Gru { .. } if self.hidden.len() != 1 => {
                bad(format!("GRU takes one hidden size, got {:?}", self.hidden))
            }
            _ => Ok(()),
        }
    }

    /// Every tensor of the head: name, shape, and the bound of its uniform initialisation
    /// (`None` for the fixed standardisation).
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, Option<f64>)> {
        let d = self.feature_dim;
        let mut v = vec![
            ("input.mean".to_string(), vec![d], None),
            ("input.std".to_string(), vec![d], None),
        ];
        let last = match self.kind {
            HeadKind::Fcnn => {
                let mut prev = d;
                for (i, &h) in self.hidden.iter().enumerate() {
                    let b = Some(1.0 / (prev as f64).sqrt());
                    v.push((format!("fc{i}.weight"), vec![h, prev], b));
                    v.push((format!("fc{i}.bias"), vec![h], b));
                    prev = h;
                }
                prev
            }
            HeadKind::Gru { .. } => {
                let h = self.hidden[0];
                let b = Some(1.0 / (h as f64).sqrt());
                v.push(("gru.weight_ih_l0".into(), vec![3 * h, d], b));
                v.push(("gru.weight_hh_l0".into(), vec![3 * h, h], b));
                v.push(("gru.bias_ih_l0".into(), vec![3 * h], b));
                v.push(("gru.bias_hh_l0".into(), vec![3 * h], b));
                h
            }
        };
        let b = Some(1.0 / (last as f64).sqrt());
        v.push(("out.weight".into(), vec![1, last], b));
        v.push(("out.bias".into(), vec![1], b));
        v
    }
}

/// A head's network, built on candle tensors (from a [`VarMap`] in training, or from
/// loaded tensors).
#[derive(Debug, Clone)]
pub struct HeadNet {
    spec: HeadSpec,
    mean: Tensor,
    std: Tensor,
    /// FCNN: the first layer's weight and bias (an [`InputProjection`]), then the rest.
    first: Option<(Tensor, Tensor)>,
    fc: Vec<Linear>,
    gru: Option<Gru>,
    out: Linear,
}

/// The GRU's tensors (PyTorch's layout and gate order r, z, n).
#[derive(Debug, Clone)]
struct Gru {
    hidden: usize,
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
}

/// `x · wᵀ` for the head's first layer, whose input is data (cached features), never
/// trained: the backward pass gives the weight's gradient only, in the weight's own
/// `[out, in]` layout. candle's `matmul` would also compute the input's gradient (as much
/// arithmetic again as the weight's, then discarded) and accumulate the weight's through a
/// transposed view; on the 4096-wide features that was a third of an epoch.
#[derive(Debug, Clone, Copy)]
pub struct InputProjection;

impl CustomOp2 for InputProjection {
    fn name(&self) -> &'static str {
        "skylane-input-projection"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        w: &CpuStorage,
        wl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, k) = xl.shape().dims2()?;
        let (o, k2) = wl.shape().dims2()?;
        if k != k2 {
            return Err(candle_core::Error::Msg(format!(
                "input projection: input [{n}, {k}] against weight [{o}, {k2}]"
            )));
        }
        let wt = wl.transpose(0, 1)?;
        let y = x.matmul(w, (1, n, o, k), xl, &wt)?;
        Ok((y, Shape::from((n, o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((None, Some(grad.t()?.matmul(x)?)))
    }
}

/// `x · wᵀ + b` with `x` `[N, in]` data (see [`InputProjection`]).
fn project(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor, ModelError> {
    Ok(x.apply_op2(w, InputProjection)?.broadcast_add(b)?)
}

impl HeadNet {
    /// Builds the network from a var builder holding every tensor of `spec`.
    pub fn build(spec: &HeadSpec, vb: &VarBuilder<'_>) -> Result<Self, ModelError> {
        spec.validate()?;
        let d = spec.feature_dim;
        // The standardisation is fixed: detached, so backprop never computes the (unused)
        // gradient of the input through the first layer.
        let mean = vb.get(d, "input.mean")?.detach();
        let std = vb.get(d, "input.std")?.detach();
        let mut first = None;
        let mut fc = Vec::new();
        let mut gru = None;
        let last = match spec.kind {
            HeadKind::Fcnn => {
                let h0 = spec.hidden[0];
                first = Some((vb.get((h0, d), "fc0.weight")?, vb.get(h0, "fc0.bias")?));
                let mut prev = h0;
                for (i, &h) in spec.hidden.iter().enumerate().skip(1) {
                    fc.push(candle_nn::linear(prev, h, vb.pp(format!("fc{i}")))?);
                    prev = h;
                }
                prev
            }
            HeadKind::Gru { .. } => {
                let h = spec.hidden[0];
                gru = Some(Gru {
                    hidden: h,
                    w_ih: vb.get((3 * h, d), "gru.weight_ih_l0")?,
                    w_hh: vb.get((3 * h, h), "gru.weight_hh_l0")?,
                    b_ih: vb.get(3 * h, "gru.bias_ih_l0")?,
                    b_hh: vb.get(3 * h, "gru.bias_hh_l0")?,
                });
                h
            }
        };
        let out = candle_nn::linear(last, 1, vb.pp("out"))?;
        Ok(HeadNet {
            spec: spec.clone(),
            mean,
            std,
            first,
            fc,
            gru,
            out,
        })
    }

    /// The head's spec.
    pub fn spec(&self) -> &HeadSpec {
        &self.spec
    }

    /// Forward pass. `x` is `[B, D]` (FCNN) or `[B, T, D]` (GRU, oldest frame first);
    /// returns `[B]`. `dropout` carries the RNG in training (`None` in inference).
    pub fn forward(
        &self,
        x: &Tensor,
        dropout: Option<&mut ChaCha8Rng>,
    ) -> Result<Tensor, ModelError> {
        self.forward_standardized(&self.standardize(x)?, dropout)
    }

    /// The head's fixed input standardisation, `(x - mean) / std` per feature (any leading
    /// dimensions). Training applies it once to all cached features instead of per batch.
    pub fn standardize(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        Ok(x.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?)
    }

    /// [`HeadNet::forward`] on features already passed through [`HeadNet::standardize`].
    pub fn forward_standardized(
        &self,
        x: &Tensor,
        dropout: Option<&mut ChaCha8Rng>,
    ) -> Result<Tensor, ModelError> {
        let p = self.spec.dropout;
        let mut rng = dropout;
        let mut h = match (&self.first, &self.gru) {
            (Some((w, b)), _) => {
                let mut h = project(x, w, b)?.relu()?;
                if let Some(r) = rng.as_deref_mut() {
                    h = apply_dropout(&h, p, r)?;
                }
                for l in &self.fc {
                    h = l.forward(&h)?.relu()?;
                    if let Some(r) = rng.as_deref_mut() {
                        h = apply_dropout(&h, p, r)?;
                    }
                }
                h
            }
            (None, Some(g)) => g.last_state(x)?,
            (None, None) => {
                return Err(ModelError::Invalid {
                    what: "head",
                    message: "neither FCNN layers nor a GRU".into(),
                })
            }
        };
        if self.gru.is_some() {
            if let Some(r) = rng {
                h = apply_dropout(&h, p, r)?;
            }
        }
        Ok(self.out.forward(&h)?.squeeze(1)?)
    }
}

impl Gru {
    /// The hidden state after the last frame of `x` `[B, T, D]` (oldest first), from a zero
    /// state. The input projections of all `T` frames are one product (`[B·T, D]`), so the
    /// big weight's gradient is one product too; the recurrence runs per frame.
    fn last_state(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        let (b, t, d) = x.dims3()?;
        if t == 0 {
            return Err(ModelError::Invalid {
                what: "GRU input",
                message: "empty window".into(),
            });
        }
        let hs = self.hidden;
        let gx =
            project(&x.reshape((b * t, d))?, &self.w_ih, &self.b_ih)?.reshape((b, t, 3 * hs))?;
        let mut h = Tensor::zeros((b, hs), x.dtype(), x.device())?;
        for step in 0..t {
            let gi = gx.narrow(1, step, 1)?.squeeze(1)?;
            let gh = h.matmul(&self.w_hh.t()?)?.broadcast_add(&self.b_hh)?;
            let r = candle_nn::ops::sigmoid(&(gi.narrow(1, 0, hs)? + gh.narrow(1, 0, hs)?)?)?;
            let z = candle_nn::ops::sigmoid(&(gi.narrow(1, hs, hs)? + gh.narrow(1, hs, hs)?)?)?;
            let n = (gi.narrow(1, 2 * hs, hs)? + (r * gh.narrow(1, 2 * hs, hs)?)?)?.tanh()?;
            // h' = (1 − z)·n + z·h
            h = (&n + (&z * (&h - &n)?)?)?;
        }
        Ok(h)
    }
}

/// Inverted dropout with a mask drawn from `rng` (repeatable, unlike candle's own).
fn apply_dropout(h: &Tensor, p: f32, rng: &mut ChaCha8Rng) -> Result<Tensor, ModelError> {
    if p <= 0.0 {
        return Ok(h.clone());
    }
    let keep = 1.0 / (1.0 - p);
    let n = h.elem_count();
    let mask: Vec<f32> = (0..n)
        .map(|_| if rng.random::<f32>() < p { 0.0 } else { keep })
        .collect();
    let m = Tensor::from_vec(mask, h.shape(), h.device())?;
    Ok(h.mul(&m)?)
}

/// A fresh, seeded set of head variables: uniform initialisation as PyTorch's defaults,
/// and the standardisation set from `mean`/`std` (each `[D]`; the stored divisor is
/// [`feature_scale`] of `std`).
pub fn init_varmap(
    spec: &HeadSpec,
    mean: &[f32],
    std: &[f32],
    seed: u64,
) -> Result<VarMap, ModelError> {
    spec.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let vm = VarMap::new();
    let dev = Device::Cpu;
    {
        let mut data = vm.data().lock().map_err(|_| ModelError::Invalid {
            what: "varmap",
            message: "poisoned".into(),
        })?;
        for (name, shape, bound) in spec.tensors() {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = match (name.as_str(), bound) {
                ("input.mean", _) => mean.to_vec(),
                ("input.std", _) => feature_scale(std),
                (_, Some(b)) => (0..n).map(|_| rng.random_range(-b..b) as f32).collect(),
                (_, None) => vec![0.0; n],
            };
            if v.len() != n {
                return Err(ModelError::Invalid {
                    what: "standardisation",
                    message: format!("{name}: {} values for {n} features", v.len()),
                });
            }
            let t = Tensor::from_vec(v, shape, &dev)?;
            data.insert(name, Var::from_tensor(&t)?);
        }
    }
    Ok(vm)
}

/// The trainable variables of a varmap (everything but the fixed standardisation).
pub fn trainable_vars(vm: &VarMap) -> Vec<Var> {
    match vm.data().lock() {
        Ok(d) => {
            let mut v: Vec<(&String, &Var)> =
                d.iter().filter(|(k, _)| !k.starts_with("input.")).collect();
            v.sort_by(|a, b| a.0.cmp(b.0));
            v.into_iter().map(|(_, var)| var.clone()).collect()
        }
        Err(_) => Vec::new(),
    }
}

/// A head network built from a plain tensor map (loaded weights).
pub fn from_tensors(spec: &HeadSpec, ts: HashMap<String, Tensor>) -> Result<HeadNet, ModelError> {
    let vb = VarBuilder::from_tensors(ts, DType::F32, &Device::Cpu);
    HeadNet::build(spec, &vb)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feature_scale_bounds_rarely_firing_features() {
        // Feature 0 is almost constant on the training rows; feature 1 varies.
        let scale = feature_scale(&[1e-6, 2.0]);
        assert!((scale[1] - (2.0 + STD_SHRINK * 1.0)).abs() < 1e-5);
        assert!(
            scale[0] >= 0.9,
            "a dead feature is divided by the mean scale, not by 1e-6"
        );
        // A firing of 5 on a new frame stays a moderate input.
        assert!(5.0 / scale[0] < 10.0);
        assert_eq!(feature_scale(&[0.0, 0.0]), vec![MIN_FEATURE_STD; 2]);
    }

    fn random(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).expect("tensor")
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .expect("sub")
            .abs()
            .expect("abs")
            .flatten_all()
            .expect("flat")
            .max(0)
            .expect("max")
            .to_scalar::<f32>()
            .expect("scalar")
    }

    #[test]
    fn input_projection_matches_matmul_forward_and_weight_gradient() {
        let x = random(&[5, 7], 1);
        let w = Var::from_tensor(&random(&[3, 7], 2)).expect("var");
        let b = random(&[3], 3);
        let ours = project(&x, w.as_tensor(), &b).expect("project");
        let reference = x
            .matmul(&w.as_tensor().t().expect("t"))
            .expect("mm")
            .broadcast_add(&b)
            .expect("add");
        assert!(max_diff(&ours, &reference) < 1e-6);
        let g_ours = ours
            .sqr()
            .expect("sq")
            .sum_all()
            .expect("sum")
            .backward()
            .expect("bwd");
        let g_ref = reference
            .sqr()
            .expect("sq")
            .sum_all()
            .expect("sum")
            .backward()
            .expect("bwd");
        let a = g_ours.get(w.as_tensor()).expect("grad");
        let r = g_ref.get(w.as_tensor()).expect("grad");
        assert_eq!(a.dims(), &[3, 7]);
        assert!(max_diff(a, r) < 1e-5, "{a} vs {r}");
    }

    #[test]
    fn gru_matches_candle_nn_gru() {
        // candle-nn's GRU (PyTorch's equations) is the independent reference for ours.
        let (d, h, b, t) = (6, 4, 3, 5);
        let spec = HeadSpec {
            kind: HeadKind::Gru { steps: t },
            hidden: vec![h],
            dropout: 0.0,
            feature_dim: d,
        };
        let vm = init_varmap(&spec, &[0.0; 6], &[1.0; 6], 11).expect("init");
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let net = HeadNet::build(&spec, &vb).expect("build");
        let x = random(&[b, t, d], 4);
        let ours = net.gru.as_ref().expect("gru").last_state(&x).expect("ours");
        use candle_nn::rnn::RNN;
        let reference =
            candle_nn::rnn::gru(d, h, candle_nn::rnn::GRUConfig::default(), vb.pp("gru"))
                .expect("candle gru");
        let states = reference.seq(&x).expect("seq");
        let last = states.last().expect("last").h().clone();
        assert!(max_diff(&ours, &last) < 1e-5, "{ours} vs {last}");
    }

    #[test]
    fn shapes_and_forward() {
        for kind in [HeadKind::Fcnn, HeadKind::Gru { steps: 4 }] {
            let spec = HeadSpec {
                kind,
                hidden: if kind == HeadKind::Fcnn {
                    vec![8, 4]
                } else {
                    vec![6]
                },
                dropout: 0.1,
                feature_dim: 5,
            };
            let vm = init_varmap(&spec, &[0.0; 5], &[1.0; 5], 7).expect("init");
            let net = HeadNet::build(
                &spec,
                &VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
            )
            .expect("build");
            let x = match kind {
                HeadKind::Fcnn => Tensor::ones((3, 5), DType::F32, &Device::Cpu),
                HeadKind::Gru { steps } => Tensor::ones((3, steps, 5), DType::F32, &Device::Cpu),
            }
            .expect("x");
            let y = net.forward(&x, None).expect("fwd");
            assert_eq!(y.dims(), &[3]);
            // Same seed, same weights.
            let vm2 = init_varmap(&spec, &[0.0; 5], &[1.0; 5], 7).expect("init");
            let net2 = HeadNet::build(
                &spec,
                &VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu),
            )
            .expect("build");
            let y2 = net2.forward(&x, None).expect("fwd");
            assert_eq!(
                y.to_vec1::<f32>().expect("v"),
                y2.to_vec1::<f32>().expect("v")
            );
            assert_eq!(trainable_vars(&vm).len(), spec.tensors().len() - 2);
        }
    }
}
