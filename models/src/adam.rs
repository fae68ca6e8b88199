//! Adam (Kingma & Ba) with the update fused into one pass over each variable.
//!
//! candle's `AdamW` builds the update from about a dozen tensor operations per variable, each
//! allocating a new tensor; for the FCNN's 4096x256 first layer that made the optimiser most
//! of a training step (measured with `perf` on `skylane train`: element-wise maps and
//! allocations took about 45 % of the time, the matrix products 27 %). Here the moments live
//! in plain `Vec<f32>`s, the update is one loop, and the variable is written once per step.
//! Same arithmetic as PyTorch's `Adam` (and candle's `AdamW` with weight decay 0), which the
//! tests check.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use candle_nn::Optimizer;

/// Adam's hyper-parameters; the defaults are PyTorch's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

struct Slot {
    var: Var,
    param: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
}

/// Adam over a set of candle variables, updated in one fused loop per variable.
pub struct FusedAdam {
    slots: Vec<Slot>,
    cfg: AdamConfig,
    step: i32,
}

impl std::fmt::Debug for FusedAdam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FusedAdam")
            .field("vars", &self.slots.len())
            .field("cfg", &self.cfg)
            .field("step", &self.step)
            .finish()
    }
}

impl Optimizer for FusedAdam {
    type Config = AdamConfig;

    fn new(vars: Vec<Var>, cfg: AdamConfig) -> Result<Self> {
        let mut slots = Vec::with_capacity(vars.len());
        for var in vars.into_iter().filter(|v| v.dtype().is_float()) {
            let param = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let n = param.len();
            slots.push(Slot {
                var,
                param,
                m: vec![0.0; n],
                v: vec![0.0; n],
            });
        }
        Ok(FusedAdam {
            slots,
            cfg,
            step: 0,
        })
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let c = self.cfg;
        let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
        let bias1 = 1.0 - c.beta1.powi(self.step);
        let bias2 = 1.0 - c.beta2.powi(self.step);
        // p -= lr/bias1 · m / (sqrt(v)/sqrt(bias2) + eps), PyTorch's arrangement.
        let step_size = (c.lr / bias1) as f32;
        let root_bias2 = bias2.sqrt() as f32;
        let eps = c.eps as f32;
        for s in &mut self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            let g = g.flatten_all()?.to_vec1::<f32>()?;
            for (((p, m), v), g) in s.param.iter_mut().zip(&mut s.m).zip(&mut s.v).zip(&g) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= step_size * *m / (v.sqrt() / root_bias2 + eps);
            }
            let t = Tensor::from_slice(&s.param, s.var.shape(), s.var.device())?;
            s.var.set(&t)?;
        }
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.cfg.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::{AdamW, ParamsAdamW};

    fn loss(w: &Var, b: &Var, x: &Tensor, y: &Tensor) -> Tensor {
        let p = x
            .matmul(w.as_tensor())
            .and_then(|p| p.broadcast_add(b.as_tensor()))
            .expect("forward");
        (p - y)
            .and_then(|d| d.sqr())
            .and_then(|d| d.mean_all())
            .expect("loss")
    }

    #[test]
    fn matches_candle_adamw_without_weight_decay() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (16, 5), &dev).expect("x");
        let y = Tensor::randn(0f32, 1.0, (16, 3), &dev).expect("y");
        let w0 = Tensor::randn(0f32, 0.5, (5, 3), &dev).expect("w");
        let b0 = Tensor::zeros(3, DType::F32, &dev).expect("b");
        let make = || {
            (
                Var::from_tensor(&w0.copy().expect("copy")).expect("var"),
                Var::from_tensor(&b0.copy().expect("copy")).expect("var"),
            )
        };
        let (wa, ba) = make();
        let (wb, bb) = make();
        let lr = 0.01;
        let mut ours = FusedAdam::new(
            vec![wa.clone(), ba.clone()],
            AdamConfig {
                lr,
                ..AdamConfig::default()
            },
        )
        .expect("ours");
        let mut theirs = AdamW::new(
            vec![wb.clone(), bb.clone()],
            ParamsAdamW {
                lr,
                weight_decay: 0.0,
                ..ParamsAdamW::default()
            },
        )
        .expect("theirs");
        let first = loss(&wa, &ba, &x, &y).to_scalar::<f32>().expect("l");
        for i in 0..50 {
            if i == 25 {
                ours.set_learning_rate(lr / 2.0);
                theirs.set_learning_rate(lr / 2.0);
            }
            ours.backward_step(&loss(&wa, &ba, &x, &y))
                .expect("ours step");
            theirs
                .backward_step(&loss(&wb, &bb, &x, &y))
                .expect("their step");
        }
        let a = wa
            .as_tensor()
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>());
        let b = wb
            .as_tensor()
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>());
        for (p, q) in a.expect("a").iter().zip(&b.expect("b")) {
            assert!((p - q).abs() < 1e-5, "{p} vs {q}");
        }
        let last = loss(&wa, &ba, &x, &y).to_scalar::<f32>().expect("l");
        assert!(last < first * 0.9, "loss {first} -> {last}");
    }

    #[test]
    fn a_variable_without_gradient_is_left_alone() {
        let dev = Device::Cpu;
        let used = Var::from_tensor(&Tensor::ones(2, DType::F32, &dev).expect("t")).expect("v");
        let unused = Var::from_tensor(&Tensor::ones(2, DType::F32, &dev).expect("t")).expect("v");
        let mut opt =
            FusedAdam::new(vec![used.clone(), unused.clone()], AdamConfig::default()).expect("opt");
        let l = used.as_tensor().sqr().and_then(|t| t.sum_all()).expect("l");
        opt.backward_step(&l).expect("step");
        let u = unused.as_tensor().to_vec1::<f32>().expect("u");
        assert_eq!(u, vec![1.0, 1.0]);
        let v = used.as_tensor().to_vec1::<f32>().expect("v");
        assert!(v.iter().all(|&x| x < 1.0));
    }
}
