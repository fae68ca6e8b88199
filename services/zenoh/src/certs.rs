//! The fleet's certificates: one CA, and one certificate per identity (the router, the
//! ground services, operators, every drone) whose common name is the identity the router's
//! access control knows ([`crate::acl`]).
//!
//! A certificate folder (`skylane certs init DIR`):
//! ```text
//! DIR/                 0700
//!   ca.pem             the fleet CA's certificate: every process trusts it
//!   ca/key.pem         the CA's private key, 0600 in 0700: stays on the machine that issues
//!   <id>/cert.pem      the certificate of <id> (CN = <id>), signed by the CA
//!   <id>/key.pem       its private key, 0600 in 0700: copy <id>/ and ca.pem to that machine
//! ```
//! [`init`] is idempotent: it makes the CA once and issues only the certificates that are
//! missing, so adding a drone is one line in fleet.toml and the same command again. An
//! existing certificate is kept only if it names its identity and verifies against the CA.
//!
//! Keys are ECDSA P-256 (what every TLS stack speaks). The router's certificate is a TLS
//! server's (extended key usage serverAuth, with the host names and addresses clients dial
//! as subject alternative names: drones check them); every other one is a client's
//! (clientAuth only, so a drone's certificate cannot pose as the router).

use crate::config::check_private_key;
use crate::defaults::{CA_VALIDITY_DAYS, CERT_BACKDATE, CERT_VALIDITY_DAYS};
use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose,
};
use std::path::{Path, PathBuf};

/// The CA certificate's file in a certificate folder.
pub const CA_CERT_FILE: &str = "ca.pem";
/// The folder of the CA's private key.
pub const CA_KEY_DIR: &str = "ca";
/// A certificate's file in its identity's folder.
pub const CERT_FILE: &str = "cert.pem";
/// A private key's file in its identity's folder (and in [`CA_KEY_DIR`]).
pub const KEY_FILE: &str = "key.pem";
/// Common name of the fleet's CA.
pub const CA_COMMON_NAME: &str = "skylane fleet CA";

/// Errors making or reading certificates.
#[derive(Debug, thiserror::Error)]
pub enum CertError {
    /// A file or folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A key or certificate could not be made or parsed.
    #[error("{path}: {message}")]
    Crypto {
        /// The file concerned.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A key others may read, or another TLS file problem.
    #[error(transparent)]
    Key(#[from] crate::config::ZenohConfigError),
    /// An identity that cannot name a certificate (and a folder).
    #[error("identity {0:?}: use [a-z0-9_-]+")]
    BadName(String),
    /// An existing certificate that does not belong to this folder's CA or identity.
    #[error("{path}: {message} (move it away, or re-issue it with --renew {name})")]
    Foreign {
        /// The certificate.
        path: PathBuf,
        /// The identity.
        name: String,
        /// What is wrong.
        message: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CertError + '_ {
    move |source| CertError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn crypto(path: &Path) -> impl FnOnce(rcgen::Error) -> CertError + '_ {
    move |e| CertError::Crypto {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// What a certificate is for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Role {
    /// The router: a TLS server reached at these host names and addresses.
    Router {
        /// Subject alternative names (DNS names or IP addresses).
        hosts: Vec<String>,
    },
    /// A client of the router (ground service, operator, drone).
    Client,
}

/// One certificate to have.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Request {
    /// The identity (common name and folder name).
    pub name: String,
    /// What it is for.
    pub role: Role,
}

impl Request {
    /// A client certificate for `name`.
    pub fn client(name: &str) -> Self {
        Self {
            name: name.to_string(),
            role: Role::Client,
        }
    }

    /// The router's certificate for `name`, reached at `hosts`.
    pub fn router(name: &str, hosts: &[String]) -> Self {
        Self {
            name: name.to_string(),
            role: Role::Router {
                hosts: hosts.to_vec(),
            },
        }
    }
}

/// How long new certificates are valid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Validity {
    /// The CA's, days.
    pub ca_days: i64,
    /// Every other certificate's, days.
    pub cert_days: i64,
}

impl Default for Validity {
    fn default() -> Self {
        Self {
            ca_days: CA_VALIDITY_DAYS,
            cert_days: CERT_VALIDITY_DAYS,
        }
    }
}

/// What [`init`] did for one identity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Issued {
    /// The identity.
    pub name: String,
    /// Its folder.
    pub dir: PathBuf,
    /// Issued now (else it was there and kept).
    pub new: bool,
}

/// What [`init`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InitReport {
    /// The CA certificate.
    pub ca: PathBuf,
    /// The CA was made now.
    pub ca_new: bool,
    /// Every identity asked for.
    pub issued: Vec<Issued>,
}

/// Whether `name` can be an identity: `[a-z0-9_-]+` (a common name, a folder, a Zenoh key
/// chunk).
pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
}

/// Creates `dir` (and parents) as a folder only its owner may enter: 0700.
fn private_dir(dir: &Path) -> Result<(), CertError> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
        if !dir.is_dir() {
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o700)
                .create(dir)
                .map_err(io(dir))?;
        }
        // An existing folder (made by hand, or by an umask) is closed too.
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700)).map_err(io(dir))?;
    }
    #[cfg(not(unix))]
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    Ok(())
}

/// Writes `bytes` to `path` via a temporary file and a rename, with `mode` (unix).
fn write_file(path: &Path, bytes: &[u8], mode: u32) -> Result<(), CertError> {
    use std::io::Write;
    let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut o, mode);
    #[cfg(not(unix))]
    let _ = mode;
    let mut f = o.open(&tmp).map_err(io(&tmp))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

fn read(path: &Path) -> Result<String, CertError> {
    std::fs::read_to_string(path).map_err(io(path))
}

fn dn(common_name: &str) -> DistinguishedName {
    let mut d = DistinguishedName::new();
    d.push(DnType::OrganizationName, "skylane");
    d.push(DnType::CommonName, common_name);
    d
}

fn window(days: i64) -> (time::OffsetDateTime, time::OffsetDateTime) {
    let now = time::OffsetDateTime::now_utc();
    let back = time::Duration::seconds(i64::try_from(CERT_BACKDATE.as_secs()).unwrap_or(0));
    (now - back, now + time::Duration::days(days))
}

/// The CA of `dir`: loaded when there, else made. Returns (certificate PEM, key, new).
fn ca(dir: &Path, validity: Validity) -> Result<(String, KeyPair, bool), CertError> {
    let cert_path = dir.join(CA_CERT_FILE);
    let key_dir = dir.join(CA_KEY_DIR);
    let key_path = key_dir.join(KEY_FILE);
    if cert_path.is_file() && key_path.is_file() {
        check_private_key(&key_path)?;
        let key = KeyPair::from_pem(&read(&key_path)?).map_err(crypto(&key_path))?;
        return Ok((read(&cert_path)?, key, false));
    }
    if cert_path.exists() || key_path.exists() {
        return Err(CertError::Crypto {
            path: dir.to_path_buf(),
            message: format!(
                "one of {CA_CERT_FILE} and {CA_KEY_DIR}/{KEY_FILE} is missing: a CA needs both (move the other away to start a new CA)"
            ),
        });
    }
    private_dir(&key_dir)?;
    let key = KeyPair::generate_for(&rcgen::PKCS_ECDSA_P256_SHA256).map_err(crypto(&key_path))?;
    let mut p = CertificateParams::new(Vec::<String>::new()).map_err(crypto(&cert_path))?;
    p.distinguished_name = dn(CA_COMMON_NAME);
    // It signs the fleet's certificates, never another CA's.
    p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    p.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    (p.not_before, p.not_after) = window(validity.ca_days);
    let cert = p.self_signed(&key).map_err(crypto(&cert_path))?;
    write_file(&key_path, key.serialize_pem().as_bytes(), 0o600)?;
    write_file(&cert_path, cert.pem().as_bytes(), 0o644)?;
    Ok((cert.pem(), key, true))
}

/// Whether the certificate at `path` is `name`'s and was signed by the CA in `ca_pem`.
fn check_existing(path: &Path, name: &str, ca_pem: &str) -> Result<(), CertError> {
    let foreign = |m: String| CertError::Foreign {
        path: path.to_path_buf(),
        name: name.to_string(),
        message: m,
    };
    let pem = read(path)?;
    let (_, cert_pem) = x509_parser::pem::parse_x509_pem(pem.as_bytes())
        .map_err(|e| foreign(format!("not a PEM certificate: {e}")))?;
    let cert = cert_pem
        .parse_x509()
        .map_err(|e| foreign(format!("not an X.509 certificate: {e}")))?;
    let cn = cert
        .subject()
        .iter_common_name()
        .next()
        .and_then(|c| c.as_str().ok())
        .unwrap_or_default();
    if cn != name {
        return Err(foreign(format!("its common name is {cn:?}, not {name:?}")));
    }
    let (_, ca_pem) = x509_parser::pem::parse_x509_pem(ca_pem.as_bytes())
        .map_err(|e| foreign(format!("the CA certificate is not PEM: {e}")))?;
    let ca = ca_pem
        .parse_x509()
        .map_err(|e| foreign(format!("the CA certificate does not parse: {e}")))?;
    cert.verify_signature(Some(ca.public_key()))
        .map_err(|_| foreign("it was not signed by this folder's CA".into()))?;
    Ok(())
}

/// Makes the CA of `dir` if needed and a certificate for every request that has none;
/// `renew` names identities to re-issue even if they have one. Private keys are written
/// 0600 in 0700 folders; existing keys are checked the same way.
pub fn init(dir: &Path, requests: &[Request], validity: Validity) -> Result<InitReport, CertError> {
    init_renewing(dir, requests, validity, &[])
}

/// [`init`], re-issuing the certificates of the identities in `renew`.
pub fn init_renewing(
    dir: &Path,
    requests: &[Request],
    validity: Validity,
    renew: &[String],
) -> Result<InitReport, CertError> {
    for r in requests {
        if !valid_name(&r.name) || r.name == CA_KEY_DIR {
            return Err(CertError::BadName(r.name.clone()));
        }
    }
    private_dir(dir)?;
    let (ca_pem, ca_key, ca_new) = ca(dir, validity)?;
    let ca_path = dir.join(CA_CERT_FILE);
    let issuer = Issuer::from_ca_cert_pem(&ca_pem, &ca_key).map_err(crypto(&ca_path))?;
    let mut issued = Vec::new();
    for r in requests {
        let idir = dir.join(&r.name);
        let cert_path = idir.join(CERT_FILE);
        let key_path = idir.join(KEY_FILE);
        if cert_path.is_file() && key_path.is_file() && !renew.contains(&r.name) {
            check_private_key(&key_path)?;
            check_existing(&cert_path, &r.name, &ca_pem)?;
            issued.push(Issued {
                name: r.name.clone(),
                dir: idir,
                new: false,
            });
            continue;
        }
        private_dir(&idir)?;
        let key =
            KeyPair::generate_for(&rcgen::PKCS_ECDSA_P256_SHA256).map_err(crypto(&key_path))?;
        let hosts = match &r.role {
            Role::Router { hosts } => hosts.clone(),
            Role::Client => Vec::new(),
        };
        let mut p = CertificateParams::new(hosts).map_err(crypto(&cert_path))?;
        p.distinguished_name = dn(&r.name);
        p.is_ca = IsCa::ExplicitNoCa;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = match r.role {
            Role::Router { .. } => vec![
                ExtendedKeyUsagePurpose::ServerAuth,
                ExtendedKeyUsagePurpose::ClientAuth,
            ],
            Role::Client => vec![ExtendedKeyUsagePurpose::ClientAuth],
        };
        p.use_authority_key_identifier_extension = true;
        (p.not_before, p.not_after) = window(validity.cert_days);
        let cert = p.signed_by(&key, &issuer).map_err(crypto(&cert_path))?;
        write_file(&key_path, key.serialize_pem().as_bytes(), 0o600)?;
        write_file(&cert_path, cert.pem().as_bytes(), 0o644)?;
        issued.push(Issued {
            name: r.name.clone(),
            dir: idir,
            new: true,
        });
    }
    Ok(InitReport {
        ca: ca_path,
        ca_new,
        issued,
    })
}

/// The common name of the certificate at `path`.
pub fn common_name(path: &Path) -> Result<String, CertError> {
    let pem = read(path)?;
    let bad = |m: String| CertError::Crypto {
        path: path.to_path_buf(),
        message: m,
    };
    let (_, p) =
        x509_parser::pem::parse_x509_pem(pem.as_bytes()).map_err(|e| bad(e.to_string()))?;
    let cert = p.parse_x509().map_err(|e| bad(e.to_string()))?;
    let cn = cert
        .subject()
        .iter_common_name()
        .next()
        .and_then(|c| c.as_str().ok())
        .map(str::to_string);
    cn.ok_or_else(|| bad("no common name".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_makes_a_ca_and_certificates_once_and_adds_only_what_is_missing() {
        let tmp = tempfile::tempdir().expect("tmp");
        let dir = tmp.path().join("certs");
        let reqs = vec![
            Request::router("skylane-router", &["localhost".into(), "127.0.0.1".into()]),
            Request::client("drone-1"),
        ];
        let r = init(&dir, &reqs, Validity::default()).expect("init");
        assert!(r.ca_new && r.issued.iter().all(|i| i.new));
        assert_eq!(
            common_name(&dir.join("drone-1").join(CERT_FILE)).expect("cn"),
            "drone-1"
        );
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = |p: &Path| std::fs::metadata(p).expect("meta").permissions().mode() & 0o777;
            assert_eq!(mode(&dir), 0o700);
            assert_eq!(mode(&dir.join("drone-1")), 0o700);
            assert_eq!(mode(&dir.join("drone-1").join(KEY_FILE)), 0o600);
            assert_eq!(mode(&dir.join(CA_KEY_DIR).join(KEY_FILE)), 0o600);
        }
        let before = std::fs::read(dir.join("drone-1").join(CERT_FILE)).expect("cert");
        // Again with one more drone: the CA and drone-1 stay, drone-2 is new.
        let mut more = reqs.clone();
        more.push(Request::client("drone-2"));
        let r = init(&dir, &more, Validity::default()).expect("again");
        assert!(!r.ca_new);
        let new: Vec<&str> = r
            .issued
            .iter()
            .filter(|i| i.new)
            .map(|i| i.name.as_str())
            .collect();
        assert_eq!(new, ["drone-2"]);
        assert_eq!(
            std::fs::read(dir.join("drone-1").join(CERT_FILE)).expect("cert"),
            before
        );
        // A certificate of another CA under drone-1's name is refused, not kept.
        let other = tmp.path().join("other");
        init(&other, &[Request::client("drone-1")], Validity::default()).expect("other CA");
        std::fs::copy(
            other.join("drone-1").join(CERT_FILE),
            dir.join("drone-1").join(CERT_FILE),
        )
        .expect("copy");
        let e = init(&dir, &more, Validity::default()).expect_err("foreign certificate");
        assert!(
            e.to_string().contains("not signed by this folder's CA"),
            "{e}"
        );
        // Renewing it issues a new one from this CA.
        init_renewing(&dir, &more, Validity::default(), &["drone-1".into()]).expect("renew");
        init(&dir, &more, Validity::default()).expect("consistent again");
        assert!(matches!(
            init(&dir, &[Request::client("Drone 1")], Validity::default()),
            Err(CertError::BadName(_))
        ));
    }
}
