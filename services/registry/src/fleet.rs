//! `fleet-config/fleet.toml`: the fleet's drones and their routes, where the keys, the
//! registry store and the telemetry state live, the router every process connects to, the
//! certificate folder, one Zenoh config per role, and the ground's identities (the router's
//! access control is generated from them and the drones: `skylane certs init`).
//!
//! Paths may start with `~/` (the home folder); relative paths are relative to the folder
//! holding fleet.toml. Unknown keys are an error.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Errors reading fleet.toml.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    /// The file could not be read.
    #[error("read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The file does not parse or breaks a rule.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The configuration could not be written as TOML.
    #[error("writing fleet.toml: {0}")]
    Serialize(#[from] toml::ser::Error),
}

/// Key locations.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct KeysSection {
    /// Key folder (see [`crate::signing`]): `root.pub` (every drone and the registry),
    /// `signing.key` and `keylist.json` (the publishing machine only). The root's secret
    /// lives elsewhere, offline.
    pub dir: PathBuf,
}

/// How every process reaches the fleet's Zenoh router.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ZenohSection {
    /// The router every process connects to, e.g. `tls/127.0.0.1:7447`.
    pub router: String,
    /// The certificate folder (`skylane certs init`): the fleet CA and one certificate per
    /// identity.
    pub certs: PathBuf,
    /// The router's configuration; its access control is generated from this file.
    pub router_config: PathBuf,
    /// Zenoh config of the registry service (json5; relative paths allowed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub registry_config: Option<PathBuf>,
    /// Zenoh config of the telemetry service.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub telemetry_config: Option<PathBuf>,
    /// Zenoh config of both processes of every drone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drone_config: Option<PathBuf>,
    /// Zenoh config of the command line's clients (`fleet report`, `registry publish`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub operator_config: Option<PathBuf>,
}

/// The ground's identities: certificate common names, and subjects in the router's access
/// control (drones are named by their ids).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IdentitiesSection {
    /// The router.
    #[serde(default = "default_router_id")]
    pub router: String,
    /// The registry service.
    #[serde(default = "default_registry_id")]
    pub registry: String,
    /// The telemetry service.
    #[serde(default = "default_telemetry_id")]
    pub telemetry: String,
    /// Operators (the command line's clients).
    #[serde(default = "default_operators")]
    pub operators: Vec<String>,
}

fn default_router_id() -> String {
    skylane_zenoh::defaults::ROUTER_ID.into()
}
fn default_registry_id() -> String {
    skylane_zenoh::defaults::REGISTRY_ID.into()
}
fn default_telemetry_id() -> String {
    skylane_zenoh::defaults::TELEMETRY_ID.into()
}
fn default_operators_first() -> String {
    skylane_zenoh::defaults::OPERATOR_ID.into()
}
fn default_operators() -> Vec<String> {
    vec![skylane_zenoh::defaults::OPERATOR_ID.into()]
}

impl Default for IdentitiesSection {
    fn default() -> Self {
        Self {
            router: default_router_id(),
            registry: default_registry_id(),
            telemetry: default_telemetry_id(),
            operators: default_operators(),
        }
    }
}

/// The kinds of process of a fleet, each with its own Zenoh config.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The registry service.
    Registry,
    /// The telemetry service.
    Telemetry,
    /// A drone's inference or controller.
    Drone,
    /// The command line's clients.
    Operator,
}

/// Registry settings.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RegistrySection {
    /// The store folder.
    pub store: PathBuf,
    /// Chunk size artifacts are served in, bytes.
    #[serde(default = "default_chunk")]
    pub chunk_size: u64,
}

fn default_chunk() -> u64 {
    crate::defaults::CHUNK_SIZE
}

/// Telemetry settings.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TelemetrySection {
    /// Folder the service keeps its state and report in.
    pub state_dir: PathBuf,
    /// Route files folder.
    pub routes_dir: PathBuf,
    /// Where the operator's dashboard listens (`HOST:PORT`, or `off`; default
    /// `127.0.0.1:8080`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub http: Option<String>,
    /// A file holding the dashboard's token (required when `http` is not loopback).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub http_token_file: Option<PathBuf>,
    /// Serve the dashboard over HTTPS with `DIR/cert.pem` and `DIR/key.pem` (the
    /// `skylane-dashboard` folder `skylane certs init` issues); default plain HTTP.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub http_tls: Option<PathBuf>,
    /// Where the Foxglove WebSocket feed listens (`HOST:PORT`, or `off`; default
    /// `127.0.0.1:8765`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub foxglove: Option<String>,
    /// A file holding the Foxglove feed's token (required when `foxglove` is not loopback).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub foxglove_token_file: Option<PathBuf>,
    /// The flight history database: `postgres://USER@HOST:PORT/DB`, or an SQLite file
    /// (default: `<state_dir>/flights.sqlite`, the embedded default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub db: Option<String>,
    /// Telemetry shards, each a service taking its own part of the fleet and writing to the
    /// one `db` (PostgreSQL); none: one service takes every drone.
    #[serde(default, rename = "shard", skip_serializing_if = "Vec::is_empty")]
    pub shards: Vec<TelemetryShard>,
}

/// One telemetry shard (`[[telemetry.shard]]`).
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TelemetryShard {
    /// Its name (its checkpoints and counters in the database): `[A-Za-z0-9_-]+`.
    pub name: String,
    /// The drone ids it takes, as one key expression chunk (`east-$*`).
    pub drones: String,
}

/// One drone.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DroneEntry {
    /// Unique id (used in Zenoh keys: `[a-z0-9_-]+`).
    pub id: String,
    /// The route it is assigned.
    pub route: String,
    /// Folder of its last good model; default `<state>/drones/<id>`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cache_dir: Option<PathBuf>,
    /// Its autopilot over MAVLink (`mavlink:udpin:0.0.0.0:14550`, `tcp:HOST:PORT`,
    /// `serial:/dev/ttyACM0:921600`); default: the built-in simulator flies it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub autopilot: Option<String>,
    /// Its camera: a GStreamer pipeline ending in an appsink; default: the simulator's
    /// camera renders its frames.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    /// After a flight that ends well, `skylane drone` uploads its flight log to the
    /// ground's telemetry service (as `skylane flights upload` does); default: no.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub upload_after_landing: bool,
}

/// The whole fleet.toml.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FleetConfig {
    /// Keys.
    pub keys: KeysSection,
    /// Zenoh.
    pub zenoh: ZenohSection,
    /// Registry.
    pub registry: RegistrySection,
    /// Telemetry.
    pub telemetry: TelemetrySection,
    /// The ground's identities.
    #[serde(default)]
    pub identities: IdentitiesSection,
    /// Drones.
    #[serde(default, rename = "drone", skip_serializing_if = "Vec::is_empty")]
    pub drones: Vec<DroneEntry>,
}

fn expand(p: &Path, base: &Path) -> PathBuf {
    if let Ok(rest) = p.strip_prefix("~") {
        if let Some(home) = std::env::var_os("HOME") {
            return PathBuf::from(home).join(rest);
        }
    }
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

impl FleetConfig {
    /// Parses fleet.toml text; relative paths resolve against `base`.
    pub fn from_toml_str(text: &str, base: &Path, path: &Path) -> Result<Self, FleetError> {
        let invalid = |m: String| FleetError::Invalid {
            path: path.to_path_buf(),
            message: m,
        };
        let mut c: FleetConfig =
            toml::from_str(text).map_err(|e| invalid(e.to_string().trim_end().to_string()))?;
        c.keys.dir = expand(&c.keys.dir, base);
        c.registry.store = expand(&c.registry.store, base);
        c.telemetry.state_dir = expand(&c.telemetry.state_dir, base);
        c.telemetry.routes_dir = expand(&c.telemetry.routes_dir, base);
        if let Some(d) = &mut c.telemetry.db {
            if !d.starts_with("postgres://") && !d.starts_with("postgresql://") {
                *d = expand(Path::new(d.as_str()), base).display().to_string();
            }
        }
        c.zenoh.certs = expand(&c.zenoh.certs, base);
        c.zenoh.router_config = expand(&c.zenoh.router_config, base);
        for t in [
            &mut c.telemetry.http_token_file,
            &mut c.telemetry.http_tls,
            &mut c.telemetry.foxglove_token_file,
        ]
        .into_iter()
        .flatten()
        {
            *t = expand(t, base);
        }
        let postgres = c
            .telemetry
            .db
            .as_deref()
            .is_some_and(|d| d.starts_with("postgres://") || d.starts_with("postgresql://"));
        let mut shard_names = std::collections::HashSet::new();
        for sh in &c.telemetry.shards {
            let ok_name = !sh.name.is_empty()
                && sh.name.len() <= 64
                && sh
                    .name
                    .chars()
                    .all(|ch| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_');
            if !ok_name {
                return Err(invalid(format!(
                    "telemetry.shard name {:?}: use 1-64 of [A-Za-z0-9_-]",
                    sh.name
                )));
            }
            if !shard_names.insert(sh.name.clone()) {
                return Err(invalid(format!(
                    "telemetry.shard name {:?} appears twice",
                    sh.name
                )));
            }
            if sh.drones.is_empty() || sh.drones.contains('/') {
                return Err(invalid(format!(
                    "telemetry.shard {:?} drones {:?}: one key expression chunk such as east-$*",
                    sh.name, sh.drones
                )));
            }
        }
        if !c.telemetry.shards.is_empty() && !postgres {
            return Err(invalid(
                "[[telemetry.shard]] needs telemetry.db = \"postgres://...\" (the shards write to one database)".into(),
            ));
        }
        for f in [
            &mut c.zenoh.registry_config,
            &mut c.zenoh.telemetry_config,
            &mut c.zenoh.drone_config,
            &mut c.zenoh.operator_config,
        ]
        .into_iter()
        .flatten()
        {
            *f = expand(f, base);
        }
        let mut seen = std::collections::HashSet::new();
        for d in &mut c.drones {
            if !crate::store::valid_route_name(&d.id) {
                return Err(invalid(format!("drone id {:?}: use [a-z0-9_-]+", d.id)));
            }
            if !seen.insert(d.id.clone()) {
                return Err(invalid(format!("drone id {:?} appears twice", d.id)));
            }
            if let Some(cd) = &mut d.cache_dir {
                *cd = expand(cd, base);
            }
        }
        if c.registry.chunk_size == 0 {
            return Err(invalid("registry.chunk_size must be > 0".into()));
        }
        c.identities()
            .validate()
            .map_err(|e| invalid(format!("identities: {e}")))?;
        Ok(c)
    }

    /// The configuration as fleet.toml text (what [`FleetConfig::load`] reads back equal
    /// when every path in it is absolute): the one writer of the schema, beside its one
    /// reader.
    pub fn to_toml_string(&self) -> Result<String, FleetError> {
        Ok(toml::to_string(self)?)
    }

    /// Loads fleet.toml.
    pub fn load(path: &Path) -> Result<Self, FleetError> {
        let text = std::fs::read_to_string(path).map_err(|source| FleetError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml_str(&text, base, path)
    }

    /// Every identity of the fleet (certificate common names): the router, the ground
    /// services, the operators and the drones.
    pub fn identities(&self) -> skylane_zenoh::acl::Identities {
        skylane_zenoh::acl::Identities {
            router: self.identities.router.clone(),
            registry: self.identities.registry.clone(),
            telemetry: self.identities.telemetry.clone(),
            operators: self.identities.operators.clone(),
            drones: self.drones.iter().map(|d| d.id.clone()).collect(),
        }
    }

    /// The Zenoh flags of a process of `role` presenting `identity`: its role's config
    /// file, the router and the certificate folder.
    pub fn zenoh_args(&self, role: Role, identity: &str) -> skylane_zenoh::ZenohArgs {
        let file = match role {
            Role::Registry => &self.zenoh.registry_config,
            Role::Telemetry => &self.zenoh.telemetry_config,
            Role::Drone => &self.zenoh.drone_config,
            Role::Operator => &self.zenoh.operator_config,
        };
        skylane_zenoh::ZenohArgs {
            zenoh_config: file.clone(),
            connect: vec![self.zenoh.router.clone()],
            certs: Some(self.zenoh.certs.clone()),
            identity: Some(identity.to_string()),
            ..Default::default()
        }
    }

    /// The Zenoh flags of the command line's clients (the first operator's certificate).
    pub fn operator_args(&self) -> skylane_zenoh::ZenohArgs {
        let id = self
            .identities
            .operators
            .first()
            .cloned()
            .unwrap_or_else(default_operators_first);
        self.zenoh_args(Role::Operator, &id)
    }

    /// The model cache folder of a drone.
    pub fn drone_cache_dir(&self, d: &DroneEntry) -> PathBuf {
        d.cache_dir.clone().unwrap_or_else(|| {
            self.telemetry
                .state_dir
                .join("..")
                .join("drones")
                .join(&d.id)
        })
    }
}

/// The fleet file: `$SKYLANE_FLEET_CONFIG`, else `fleet-config/fleet.toml` in the current
/// folder or a parent, else the source tree's.
pub fn default_fleet_file() -> PathBuf {
    if let Some(p) = std::env::var_os("SKYLANE_FLEET_CONFIG") {
        return PathBuf::from(p);
    }
    if let Ok(cwd) = std::env::current_dir() {
        for dir in cwd.ancestors() {
            let c = dir.join("fleet-config").join("fleet.toml");
            if c.is_file() {
                return c;
            }
        }
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fleet-config/fleet.toml")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_repository_fleet_file() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fleet-config/fleet.toml");
        let c = FleetConfig::load(&p).expect("fleet.toml");
        assert!(!c.drones.is_empty());
        assert!(c.telemetry.routes_dir.ends_with("routes"));
        assert!(c.zenoh.router.starts_with("tls/"));
        assert!(
            c.zenoh.router_config.is_file(),
            "{}",
            c.zenoh.router_config.display()
        );
        for f in [
            &c.zenoh.registry_config,
            &c.zenoh.telemetry_config,
            &c.zenoh.drone_config,
            &c.zenoh.operator_config,
        ] {
            let f = f.as_ref().expect("a config per role");
            zenoh::Config::from_file(f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        }
    }

    #[test]
    fn telemetry_live_view_keys_and_shards_are_read_and_checked() {
        let base = Path::new("/x");
        let head = "[keys]\ndir='k'\n[zenoh]\nrouter='tls/127.0.0.1:1'\ncerts='c'\nrouter_config='r.json5'\n[registry]\nstore='s'\n[telemetry]\nstate_dir='t'\nroutes_dir='r'\n";
        let c = FleetConfig::from_toml_str(
            &format!("{head}http_tls='tls/dash'\nfoxglove_token_file='fox.token'\ndb='postgres://u@127.0.0.1:5/f'\n[[telemetry.shard]]\nname='east'\ndrones='east-$*'\n[[telemetry.shard]]\nname='west'\ndrones='west-$*'\n"),
            base,
            base,
        )
        .expect("ok");
        assert_eq!(c.telemetry.http_tls, Some(PathBuf::from("/x/tls/dash")));
        assert_eq!(
            c.telemetry.foxglove_token_file,
            Some(PathBuf::from("/x/fox.token"))
        );
        assert_eq!(c.telemetry.shards.len(), 2);
        let bad = |tail: &str| {
            FleetConfig::from_toml_str(&format!("{head}{tail}"), base, base)
                .expect_err(tail)
                .to_string()
        };
        // Shards write to one PostgreSQL; names are unique and plain; drones one chunk.
        assert!(bad("[[telemetry.shard]]\nname='east'\ndrones='east-$*'\n").contains("postgres"));
        let pg = "db='postgres://u@127.0.0.1:5/f'\n";
        assert!(bad(&format!("{pg}[[telemetry.shard]]\nname='a'\ndrones='a-$*'\n[[telemetry.shard]]\nname='a'\ndrones='b-$*'\n")).contains("twice"));
        assert!(bad(&format!(
            "{pg}[[telemetry.shard]]\nname='a/b'\ndrones='a-$*'\n"
        ))
        .contains("name"));
        assert!(bad(&format!(
            "{pg}[[telemetry.shard]]\nname='a'\ndrones='a/b'\n"
        ))
        .contains("chunk"));
    }

    #[test]
    fn a_written_config_reads_back_equal() {
        let base = Path::new("/x");
        let p = |s: &str| PathBuf::from(format!("/abs/{s}"));
        let c = FleetConfig {
            keys: KeysSection { dir: p("keys") },
            zenoh: ZenohSection {
                router: "tls/127.0.0.1:7447".into(),
                certs: p("certs"),
                router_config: p("router.json5"),
                registry_config: Some(p("registry.json5")),
                telemetry_config: None,
                drone_config: Some(p("drone.json5")),
                operator_config: Some(p("operator.json5")),
            },
            registry: RegistrySection {
                store: p("store"),
                chunk_size: 4096,
            },
            telemetry: TelemetrySection {
                state_dir: p("state"),
                routes_dir: p("routes"),
                http: Some("127.0.0.1:8080".into()),
                http_token_file: None,
                http_tls: Some(p("tls")),
                foxglove: Some("off".into()),
                foxglove_token_file: Some(p("fox.token")),
                db: Some("postgres://u@127.0.0.1:5432/f".into()),
                shards: vec![TelemetryShard {
                    name: "east".into(),
                    drones: "east-$*".into(),
                }],
            },
            identities: IdentitiesSection {
                operators: vec!["op-a".into(), "op-b".into()],
                ..Default::default()
            },
            drones: vec![
                DroneEntry {
                    id: "drone-1".into(),
                    route: "square".into(),
                    cache_dir: Some(p("drones/drone-1")),
                    autopilot: Some("tcp:127.0.0.1:5760".into()),
                    camera: None,
                    upload_after_landing: true,
                },
                DroneEntry {
                    id: "drone-2".into(),
                    route: "square".into(),
                    cache_dir: None,
                    autopilot: None,
                    camera: Some("videotestsrc ! appsink".into()),
                    upload_after_landing: false,
                },
            ],
        };
        let text = c.to_toml_string().expect("serialise");
        let back = FleetConfig::from_toml_str(&text, base, base).expect(&text);
        assert_eq!(back, c, "{text}");
        // The repository's file too: read, written, read again gives the same value.
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fleet-config/fleet.toml");
        let c = FleetConfig::load(&repo).expect("fleet.toml");
        let text = c.to_toml_string().expect("serialise");
        assert_eq!(
            FleetConfig::from_toml_str(&text, base, base).expect(&text),
            c
        );
    }

    #[test]
    fn refuses_typos_and_duplicates() {
        let base = Path::new("/x");
        let ok = "[keys]\ndir='k'\n[zenoh]\nrouter='tls/127.0.0.1:1'\ncerts='c'\nrouter_config='r.json5'\n[registry]\nstore='s'\n[telemetry]\nstate_dir='t'\nroutes_dir='r'\n";
        let c = FleetConfig::from_toml_str(ok, base, base).expect("ok");
        assert_eq!(c.registry.store, PathBuf::from("/x/s"));
        assert!(FleetConfig::from_toml_str(
            &format!("{ok}[[drone]]\nid='a'\nroute='r'\nrout='x'\n"),
            base,
            base
        )
        .is_err());
        assert!(FleetConfig::from_toml_str(
            &format!("{ok}[[drone]]\nid='a'\nroute='r'\n[[drone]]\nid='a'\nroute='r'\n"),
            base,
            base
        )
        .is_err());
        // A drone named like a ground service would share its rights.
        let e = FleetConfig::from_toml_str(
            &format!("{ok}[[drone]]\nid='skylane-registry'\nroute='r'\n"),
            base,
            base,
        )
        .expect_err("a drone named like the registry");
        assert!(e.to_string().contains("skylane-registry"), "{e}");
    }
}
