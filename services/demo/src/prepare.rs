//! Steps 1 to 4 of every scenario: the work folder, the fleet's keys, the dataset, the
//! trained model (and, for the rollout, its poor and its good model; for the flywheel, the
//! model retrained on its own flights), the demo's fleet.toml and the model published to
//! the registry, signed.

use crate::{ground, Progress, Settings, ROUTE_NAME, ROUTE_TOML};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use skylane_core::wire::HeadKind;
use skylane_core::Route;
use skylane_models::pipeline::{self, TrainReport, TrainRequest};
use skylane_models::{BackboneConfig, Store as ModelStore};
use skylane_registry::fleet::FleetConfig;
use skylane_registry::{ManifestBody, Signer, Store};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The folders of a demo run.
#[derive(Debug, Clone)]
pub struct Folders {
    /// The work folder: everything but the secrets.
    pub work: PathBuf,
    /// The fleet's signing keys.
    pub keys: PathBuf,
    /// The fleet's certificates.
    pub certs: PathBuf,
    /// The demo's routes folder.
    pub routes: PathBuf,
}

/// What steps 1 to 3 made.
pub struct Trained {
    /// The folders.
    pub dirs: Folders,
    /// The demo's route.
    pub route: Route,
    /// The model store (backbone, ONNX Runtime).
    pub models: ModelStore,
    /// The training request of model A (the rollout trains B and C from it).
    pub request: TrainRequest,
    /// Model A's training.
    pub report: TrainReport,
    /// Seconds collecting and training took.
    pub collect_s: f64,
    /// Seconds training took (features included).
    pub train_s: f64,
}

/// What step 4 made.
pub struct Published {
    /// The demo's fleet.toml.
    pub fleet_file: PathBuf,
    /// Its contents.
    pub fleet: FleetConfig,
    /// The registry's store.
    pub store: Store,
    /// The fleet's signer.
    pub signer: Signer,
    /// Model A's manifest.
    pub body: ManifestBody,
    /// The dashboard's and the Foxglove feed's addresses.
    pub live: (SocketAddr, SocketAddr),
}

/// The model store, checked: a backbone and ONNX Runtime are installed.
fn model_store() -> Result<ModelStore> {
    let models = ModelStore::from_env();
    models.default_backbone().context(
        "no backbone in the model store: run `bash deploy/setup.sh` first (it imports VGG-16)",
    )?;
    models
        .ort_library()
        .context("ONNX Runtime not found: run `bash deploy/setup.sh` first")?;
    Ok(models)
}

/// The work folder (made), and where the secrets go: never inside a git repository.
fn folders(s: &Settings, progress: &dyn Progress) -> Result<Folders> {
    let work = s.work.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("skylane-demo-{}", skylane_registry::now_unix_s()))
    });
    std::fs::create_dir_all(&work).with_context(|| format!("creating {}", work.display()))?;
    let work = work.canonicalize().unwrap_or(work);
    progress.note(&format!("skylane demo: work folder {}", work.display()));
    let secrets = if skylane_registry::signing::enclosing_repository(&work).is_some() {
        std::env::temp_dir().join(format!(
            "skylane-demo-secrets-{}",
            skylane_registry::now_unix_s()
        ))
    } else {
        work.clone()
    };
    Ok(Folders {
        keys: secrets.join("keys"),
        certs: secrets.join("certs"),
        routes: work.join("routes"),
        work,
    })
}

/// Step 1: an offline root key and a signing key it lists.
fn make_keys(dirs: &Folders, progress: &dyn Progress) -> Result<()> {
    progress.step(
        1,
        "the fleet's keys: an offline root key and a signing key it lists",
    );
    let root_dir = skylane_registry::signing::default_root_dir(&dirs.keys);
    let k = skylane_registry::signing::init_keys(
        &dirs.keys,
        &root_dir,
        skylane_registry::defaults::KEY_LIST_EXPIRY,
    )
    .with_context(|| format!("making keys in {}", dirs.keys.display()))?;
    progress.note(&format!(
        "  root key in {} (key id {}), signing key and key list in {} (key id {})",
        root_dir.display(),
        k.root_key_id,
        dirs.keys.display(),
        k.signing_key_id
    ));
    Ok(())
}

/// The demo's route, written into its routes folder.
fn write_route(dirs: &Folders) -> Result<Route> {
    std::fs::create_dir_all(&dirs.routes)?;
    std::fs::write(dirs.routes.join(format!("{ROUTE_NAME}.toml")), ROUTE_TOML)?;
    Route::resolve(ROUTE_NAME, &dirs.routes).context("the demo route")
}

/// Collects `route` with `aux_paths` envelope paths at `size` into `out`, with a progress
/// bar when `bar` is set.
fn collect_to(
    route: &Route,
    out: &Path,
    aux_paths: usize,
    size: (u32, u32),
    bar: bool,
) -> Result<String> {
    let mut cfg = skylane_sim::collect::CollectConfig::new(out);
    cfg.aux_paths = aux_paths;
    cfg.width = size.0;
    cfg.height = size.1;
    if !bar {
        let summary = skylane_sim::collect::collect(route, &cfg, |_| {})?;
        return Ok(summary.to_string());
    }
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("  collect [{bar:40}] {pos}/{len} frames, {msg} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let summary = skylane_sim::collect::collect(route, &cfg, |p| {
        if bar.length() != Some(p.frames_total) {
            bar.set_length(p.frames_total);
        }
        bar.set_position(p.frames_done);
        bar.set_message(format!("path {}/{}", p.path + 1, p.paths));
    })?;
    bar.finish_and_clear();
    Ok(summary.to_string())
}

/// Step 2: the dataset of model A.
fn collect_dataset(
    s: &Settings,
    dirs: &Folders,
    route: &Route,
    progress: &dyn Progress,
) -> Result<PathBuf> {
    progress.step(
        2,
        &format!(
            "collecting route {} ({:.0} m, {} world): optimal path + {} envelope paths at {}x{}",
            route.name,
            route.length_m(),
            route.world.kind,
            s.aux_paths,
            s.width,
            s.height
        ),
    );
    let dataset = dirs.work.join("dataset.mcap");
    let summary = collect_to(route, &dataset, s.aux_paths, (s.width, s.height), true)
        .context("collecting the dataset")?;
    progress.note(&format!("  {summary}"));
    Ok(dataset)
}

/// Model A's training request: an FCNN head on frozen VGG-16 features.
fn train_request(
    s: &Settings,
    models: &ModelStore,
    dataset: PathBuf,
    out: PathBuf,
) -> Result<TrainRequest> {
    let backbone = models
        .default_backbone()
        .context("no backbone in the model store")?;
    Ok(TrainRequest {
        dataset,
        head: HeadKind::Fcnn,
        hidden: None,
        dropout: None,
        out,
        backbone: BackboneConfig {
            input_width: s.width,
            input_height: s.height,
            ..BackboneConfig::default()
        },
        backbone_sha256: Some(backbone.sha256.clone()),
        frame_stride: 1,
        train: skylane_models::train::TrainConfig {
            epochs: s.epochs,
            progress: true,
            ..Default::default()
        },
    })
}

/// Steps 1 to 3: keys, dataset, model A.
pub fn train(s: &Settings, progress: &dyn Progress) -> Result<Trained> {
    let models = model_store()?;
    let dirs = folders(s, progress)?;
    make_keys(&dirs, progress)?;
    let route = write_route(&dirs)?;
    let t = Instant::now();
    let dataset = collect_dataset(s, &dirs, &route, progress)?;
    let collect_s = t.elapsed().as_secs_f64();
    progress.step(
        3,
        &format!(
            "training an FCNN head on frozen VGG-16 features ({} epochs)",
            s.epochs
        ),
    );
    let t = Instant::now();
    let request = train_request(s, &models, dataset, dirs.work.join("model"))?;
    let report = pipeline::train_dataset(&models, &request).context("training")?;
    Ok(Trained {
        dirs,
        route,
        models,
        request,
        report,
        collect_s,
        train_s: t.elapsed().as_secs_f64(),
    })
}

/// The rollout's other two models: B, poor (one epoch on two envelope paths), and C, good:
/// trained like A, on A's data from A's seed, for a fifth more epochs. Not another seed: how
/// good a model of another seed flies is a draw (on one machine such a C crashed on a
/// canary start that A flies), and the demo shows the gate, not the draw. Returns their
/// folders.
pub fn train_rollout_models(
    s: &Settings,
    t: &Trained,
    progress: &dyn Progress,
) -> Result<(PathBuf, PathBuf)> {
    let work = &t.dirs.work;
    collect_to(
        &t.route,
        &work.join("dataset-poor.mcap"),
        1,
        (s.width, s.height),
        false,
    )
    .context("collecting model B's dataset")?;
    let poor = TrainRequest {
        dataset: work.join("dataset-poor.mcap"),
        out: work.join("model-b-poor"),
        train: skylane_models::train::TrainConfig {
            epochs: 1,
            progress: false,
            ..Default::default()
        },
        ..t.request.clone()
    };
    let b = pipeline::train_dataset(&t.models, &poor).context("training model B")?;
    let good = TrainRequest {
        out: work.join("model-c-good"),
        train: skylane_models::train::TrainConfig {
            epochs: good_model_epochs(s.epochs),
            progress: false,
            ..Default::default()
        },
        ..t.request.clone()
    };
    let c = pipeline::train_dataset(&t.models, &good).context("training model C")?;
    progress.note(&format!(
        "  rollout models: B (poor) {} frames, 1 epoch, validation loss {:.4} rad²; C (good) validation loss {:.4} rad²",
        b.frames, b.manifest.val_loss, c.manifest.val_loss
    ));
    Ok((poor.out, good.out))
}

/// The flywheel's turn for `skylane demo --flywheel`: model A flies the demo route from
/// random starts in the simulator, the frames it kept are labelled from their poses, and A
/// is retrained (warm) on them beside its envelope; model A and A' are judged on the same
/// evaluation starts beside the oracle. Returns model A''s folder; the record is
/// `WORK/flywheel/flywheel.json`.
pub fn turn_flywheel(t: &Trained, progress: &dyn Progress) -> Result<PathBuf> {
    let req = skylane_flywheel::FlywheelRequest {
        route: t.route.clone(),
        model: t.request.out.clone(),
        envelope: Some(t.request.dataset.clone()),
        out: t.dirs.work.join("flywheel"),
        settings: skylane_flywheel::FlywheelSettings {
            iterations: 1,
            ..Default::default()
        },
    };
    let record = skylane_flywheel::flywheel(&t.models, &req, &mut |stage| {
        progress.note(&format!("  flywheel: {}", stage.describe()))
    })
    .context("one turn of the flywheel on the demo route")?;
    progress.note(&format!(
        "  flywheel: the oracle {}; record {}",
        record.oracle_words(),
        req.out
            .join(skylane_flywheel::iterate::RECORD_FILE)
            .display()
    ));
    record
        .iterations
        .last()
        .filter(|r| r.iteration == 1)
        .map(|r| r.model.clone())
        .context("the flywheel ended without retraining model A")
}

/// The line about model A's training.
pub fn note_trained(t: &Trained, progress: &dyn Progress) {
    let r = &t.report;
    progress.note(&format!(
        "  {} frames; train loss {:.4}, validation loss {:.4} rad²; features {:.0} s{}, training {:.0} s",
        r.frames,
        r.manifest.train_loss,
        r.manifest.val_loss,
        r.features_s,
        if r.features_cached { " (cached)" } else { "" },
        r.train_s
    ));
}

/// Step 4: the demo's fleet.toml, and model A published to its registry, signed.
pub fn publish(
    s: &Settings,
    t: &Trained,
    drones: usize,
    progress: &dyn Progress,
) -> Result<Published> {
    progress.step(4, "publishing the model to the registry, signed");
    let live = (
        ground::listen_addr(&s.http)?,
        ground::listen_addr(&s.foxglove)?,
    );
    let (fleet_file, fleet) = ground::write_fleet(&t.dirs, drones, live)?;
    let store = Store::open(&fleet.registry.store)?;
    let signer = skylane_registry::signing::load_signer(&t.dirs.keys)?;
    let body = store.publish(
        ROUTE_NAME,
        &t.request.out,
        &signer,
        fleet.registry.chunk_size,
        skylane_registry::defaults::MANIFEST_EXPIRY,
    )?;
    progress.note(&format!(
        "  route {} version {}: sha256 {} ({} bytes) in {}",
        body.route,
        body.version,
        body.artifact_sha256,
        body.artifact_size,
        store.root().display()
    ));
    Ok(Published {
        fleet_file,
        fleet,
        store,
        signer,
        body,
        live,
    })
}

/// Epochs of the rollout's good model C: a fifth more than model A's (at least one more), so
/// that it is another model that flies like A.
fn good_model_epochs(a: usize) -> usize {
    a + (a / 5).max(1)
}

#[cfg(test)]
mod tests {
    #[test]
    fn model_c_trains_longer_than_a() {
        assert_eq!(super::good_model_epochs(20), 24);
        assert_eq!(super::good_model_epochs(1), 2);
        assert_eq!(super::good_model_epochs(0), 1);
    }
}
