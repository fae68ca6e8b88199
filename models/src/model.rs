//! The inference API: a loaded model (frozen backbone + trained head) and a per-flight
//! [`Policy`] that turns one camera frame into one relative yaw, keeping the GRU's window
//! of past features.
//!
//! ```text
//! Model::load(dir) ─▶ Arc<Model> ─▶ Policy::new(model)  (one per flight)
//!   frame (RgbImage) ─▶ backbone (ONNX Runtime) ─▶ features ─▶ window ─▶ head (candle) ─▶ yaw
//! ```

use crate::artifact::{self, Artifact};
use crate::backbone::{Backbone, BackboneConfig};
use crate::error::ModelError;
use crate::heads::HeadSpec;
use crate::store::Store;
use candle_core::{Device, Tensor};
use image::RgbImage;
use skylane_core::wire::{HeadKind, ModelManifest};
use skylane_core::wrap_angle;
use std::collections::VecDeque;
use std::path::Path;
use std::sync::Arc;

/// A model ready to run: checked manifest, head network, and a backbone session built
/// for the manifest's input size and grid.
#[derive(Debug)]
pub struct Model {
    artifact: Artifact,
    backbone: Arc<Backbone>,
}

impl Model {
    /// Loads an artifact folder with the backbone from the default store
    /// (`$SKYLANE_HOME`, else `~/.skylane`).
    pub fn load(dir: &Path) -> Result<Self, ModelError> {
        Self::load_with_store(dir, &Store::from_env())
    }

    /// Loads an artifact folder, taking its backbone (by sha256) from `store`.
    pub fn load_with_store(dir: &Path, store: &Store) -> Result<Self, ModelError> {
        let art = artifact::load(dir)?;
        let b = &art.manifest.backbone;
        let stored = store.backbone(&b.sha256)?;
        let cfg = BackboneConfig {
            input_width: b.input_width,
            input_height: b.input_height,
            grid: b.feature_grid,
            threads: 0,
        };
        let backbone = Backbone::from_store(store, &stored, cfg)?;
        Self::from_parts(art, Arc::new(backbone))
    }

    /// Loads an artifact folder and pairs it with an existing backbone session (e.g. to
    /// swap heads without rebuilding the backbone). The backbone must be the one the head
    /// was trained on: same weights, input size, grid and normalisation.
    pub fn load_with_backbone(dir: &Path, backbone: Arc<Backbone>) -> Result<Self, ModelError> {
        Self::from_parts(artifact::load(dir)?, backbone)
    }

    fn from_parts(artifact: Artifact, backbone: Arc<Backbone>) -> Result<Self, ModelError> {
        let want = &artifact.manifest.backbone;
        let have = backbone.spec();
        if want.sha256 != have.sha256 {
            return Err(ModelError::BackboneMismatch {
                expected: want.sha256.clone(),
                found: have.sha256.clone(),
            });
        }
        if want != have {
            return Err(ModelError::Invalid {
                what: "backbone",
                message: format!("the head expects {want:?}, the backbone is {have:?}"),
            });
        }
        Ok(Model { artifact, backbone })
    }

    /// The manifest.
    pub fn manifest(&self) -> &ModelManifest {
        &self.artifact.manifest
    }

    /// sha256 of the manifest (the model's identity).
    pub fn sha256(&self) -> &str {
        &self.artifact.sha256
    }

    /// The head's spec.
    pub fn head_spec(&self) -> &HeadSpec {
        &self.artifact.spec
    }

    /// The backbone session.
    pub fn backbone(&self) -> &Arc<Backbone> {
        &self.backbone
    }

    /// Frames the head looks at (1 for FCNN, T for GRU-T).
    pub fn window(&self) -> usize {
        self.artifact.spec.window()
    }

    /// Yaw for each window of features (`windows[i]` holds [`Self::window`] feature
    /// vectors, oldest first). The batch path for offline evaluation.
    pub fn head_batch(&self, windows: &[Vec<&[f32]>]) -> Result<Vec<f64>, ModelError> {
        if windows.is_empty() {
            return Ok(Vec::new());
        }
        let t = self.window();
        let d = self.artifact.spec.feature_dim;
        let mut flat = Vec::with_capacity(windows.len() * t * d);
        for w in windows {
            if w.len() != t || w.iter().any(|f| f.len() != d) {
                return Err(ModelError::Invalid {
                    what: "head input",
                    message: format!("need {t} feature vectors of {d} values per sample"),
                });
            }
            for f in w {
                flat.extend_from_slice(f);
            }
        }
        let n = windows.len();
        let x = match self.artifact.spec.kind {
            HeadKind::Fcnn => Tensor::from_vec(flat, (n, d), &Device::Cpu)?,
            HeadKind::Gru { .. } => Tensor::from_vec(flat, (n, t, d), &Device::Cpu)?,
        };
        let y = self.artifact.head.forward(&x, None)?.to_vec1::<f32>()?;
        y.into_iter()
            .map(|v| {
                if v.is_finite() {
                    Ok(wrap_angle(f64::from(v)))
                } else {
                    Err(ModelError::Invalid {
                        what: "yaw",
                        message: format!("the head output {v}"),
                    })
                }
            })
            .collect()
    }

    /// One step for many flights at once: one backbone batch for all frames, then one head
    /// batch. `policies[i]` gets `frames[i]`; each must belong to this model.
    pub fn step_many(
        &self,
        policies: &mut [&mut Policy],
        frames: &[&RgbImage],
    ) -> Result<Vec<f64>, ModelError> {
        if policies.len() != frames.len() {
            return Err(ModelError::Invalid {
                what: "batch",
                message: format!("{} policies for {} frames", policies.len(), frames.len()),
            });
        }
        if let Some(p) = policies.iter().find(|p| p.model.sha256() != self.sha256()) {
            return Err(ModelError::Invalid {
                what: "batch",
                message: format!(
                    "a policy of model {} in a batch of {}",
                    p.model.sha256(),
                    self.sha256()
                ),
            });
        }
        let feats = self.backbone.features_batch(frames)?;
        for (p, f) in policies.iter_mut().zip(feats) {
            let t = p.steps as f64 * skylane_core::params::TIME_STEP_S;
            p.steps += 1;
            p.push(t, f);
        }
        let windows: Vec<Vec<&[f32]>> = policies.iter().map(|p| p.head_window()).collect();
        self.head_batch(&windows)
    }
}

/// One flight's inference state: the model and the window of past frames' features, kept
/// **by frame time**. A GRU-T trained on every N-th frame sees, at time `t`, the frames
/// nearest to `t, t − N·dt, …, t − (T−1)·N·dt` (`dt` = [`skylane_core::params::TIME_STEP_S`],
/// the spacing of the training frames), whatever frames reached it in between — so a drone
/// whose inference skipped frames (real-time clock) keeps the spacing it was trained on. At the
/// start of a flight, before `(T−1)·N·dt` has passed, the missing frames are the first one (as
/// in training). A frame time earlier than the last one starts a new flight.
#[derive(Debug, Clone)]
pub struct Policy {
    model: Arc<Model>,
    /// (frame time s, features), oldest first.
    window: VecDeque<(f64, Vec<f32>)>,
    /// Frames taken by [`Policy::step`]/[`Policy::step_features`] (their clock).
    steps: u64,
}

impl Policy {
    /// A fresh flight on `model`.
    pub fn new(model: Arc<Model>) -> Self {
        Policy {
            model,
            window: VecDeque::new(),
            steps: 0,
        }
    }

    /// The model.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    /// Forgets the window (a new flight).
    pub fn reset(&mut self) {
        self.window.clear();
        self.steps = 0;
    }

    /// Seconds between the head's frames: the training frame stride times the time step.
    fn spacing_s(&self) -> f64 {
        f64::from(self.model.manifest().frame_stride.max(1)) * skylane_core::params::TIME_STEP_S
    }

    fn push(&mut self, time_s: f64, f: Vec<f32>) {
        if self.window.back().is_some_and(|(t, _)| time_s < *t) {
            self.window.clear();
        }
        self.window.push_back((time_s, f));
        // Keep one frame at or before the oldest time the head can ask for.
        let cutoff = time_s - (self.model.window() - 1) as f64 * self.spacing_s();
        while self.window.len() >= 2 && self.window[1].0 <= cutoff {
            self.window.pop_front();
        }
    }

    /// The head's input at the newest frame's time: for each of its times, the kept frame
    /// nearest to it (the older of two equally near); oldest first.
    fn head_window(&self) -> Vec<&[f32]> {
        let Some((now, _)) = self.window.back() else {
            return Vec::new();
        };
        let t = self.model.window();
        (0..t)
            .rev()
            .map(|k| {
                let target = now - k as f64 * self.spacing_s();
                self.window
                    .iter()
                    .fold(None::<&(f64, Vec<f32>)>, |best, c| match best {
                        Some(b) if (b.0 - target).abs() <= (c.0 - target).abs() => Some(b),
                        _ => Some(c),
                    })
                    .map_or(&[][..], |(_, f)| f.as_slice())
            })
            .collect()
    }

    /// One camera frame in (any size; resized to the model's input), the relative yaw
    /// out, radians in (-π, π]. Frames are taken one time step apart.
    pub fn step(&mut self, frame: &RgbImage) -> Result<f64, ModelError> {
        let f = self.model.backbone.features(frame)?;
        self.step_features(f)
    }

    /// As [`Self::step`], from a frame's features computed elsewhere.
    pub fn step_features(&mut self, features: Vec<f32>) -> Result<f64, ModelError> {
        let t = self.steps as f64 * skylane_core::params::TIME_STEP_S;
        self.step_features_at(t, features)
    }

    /// As [`Self::step_features`], for the frame captured at flight time `time_s` seconds
    /// (what a drone's inference does: its frames carry their time, and some are skipped).
    pub fn step_features_at(&mut self, time_s: f64, features: Vec<f32>) -> Result<f64, ModelError> {
        let d = self.model.head_spec().feature_dim;
        if features.len() != d {
            return Err(ModelError::Invalid {
                what: "features",
                message: format!("{} values, the head takes {d}", features.len()),
            });
        }
        if !time_s.is_finite() {
            return Err(ModelError::Invalid {
                what: "frame time",
                message: format!("{time_s} s"),
            });
        }
        self.steps += 1;
        self.push(time_s, features);
        let mut y = self.model.head_batch(&[self.head_window()])?;
        y.pop()
            .ok_or_else(|| ModelError::Runtime("no yaw from the head".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::artifact::{save, tensors_to_safetensors, MANIFEST_FILE, WEIGHTS_FILE};
    use crate::backbone::tests::test_store;
    use crate::heads::init_varmap;
    use crate::weights::{sha256_hex, tests::tiny_weights};
    use skylane_core::wire::MODEL_MANIFEST_VERSION;

    fn manifest_for(spec: &HeadSpec, backbone: &Backbone) -> ModelManifest {
        ModelManifest {
            format_version: MODEL_MANIFEST_VERSION,
            route: "test-route".into(),
            head: spec.kind,
            hidden: spec.hidden.clone(),
            dropout: spec.dropout,
            backbone: backbone.spec().clone(),
            dataset_sha256: "00".repeat(32),
            weights_sha256: String::new(),
            train_loss: 0.1,
            val_loss: 0.2,
            epochs: 1,
            frame_stride: 1,
            sample_stride: 1,
            created_unix_s: 0,
        }
    }

    fn tensors(vm: &candle_nn::VarMap) -> std::collections::HashMap<String, Tensor> {
        vm.data()
            .lock()
            .expect("lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// A tiny random VGG-shaped backbone imported into `store`, run at `size` with `grid`.
    fn tiny_backbone(
        dir: &tempfile::TempDir,
        store: &Store,
        widths: [usize; 5],
        seed: u64,
        size: u32,
        grid: [u32; 2],
    ) -> Arc<Backbone> {
        let w = tiny_weights(widths, seed);
        let f = dir.path().join(format!("tiny-{seed}.safetensors"));
        std::fs::write(&f, w.to_safetensors().expect("st")).expect("write");
        let stored = store.import_backbone(&f, true).expect("import").stored;
        let cfg = BackboneConfig {
            input_width: size,
            input_height: size,
            grid,
            threads: 1,
        };
        Arc::new(Backbone::from_store(store, &stored, cfg).expect("bb"))
    }

    #[test]
    fn artifact_round_trip_and_policy() {
        let (dir, store) = test_store();
        let backbone = tiny_backbone(&dir, &store, [2, 3, 3, 4, 4], 21, 64, [2, 1]);
        let d = backbone.feature_dim();
        let img = RgbImage::from_fn(80, 70, |x, y| {
            image::Rgb([(x * 3) as u8, (y * 5) as u8, 77])
        });
        for kind in [HeadKind::Fcnn, HeadKind::Gru { steps: 2 }] {
            let spec = HeadSpec::default_for(kind, d);
            let vm = init_varmap(&spec, &vec![0.1; d], &vec![2.0; d], 3).expect("init");
            let art = dir.path().join(format!("model-{kind}"));
            let (m, sha) =
                save(&art, &manifest_for(&spec, &backbone), &tensors(&vm)).expect("save");
            let model = Arc::new(Model::load_with_store(&art, &store).expect("load"));
            assert_eq!(model.sha256(), sha);
            assert_eq!(model.manifest(), &m);
            // The policy's yaw equals the head on the backbone's features.
            let feats = backbone.features(&img).expect("features");
            let direct = model
                .head_batch(&[vec![feats.as_slice(); model.window()]])
                .expect("head");
            let mut p = Policy::new(model.clone());
            let y1 = p.step(&img).expect("step");
            assert!((y1 - direct[0]).abs() < 1e-5, "{y1} vs {direct:?}");
            let y2 = p.step(&img).expect("step");
            assert!((y2 - y1).abs() < 1e-5);
            // Batch path for two flights.
            let mut q = Policy::new(model.clone());
            let mut r = Policy::new(model.clone());
            let ys = model
                .step_many(&mut [&mut q, &mut r], &[&img, &img])
                .expect("many");
            assert!(
                (ys[0] - y1).abs() < 1e-4 && (ys[1] - y1).abs() < 1e-4,
                "{ys:?}"
            );
            // Sharing the backbone works; a backbone of other weights is refused.
            Model::load_with_backbone(&art, backbone.clone()).expect("shared");
        }
    }

    #[test]
    fn gru_window_at_flight_time_has_the_training_stride() {
        let (dir, store) = test_store();
        let backbone = tiny_backbone(&dir, &store, [2, 2, 2, 2, 3], 24, 32, [1, 1]);
        let d = backbone.feature_dim();
        let spec = HeadSpec::default_for(HeadKind::Gru { steps: 2 }, d);
        let vm = init_varmap(&spec, &vec![0.0; d], &vec![1.0; d], 5).expect("init");
        let art = dir.path().join("gru2-stride3");
        let manifest = ModelManifest {
            frame_stride: 3,
            ..manifest_for(&spec, &backbone)
        };
        save(&art, &manifest, &tensors(&vm)).expect("save");
        let model = Arc::new(Model::load_with_store(&art, &store).expect("load"));
        let feats: Vec<Vec<f32>> = (0..6)
            .map(|i| (0..d).map(|j| (i * 7 + j) as f32 * 0.01).collect())
            .collect();
        let mut p = Policy::new(model.clone());
        let ys: Vec<f64> = feats
            .iter()
            .map(|f| p.step_features(f.clone()).expect("step"))
            .collect();
        let head = |a: usize, b: usize| {
            model
                .head_batch(&[vec![feats[a].as_slice(), feats[b].as_slice()]])
                .expect("head")[0]
        };
        // Before three frames have passed, the oldest slot repeats the first frame.
        assert!((ys[0] - head(0, 0)).abs() < 1e-6);
        assert!((ys[2] - head(0, 2)).abs() < 1e-6);
        // Then frames t-3 and t, as training's windows over every 3rd frame.
        for (t, y) in ys.iter().enumerate().skip(3) {
            assert!((y - head(t - 3, t)).abs() < 1e-6, "step {t}");
        }
        assert!(
            (ys[5] - head(4, 5)).abs() > 1e-9,
            "consecutive frames are not the window"
        );
        // By frame time: frames 1, 2 and 4 skipped (a real-time drone's inference was busy)
        // still pair the frame at t with the one nearest t − 0.75 s, not the previous one.
        let dt = skylane_core::params::TIME_STEP_S;
        let mut q = Policy::new(model.clone());
        let at = |q: &mut Policy, i: usize| {
            q.step_features_at(i as f64 * dt, feats[i].clone())
                .expect("step")
        };
        assert!((at(&mut q, 0) - head(0, 0)).abs() < 1e-6);
        assert!((at(&mut q, 3) - head(0, 3)).abs() < 1e-6);
        // t − 3 is frame 2, skipped: the nearest kept frame is 3 (0 is further).
        assert!((at(&mut q, 5) - head(3, 5)).abs() < 1e-6);
        // A frame time earlier than the last starts a new flight.
        assert!((at(&mut q, 1) - head(1, 1)).abs() < 1e-6);
        assert!(q.step_features_at(f64::NAN, feats[0].clone()).is_err());
    }

    #[test]
    fn bad_artifacts_are_refused() {
        let (dir, store) = test_store();
        let w = tiny_weights([2, 2, 2, 2, 3], 22);
        let f = dir.path().join("tiny.safetensors");
        std::fs::write(&f, w.to_safetensors().expect("st")).expect("write");
        let stored = store.import_backbone(&f, true).expect("import").stored;
        let cfg = BackboneConfig {
            input_width: 32,
            input_height: 32,
            grid: [1, 1],
            threads: 1,
        };
        let backbone = Arc::new(Backbone::from_store(&store, &stored, cfg).expect("bb"));
        let d = backbone.feature_dim();
        let spec = HeadSpec {
            kind: HeadKind::Fcnn,
            hidden: vec![4],
            dropout: 0.0,
            feature_dim: d,
        };
        let vm = init_varmap(&spec, &vec![0.0; d], &vec![1.0; d], 1).expect("init");
        let art = dir.path().join("m");
        let (m, _) = save(&art, &manifest_for(&spec, &backbone), &tensors(&vm)).expect("save");
        let write_manifest = |m: &ModelManifest| {
            std::fs::write(
                art.join(MANIFEST_FILE),
                serde_json::to_vec(m).expect("json"),
            )
            .expect("w")
        };
        let load_err = || {
            Model::load_with_store(&art, &store)
                .expect_err("must fail")
                .to_string()
        };

        // Unknown format version.
        write_manifest(&ModelManifest {
            format_version: 99,
            ..m.clone()
        });
        assert!(load_err().contains("version 99"));
        // A head of another backbone.
        let mut other = m.clone();
        other.backbone.sha256 = "ab".repeat(32);
        write_manifest(&other);
        assert!(load_err().contains("not in the store"));
        write_manifest(&m);
        let e = Model::load_with_backbone(&art, {
            let w2 = tiny_weights([2, 2, 2, 2, 3], 23);
            let f2 = dir.path().join("other.safetensors");
            std::fs::write(&f2, w2.to_safetensors().expect("st")).expect("write");
            let s2 = store.import_backbone(&f2, true).expect("import").stored;
            Arc::new(Backbone::from_store(&store, &s2, cfg).expect("bb"))
        })
        .expect_err("other backbone");
        assert!(matches!(e, ModelError::BackboneMismatch { .. }), "{e}");
        // Tampered weights (sha mismatch).
        let good = std::fs::read(art.join(WEIGHTS_FILE)).expect("read");
        let mut bad = good.clone();
        let last = bad.len() - 1;
        bad[last] ^= 1;
        std::fs::write(art.join(WEIGHTS_FILE), &bad).expect("w");
        assert!(load_err().contains("does not match"));
        // Missing tensor, wrong shape, wrong dtype — each with a matching sha, so the
        // tensor check itself must catch it.
        let mut list: Vec<(String, Vec<usize>, Vec<f32>)> = spec
            .tensors()
            .into_iter()
            .map(|(n, s, _)| {
                let t = tensors(&vm)[&n]
                    .flatten_all()
                    .expect("f")
                    .to_vec1::<f32>()
                    .expect("v");
                (n, s, t)
            })
            .collect();
        let put = |bytes: Vec<u8>| {
            std::fs::write(art.join(WEIGHTS_FILE), &bytes).expect("w");
            write_manifest(&ModelManifest {
                weights_sha256: sha256_hex(&bytes),
                ..m.clone()
            });
        };
        let removed = list.remove(2);
        put(tensors_to_safetensors(&list).expect("st"));
        assert!(load_err().contains(&format!("missing tensor `{}`", removed.0)));
        let mut wrong = removed.clone();
        wrong.1 = vec![wrong.2.len()];
        list.insert(2, wrong);
        put(tensors_to_safetensors(&list).expect("st"));
        assert!(load_err().contains("has shape"));
        list[2] = removed;
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = Vec::new();
        drop(views);
        let bytes16: Vec<Vec<u8>> = list
            .iter()
            .map(|(_, _, d)| vec![0u8; d.len() * 2])
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = list
            .iter()
            .zip(&bytes16)
            .map(|((n, s, _), b)| {
                (
                    n.clone(),
                    safetensors::tensor::TensorView::new(
                        safetensors::tensor::Dtype::F16,
                        s.clone(),
                        b,
                    )
                    .expect("v"),
                )
            })
            .collect();
        put(safetensors::serialize(views, None).expect("ser"));
        assert!(load_err().contains("dtype F16"));
        // Restored, it loads again.
        put(tensors_to_safetensors(&list).expect("st"));
        Model::load_with_store(&art, &store).expect("restored");
    }
}
