//! `skylane bench <area>`: benchmarks that print figures and ratios against a baseline
//! measured in the same run. Each area adds one variant here.

use anyhow::Result;
use clap::Subcommand;

/// Benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Frame hand-off controller → inference → controller (iceoryx2 vs Zenoh, event-driven
    /// and spinning), and with `--model` the end-to-end step rate against the backbone alone.
    Drone(crate::cmd_drone::BenchDroneArgs),
    /// Simulator frame rates (both worlds, 512x288 and 256x144) and a whole collection.
    Sim(crate::cmd_sim::BenchSimArgs),
    /// The networks: backbone ms/frame vs Python onnxruntime, % of peak, feature
    /// extraction fps, head training s/epoch.
    Model(crate::cmd_model::BenchModelArgs),
}

/// Runs a benchmark.
pub fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Drone(a) => crate::cmd_drone::bench(a),
        BenchCmd::Model(a) => crate::cmd_model::bench(a),
        BenchCmd::Sim(a) => crate::cmd_sim::bench(a),
    }
}

/// Linux's `USER_HZ`, the unit of the CPU times in `/proc/<pid>/stat`.
const CLOCK_TICKS_PER_S: f64 = 100.0;

/// CPU time (user + system, all threads) of process `pid`, or of this process with `None`,
/// in seconds, from `/proc/<pid>/stat`.
pub fn cpu_seconds(pid: Option<u32>) -> Option<f64> {
    let file = match pid {
        Some(p) => format!("/proc/{p}/stat"),
        None => "/proc/self/stat".to_string(),
    };
    let s = std::fs::read_to_string(file).ok()?;
    let (_, rest) = s.rsplit_once(')')?;
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After the command: state is field 0, utime 11 and stime 12, in clock ticks.
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / CLOCK_TICKS_PER_S)
}
