//! The model behind the service: anything that turns one RGB8 frame into a relative yaw.

/// Errors of loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The artifact could not be loaded.
    #[error("model {dir} did not load: {message}")]
    Load {
        /// The artifact directory.
        dir: std::path::PathBuf,
        /// Why.
        message: String,
    },
    /// Inference failed on a frame.
    #[error("inference failed: {0}")]
    Infer(String),
}

/// A model answering frames: backbone + head, with its identity.
pub trait FrameModel: Send {
    /// sha256 (hex) of the model artifact: the identity reported with every command.
    fn sha256(&self) -> &str;
    /// Registry version, when the model came from the registry.
    fn version(&self) -> Option<u64> {
        None
    }
    /// The frame size it takes: (width, height).
    fn input_size(&self) -> (u32, u32);
    /// Forgets the frames seen so far (a GRU's window), as at the start of a flight.
    fn reset(&mut self) {}
    /// Where the last [`FrameModel::infer`] spent its time, for models that measure it.
    fn last_split(&self) -> Option<InferSplit> {
        None
    }
    /// The relative yaw (radians) for one RGB8 frame captured at flight time `time_s`,
    /// `width * height * 3` bytes read in place from shared memory (the network's input
    /// conversion is the only copy). A GRU's window is kept by this time, so frames the
    /// service skipped do not change the spacing it was trained on.
    fn infer(
        &mut self,
        time_s: f64,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<f64, ModelError>;
}

/// Where one [`FrameModel::infer`] spent its time, microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InferSplit {
    /// The frame into the backbone's f32 input (for a frame of another size, its copy into
    /// an image; the resize is then counted with the backbone).
    pub convert_us: u64,
    /// The backbone's graph.
    pub backbone_us: u64,
    /// The head on the features (the GRU's window of kept features included).
    pub head_us: u64,
}

/// A model artifact (frozen backbone + trained head) from `skylane-models`, with a
/// per-flight [`skylane_models::Policy`] (the GRU's window of past frames).
pub struct ArtifactModel {
    policy: skylane_models::Policy,
    sha256: String,
    version: Option<u64>,
    frame: (u32, u32),
    input: (u32, u32),
    /// Reused input buffer: the one conversion the network needs (u8 → f32 NHWC 0–255).
    nhwc: Vec<f32>,
    /// The last frame's split.
    split: Option<InferSplit>,
}

impl std::fmt::Debug for ArtifactModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArtifactModel")
            .field("sha256", &self.sha256)
            .field("version", &self.version)
            .field("frame", &self.frame)
            .field("input", &self.input)
            .finish_non_exhaustive()
    }
}

impl ArtifactModel {
    /// Wraps a loaded model for camera frames of `frame_size` (width, height).
    pub fn new(model: std::sync::Arc<skylane_models::Model>, frame_size: (u32, u32)) -> Self {
        let b = &model.manifest().backbone;
        let input = (b.input_width, b.input_height);
        Self {
            sha256: model.sha256().to_string(),
            version: None,
            policy: skylane_models::Policy::new(model),
            frame: frame_size,
            input,
            nhwc: Vec::new(),
            split: None,
        }
    }

    /// Reports the registry's identity instead of the artifact folder's own: `sha256` of
    /// the registry artifact (what `skylane registry list` shows) and its `version`.
    pub fn with_registry_identity(mut self, sha256: impl Into<String>, version: u64) -> Self {
        self.sha256 = sha256.into();
        self.version = Some(version);
        self
    }

    /// The model.
    pub fn model(&self) -> &std::sync::Arc<skylane_models::Model> {
        self.policy.model()
    }
}

impl FrameModel for ArtifactModel {
    fn sha256(&self) -> &str {
        &self.sha256
    }
    fn version(&self) -> Option<u64> {
        self.version
    }
    fn input_size(&self) -> (u32, u32) {
        self.frame
    }
    fn reset(&mut self) {
        self.policy.reset();
    }
    fn last_split(&self) -> Option<InferSplit> {
        self.split
    }
    fn infer(
        &mut self,
        time_s: f64,
        width: u32,
        height: u32,
        rgb: &[u8],
    ) -> Result<f64, ModelError> {
        let err = |e: skylane_models::ModelError| ModelError::Infer(e.to_string());
        let us = |t: std::time::Instant| t.elapsed().as_micros() as u64;
        let backbone = self.policy.model().backbone().clone();
        let t0 = std::time::Instant::now();
        let (features, convert_us, t1) = if (width, height) == self.input {
            // The frame is read in place from shared memory; the only copy is the
            // conversion to the backbone's f32 input, exactly as the backbone does it.
            self.nhwc.clear();
            self.nhwc.extend(rgb.iter().map(|&p| f32::from(p)));
            let (convert_us, t1) = (us(t0), std::time::Instant::now());
            (
                backbone.run_raw(&self.nhwc, 1).map_err(err)?,
                convert_us,
                t1,
            )
        } else {
            // Another size: the backbone resizes (one copy into an image first), counted
            // with the graph.
            let img = image::RgbImage::from_raw(width, height, rgb.to_vec()).ok_or_else(|| {
                ModelError::Infer(format!(
                    "{} bytes is not a {width}x{height} RGB frame",
                    rgb.len()
                ))
            })?;
            let (convert_us, t1) = (us(t0), std::time::Instant::now());
            (backbone.features(&img).map_err(err)?, convert_us, t1)
        };
        let (backbone_us, t2) = (us(t1), std::time::Instant::now());
        let yaw = self
            .policy
            .step_features_at(time_s, features)
            .map_err(err)?;
        self.split = Some(InferSplit {
            convert_us,
            backbone_us,
            head_us: us(t2),
        });
        Ok(yaw)
    }
}

/// Loads the artifact directory `dir` (backbone from the default store, `$SKYLANE_HOME`)
/// for camera frames of `frame_size`.
pub fn load_model(
    dir: &std::path::Path,
    frame_size: (u32, u32),
) -> Result<Box<dyn FrameModel>, ModelError> {
    load_model_on(dir, frame_size, None)
}

/// As [`load_model`], on the drone's backbone `backbone` (a selector of
/// [`skylane_models::Store::resolve_backbone`]: sha256, id, `int8`, `fp32`) when given: a
/// model trained on another backbone is refused, naming both.
pub fn load_model_on(
    dir: &std::path::Path,
    frame_size: (u32, u32),
    backbone: Option<&str>,
) -> Result<Box<dyn FrameModel>, ModelError> {
    let load = |message: String| ModelError::Load {
        dir: dir.to_path_buf(),
        message,
    };
    let store = skylane_models::Store::from_env();
    let model =
        skylane_models::Model::load_with_store(dir, &store).map_err(|e| load(e.to_string()))?;
    if let Some(sel) = backbone {
        let want = store
            .resolve_backbone(sel)
            .map_err(|e| load(format!("the drone's backbone `{sel}`: {e}")))?;
        let have = &model.manifest().backbone;
        if have.sha256 != want.sha256 {
            return Err(load(format!(
                "trained on backbone {} ({}), but this drone runs {} (`{sel}`)",
                have.sha256, have.id, want.sha256
            )));
        }
    }
    Ok(Box::new(ArtifactModel::new(
        std::sync::Arc::new(model),
        frame_size,
    )))
}
