//! Helpers of the security tests: a fleet.toml whose processes all go through a router over
//! mutual TLS, its certificates (`skylane certs init`), the shipped router config, the
//! rogue process, and the real `zenohd` where installed.
#![allow(dead_code)]

use skylane_e2e::{repo_root, skylane};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The router configuration the repository ships (generated from fleet-config/fleet.toml).
pub fn shipped_router_config() -> PathBuf {
    repo_root().join("deploy/zenohd/router.json5")
}

/// The repository's Zenoh config of a role (`registry`, `telemetry`, `drone`, `operator`).
pub fn role_config(role: &str) -> PathBuf {
    repo_root().join(format!("fleet-config/zenoh/{role}.json5"))
}

/// A loopback TLS endpoint on a port that was free a moment ago.
pub fn free_tls_endpoint() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    format!("tls/127.0.0.1:{}", l.local_addr().expect("addr").port())
}

/// The shipped fleet's drones (drone-1..3), each on `route` with its cache folder
/// `cache-<id>` under `dir`, as [`SecureFleet::drones`] takes them.
pub fn shipped_drones(dir: &Path, route: &str) -> Vec<(String, String, PathBuf)> {
    ["drone-1", "drone-2", "drone-3"]
        .iter()
        .map(|d| {
            (
                d.to_string(),
                route.to_string(),
                dir.join(format!("cache-{d}")),
            )
        })
        .collect()
}

/// What a secure fleet.toml holds.
pub struct SecureFleet<'a> {
    /// Where every process connects.
    pub router: &'a str,
    /// Certificate folder.
    pub certs: &'a Path,
    /// Router config the fleet names (written by `certs init`).
    pub router_config: &'a Path,
    /// Key folder.
    pub keys: &'a Path,
    /// Registry store.
    pub store: &'a Path,
    /// Telemetry state.
    pub state: &'a Path,
    /// Routes folder.
    pub routes: &'a Path,
    /// (drone id, route, cache folder).
    pub drones: Vec<(String, String, PathBuf)>,
}

impl SecureFleet<'_> {
    /// Writes it to `path`.
    pub fn write(&self, path: &Path) -> PathBuf {
        let q = |p: &Path| format!("{:?}", p.display().to_string());
        let mut t = format!(
            "[keys]\ndir = {}\n[zenoh]\nrouter = \"{}\"\ncerts = {}\nrouter_config = {}\nregistry_config = {}\ntelemetry_config = {}\ndrone_config = {}\noperator_config = {}\n[registry]\nstore = {}\n[telemetry]\nstate_dir = {}\nroutes_dir = {}\n",
            q(self.keys),
            self.router,
            q(self.certs),
            q(self.router_config),
            q(&role_config("registry")),
            q(&role_config("telemetry")),
            q(&role_config("drone")),
            q(&role_config("operator")),
            q(self.store),
            q(self.state),
            q(self.routes),
        );
        for (id, route, cache) in &self.drones {
            t.push_str(&format!(
                "[[drone]]\nid = \"{id}\"\nroute = \"{route}\"\ncache_dir = {}\n",
                q(cache)
            ));
        }
        std::fs::write(path, t).expect("fleet.toml");
        path.to_path_buf()
    }
}

/// `skylane certs init` for `fleet` (extra router hosts), returning its stdout.
pub fn certs_init(fleet: &Path, hosts: &[&str]) -> String {
    certs_init_to(fleet, hosts, None)
}

/// [`certs_init`], writing the router config to `router_config` instead of the fleet's.
pub fn certs_init_to(fleet: &Path, hosts: &[&str], router_config: Option<&Path>) -> String {
    let mut c = skylane();
    c.args(["certs", "init", "--fleet"]).arg(fleet);
    if let Some(r) = router_config {
        c.arg("--router-config").arg(r);
    }
    for h in hosts {
        c.args(["--router-host", h]);
    }
    let o = c.output().expect("certs init");
    assert!(
        o.status.success(),
        "certs init: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The Zenoh flags of identity `id` with the repository's `role` config.
pub fn zenoh_flags(role: &str, router: &str, certs: &Path, id: &str) -> Vec<String> {
    vec![
        "--zenoh-config".into(),
        role_config(role).display().to_string(),
        "--connect".into(),
        router.into(),
        "--certs".into(),
        certs.display().to_string(),
        "--identity".into(),
        id.into(),
    ]
}

/// The rogue binary.
pub fn rogue() -> Command {
    Command::new(env!("CARGO_BIN_EXE_skylane-e2e-rogue"))
}

/// Runs a command to its end and parses its last stdout line as JSON.
pub fn json_of(mut c: Command) -> serde_json::Value {
    let o = c.output().expect("run");
    let out = String::from_utf8_lossy(&o.stdout);
    let line = out
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or("{}");
    serde_json::from_str(line)
        .unwrap_or_else(|e| panic!("{c:?}: {e}: {out}{}", String::from_utf8_lossy(&o.stderr)))
}

/// The real `zenohd`: `$ZENOHD`, else on the PATH.
pub fn zenohd() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ZENOHD").map(PathBuf::from) {
        return p.is_file().then_some(p);
    }
    std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|d| d.join("zenohd"))
            .find(|p| p.is_file())
    })
}

/// The router from the shipped config, as `skylane router` or the real `zenohd`, listening
/// on `listen` with the certificates of `certs`.
pub fn router_command(zenohd: Option<&Path>, listen: &str, certs: &Path) -> Command {
    let config = shipped_router_config();
    match zenohd {
        None => {
            let mut c = skylane();
            c.args(["router", "--config"])
                .arg(&config)
                .args(["--listen", listen, "--certs"])
                .arg(certs)
                .env("SKYLANE_LOG", "warn");
            c
        }
        Some(z) => {
            let mut c = Command::new(z);
            let f = |rel: &str| format!("\"{}\"", certs.join(rel).display());
            c.arg("-c")
                .arg(&config)
                .args(["-l", listen])
                .arg("--cfg")
                .arg(format!(
                    "transport/link/tls/root_ca_certificate:{}",
                    f("ca.pem")
                ))
                .arg("--cfg")
                .arg(format!(
                    "transport/link/tls/listen_certificate:{}",
                    f("skylane-router/cert.pem")
                ))
                .arg("--cfg")
                .arg(format!(
                    "transport/link/tls/listen_private_key:{}",
                    f("skylane-router/key.pem")
                ))
                .env("RUST_LOG", "warn");
            c
        }
    }
}
