//! Helpers of the drone e2e tests: unique ids, a tiny route, starting the drone's processes,
//! and a "pilot" that plays the inference side over the real iceoryx2 services when a test
//! needs answers no model gives (NaN) or needs to pace the flight.
#![allow(dead_code)]

use skylane_e2e::bin;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A process-unique drone id.
pub fn unique_id(tag: &str) -> String {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!("t{}-{tag}-{ns}", std::process::id())
}

/// A short straight route in a Blocks world, written to `dir`.
pub fn write_route(dir: &Path, name: &str, length_m: f64) -> PathBuf {
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(
        &p,
        format!(
            "name = \"{name}\"\nworld = {{ kind = \"blocks\", seed = 3 }}\nwaypoints = [[0.0, 0.0], [0.0, {length_m}]]\n"
        ),
    )
    .expect("write route");
    p
}

/// `skylane-controller` with small frames and no telemetry unless asked.
pub fn controller(id: &str, route: &Path, log: &Path) -> Command {
    let mut c = Command::new(bin("skylane-controller"));
    c.arg("--id")
        .arg(id)
        .arg("--route")
        .arg(route)
        .arg("--log")
        .arg(log)
        .arg("--width")
        .arg("64")
        .arg("--height")
        .arg("36")
        .arg("--image-every")
        .arg("4")
        .env("SKYLANE_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    c
}

/// Waits for a child with a deadline; kills it and panics on timeout. Returns (status,
/// stdout, stderr).
pub fn wait_output(
    mut child: Child,
    timeout: Duration,
) -> (std::process::ExitStatus, String, String) {
    let start = Instant::now();
    loop {
        if let Some(st) = child.try_wait().expect("try_wait") {
            let mut out = String::new();
            let mut err = String::new();
            if let Some(mut o) = child.stdout.take() {
                let _ = o.read_to_string(&mut out);
            }
            if let Some(mut e) = child.stderr.take() {
                let _ = e.read_to_string(&mut err);
            }
            return (st, out, err);
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = e.read_to_string(&mut err);
            }
            panic!("process did not finish within {timeout:?}; stderr:\n{err}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The controller's one-line JSON summary.
pub fn summary(stdout: &str) -> serde_json::Value {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or("{}");
    serde_json::from_str(line).expect("summary JSON")
}

/// Plays the inference side of drone `id` over the real iceoryx2 services.
pub struct Pilot {
    node: iceoryx2::node::Node<skylane_shm::Ipc>,
    frames: skylane_shm::FrameReceiver,
    commands: skylane_shm::CommandSender,
}

impl Pilot {
    /// Opens the drone's frames and commands services.
    pub fn new(id: &str) -> Self {
        let cfg = skylane_shm::ChannelConfig::default();
        let (node, _) = skylane_shm::open_node("test-pilot").expect("node");
        let frames = skylane_shm::FrameReceiver::for_drone(&node, id, &cfg).expect("frames");
        let commands = skylane_shm::CommandSender::for_drone(&node, id, &cfg).expect("commands");
        Self {
            node,
            frames,
            commands,
        }
    }

    /// Waits for the next frame of the flight; returns its header. The controller's
    /// pre-flight probe frames are answered (a finite yaw of 0), as an inference process
    /// answers them, and not returned.
    pub fn next_frame(&self, timeout: Duration) -> Option<skylane_shm::FrameHeader> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let h = self
                .frames
                .wait(&self.node, left)
                .expect("frame wait")
                .map(|s| *s.user_header())?;
            if h.seq != skylane_shm::PROBE_FRAME_SEQ {
                return Some(h);
            }
            self.answer(h.seq, 0.0);
        }
    }

    /// Answers frame `seq` with `yaw`.
    pub fn answer(&self, seq: u64, yaw: f64) {
        let cmd = skylane_core::wire::YawCommand {
            format_version: skylane_core::wire::YAW_COMMAND_VERSION,
            frame_seq: seq,
            yaw_rad: yaw,
            model_sha256: "ab".repeat(32),
            compute_us: 1,
        };
        self.commands
            .send(skylane_shm::CommandMsg::from_command(&cmd, None))
            .expect("send command");
    }
}

/// CPU time (user + system) of a process so far, from /proc, in clock ticks.
pub fn cpu_ticks(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("stat");
    // Fields after the parenthesised command name: state is field 3; utime 14, stime 15.
    let rest = &s[s.rfind(')').expect("comm") + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    f[11].parse::<u64>().expect("utime") + f[12].parse::<u64>().expect("stime")
}
