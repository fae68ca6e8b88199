#!/usr/bin/env bash
# Starts a local fleet (registry, telemetry, drones) from fleet-config/fleet.toml on this
# machine: Zenoh peers on loopback, no multicast, no router. Ctrl-C stops everything.
#   deploy/local-fleet.sh               # the drones of fleet.toml, each following its route's
#                                       # model in the registry (publish one first)
#   deploy/local-fleet.sh --width 128 --height 72   # camera = the model's backbone input
#   deploy/local-fleet.sh --stand-in    # stand-in drones publishing simulated telemetry
#   deploy/local-fleet.sh --drones 20 --stand-in
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p skylane -p skylane-registry -p skylane-telemetry -p skylane-inference \
  -p skylane-controller
exec target/release/skylane fleet up --fleet fleet-config/fleet.toml "$@"
