//! The fleet's certificates and the router's configuration, from fleet.toml: which
//! certificates the fleet needs (router, ground services, operators, drones, the
//! dashboard's HTTPS identity), issuing them, writing the router's access control, and
//! checking that a fleet about to start has them all. Used by `skylane certs`, `skylane
//! fleet up` and the demo; the certificate and ACL machinery itself is `skylane-zenoh`'s.

use crate::local;
use skylane_registry::fleet::FleetConfig;
use skylane_zenoh::acl::{router_config_with, AclError, RouterPlacement};
use skylane_zenoh::certs::{CertError, Generations, InitReport, Request, Validity};
use std::path::{Path, PathBuf};

/// The dashboard's HTTPS identity (`skylane-telemetry serve --http-tls DIR/skylane-dashboard`):
/// a TLS server's certificate from the fleet's CA for the router's host names, serverAuth
/// only — it is no Zenoh identity (the router's access control knows no such subject).
pub const DASHBOARD_ID: &str = "skylane-dashboard";

/// Errors issuing or checking the fleet's certificates.
#[derive(Debug, thiserror::Error)]
pub enum CertsError {
    /// The certificate folder is inside a git repository.
    #[error("{} is inside the git repository {}: private keys must not be; choose a folder outside it", dir.display(), repo.display())]
    InsideRepository {
        /// The certificate folder.
        dir: PathBuf,
        /// The repository.
        repo: PathBuf,
    },
    /// Issuing or reading the certificates failed.
    #[error("certificates in {}: {source}", dir.display())]
    Certs {
        /// The certificate folder.
        dir: PathBuf,
        /// Why.
        source: CertError,
    },
    /// An identity fleet.toml does not name.
    #[error("{0} is no identity of the fleet (fleet.toml names the router, the ground services, the operators and the drones)")]
    UnknownIdentity(String),
    /// Generating the router's access control failed.
    #[error("the router's access control: {0}")]
    Acl(#[from] AclError),
    /// Writing the router's configuration failed.
    #[error("writing {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Certificates the fleet needs are missing.
    #[error("no certificate for {} in {}: run `skylane certs init` (it issues what is missing)", ids.join(", "), dir.display())]
    Missing {
        /// The identities without one.
        ids: Vec<String>,
        /// The certificate folder.
        dir: PathBuf,
    },
    /// The router's own settings do not build (key permissions, files).
    #[error("the router's config {}: {reason}", path.display())]
    Router {
        /// fleet.toml's router config.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// The host of a `proto/host:port` endpoint (brackets of an IPv6 address removed).
pub fn endpoint_host(ep: &str) -> Option<String> {
    let addr = ep.split_once('/')?.1;
    let addr = addr.split(['?', '#']).next().unwrap_or(addr);
    let host = match addr.strip_prefix('[') {
        Some(rest) => rest.split(']').next()?,
        None => addr.rsplit_once(':').map_or(addr, |(h, _)| h),
    };
    (!host.is_empty() && host != "0.0.0.0" && host != "::").then(|| host.to_string())
}

/// The names and addresses in the router's certificate: loopback, fleet.toml's router host
/// and `extra`.
pub fn router_hosts(f: &FleetConfig, extra: &[String]) -> Vec<String> {
    let mut v: Vec<String> = ["localhost", "127.0.0.1", "::1"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    v.extend(endpoint_host(&f.zenoh.router));
    v.extend(extra.iter().cloned());
    let mut seen = std::collections::HashSet::new();
    v.retain(|h| seen.insert(h.clone()));
    v
}

/// Issues the fleet's certificates in `dir` (see `skylane certs init`): the CA once, a
/// certificate for every identity that has none, and those of `renew` again.
pub fn init_certs(
    f: &FleetConfig,
    dir: &Path,
    extra_hosts: &[String],
    renew: &[String],
) -> Result<InitReport, CertsError> {
    if let Some(repo) = skylane_registry::signing::enclosing_repository(dir) {
        return Err(CertsError::InsideRepository {
            dir: dir.to_path_buf(),
            repo,
        });
    }
    let ids = f.identities();
    let hosts = router_hosts(f, extra_hosts);
    let mut reqs = vec![Request::router(&ids.router, &hosts)];
    reqs.extend(ids.all().into_iter().skip(1).map(Request::client));
    reqs.push(Request::server(DASHBOARD_ID, &hosts));
    skylane_zenoh::certs::init_renewing(dir, &reqs, Validity::default(), renew).map_err(|source| {
        CertsError::Certs {
            dir: dir.to_path_buf(),
            source,
        }
    })
}

/// The certificate generations of `dir` (none when it has no table).
pub fn generations(dir: &Path) -> Result<Generations, CertsError> {
    Generations::load(dir).map_err(|source| CertsError::Certs {
        dir: dir.to_path_buf(),
        source,
    })
}

/// Writes the router configuration fleet `f` generates for `at` to `path`, following the
/// generations (revocations) of fleet.toml's certificate folder.
pub fn write_router_config(
    f: &FleetConfig,
    at: &RouterPlacement,
    path: &Path,
) -> Result<(), CertsError> {
    write_router_config_for(f, at, &generations(&f.zenoh.certs)?, path)
}

/// [`write_router_config`] with the generations `gens`.
pub fn write_router_config_for(
    f: &FleetConfig,
    at: &RouterPlacement,
    gens: &Generations,
    path: &Path,
) -> Result<(), CertsError> {
    let text = router_config_with(&f.identities(), at, gens)?;
    let write = |p: &Path, r: std::io::Result<()>| {
        r.map_err(|source| CertsError::Write {
            path: p.to_path_buf(),
            source,
        })
    };
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        write(d, std::fs::create_dir_all(d))?;
    }
    write(path, std::fs::write(path, text))
}

/// Checks that the certificates fleet `f` needs are in its certificate folder, and that the
/// router's own settings build from them (key permissions, files) before it starts.
pub fn check_certs(f: &FleetConfig) -> Result<(), CertsError> {
    let dir = &f.zenoh.certs;
    let ids = f.identities();
    let missing: Vec<String> = ids
        .all()
        .into_iter()
        .filter(|id| {
            let t = skylane_zenoh::TlsIdentity::in_folder(dir, id);
            !(t.ca.is_file() && t.cert.is_file() && t.key.is_file())
        })
        .map(str::to_string)
        .collect();
    if !missing.is_empty() {
        return Err(CertsError::Missing {
            ids: missing,
            dir: dir.clone(),
        });
    }
    let router = |reason: String| CertsError::Router {
        path: f.zenoh.router_config.clone(),
        reason,
    };
    skylane_zenoh::router::RouterArgs {
        config: f.zenoh.router_config.clone(),
        listen: vec![local::router_listen(f)],
        certs: Some(dir.clone()),
        identity: f.identities.router.clone(),
        cfg: Vec::new(),
    }
    .settings()
    .map_err(|e| router(e.to_string()))?
    .build()
    .map_err(|e| router(e.to_string()))?;
    Ok(())
}

/// Revokes identity `id` of fleet `f` in the certificate folder `dir` (its next
/// generation is the only one the router admits) and writes the router configuration to
/// `out`. An id fleet.toml does not name is refused.
pub fn revoke(
    f: &FleetConfig,
    dir: &Path,
    id: &str,
    out: &Path,
) -> Result<skylane_zenoh::certs::Revoked, CertsError> {
    if !f.identities().all().contains(&id) {
        return Err(CertsError::UnknownIdentity(id.to_string()));
    }
    let r = skylane_zenoh::certs::revoke(dir, id).map_err(|source| CertsError::Certs {
        dir: dir.to_path_buf(),
        source,
    })?;
    write_router_config_for(f, &RouterPlacement::default(), &generations(dir)?, out)?;
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoint_hosts() {
        assert_eq!(
            endpoint_host("tls/127.0.0.1:7447").as_deref(),
            Some("127.0.0.1")
        );
        assert_eq!(
            endpoint_host("tls/router.example:7447#iface=eth0").as_deref(),
            Some("router.example")
        );
        assert_eq!(endpoint_host("tls/[::1]:7447").as_deref(), Some("::1"));
        assert_eq!(endpoint_host("tls/0.0.0.0:7447"), None);
    }

    #[test]
    fn certificates_are_refused_inside_a_repository() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let f = FleetConfig::load(&root.join("fleet-config/fleet.toml")).expect("fleet.toml");
        let err = init_certs(&f, &root.join("target/certs-here"), &[], &[]);
        assert!(
            matches!(err, Err(CertsError::InsideRepository { .. })),
            "{err:?}"
        );
    }

    #[test]
    fn the_shipped_router_config_is_what_the_shipped_fleet_file_generates() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let f = FleetConfig::load(&root.join("fleet-config/fleet.toml")).expect("fleet.toml");
        let shipped = root.join("deploy/zenohd/router.json5");
        assert_eq!(
            f.zenoh.router_config.canonicalize().expect("router_config"),
            shipped.canonicalize().expect("shipped")
        );
        let generated =
            skylane_zenoh::acl::router_config(&f.identities(), &RouterPlacement::default())
                .expect("generate");
        let on_disk = std::fs::read_to_string(&shipped).expect("router.json5");
        assert!(
            on_disk == generated,
            "deploy/zenohd/router.json5 is not what fleet-config/fleet.toml generates: run `skylane certs router-config --out deploy/zenohd/router.json5`"
        );
        for d in &f.drones {
            assert!(
                on_disk.contains(&format!("\"{}\"", skylane_core::keys::telemetry(&d.id))),
                "{} has its own rule",
                d.id
            );
        }
    }

    #[test]
    fn only_an_identity_of_the_fleet_is_revoked() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let f = FleetConfig::load(&root.join("fleet-config/fleet.toml")).expect("fleet.toml");
        let tmp = tempfile::tempdir().expect("tmp");
        let out = tmp.path().join("router.json5");
        let e = revoke(&f, tmp.path(), "stranger", &out).expect_err("no such identity");
        assert!(matches!(e, CertsError::UnknownIdentity(_)), "{e}");
        assert!(!out.exists(), "nothing written for a refused revocation");
    }
}
