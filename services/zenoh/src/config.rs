//! The one builder of every skylane process's Zenoh configuration.
//!
//! A process's settings come from (later wins):
//! 1. a json5 Zenoh config file (`--zenoh-config FILE`; `fleet.toml` names one per role:
//!    mode, retries, TLS), else Zenoh's defaults with multicast scouting off and no listener;
//! 2. `--mode` (else the file's mode, else `peer`, Zenoh's own default);
//! 3. `--connect` / `--listen` endpoints (when given, they replace the file's);
//! 4. `--certs DIR` (a folder made by `skylane certs init`) with `--identity NAME`: the
//!    process trusts `DIR/ca.pem` and presents `DIR/NAME/cert.pem` over mutual TLS, on the
//!    links it opens and on those it accepts;
//! 5. raw `KEY:VALUE` overrides (as `zenohd --cfg`).
//!
//! Then the result is checked before Zenoh sees it: every private key it names must be a
//! file readable by its owner only, in a folder open to no one else (a key others can read
//! is refused with the `chmod` that fixes it), every certificate must exist, and a `tls/`
//! endpoint without the certificates it needs is refused with what is missing — instead of
//! a link that silently never comes up.

use crate::defaults::{CONNECT_RETRY_INIT, CONNECT_RETRY_MAX};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Errors building a Zenoh configuration.
#[derive(Debug, thiserror::Error)]
pub enum ZenohConfigError {
    /// The config file could not be read or parsed.
    #[error("zenoh config {path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// Zenoh's message.
        message: String,
    },
    /// A setting was refused.
    #[error("zenoh config setting {key}: {message}")]
    Setting {
        /// The setting's path, e.g. `connect/endpoints`.
        key: String,
        /// Zenoh's message.
        message: String,
    },
    /// A `KEY:VALUE` override without the colon.
    #[error(
        "zenoh config override {0:?}: write KEY:VALUE, e.g. 'transport/link/tls/enable_mtls:true'"
    )]
    Override(String),
    /// A certificate or key file named by the config is missing or unreadable.
    #[error("{field} {path}: {message}")]
    TlsFile {
        /// The config field naming it, e.g. `transport/link/tls/connect_certificate`.
        field: String,
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A private key others may read.
    #[error("private key {path} is open to others (mode {mode:03o}): run `chmod 600 {path}`")]
    KeyPermissions {
        /// The key file.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// A private key in a folder others may read or write.
    #[error(
        "private key folder {path} is open to others (mode {mode:03o}): run `chmod 700 {path}`"
    )]
    FolderPermissions {
        /// The folder.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// A `tls/` endpoint without the certificates it needs.
    #[error("{endpoint}: a tls/ endpoint needs {missing} (give --certs DIR, or set transport/link/tls in the config file)")]
    TlsMissing {
        /// The endpoint.
        endpoint: String,
        /// The missing setting.
        missing: String,
    },
}

/// A Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Connects to a router (or a peer) and talks only through it.
    Client,
    /// Talks to every peer it is connected to; listens if given endpoints.
    Peer,
    /// Routes for clients and peers (the fleet's router).
    Router,
}

impl Mode {
    /// Zenoh's name of the mode.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Client => "client",
            Mode::Peer => "peer",
            Mode::Router => "router",
        }
    }
}

/// The certificate a process presents and the CA it trusts (PEM files).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsIdentity {
    /// The fleet's CA certificate.
    pub ca: PathBuf,
    /// This process's certificate (its common name is its identity in the ACL).
    pub cert: PathBuf,
    /// Its private key.
    pub key: PathBuf,
}

impl TlsIdentity {
    /// The files of `identity` in a certificate folder made by `skylane certs init`.
    pub fn in_folder(dir: &Path, identity: &str) -> Self {
        Self {
            ca: dir.join(crate::certs::CA_CERT_FILE),
            cert: dir.join(identity).join(crate::certs::CERT_FILE),
            key: dir.join(identity).join(crate::certs::KEY_FILE),
        }
    }
}

/// The Zenoh flags every skylane process takes.
#[derive(Debug, Clone, Default, PartialEq, Eq, clap::Args)]
pub struct ZenohArgs {
    /// A json5 Zenoh config to start from (mode, endpoints, TLS); fleet.toml names one per
    /// role (fleet-config/zenoh/).
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh mode (default: the config file's, else peer).
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Zenoh endpoint to connect to, e.g. tls/10.0.0.1:7447 (repeatable; replaces the
    /// config file's).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh endpoint to listen on (repeatable; replaces the config file's).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// The fleet's certificate folder (`skylane certs init`): trust its ca.pem and present
    /// the certificate of --identity over mutual TLS.
    #[arg(long, value_name = "DIR")]
    pub certs: Option<PathBuf>,
    /// Which certificate of --certs to present (its common name is this process's identity
    /// in the router's access control; default: the process's own, e.g. the drone id).
    #[arg(long, value_name = "NAME")]
    pub identity: Option<String>,
}

impl ZenohArgs {
    /// The settings these flags ask for; `default_identity` is the certificate presented
    /// when `--certs` is given without `--identity`.
    pub fn settings(&self, default_identity: &str) -> ZenohSettings {
        ZenohSettings {
            file: self.zenoh_config.clone(),
            mode: self.mode,
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            tls: self.certs.as_ref().map(|d| {
                TlsIdentity::in_folder(d, self.identity.as_deref().unwrap_or(default_identity))
            }),
            overrides: Vec::new(),
        }
    }

    /// The same flags as arguments, to hand to a child process.
    pub fn to_args(&self) -> Vec<std::ffi::OsString> {
        let mut v: Vec<std::ffi::OsString> = Vec::new();
        if let Some(f) = &self.zenoh_config {
            v.push("--zenoh-config".into());
            v.push(f.into());
        }
        if let Some(m) = self.mode {
            v.push("--mode".into());
            v.push(m.as_str().into());
        }
        for c in &self.connect {
            v.push("--connect".into());
            v.push(c.into());
        }
        for l in &self.listen {
            v.push("--listen".into());
            v.push(l.into());
        }
        if let Some(d) = &self.certs {
            v.push("--certs".into());
            v.push(d.into());
        }
        if let Some(i) = &self.identity {
            v.push("--identity".into());
            v.push(i.into());
        }
        v
    }
}

/// Everything that decides a session's Zenoh configuration (see the module docs for the
/// order in which they apply).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ZenohSettings {
    /// json5 config file to start from.
    pub file: Option<PathBuf>,
    /// Mode override.
    pub mode: Option<Mode>,
    /// Endpoints to connect to (replace the file's when not empty).
    pub connect: Vec<String>,
    /// Endpoints to listen on (replace the file's when not empty).
    pub listen: Vec<String>,
    /// Mutual TLS with these files.
    pub tls: Option<TlsIdentity>,
    /// Raw `(key, json5 value)` overrides, applied last.
    pub overrides: Vec<(String, String)>,
}

fn set(cfg: &mut zenoh::Config, key: &str, value: &str) -> Result<(), ZenohConfigError> {
    cfg.insert_json5(key, value)
        .map_err(|e| ZenohConfigError::Setting {
            key: key.into(),
            message: e.to_string(),
        })
}

fn json_str(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}

fn json_list(v: &[String]) -> String {
    serde_json::Value::Array(v.iter().cloned().map(serde_json::Value::String).collect()).to_string()
}

/// Reads a setting back as JSON (`Null` when unset or unknown).
fn get(cfg: &zenoh::Config, key: &str) -> serde_json::Value {
    cfg.get_json(key)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::Value::Null)
}

/// Every string in a JSON value (endpoint lists may be per-mode objects or nested groups).
fn strings(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::String(s) => out.push(s.clone()),
        serde_json::Value::Array(a) => a.iter().for_each(|x| strings(x, out)),
        serde_json::Value::Object(o) => o.values().for_each(|x| strings(x, out)),
        _ => {}
    }
}

/// Parses `KEY:VALUE` (the value a json5 literal), as `zenohd --cfg` does.
pub fn parse_override(s: &str) -> Result<(String, String), ZenohConfigError> {
    match s.split_once(':') {
        Some((k, v)) if !k.is_empty() && !v.is_empty() => Ok((k.to_string(), v.to_string())),
        _ => Err(ZenohConfigError::Override(s.to_string())),
    }
}

impl ZenohSettings {
    /// Settings that connect to `endpoints` with defaults otherwise (a peer).
    pub fn connecting_to(endpoints: &[String]) -> Self {
        Self {
            connect: endpoints.to_vec(),
            ..Self::default()
        }
    }

    /// Builds the Zenoh configuration and checks its TLS files.
    pub fn build(&self) -> Result<zenoh::Config, ZenohConfigError> {
        let mut cfg = match &self.file {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| ZenohConfigError::File {
                path: p.clone(),
                message: e.to_string(),
            })?,
            None => {
                let mut c = zenoh::Config::default();
                // Zenoh's default peer listens on every interface and scouts by multicast:
                // skylane listens only where asked and finds no one it was not told of.
                set(&mut c, "listen/endpoints", "[]")?;
                set(&mut c, "scouting/multicast/enabled", "false")?;
                set(
                    &mut c,
                    "connect/retry",
                    &format!(
                        "{{\"period_init_ms\": {}, \"period_max_ms\": {}, \"period_increase_factor\": 2.0}}",
                        CONNECT_RETRY_INIT.as_millis(),
                        CONNECT_RETRY_MAX.as_millis()
                    ),
                )?;
                // A peer keeps retrying its endpoints in the background for ever and never
                // fails to open because the other side is not up yet.
                set(&mut c, "connect/exit_on_failure", "false")?;
                c
            }
        };
        if let Some(m) = self.mode {
            set(&mut cfg, "mode", &json_str(m.as_str()))?;
        } else if self.file.is_none() {
            set(&mut cfg, "mode", &json_str(Mode::Peer.as_str()))?;
        }
        if !self.connect.is_empty() {
            set(&mut cfg, "connect/endpoints", &json_list(&self.connect))?;
        }
        if !self.listen.is_empty() {
            set(&mut cfg, "listen/endpoints", &json_list(&self.listen))?;
        }
        if let Some(t) = &self.tls {
            let path = |p: &Path| json_str(&p.display().to_string());
            set(
                &mut cfg,
                "transport/link/tls/root_ca_certificate",
                &path(&t.ca),
            )?;
            set(
                &mut cfg,
                "transport/link/tls/connect_certificate",
                &path(&t.cert),
            )?;
            set(
                &mut cfg,
                "transport/link/tls/connect_private_key",
                &path(&t.key),
            )?;
            set(
                &mut cfg,
                "transport/link/tls/listen_certificate",
                &path(&t.cert),
            )?;
            set(
                &mut cfg,
                "transport/link/tls/listen_private_key",
                &path(&t.key),
            )?;
            set(&mut cfg, "transport/link/tls/enable_mtls", "true")?;
        }
        for (k, v) in &self.overrides {
            set(&mut cfg, k, v)?;
        }
        check_tls(&cfg)?;
        Ok(cfg)
    }
}

/// A TLS file setting of `cfg` (`None` when unset).
fn tls_file(cfg: &zenoh::Config, field: &str) -> Option<PathBuf> {
    match get(cfg, &format!("transport/link/tls/{field}")) {
        serde_json::Value::String(s) => Some(PathBuf::from(s)),
        _ => None,
    }
}

/// Checks the TLS side of a built configuration: key permissions, files present, and that
/// `tls/` endpoints have what they need.
pub fn check_tls(cfg: &zenoh::Config) -> Result<(), ZenohConfigError> {
    let field = |f: &str| format!("transport/link/tls/{f}");
    for f in ["connect_private_key", "listen_private_key"] {
        if let Some(p) = tls_file(cfg, f) {
            check_private_key(&p).map_err(|e| match e {
                ZenohConfigError::TlsFile { path, message, .. } => ZenohConfigError::TlsFile {
                    field: field(f),
                    path,
                    message,
                },
                other => other,
            })?;
        }
    }
    for f in [
        "root_ca_certificate",
        "connect_certificate",
        "listen_certificate",
    ] {
        if let Some(p) = tls_file(cfg, f) {
            if let Err(e) = std::fs::File::open(&p) {
                return Err(ZenohConfigError::TlsFile {
                    field: field(f),
                    path: p,
                    message: e.to_string(),
                });
            }
        }
    }
    let mtls = get(cfg, "transport/link/tls/enable_mtls") == serde_json::Value::Bool(true);
    let mut connect = Vec::new();
    strings(&get(cfg, "connect/endpoints"), &mut connect);
    let mut listen = Vec::new();
    strings(&get(cfg, "listen/endpoints"), &mut listen);
    let need = |endpoint: &str, f: &str| -> Result<(), ZenohConfigError> {
        if tls_file(cfg, f).is_none() {
            return Err(ZenohConfigError::TlsMissing {
                endpoint: endpoint.to_string(),
                missing: field(f),
            });
        }
        Ok(())
    };
    for ep in connect.iter().filter(|e| e.starts_with("tls/")) {
        need(ep, "root_ca_certificate")?;
        if mtls {
            need(ep, "connect_certificate")?;
            need(ep, "connect_private_key")?;
        }
    }
    for ep in listen.iter().filter(|e| e.starts_with("tls/")) {
        need(ep, "listen_certificate")?;
        need(ep, "listen_private_key")?;
        if mtls {
            need(ep, "root_ca_certificate")?;
        }
    }
    Ok(())
}

/// Checks that `path` is a private key file only its owner can read, in a folder open to
/// no one else (what `skylane certs init` writes: 0600 in 0700).
pub fn check_private_key(path: &Path) -> Result<(), ZenohConfigError> {
    use crate::secret::SecretError;
    let tls_file = |message: String| ZenohConfigError::TlsFile {
        field: "private key".into(),
        path: path.to_path_buf(),
        message,
    };
    crate::secret::check_private(path).map_err(|e| match e {
        SecretError::Io { source, .. } => tls_file(source.to_string()),
        SecretError::NotAFile { .. } => tls_file("not a file".into()),
        SecretError::OpenFile { path, mode } => ZenohConfigError::KeyPermissions { path, mode },
        SecretError::OpenFolder { path, mode } => {
            ZenohConfigError::FolderPermissions { path, mode }
        }
    })
}

/// Waits until `session` has at least `n` Zenoh peers or routers connected, or `timeout`
/// passes; true when reached. (A peer connects in the background: a query sent before the
/// link is up finds no one.)
pub async fn wait_for_peers(session: &zenoh::Session, n: usize, timeout: Duration) -> bool {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let peers =
            session.info().peers_zid().await.count() + session.info().routers_zid().await.count();
        if peers >= n {
            return true;
        }
        if tokio::time::Instant::now() >= deadline {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mode_of(c: &zenoh::Config) -> String {
        c.get_json("mode").expect("mode")
    }

    #[test]
    fn defaults_are_a_quiet_peer_and_flags_override_the_file() {
        let c = ZenohSettings::connecting_to(&["tcp/127.0.0.1:1".into()])
            .build()
            .expect("build");
        assert_eq!(mode_of(&c), "\"peer\"");
        assert_eq!(get(&c, "listen/endpoints"), serde_json::json!([]));
        assert_eq!(
            get(&c, "scouting/multicast/enabled"),
            serde_json::json!(false)
        );
        let tmp = tempfile::tempdir().expect("tmp");
        let f = tmp.path().join("c.json5");
        std::fs::write(
            &f,
            "{ mode: 'client', connect: { endpoints: ['tcp/127.0.0.1:9'] } }",
        )
        .expect("write");
        let from_file = ZenohSettings {
            file: Some(f.clone()),
            ..Default::default()
        }
        .build()
        .expect("file");
        assert_eq!(mode_of(&from_file), "\"client\"");
        let overridden = ZenohSettings {
            file: Some(f),
            mode: Some(Mode::Peer),
            connect: vec!["tcp/127.0.0.1:2".into()],
            ..Default::default()
        }
        .build()
        .expect("override");
        assert_eq!(mode_of(&overridden), "\"peer\"");
        assert_eq!(
            get(&overridden, "connect/endpoints"),
            serde_json::json!(["tcp/127.0.0.1:2"])
        );
    }

    #[test]
    fn a_typo_in_a_file_or_an_override_names_the_problem() {
        let tmp = tempfile::tempdir().expect("tmp");
        let f = tmp.path().join("bad.json5");
        std::fs::write(&f, "{ mdoe: 'client' }").expect("write");
        let e = ZenohSettings {
            file: Some(f.clone()),
            ..Default::default()
        }
        .build()
        .expect_err("typo refused");
        assert!(e.to_string().contains("bad.json5"), "{e}");
        assert!(matches!(
            parse_override("transport/link/tls/enable_mtls"),
            Err(ZenohConfigError::Override(_))
        ));
        assert_eq!(
            parse_override("mode:\"router\"").expect("ok"),
            ("mode".to_string(), "\"router\"".to_string())
        );
    }

    #[cfg(unix)]
    #[test]
    fn keys_others_can_read_are_refused_and_tls_endpoints_need_certificates() {
        use std::os::unix::fs::PermissionsExt;
        let tmp = tempfile::tempdir().expect("tmp");
        let dir = tmp.path().join("certs");
        crate::certs::init(
            &dir,
            &[crate::certs::Request::client("drone-1")],
            crate::certs::Validity::default(),
        )
        .expect("certs");
        let tls = TlsIdentity::in_folder(&dir, "drone-1");
        let s = ZenohSettings {
            connect: vec!["tls/127.0.0.1:7447".into()],
            tls: Some(tls.clone()),
            ..Default::default()
        };
        s.build().expect("0600 key in a 0700 folder");
        std::fs::set_permissions(&tls.key, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let e = s.build().expect_err("world-readable key");
        assert!(
            matches!(e, ZenohConfigError::KeyPermissions { mode: 0o644, .. }),
            "{e}"
        );
        assert!(e.to_string().contains("chmod 600"), "{e}");
        std::fs::set_permissions(&tls.key, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        let folder = tls.key.parent().expect("folder");
        std::fs::set_permissions(folder, std::fs::Permissions::from_mode(0o750)).expect("chmod");
        assert!(matches!(
            s.build(),
            Err(ZenohConfigError::FolderPermissions { .. })
        ));
        std::fs::set_permissions(folder, std::fs::Permissions::from_mode(0o700)).expect("chmod");
        // A tls/ endpoint with no certificate at all.
        let e = ZenohSettings::connecting_to(&["tls/127.0.0.1:7447".into()])
            .build()
            .expect_err("no CA");
        assert!(
            matches!(&e, ZenohConfigError::TlsMissing { missing, .. } if missing.ends_with("root_ca_certificate")),
            "{e}"
        );
        // A certificate that is not there.
        let e = ZenohSettings {
            connect: vec!["tls/127.0.0.1:7447".into()],
            tls: Some(TlsIdentity::in_folder(&dir, "drone-9")),
            ..Default::default()
        }
        .build()
        .expect_err("no such identity");
        assert!(e.to_string().contains("drone-9"), "{e}");
    }
}
