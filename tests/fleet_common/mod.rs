//! Helpers of the ground-side fleet tests: free ports, child processes that are stopped
//! when dropped, JSON-line readers, model directories.

#![allow(dead_code)]

use skylane_core::wire::{
    BackboneSpec, HeadKind, ModelManifest, Normalisation, MODEL_MANIFEST_VERSION,
};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::time::{Duration, Instant};

/// A TCP endpoint on loopback with a port that was free a moment ago.
pub fn free_endpoint() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let port = l.local_addr().expect("addr").port();
    format!("tcp/127.0.0.1:{port}")
}

/// A child process, SIGTERMed (then killed) when dropped.
pub struct Proc {
    pub child: Child,
    pub lines: Option<Receiver<String>>,
}

impl Proc {
    /// Starts `cmd`; with `read_stdout`, its stdout lines arrive on `lines`.
    pub fn start(mut cmd: Command, read_stdout: bool) -> Self {
        cmd.stdin(Stdio::null());
        if read_stdout {
            cmd.stdout(Stdio::piped());
        }
        let mut child = cmd.spawn().expect("spawn");
        let lines = if read_stdout {
            let out = child.stdout.take().expect("stdout");
            let (tx, rx) = channel();
            std::thread::spawn(move || {
                for l in BufReader::new(out).lines().map_while(Result::ok) {
                    if tx.send(l).is_err() {
                        break;
                    }
                }
            });
            Some(rx)
        } else {
            None
        };
        Self { child, lines }
    }

    /// Sends SIGTERM and waits for the exit.
    pub fn terminate(&mut self) {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Kills with SIGKILL (a crash).
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// The next JSON line within `timeout` that satisfies `pred`.
    pub fn next_json(
        &self,
        timeout: Duration,
        pred: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let rx = self.lines.as_ref().expect("reading stdout");
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = rx
                .recv_timeout(left)
                .unwrap_or_else(|_| panic!("no matching line within {timeout:?}"));
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
                if pred(&v) {
                    return v;
                }
            }
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.terminate();
        }
    }
}

/// The backbone sha256 the test drones run.
pub const BACKBONE: &str = "1111111111111111111111111111111111111111111111111111111111111111";

/// Writes a model directory (manifest.json + head.safetensors stand-in bytes).
pub fn write_model(dir: &Path, route: &str, backbone: &str, weights: &[u8]) {
    std::fs::create_dir_all(dir).expect("mkdir");
    std::fs::write(dir.join("head.safetensors"), weights).expect("weights");
    let m = ModelManifest {
        format_version: MODEL_MANIFEST_VERSION,
        route: route.into(),
        head: HeadKind::Fcnn,
        hidden: vec![64],
        dropout: 0.0,
        backbone: BackboneSpec {
            id: "vgg16-imagenet".into(),
            sha256: backbone.into(),
            input_width: 224,
            input_height: 224,
            feature_grid: [1, 1],
            feature_dim: 512,
            normalisation: Normalisation {
                channel_order: "rgb".into(),
                scale: 255.0,
                mean: [0.485, 0.456, 0.406],
                std: [0.229, 0.224, 0.225],
            },
        },
        dataset_sha256: "22".repeat(32),
        weights_sha256: skylane_registry::archive::sha256_hex(weights),
        train_loss: 0.0,
        val_loss: 0.0,
        epochs: 1,
        frame_stride: 1,
        sample_stride: 1,
        created_unix_s: 0,
    };
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_vec_pretty(&m).expect("json"),
    )
    .expect("manifest");
}

/// Writes a short route file and returns its folder.
pub fn write_route(dir: &Path, name: &str) -> std::path::PathBuf {
    let routes = dir.join("routes");
    std::fs::create_dir_all(&routes).expect("mkdir");
    std::fs::write(
        routes.join(format!("{name}.toml")),
        format!("name = \"{name}\"\nworld = {{ kind = \"blocks\", seed = 1 }}\nwaypoints = [[0.0, 0.0], [0.0, 6.0], [4.0, 6.0]]\n"),
    )
    .expect("route");
    routes
}
