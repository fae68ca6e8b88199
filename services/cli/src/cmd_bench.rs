//! `skylane bench <area>`: benchmarks that print figures and ratios against a baseline
//! measured in the same run (crate `skylane-bench`). Each area adds one variant here.

use anyhow::Result;
use clap::Subcommand;

/// Benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchCmd {
    /// Frame hand-off controller → inference → controller (iceoryx2 vs Zenoh, event-driven
    /// and spinning), and with `--model` the end-to-end step rate against the backbone alone.
    Drone(skylane_bench::drone::DroneBench),
    /// Simulator frame rates (both worlds, 512x288 and 256x144) and a whole collection.
    Sim(skylane_bench::sim::SimBench),
    /// The networks: backbone ms/frame vs Python onnxruntime, % of peak, feature
    /// extraction fps, head training s/epoch.
    Model(skylane_bench::model::ModelBench),
}

/// Runs a benchmark.
pub fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Drone(a) => skylane_bench::drone::run(a),
        BenchCmd::Model(a) => skylane_bench::model::run(a),
        BenchCmd::Sim(a) => skylane_bench::sim::run(a),
    }
}
