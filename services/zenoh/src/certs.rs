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
//! ## Revocation: a generation in the common name
//!
//! Zenoh's TLS links (1.x) read no revocation list, but its access control names subjects by
//! certificate common name. So every identity has a **generation** (`DIR/generations.json`,
//! 0 when absent) and its certificate's common name carries it: `drone-2` at generation 0,
//! `drone-2.g3` at generation 3 ([`Generations::common_name`]; `.` is not in an identity,
//! so no identity's name is another's common name). The router's access control lists only
//! the current generation's common name ([`crate::acl::router_config_with`]). [`revoke`]
//! (`skylane certs revoke ID`) and a renewal (`certs init --renew ID`) raise the generation:
//! the old certificate still completes a TLS handshake with the fleet's CA, but the router
//! knows no subject of its name, and its default-deny policy drops every message of it —
//! it can neither put telemetry nor read a manifest. A running `skylane router` reloads the
//! regenerated configuration within [`crate::defaults::REVOCATION_WITHIN`].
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
/// The certificate generation of every identity ([`Generations`]), in the certificate
/// folder.
pub const GENERATIONS_FILE: &str = "generations.json";

/// Each identity's certificate generation: raised by a revocation or a renewal, carried in
/// the certificate's common name, and the only one the router's access control knows.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct Generations(pub std::collections::BTreeMap<String, u32>);

impl Generations {
    /// The generation of `id` (0 if never raised).
    pub fn of(&self, id: &str) -> u32 {
        self.0.get(id).copied().unwrap_or(0)
    }

    /// The common name of `id`'s current certificate: `id` at generation 0, `id.gN` after.
    pub fn common_name(&self, id: &str) -> String {
        match self.of(id) {
            0 => id.to_string(),
            n => format!("{id}.g{n}"),
        }
    }

    /// Raises `id`'s generation; returns the new one.
    pub fn raise(&mut self, id: &str) -> u32 {
        let g = self.0.entry(id.to_string()).or_insert(0);
        *g = g.saturating_add(1);
        *g
    }

    /// The generations of the certificate folder `dir` (none yet: all 0). A file that does
    /// not parse is an error, never an empty table: that would admit revoked certificates
    /// again.
    pub fn load(dir: &Path) -> Result<Self, CertError> {
        let p = dir.join(GENERATIONS_FILE);
        match std::fs::read_to_string(&p) {
            Ok(t) => serde_json::from_str(&t).map_err(|e| CertError::Crypto {
                path: p.clone(),
                message: format!("not a generations table ({e}); restore it from a backup: without it revoked certificates would be valid again"),
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Self::default()),
            Err(e) => Err(CertError::Io { path: p, source: e }),
        }
    }

    /// Writes the table to `dir` (atomically).
    pub fn save(&self, dir: &Path) -> Result<(), CertError> {
        let p = dir.join(GENERATIONS_FILE);
        let text = serde_json::to_string_pretty(self).map_err(|e| CertError::Crypto {
            path: p.clone(),
            message: e.to_string(),
        })?;
        write_file(&p, text.as_bytes(), 0o644)
    }
}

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
    /// A private key or its folder could not be written.
    #[error(transparent)]
    Secret(#[from] crate::secret::SecretError),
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
    /// A TLS server other than the router (the dashboard's HTTPS), reached at these names:
    /// serverAuth only, so it is no client of the router and cannot pose as one.
    Server {
        /// Subject alternative names (DNS names or IP addresses).
        hosts: Vec<String>,
    },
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

    /// A TLS server's certificate for `name` (not the router's), reached at `hosts`.
    pub fn server(name: &str, hosts: &[String]) -> Self {
        Self {
            name: name.to_string(),
            role: Role::Server {
                hosts: hosts.to_vec(),
            },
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
    Ok(crate::secret::private_dir(dir)?)
}

/// Writes a public file (a certificate, the generations table) via a temporary file and a
/// rename, with `mode` (unix); secrets go through [`crate::secret::write_private`].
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
    crate::secret::write_private(&key_path, key.serialize_pem().as_bytes())?;
    write_file(&cert_path, cert.pem().as_bytes(), 0o644)?;
    Ok((cert.pem(), key, true))
}

/// Whether the certificate at `path` is `name`'s (common name `cn`, its current generation)
/// and was signed by the CA in `ca_pem`.
fn check_existing(path: &Path, name: &str, want_cn: &str, ca_pem: &str) -> Result<(), CertError> {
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
    if cn != want_cn {
        return Err(foreign(format!(
            "its common name is {cn:?}, not {want_cn:?} (a revoked generation, or another identity's)"
        )));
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
    // A renewal makes the old certificate useless: its generation is passed. Saved before
    // anything is issued, so a failure half-way never leaves a new certificate at an old
    // generation.
    let mut gens = Generations::load(dir)?;
    let renewing: Vec<&Request> = requests
        .iter()
        .filter(|r| renew.contains(&r.name))
        .collect();
    if !renewing.is_empty() {
        for r in &renewing {
            gens.raise(&r.name);
        }
        gens.save(dir)?;
    }
    let issuer = Issuer::from_ca_cert_pem(&ca_pem, &ca_key).map_err(crypto(&ca_path))?;
    let mut issued = Vec::new();
    for r in requests {
        let idir = dir.join(&r.name);
        let cert_path = idir.join(CERT_FILE);
        let key_path = idir.join(KEY_FILE);
        let cn = gens.common_name(&r.name);
        if cert_path.is_file() && key_path.is_file() && !renew.contains(&r.name) {
            check_private_key(&key_path)?;
            check_existing(&cert_path, &r.name, &cn, &ca_pem)?;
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
            Role::Router { hosts } | Role::Server { hosts } => hosts.clone(),
            Role::Client => Vec::new(),
        };
        let mut p = CertificateParams::new(hosts).map_err(crypto(&cert_path))?;
        p.distinguished_name = dn(&cn);
        p.is_ca = IsCa::ExplicitNoCa;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = match r.role {
            Role::Router { .. } => vec![
                ExtendedKeyUsagePurpose::ServerAuth,
                ExtendedKeyUsagePurpose::ClientAuth,
            ],
            Role::Client => vec![ExtendedKeyUsagePurpose::ClientAuth],
            Role::Server { .. } => vec![ExtendedKeyUsagePurpose::ServerAuth],
        };
        p.use_authority_key_identifier_extension = true;
        (p.not_before, p.not_after) = window(validity.cert_days);
        let cert = p.signed_by(&key, &issuer).map_err(crypto(&cert_path))?;
        crate::secret::write_private(&key_path, key.serialize_pem().as_bytes())?;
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

/// What [`revoke`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Revoked {
    /// The identity.
    pub name: String,
    /// Its generation now (the revoked certificate had the one before).
    pub generation: u32,
    /// The common name the router admits from now on (no certificate has it until the next
    /// `certs init`).
    pub common_name: String,
}

/// Revokes `name`'s certificate in the folder `dir`: raises its generation (so the router's
/// regenerated access control no longer knows the old common name) and removes its
/// certificate and key from the folder, so that they are not copied out again; the next
/// [`init`] issues a certificate of the new generation. `name` must have a certificate here
/// or a generation already (a typo is refused, not recorded).
pub fn revoke(dir: &Path, name: &str) -> Result<Revoked, CertError> {
    if !valid_name(name) || name == CA_KEY_DIR {
        return Err(CertError::BadName(name.to_string()));
    }
    let idir = dir.join(name);
    let mut gens = Generations::load(dir)?;
    if !idir.join(CERT_FILE).is_file() && gens.of(name) == 0 {
        return Err(CertError::Io {
            path: idir.join(CERT_FILE),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("{name} has no certificate in this folder to revoke"),
            ),
        });
    }
    let generation = gens.raise(name);
    gens.save(dir)?;
    for f in [CERT_FILE, KEY_FILE] {
        let p = idir.join(f);
        match std::fs::remove_file(&p) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(CertError::Io { path: p, source: e }),
        }
    }
    Ok(Revoked {
        name: name.to_string(),
        generation,
        common_name: gens.common_name(name),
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
        // Renewing it issues a new one from this CA, of the next generation.
        init_renewing(&dir, &more, Validity::default(), &["drone-1".into()]).expect("renew");
        init(&dir, &more, Validity::default()).expect("consistent again");
        assert_eq!(
            common_name(&dir.join("drone-1").join(CERT_FILE)).expect("cn"),
            "drone-1.g1"
        );
        // Revoking drone-2: its files go, its generation rises; init issues generation 2's.
        let old2 = dir.join("drone-2").join(CERT_FILE);
        let kept = tmp.path().join("drone-2-old.pem");
        std::fs::copy(&old2, &kept).expect("keep a copy, as a stolen drone would");
        let r = revoke(&dir, "drone-2").expect("revoke");
        assert_eq!((r.generation, r.common_name.as_str()), (1, "drone-2.g1"));
        assert!(!old2.exists() && !dir.join("drone-2").join(KEY_FILE).exists());
        assert_eq!(Generations::load(&dir).expect("gens").of("drone-2"), 1);
        init(&dir, &more, Validity::default()).expect("reissue");
        assert_eq!(common_name(&old2).expect("cn"), "drone-2.g1");
        // The old certificate, put back, is refused as of a revoked generation.
        std::fs::copy(&kept, &old2).expect("put back");
        let e = init(&dir, &more, Validity::default()).expect_err("old generation");
        assert!(e.to_string().contains("revoked generation"), "{e}");
        assert!(matches!(revoke(&dir, "nobody"), Err(CertError::Io { .. })));
        // A corrupt table is an error, not a reset.
        std::fs::write(dir.join(GENERATIONS_FILE), "{not json").expect("corrupt");
        assert!(Generations::load(&dir).is_err());
        assert!(matches!(
            init(&dir, &[Request::client("Drone 1")], Validity::default()),
            Err(CertError::BadName(_))
        ));
    }
}
