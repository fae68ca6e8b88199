//! The processes of a fleet on one machine (`skylane fleet up`, `skylane demo`): the router,
//! the registry and the telemetry service, and one `skylane drone` per drone — each the
//! `skylane` executable itself running a subcommand (`skylane router`, `skylane service
//! registry serve`, ...), so a machine needs no binary but the one it built. Every ground
//! process is restarted with backoff if it dies; every process but the router connects to it
//! as fleet.toml says (role config, router endpoint, its own certificate).

use crate::supervisor::{Backoff, Output, ProcessSpec, Restart};
use skylane_registry::fleet::{FleetConfig, Role};
use std::path::{Path, PathBuf};

/// Errors assembling the local fleet.
#[derive(Debug, thiserror::Error)]
pub enum LocalError {
    /// This executable cannot be found.
    #[error("locating this executable: {0}")]
    Exe(std::io::Error),
    /// Drones were asked for and fleet.toml lists none.
    #[error("fleet.toml lists no drones")]
    NoDrones,
    /// More drones were asked for than fleet.toml lists.
    #[error("--drones {asked}: fleet.toml lists {listed} (each drone needs its entry, certificate and access-control rules: add entries, then `skylane certs init`)")]
    TooManyDrones {
        /// Drones asked for.
        asked: usize,
        /// Drones in fleet.toml.
        listed: usize,
    },
}

/// This executable: every process of the fleet runs it.
pub fn exe() -> Result<PathBuf, LocalError> {
    std::env::current_exe().map_err(LocalError::Exe)
}

/// Where each process's log goes: a folder (`<name>.log` appended), or inherited.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Logs {
    /// The caller's standard error.
    Inherit,
    /// `DIR/<name>.log`.
    Folder(PathBuf),
}

impl Logs {
    /// The output of process `name`.
    pub fn of(&self, name: &str) -> Output {
        match self {
            Logs::Inherit => Output::Inherit,
            Logs::Folder(d) => Output::Append(d.join(format!("{name}.log"))),
        }
    }
}

/// The router's listen endpoint for the fleet's `zenoh.router` endpoint: the same address.
pub fn router_listen(f: &FleetConfig) -> String {
    f.zenoh.router.clone()
}

/// `skylane router` of the fleet: its router config (fleet.toml's `zenoh.router_config`),
/// listening on the fleet's router endpoint, with the certificates of `zenoh.certs`.
pub fn router(f: &FleetConfig, exe: &Path, logs: &Logs) -> ProcessSpec {
    ProcessSpec::new("router", exe)
        .arg("router")
        .arg("--config")
        .arg(&f.zenoh.router_config)
        .arg("--listen")
        .arg(router_listen(f))
        .arg("--certs")
        .arg(&f.zenoh.certs)
        .arg("--identity")
        .arg(&f.identities.router)
        .stdout(Output::Null)
        .stderr(logs.of("router"))
        .restart(Restart::Always(Backoff::default()))
}

/// The registry service of the fleet (announcing only manifests whose chain verifies
/// against the fleet's root key when its root.pub is there; running the rollout controller
/// when the signing key is there).
pub fn registry(f: &FleetConfig, exe: &Path, logs: &Logs) -> ProcessSpec {
    let mut s = ProcessSpec::new("registry", exe)
        .args(["service", "registry", "serve", "--store"])
        .arg(&f.registry.store);
    let pubkey = f.keys.dir.join(skylane_registry::signing::PUBLIC_KEY_FILE);
    if pubkey.is_file() {
        s = s.arg("--public-key").arg(pubkey);
    }
    // With the online signing key the rollout controller runs (gates canary candidates).
    if f.keys
        .dir
        .join(skylane_registry::signing::SIGNING_KEY_FILE)
        .is_file()
    {
        s = s.arg("--keys").arg(&f.keys.dir);
    }
    s.args(
        f.zenoh_args(Role::Registry, &f.identities.registry)
            .to_args(),
    )
    .stdout(Output::Null)
    .stderr(logs.of("registry"))
    .restart(Restart::Always(Backoff::default()))
}

/// The telemetry service of the fleet, with its live view (the dashboard and the Foxglove
/// feed) where fleet.toml puts it (the service's defaults otherwise). With
/// `[[telemetry.shard]]` entries, see [`telemetry_shards`].
pub fn telemetry(f: &FleetConfig, exe: &Path, logs: &Logs) -> ProcessSpec {
    telemetry_spec(f, exe, logs, None, true)
}

/// One telemetry service per `[[telemetry.shard]]` of fleet.toml, each taking its drones
/// and writing to the one `db`, each with its own state folder (`<state_dir>/<name>`); the
/// first serves the live view (the dashboard and the Foxglove feed, of its drones), the
/// others none (one address each is all fleet.toml names). None without shards.
pub fn telemetry_shards(f: &FleetConfig, exe: &Path, logs: &Logs) -> Vec<ProcessSpec> {
    f.telemetry
        .shards
        .iter()
        .enumerate()
        .map(|(i, sh)| telemetry_spec(f, exe, logs, Some(sh), i == 0))
        .collect()
}

fn telemetry_spec(
    f: &FleetConfig,
    exe: &Path,
    logs: &Logs,
    shard: Option<&skylane_registry::fleet::TelemetryShard>,
    live: bool,
) -> ProcessSpec {
    let name = shard.map_or("telemetry".to_string(), |sh| {
        format!("telemetry-{}", sh.name)
    });
    let state = shard.map_or(f.telemetry.state_dir.clone(), |sh| {
        f.telemetry.state_dir.join(&sh.name)
    });
    let mut s = ProcessSpec::new(&name, exe)
        .args(["service", "telemetry", "serve", "--routes-dir"])
        .arg(&f.telemetry.routes_dir)
        .arg("--state-dir")
        .arg(&state);
    if let Some(sh) = shard {
        s = s.args(["--shard", &sh.name, "--drones", &sh.drones]);
    }
    if !live {
        s = s.args(["--http", "off", "--foxglove", "off"]);
    } else {
        if let Some(h) = &f.telemetry.http {
            s = s.args(["--http", h]);
        }
        if let Some(t) = &f.telemetry.http_token_file {
            s = s.arg("--http-token-file").arg(t);
        }
        if let Some(t) = &f.telemetry.http_tls {
            s = s.arg("--http-tls").arg(t);
        }
        if let Some(x) = &f.telemetry.foxglove {
            s = s.args(["--foxglove", x]);
        }
        if let Some(t) = &f.telemetry.foxglove_token_file {
            s = s.arg("--foxglove-token-file").arg(t);
        }
    }
    if let Some(d) = &f.telemetry.db {
        s = s.args(["--db", d]);
    }
    s.args(
        f.zenoh_args(Role::Telemetry, &f.identities.telemetry)
            .to_args(),
    )
    // Its one stdout line (where the live view listens) goes to its log.
    .stdout(logs.of(&format!("{name}-stdout")))
    .stderr(logs.of(&name))
    .restart(Restart::Always(Backoff::default()))
}

/// The router, the registry and the telemetry service (or its shards), in the order to
/// start them.
pub fn ground(f: &FleetConfig, exe: &Path, logs: &Logs) -> Vec<ProcessSpec> {
    let mut g = vec![router(f, exe, logs), registry(f, exe, logs)];
    if f.telemetry.shards.is_empty() {
        g.push(telemetry(f, exe, logs));
    } else {
        g.extend(telemetry_shards(f, exe, logs));
    }
    g
}

/// `skylane drone` of drone `id` on `route` of the fleet in `fleet_file`: its inference
/// follows the route's model in the registry, its controller flies a simulated camera of
/// `camera` (width, height) and logs to `log`; both reach the router as fleet.toml says.
/// Not restarted: its flight ends.
pub fn drone(
    fleet_file: &Path,
    id: &str,
    route: &str,
    camera: (u32, u32),
    log: &Path,
    exe: &Path,
) -> ProcessSpec {
    ProcessSpec::new(&format!("drone {id}"), exe)
        .args(["drone", "--id", id, "--route", route, "--fleet"])
        .arg(fleet_file)
        .args(["--width", &camera.0.to_string()])
        .args(["--height", &camera.1.to_string()])
        .arg("--log")
        .arg(log)
}

/// A stand-in for drone `id` on `route`: `skylane service telemetry simulate`, sending
/// `samples` simulated telemetry samples as that drone (its certificate, through the
/// router) and finishing its flight, instead of flying one.
pub fn stand_in(f: &FleetConfig, id: &str, route: &str, samples: u64, exe: &Path) -> ProcessSpec {
    ProcessSpec::new(&format!("stand-in {id}"), exe)
        .args(["service", "telemetry", "simulate", "--route", route])
        .args(["--id", id, "--wait-subscriber-ms", "5000"])
        .args(["--end-seq", &samples.to_string(), "--finish"])
        .arg("--routes-dir")
        .arg(&f.telemetry.routes_dir)
        .args(f.zenoh_args(Role::Drone, id).to_args())
        .stdout(Output::Null)
}

/// What flies for each drone of `skylane fleet up`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Flyer {
    /// `skylane drone` with a simulated camera of (width, height) and this backbone (the
    /// model store's default if none).
    Drone {
        /// Camera size, pixels.
        camera: (u32, u32),
        /// The backbone flag.
        backbone: Option<String>,
    },
    /// A telemetry stand-in sending this many samples ([`stand_in`]).
    StandIn {
        /// Samples per drone.
        samples: u64,
    },
}

/// The processes of the first `n` drones of fleet `f` (read from `fleet_file`), each
/// flying as `flyer` says; a drone's flight log goes to `<state_dir>/../flights/<id>-<unix
/// seconds>.mcap` (the folder must exist). Each drone needs its fleet.toml entry (its
/// certificate and access-control rules), so `n` may not exceed them.
pub fn drones(
    f: &FleetConfig,
    fleet_file: &Path,
    n: usize,
    flyer: &Flyer,
    exe: &Path,
) -> Result<Vec<ProcessSpec>, LocalError> {
    if n > 0 && f.drones.is_empty() {
        return Err(LocalError::NoDrones);
    }
    if n > f.drones.len() {
        return Err(LocalError::TooManyDrones {
            asked: n,
            listed: f.drones.len(),
        });
    }
    let stamp = skylane_registry::now_unix_s();
    let flights = flights_dir(f);
    let spec = |d: &skylane_registry::fleet::DroneEntry| match flyer {
        Flyer::StandIn { samples } => stand_in(f, &d.id, &d.route, *samples, exe),
        Flyer::Drone { camera, backbone } => {
            let log = flights.join(format!("{}-{stamp}.mcap", d.id));
            let s = drone(fleet_file, &d.id, &d.route, *camera, &log, exe);
            match backbone {
                Some(b) => s.args(["--backbone", b.as_str()]),
                None => s,
            }
        }
    };
    Ok(f.drones.iter().take(n).map(spec).collect())
}

/// The folder `skylane fleet up`'s drones log their flights to.
pub fn flights_dir(f: &FleetConfig) -> PathBuf {
    f.telemetry.state_dir.join("..").join("flights")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_ground_process_is_this_executable_with_its_certificate() {
        let tmp = tempfile::tempdir().expect("tmp");
        let text = "[keys]\ndir='k'\n[zenoh]\nrouter='tls/127.0.0.1:17447'\ncerts='c'\nrouter_config='r.json5'\nregistry_config='reg.json5'\n[registry]\nstore='s'\n[telemetry]\nstate_dir='t'\nroutes_dir='r'\n[[drone]]\nid='d1'\nroute='x'\n";
        let f = FleetConfig::from_toml_str(text, tmp.path(), tmp.path()).expect("fleet");
        let exe = PathBuf::from("/opt/skylane");
        let g = ground(&f, &exe, &Logs::Folder(tmp.path().to_path_buf()));
        assert_eq!(g.len(), 3);
        assert!(g.iter().all(|s| s.program == exe));
        let args = |s: &ProcessSpec| -> Vec<String> {
            s.args
                .iter()
                .map(|a| a.to_string_lossy().into_owned())
                .collect()
        };
        let r = args(&g[0]);
        assert_eq!(r[0], "router");
        assert!(r
            .windows(2)
            .any(|w| w[0] == "--listen" && w[1] == "tls/127.0.0.1:17447"));
        let reg = args(&g[1]);
        assert_eq!(&reg[..3], ["service", "registry", "serve"]);
        assert!(reg
            .windows(2)
            .any(|w| w[0] == "--identity" && w[1] == "skylane-registry"));
        assert!(reg
            .windows(2)
            .any(|w| w[0] == "--connect" && w[1] == "tls/127.0.0.1:17447"));
        assert!(reg
            .windows(2)
            .any(|w| w[0] == "--zenoh-config" && w[1].ends_with("reg.json5")));
        let tel = args(&g[2]);
        assert!(tel
            .windows(2)
            .any(|w| w[0] == "--identity" && w[1] == "skylane-telemetry"));
        assert!(g.iter().all(|s| matches!(s.restart, Restart::Always(_))));
    }

    #[test]
    fn the_live_view_keys_reach_the_service_and_each_shard_is_a_service() {
        let tmp = tempfile::tempdir().expect("tmp");
        let head = "[keys]\ndir='k'\n[zenoh]\nrouter='tls/127.0.0.1:17447'\ncerts='c'\nrouter_config='r.json5'\n[registry]\nstore='s'\n[telemetry]\nstate_dir='t'\nroutes_dir='r'\nhttp_tls='dash'\nfoxglove='0.0.0.0:8765'\nfoxglove_token_file='fox.token'\n";
        let args = |s: &ProcessSpec| -> Vec<String> {
            s.args
                .iter()
                .map(|a| a.to_string_lossy().into_owned())
                .collect()
        };
        let has =
            |a: &[String], k: &str, v: &str| a.windows(2).any(|w| w[0] == k && w[1].ends_with(v));
        let exe = PathBuf::from("/opt/skylane");
        let logs = Logs::Folder(tmp.path().to_path_buf());
        let f = FleetConfig::from_toml_str(head, tmp.path(), tmp.path()).expect("fleet");
        let tel = args(&telemetry(&f, &exe, &logs));
        assert!(has(&tel, "--http-tls", "dash"), "{tel:?}");
        assert!(has(&tel, "--foxglove-token-file", "fox.token"), "{tel:?}");
        let text = format!("{head}db='postgres://u@127.0.0.1:5/f'\n[[telemetry.shard]]\nname='east'\ndrones='east-$*'\n[[telemetry.shard]]\nname='west'\ndrones='west-$*'\n");
        let f = FleetConfig::from_toml_str(&text, tmp.path(), tmp.path()).expect("fleet");
        let g = ground(&f, &exe, &logs);
        assert_eq!(g.len(), 4);
        let (east, west) = (args(&g[2]), args(&g[3]));
        assert!(has(&east, "--shard", "east") && has(&east, "--drones", "east-$*"));
        assert!(has(&west, "--shard", "west") && has(&west, "--drones", "west-$*"));
        assert!(has(&east, "--state-dir", "t/east") && has(&west, "--state-dir", "t/west"));
        assert!(has(&east, "--db", "postgres://u@127.0.0.1:5/f") && has(&west, "--db", "/f"));
        // One live view: the first shard's; the other serves none (no port taken twice).
        assert!(has(&east, "--foxglove-token-file", "fox.token"));
        assert!(has(&west, "--http", "off") && has(&west, "--foxglove", "off"));
        assert_ne!(g[2].name, g[3].name);
    }

    #[test]
    fn fleet_up_flies_each_listed_drone_or_its_stand_in_and_no_more() {
        let tmp = tempfile::tempdir().expect("tmp");
        let text = "[keys]\ndir='k'\n[zenoh]\nrouter='tls/127.0.0.1:17447'\ncerts='c'\nrouter_config='r.json5'\n[registry]\nstore='s'\n[telemetry]\nstate_dir='t'\nroutes_dir='r'\n[[drone]]\nid='d1'\nroute='x'\n[[drone]]\nid='d2'\nroute='y'\n";
        let f = FleetConfig::from_toml_str(text, tmp.path(), tmp.path()).expect("fleet");
        let exe = PathBuf::from("/opt/skylane");
        let file = tmp.path().join("fleet.toml");
        let args = |s: &ProcessSpec| -> Vec<String> {
            s.args
                .iter()
                .map(|a| a.to_string_lossy().into_owned())
                .collect()
        };
        let fly = Flyer::Drone {
            camera: (64, 36),
            backbone: Some("int8".into()),
        };
        let d = drones(&f, &file, 2, &fly, &exe).expect("two drones");
        assert_eq!(d.len(), 2);
        let a = args(&d[1]);
        assert_eq!(&a[..5], ["drone", "--id", "d2", "--route", "y"]);
        assert!(a.windows(2).any(|w| w[0] == "--backbone" && w[1] == "int8"));
        assert!(a
            .windows(2)
            .any(|w| w[0] == "--log" && w[1].contains("flights/d2-")));
        let s = drones(&f, &file, 1, &Flyer::StandIn { samples: 9 }, &exe).expect("one");
        let a = args(&s[0]);
        assert_eq!(&a[..3], ["service", "telemetry", "simulate"]);
        assert!(a.windows(2).any(|w| w[0] == "--end-seq" && w[1] == "9"));
        assert!(a.windows(2).any(|w| w[0] == "--identity" && w[1] == "d1"));
        let e = drones(&f, &file, 3, &fly, &exe).expect_err("three");
        assert!(
            e.to_string().contains("--drones 3: fleet.toml lists 2"),
            "{e}"
        );
    }
}
