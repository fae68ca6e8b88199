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
