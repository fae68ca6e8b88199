//! Helpers of the model-following tests: a tiny VGG-shaped backbone in a private model
//! store, real datasets from `skylane collect`, real heads from the training pipeline, the
//! ground services and drones as processes.
#![allow(dead_code)]

// Not every test that includes this module reads logs.
#[allow(unused_imports)]
pub use skylane_e2e::lines_with;
use skylane_e2e::{bin, skylane};
use skylane_models::weights::{
    caffe_normalisation, BackboneMeta, BackboneWeights, ConvLayer, VGG16_BLOCKS,
};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// Camera and backbone input of the test drones: small, so a step takes milliseconds.
pub const FRAME: (u32, u32) = (64, 36);

/// `n` distinct TCP endpoints on loopback with ports that were free a moment ago (all held
/// at once while choosing, so no two are the same).
pub fn free_endpoints<const N: usize>() -> [String; N] {
    let held: Vec<std::net::TcpListener> = (0..N)
        .map(|_| std::net::TcpListener::bind("127.0.0.1:0").expect("bind"))
        .collect();
    std::array::from_fn(|i| {
        format!(
            "tcp/127.0.0.1:{}",
            held[i].local_addr().expect("addr").port()
        )
    })
}

/// The ONNX Runtime library: `$ORT_DYLIB_PATH`, else the set-up's copy.
pub fn ort_library() -> PathBuf {
    let p = std::env::var_os("ORT_DYLIB_PATH").map_or_else(
        || {
            PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".skylane/onnxruntime/libonnxruntime.so")
        },
        PathBuf::from,
    );
    assert!(
        p.is_file(),
        "ONNX Runtime not found at {} (set ORT_DYLIB_PATH or run deploy/setup.sh)",
        p.display()
    );
    p
}

/// A VGG-16-shaped network with small channel widths and seeded random weights.
pub fn tiny_weights(widths: [usize; 5], seed: u64) -> BackboneWeights {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    };
    let mut convs = Vec::new();
    let mut prev = 3;
    for (b, &n) in VGG16_BLOCKS.iter().enumerate() {
        for _ in 0..n {
            let out = widths[b];
            let s = (2.0 / (prev * 9) as f32).sqrt();
            convs.push(ConvLayer {
                out_ch: out,
                in_ch: prev,
                weight: (0..out * prev * 9).map(|_| next() * s).collect(),
                bias: (0..out).map(|_| next() * 0.1).collect(),
            });
            prev = out;
        }
    }
    BackboneWeights {
        meta: BackboneMeta {
            id: "tiny-e2e".into(),
            normalisation: caffe_normalisation(),
        },
        convs,
    }
}

/// Links ONNX Runtime into the model store at `home` (children and this process alike
/// find it there).
fn link_ort(home: &Path) {
    let ort = home.join("onnxruntime");
    std::fs::create_dir_all(&ort).expect("ort dir");
    let link = ort.join("libonnxruntime.so");
    if !link.exists() {
        std::os::unix::fs::symlink(ort_library(), &link).expect("link ONNX Runtime");
    }
}

/// A private model store at `home` with a tiny random VGG-shaped backbone as its default
/// (a backbone the drones do not run); returns its sha256.
pub fn tiny_store(home: &Path, seed: u64) -> String {
    std::fs::create_dir_all(home).expect("home");
    link_ort(home);
    let f = home.join(format!("tiny-{seed}.safetensors"));
    std::fs::write(
        &f,
        tiny_weights([4, 4, 8, 8, 8], seed)
            .to_safetensors()
            .expect("safetensors"),
    )
    .expect("write weights");
    skylane_models::Store::at(home)
        .import_backbone(&f, true)
        .expect("import")
        .stored
        .sha256
}

/// A private model store at `home` whose default backbone is the real ImageNet VGG-16 of
/// the user's store (`$SKYLANE_HOME` or `~/.skylane`, linked, not copied): at [`FRAME`] it
/// costs a few milliseconds a frame, and its features steer. Returns its sha256.
pub fn vgg16_store(home: &Path) -> String {
    let real = skylane_models::Store::from_env();
    let b = real.default_backbone().unwrap_or_else(|e| {
        panic!(
            "no VGG-16 in {} ({e}): run deploy/setup.sh",
            real.root().display()
        )
    });
    let dir = home.join("backbones");
    std::fs::create_dir_all(&dir).expect("backbones");
    link_ort(home);
    let link = dir.join(format!("{}.safetensors", b.sha256));
    if !link.exists() {
        std::os::unix::fs::symlink(&b.path, &link).expect("link backbone");
    }
    std::fs::write(dir.join("DEFAULT"), &b.sha256).expect("DEFAULT");
    b.sha256
}

/// A straight route of `length_m` north along the first leg of blocks-1 (Blocks world,
/// seed 1), in `routes/`.
pub fn straight_route(routes: &Path, name: &str, length_m: f64) -> PathBuf {
    std::fs::create_dir_all(routes).expect("routes");
    let p = routes.join(format!("{name}.toml"));
    let (x, y) = (-18.49, -52.72);
    std::fs::write(
        &p,
        format!(
            "name = \"{name}\"\nworld = {{ kind = \"blocks\", seed = 1 }}\nwaypoints = [[{x}, {y}], [{x}, {}]]\n",
            y + length_m
        ),
    )
    .expect("route");
    p
}

/// `skylane collect` of `route` at [`FRAME`] with `aux` envelope paths.
pub fn collect(route: &Path, aux: usize, out: &Path) {
    let o = skylane()
        .args(["collect", "--route"])
        .arg(route)
        .args(["--aux-paths", &aux.to_string()])
        .args(["--width", &FRAME.0.to_string()])
        .args(["--height", &FRAME.1.to_string()])
        .arg("--out")
        .arg(out)
        .output()
        .expect("collect");
    assert!(
        o.status.success(),
        "collect: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Trains an FCNN on `dataset` with the default backbone of the store at `home`.
pub fn train(home: &Path, dataset: &Path, out: &Path, seed: u64) -> String {
    let req = skylane_models::pipeline::TrainRequest {
        dataset: dataset.to_path_buf(),
        head: skylane_core::wire::HeadKind::Fcnn,
        hidden: None,
        dropout: None,
        out: out.to_path_buf(),
        backbone: skylane_models::BackboneConfig {
            input_width: FRAME.0,
            input_height: FRAME.1,
            grid: [1, 2],
            threads: 1,
        },
        backbone_sha256: None,
        frame_stride: 1,
        train: skylane_models::train::TrainConfig {
            epochs: 20,
            seed,
            progress: false,
            ..Default::default()
        },
    };
    skylane_models::pipeline::train_dataset(&skylane_models::Store::at(home), &req)
        .expect("train")
        .sha256
}

/// `skylane keys init DIR`.
pub fn init_keys(dir: &Path) {
    let o = skylane()
        .args(["keys", "init"])
        .arg(dir)
        .output()
        .expect("keys");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The registry service on `ep` (every manifest served: the drones must refuse).
pub fn registry(store: &Path, ep: &str) -> Command {
    let mut c = Command::new(bin("skylane-registry"));
    c.args(["serve", "--store"])
        .arg(store)
        .args(["--listen", ep, "--poll-ms", "200"])
        .env("SKYLANE_LOG", "warn");
    c
}

/// The telemetry service on `ep`.
pub fn telemetry(routes: &Path, state: &Path, ep: &str) -> Command {
    let mut c = Command::new(bin("skylane-telemetry"));
    c.args([
        "serve",
        "--listen",
        ep,
        "--snapshot-ms",
        "100",
        // The live view on any free ports (the defaults may be taken, or by another test).
        "--http",
        "127.0.0.1:0",
        "--foxglove",
        "127.0.0.1:0",
        "--routes-dir",
    ])
    .arg(routes)
    .arg("--state-dir")
    .arg(state)
    .env("SKYLANE_LOG", "warn");
    c
}

/// `skylane registry publish` of `dir` as the next version of `route`; returns stdout.
pub fn publish(store: &Path, keys: &Path, ep: &str, route: &str, dir: &Path) -> String {
    let o = skylane()
        .args(["registry", "publish", "--route", route, "--store"])
        .arg(store)
        .arg("--keys")
        .arg(keys)
        .args(["--connect", ep])
        .arg(dir)
        .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
        .output()
        .expect("publish");
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "publish: {text}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    text
}

/// A `skylane drone` whose inference follows the registry, with a private model store.
pub fn drone(home: &Path, id: &str, log: &Path, stderr: &Path) -> Command {
    let mut c = skylane();
    c.args(["drone", "--id", id])
        .args(["--width", &FRAME.0.to_string()])
        .args(["--height", &FRAME.1.to_string()])
        .args(["--image-every", "0", "--requery-ms", "500"])
        .arg("--log")
        .arg(log)
        .env("SKYLANE_HOME", home)
        .env("ORT_DYLIB_PATH", ort_library())
        .env("SKYLANE_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(stderr).expect("stderr file"));
    c
}

/// `skylane fleet report` from the telemetry service at `ep`, as JSON.
pub fn report(ep: &str, routes: &Path, out: &Path) -> serde_json::Value {
    let o = skylane()
        .args(["fleet", "report", "--connect", ep, "--out"])
        .arg(out)
        .env("SKYLANE_FLEET_CONFIG", "/nonexistent/fleet.toml")
        .env("SKYLANE_ROUTES_DIR", routes)
        .output()
        .expect("report");
    assert!(
        o.status.success(),
        "report: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&std::fs::read(out.join("report.json")).expect("report.json"))
        .expect("report JSON")
}
