#!/usr/bin/env bash
# Starts a local fleet from fleet-config/fleet.toml on this machine: the router (mutual
# TLS, access control), the registry, the telemetry service and the drones behind it, all
# run by the one `skylane` binary. Certificates first: `skylane certs init`. Ctrl-C stops
# everything.
#   deploy/local-fleet.sh               # the drones of fleet.toml, each following its route's
#                                       # model in the registry (publish one first)
#   deploy/local-fleet.sh --width 128 --height 72   # camera = the model's backbone input
#   deploy/local-fleet.sh --stand-in    # stand-in drones publishing simulated telemetry
#   deploy/local-fleet.sh --drones 2 --stand-in
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p skylane
exec target/release/skylane fleet up --fleet fleet-config/fleet.toml "$@"
