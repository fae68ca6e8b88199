//! The router's configuration, generated from the fleet's identities: mutual TLS only, and
//! access control that denies everything not allowed here.
//!
//! Zenoh's access control (1.x) checks every message a router receives from a session
//! (`ingress`) and every message it would send to one (`egress`), by the *subjects* the
//! session matches — here the common name of the certificate it presented — against
//! *rules* (message kinds × key expressions that must include the message's key). A
//! session allowed nothing is allowed nothing: `default_permission: "deny"`.
//!
//! What each identity may do ([`rules`] is the whole list):
//! - **drone-N** puts only `skylane/telemetry/drone-N` and `skylane/thumbnail/drone-N` and
//!   holds only the liveliness token `skylane/alive/drone/drone-N`; it subscribes to and
//!   queries what the registry serves ([`REGISTRY_SERVES`]: manifests, artifact chunks) and
//!   receives its announcements and replies; it sees that a subscriber takes telemetry
//!   (without which its publisher would buffer for ever), listens for and receives only
//!   requests to put its own telemetry again (`skylane/resend/telemetry/drone-N`), and asks
//!   only about its own flights what the ground lacks (`skylane/receipt/telemetry/drone-N`),
//!   and uploads flight logs only under its own id (`skylane/upload/flight/drone-N/**`,
//!   [`crate::upload`]);
//! - the **registry** alone puts manifests and answers what [`REGISTRY_SERVES`] names and the
//!   rescan control;
//! - the **telemetry** service alone subscribes to telemetry, thumbnails and drones'
//!   liveliness, answers the fleet report, the drones' receipt queries and their flight-log
//!   uploads, and alone asks
//!   drones to put again the telemetry the ground missed;
//! - an **operator** queries the fleet report and asks the registry to rescan (what
//!   `skylane registry publish` sends).
//!
//! Anything else — another drone's key, a manifest from a drone, an answer to an artifact
//! or report query from anyone but their service, a certificate of this CA with an unknown
//! name — is dropped by the router. The generated text is deterministic: a test checks that
//! `deploy/zenohd/router.json5` is what `fleet-config/fleet.toml` generates.

use crate::certs::{valid_name, Generations, CA_CERT_FILE, CERT_FILE, KEY_FILE};
use crate::defaults::ROUTER_MAX_MESSAGE_BYTES;
use skylane_core::keys;
use std::fmt::Write as _;

/// Key expressions the registry serves (puts, answers) and drones read (subscribe, query).
/// The update-security work's signed key list goes here when it gets a key of its own.
pub const REGISTRY_SERVES: &[&str] = &[keys::MANIFEST_ALL, keys::ARTIFACT_ALL];

/// Errors generating the router's configuration.
#[derive(Debug, thiserror::Error)]
pub enum AclError {
    /// An identity that cannot be a certificate's common name.
    #[error("identity {0:?}: use [a-z0-9_-]+")]
    BadName(String),
    /// Two identities with the same name.
    #[error(
        "identity {0:?} is named twice (drones, ground services and operators share one namespace)"
    )]
    Duplicate(String),
}

/// Every identity of a fleet (certificate common names).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identities {
    /// The router.
    pub router: String,
    /// The registry service.
    pub registry: String,
    /// The telemetry service.
    pub telemetry: String,
    /// Operators (the command line's Zenoh clients).
    pub operators: Vec<String>,
    /// Drones.
    pub drones: Vec<String>,
}

impl Identities {
    /// Every identity, the router first.
    pub fn all(&self) -> Vec<&str> {
        let mut v = vec![
            self.router.as_str(),
            self.registry.as_str(),
            self.telemetry.as_str(),
        ];
        v.extend(self.operators.iter().map(String::as_str));
        v.extend(self.drones.iter().map(String::as_str));
        v
    }

    /// Checks names and uniqueness.
    pub fn validate(&self) -> Result<(), AclError> {
        let mut seen = std::collections::HashSet::new();
        for n in self.all() {
            if !valid_name(n) || n == crate::certs::CA_KEY_DIR {
                return Err(AclError::BadName(n.to_string()));
            }
            if !seen.insert(n) {
                return Err(AclError::Duplicate(n.to_string()));
            }
        }
        Ok(())
    }
}

/// Where the router listens and finds its certificates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RouterPlacement {
    /// Endpoints to listen on (`tls/…`).
    pub listen: Vec<String>,
    /// The certificate folder (the layout of `skylane certs init`), as the router sees it.
    pub certs_dir: String,
}

impl Default for RouterPlacement {
    /// A deployed router: [`crate::defaults::DEPLOY_LISTEN`],
    /// [`crate::defaults::DEPLOY_CERTS_DIR`].
    fn default() -> Self {
        Self {
            listen: vec![crate::defaults::DEPLOY_LISTEN.to_string()],
            certs_dir: crate::defaults::DEPLOY_CERTS_DIR.to_string(),
        }
    }
}

/// Which way a rule looks at messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Messages the router receives from the subject.
    Ingress,
    /// Messages the router sends to the subject.
    Egress,
}

/// One access-control rule (allow).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rule {
    /// Unique id.
    pub id: String,
    /// What it is for (a comment in the file).
    pub why: String,
    /// Direction.
    pub flow: Flow,
    /// Zenoh's message kinds: `put`, `declare_subscriber`, `query`, `reply`, …
    pub messages: Vec<&'static str>,
    /// Key expressions (a message's key must be included in one).
    pub key_exprs: Vec<String>,
    /// The subjects it applies to (subject ids).
    pub subjects: Vec<String>,
}

fn rule(
    id: &str,
    why: &str,
    flow: Flow,
    messages: &[&'static str],
    key_exprs: &[&str],
    subject: &str,
) -> Rule {
    Rule {
        id: id.to_string(),
        why: why.to_string(),
        flow,
        messages: messages.to_vec(),
        key_exprs: key_exprs.iter().map(|k| k.to_string()).collect(),
        subjects: vec![subject.to_string()],
    }
}

/// Subject id of the registry.
pub const SUBJECT_REGISTRY: &str = "role-registry";
/// Subject id of the telemetry service.
pub const SUBJECT_TELEMETRY: &str = "role-telemetry";
/// Subject id of the operators.
pub const SUBJECT_OPERATORS: &str = "role-operators";
/// Subject id of every drone.
pub const SUBJECT_DRONES: &str = "role-drones";

/// Subject id of one drone.
pub fn drone_subject(id: &str) -> String {
    format!("drone-{id}")
}

/// The subjects: (id, certificate common names), every identity at generation 0.
pub fn subjects(ids: &Identities) -> Vec<(String, Vec<String>)> {
    subjects_with(ids, &Generations::default())
}

/// The subjects: (id, certificate common names), each identity named by the common name of
/// its current generation ([`Generations::common_name`]): a revoked or renewed
/// certificate's older name is in no subject, so the default-deny policy drops all it sends.
pub fn subjects_with(ids: &Identities, gens: &Generations) -> Vec<(String, Vec<String>)> {
    let cn = |id: &String| gens.common_name(id);
    let mut v = vec![
        (SUBJECT_REGISTRY.to_string(), vec![cn(&ids.registry)]),
        (SUBJECT_TELEMETRY.to_string(), vec![cn(&ids.telemetry)]),
    ];
    if !ids.operators.is_empty() {
        v.push((
            SUBJECT_OPERATORS.to_string(),
            ids.operators.iter().map(cn).collect(),
        ));
    }
    if !ids.drones.is_empty() {
        v.push((
            SUBJECT_DRONES.to_string(),
            ids.drones.iter().map(cn).collect(),
        ));
    }
    for d in &ids.drones {
        v.push((drone_subject(d), vec![cn(d)]));
    }
    v
}

/// Every rule of the fleet, in file order: the registry's, the telemetry service's, the
/// operators' (when there are any), every drone's in common, then each drone's own.
pub fn rules(ids: &Identities) -> Vec<Rule> {
    let mut v = registry_rules();
    v.extend(telemetry_rules());
    if !ids.operators.is_empty() {
        v.extend(operator_rules());
    }
    if !ids.drones.is_empty() {
        v.extend(fleet_drone_rules());
    }
    for d in &ids.drones {
        v.extend(drone_rules(d));
    }
    v
}

/// What the registry serves, with its rescan control.
fn serves_and_control() -> Vec<&'static str> {
    let mut v = REGISTRY_SERVES.to_vec();
    v.push(keys::REGISTRY_CONTROL);
    v
}

/// The drones' telemetry and thumbnail samples, every drone.
const SAMPLES: [&str; 2] = [keys::TELEMETRY_ALL, keys::THUMBNAIL_ALL];

/// The registry: serving models, the rollout states, asking for the live figures.
fn registry_rules() -> Vec<Rule> {
    use Flow::{Egress, Ingress};
    vec![
    rule(
        "registry-serves",
        "The registry alone announces manifests and answers manifest and artifact queries.",
        Ingress,
        &["put", "declare_queryable", "reply"],
        REGISTRY_SERVES,
        SUBJECT_REGISTRY,
    ),
    rule(
        "registry-control",
        "... and answers the rescan control (`skylane registry publish`).",
        Ingress,
        &["declare_queryable", "reply"],
        &[keys::REGISTRY_CONTROL],
        SUBJECT_REGISTRY,
    ),
    rule(
        "registry-hears",
        "It receives the queries addressed to it and learns who subscribes to its announcements.",
        Egress,
        &["query", "declare_subscriber"],
        &serves_and_control(),
        SUBJECT_REGISTRY,
    ),
    rule(
        "registry-rollouts",
        "It announces each route's rollout state (candidate, decisions) and answers queries for it...",
        Ingress,
        &["put", "declare_queryable", "reply"],
        &[keys::ROLLOUT_ALL],
        SUBJECT_REGISTRY,
    ),
    rule(
        "registry-rollouts-heard",
        "... receiving those queries and learning who subscribes.",
        Egress,
        &["query", "declare_subscriber"],
        &[keys::ROLLOUT_ALL],
        SUBJECT_REGISTRY,
    ),
    rule(
        "registry-asks-figures",
        "Its rollout controller asks the telemetry service for the live figures per model version...",
        Ingress,
        &["query"],
        &[keys::TELEMETRY_ROLLOUT],
        SUBJECT_REGISTRY,
    ),
    rule(
        "registry-gets-figures",
        "... and receives the answer.",
        Egress,
        &["reply", "declare_queryable"],
        &[keys::TELEMETRY_ROLLOUT],
        SUBJECT_REGISTRY,
    ),
    ]
}

/// The telemetry service: the drones' samples, liveliness, resends, receipts, uploads, the
/// report and the live figures, following the rollouts.
fn telemetry_rules() -> Vec<Rule> {
    use Flow::{Egress, Ingress};
    vec![
    rule(
        "telemetry-subscribes",
        "The telemetry service alone subscribes to every drone's telemetry and thumbnails...",
        Ingress,
        &["declare_subscriber"],
        &SAMPLES,
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-receives",
        "... and receives them.",
        Egress,
        &["put"],
        &SAMPLES,
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-watches",
        "It watches every drone's liveliness token...",
        Ingress,
        &["declare_liveliness_subscriber", "liveliness_query"],
        &[keys::DRONE_ALIVE_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-sees-tokens",
        "... and sees them come and go.",
        Egress,
        &["liveliness_token"],
        &[keys::DRONE_ALIVE_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-answers",
        "It alone answers the fleet report and the live figures per model version...",
        Ingress,
        &["declare_queryable", "reply"],
        &[keys::TELEMETRY_REPORT, keys::TELEMETRY_ROLLOUT],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-hears",
        "... and receives their queries.",
        Egress,
        &["query"],
        &[keys::TELEMETRY_REPORT, keys::TELEMETRY_ROLLOUT],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-asks-again",
        "It alone asks a drone to put again the telemetry samples the ground missed...",
        Ingress,
        &["put"],
        &[keys::TELEMETRY_RESEND_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-sees-askers",
        "... learning which drones listen for that.",
        Egress,
        &["declare_subscriber"],
        &[keys::TELEMETRY_RESEND_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-gives-receipts",
        "It alone answers a drone's question at the end of a flight, what of its telemetry the ground lacks...",
        Ingress,
        &["declare_queryable", "reply"],
        &[keys::TELEMETRY_RECEIPT_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-hears-receipts",
        "... and receives those questions.",
        Egress,
        &["query"],
        &[keys::TELEMETRY_RECEIPT_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-takes-uploads",
        "It alone answers the drones' flight-log uploads (offers and chunks)...",
        Ingress,
        &["declare_queryable", "reply"],
        &[crate::upload::UPLOADS_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-hears-uploads",
        "... and receives them.",
        Egress,
        &["query"],
        &[crate::upload::UPLOADS_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-follows-rollouts",
        "It follows the registry's rollout states (for the report and the dashboard)...",
        Ingress,
        &["declare_subscriber", "query"],
        &[keys::ROLLOUT_ALL],
        SUBJECT_TELEMETRY,
    ),
    rule(
        "telemetry-gets-rollouts",
        "... and receives them.",
        Egress,
        &["put", "reply", "declare_queryable"],
        &[keys::ROLLOUT_ALL],
        SUBJECT_TELEMETRY,
    ),
    ]
}

/// The operators: asking for the report, the figures and the rollout states, and for a rescan.
fn operator_rules() -> Vec<Rule> {
    use Flow::{Egress, Ingress};
    vec![
    rule(
        "operators-ask",
        "Operators query the fleet report, the live figures per model version and the rollout states, and ask the registry to rescan...",
        Ingress,
        &["query"],
        &[
            keys::TELEMETRY_REPORT,
            keys::TELEMETRY_ROLLOUT,
            keys::ROLLOUT_ALL,
            keys::REGISTRY_CONTROL,
        ],
        SUBJECT_OPERATORS,
    ),
    rule(
        "operators-hear",
        "... and receive the answers.",
        Egress,
        &["reply", "declare_queryable"],
        &[
            keys::TELEMETRY_REPORT,
            keys::TELEMETRY_ROLLOUT,
            keys::ROLLOUT_ALL,
            keys::REGISTRY_CONTROL,
        ],
        SUBJECT_OPERATORS,
    ),
    ]
}

/// What every drone may do: read the registry's models, see that the ground listens.
fn fleet_drone_rules() -> Vec<Rule> {
    use Flow::{Egress, Ingress};
    vec![
    rule(
        "drones-read-models",
        "Every drone subscribes to and queries what the registry serves...",
        Ingress,
        &["declare_subscriber", "query"],
        REGISTRY_SERVES,
        SUBJECT_DRONES,
    ),
    rule(
        "drones-receive-models",
        "... and receives its announcements and answers.",
        Egress,
        &["put", "reply", "declare_queryable"],
        REGISTRY_SERVES,
        SUBJECT_DRONES,
    ),
    rule(
        "drones-see-listeners",
        "A drone learns that the ground subscribes to telemetry (its publisher sends only then).",
        Egress,
        &["declare_subscriber"],
        &SAMPLES,
        SUBJECT_DRONES,
    ),
    ]
}

/// What one drone may do, on its own keys only.
fn drone_rules(d: &str) -> Vec<Rule> {
    use Flow::{Egress, Ingress};
    let s = drone_subject(d);
    let tel = keys::telemetry(d);
    let thumb = keys::thumbnail(d);
    let alive = keys::drone_alive(d);
    let resend = keys::telemetry_resend(d);
    let receipt = keys::telemetry_receipt(d);
    let uploads = crate::upload::drone_uploads(d);
    vec![
        rule(
            &format!("{d}-publishes"),
            &format!("{d} puts only its own telemetry and thumbnails..."),
            Ingress,
            &["put"],
            &[&tel, &thumb],
            &s,
        ),
        rule(
            &format!("{d}-alive"),
            "... and holds only its own liveliness token.",
            Ingress,
            &["liveliness_token"],
            &[&alive],
            &s,
        ),
        rule(
            &format!("{d}-listens-for-resends"),
            "... listens only for requests to put its own telemetry again...",
            Ingress,
            &["declare_subscriber"],
            &[&resend],
            &s,
        ),
        rule(
            &format!("{d}-gets-resends"),
            "... and receives only those...",
            Egress,
            &["put"],
            &[&resend],
            &s,
        ),
        rule(
            &format!("{d}-asks-for-receipts"),
            "... asks only about its own flights what the ground lacks...",
            Ingress,
            &["query"],
            &[&receipt],
            &s,
        ),
        rule(
            &format!("{d}-gets-receipts"),
            "... and receives only those answers.",
            Egress,
            &["reply", "declare_queryable"],
            &[&receipt],
            &s,
        ),
        rule(
            &format!("{d}-uploads-logs"),
            "... uploads flight logs only under its own id...",
            Ingress,
            &["query"],
            &[&uploads],
            &s,
        ),
        rule(
            &format!("{d}-hears-upload-status"),
            "... and receives only the answers about those.",
            Egress,
            &["reply", "declare_queryable"],
            &[&uploads],
            &s,
        ),
    ]
}

/// The router's size caps on puts: (filter id, key expression, most bytes of payload and
/// attachment). A drone's telemetry sample is under
/// [`MAX_TELEMETRY_SAMPLE_BYTES`](skylane_core::wire::MAX_TELEMETRY_SAMPLE_BYTES), its
/// thumbnail under [`THUMBNAIL_MAX_BYTES`](skylane_core::wire::THUMBNAIL_MAX_BYTES): a
/// stolen drone certificate cannot make the router carry more to the ground.
pub fn size_limits() -> [(&'static str, &'static str, usize); 2] {
    [
        (
            "telemetry-size",
            keys::TELEMETRY_ALL,
            skylane_core::wire::MAX_TELEMETRY_SAMPLE_BYTES,
        ),
        (
            "thumbnail-size",
            keys::THUMBNAIL_ALL,
            skylane_core::wire::THUMBNAIL_MAX_BYTES,
        ),
    ]
}

fn q(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}

fn list(v: &[String]) -> String {
    let items: Vec<String> = v.iter().map(|s| q(s)).collect();
    format!("[{}]", items.join(", "))
}

/// The router's configuration (json5, with comments) for `ids`, listening and finding its
/// certificates as `at` says.
pub fn router_config(ids: &Identities, at: &RouterPlacement) -> Result<String, AclError> {
    router_config_with(ids, at, &Generations::default())
}

/// [`router_config`] with the certificate generations of the fleet's certificate folder
/// (`skylane certs init` and `certs revoke` write it so): only each identity's current
/// certificate is admitted.
pub fn router_config_with(
    ids: &Identities,
    at: &RouterPlacement,
    gens: &Generations,
) -> Result<String, AclError> {
    ids.validate()?;
    let certs = at.certs_dir.trim_end_matches('/');
    let file = |rel: &str| q(&format!("{certs}/{rel}"));
    let mut s = String::new();
    let _ = writeln!(
        s,
        "// The skylane fleet's Zenoh router: every ground service and drone connects to it over
// mutual TLS, and its access control (default deny) lets each identity do only its job.
//
// GENERATED from fleet-config/fleet.toml by `skylane certs init` (or `skylane certs
// router-config`): edit fleet.toml and generate it again, never this file. A test checks
// that the two agree.
//
//   zenohd -c deploy/zenohd/router.json5               (the real router; deploy/README.md)
//   skylane router --config deploy/zenohd/router.json5  (the same file, a router-mode session)
//
// Certificates: `skylane certs init DIR` (one CA; one certificate per identity, its common
// name the identity below), installed under {certs}/. Elsewhere, override the paths:
//   --cfg 'transport/link/tls/root_ca_certificate:\"DIR/{CA_CERT_FILE}\"' (and the listen_*
//   pair), or `skylane router --certs DIR`."
    );
    let _ = writeln!(s, "{{");
    let _ = writeln!(s, "  mode: \"router\",");
    let _ = writeln!(s, "  listen: {{ endpoints: {} }},", list(&at.listen));
    let _ = writeln!(s, "  connect: {{ endpoints: [] }},");
    let _ = writeln!(
        s,
        "  // No multicast, no gossip: the router is found at its address, and tells no one of others."
    );
    let _ = writeln!(
        s,
        "  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},"
    );
    let _ = writeln!(s, "  adminspace: {{ enabled: false }},");
    let _ = writeln!(s, "  transport: {{");
    let _ = writeln!(s, "    link: {{");
    let _ = writeln!(
        s,
        "      // TLS links only, each side authenticated by the fleet's CA."
    );
    let _ = writeln!(s, "      protocols: [\"tls\"],");
    let _ = writeln!(s, "      tls: {{");
    let _ = writeln!(s, "        root_ca_certificate: {},", file(CA_CERT_FILE));
    let _ = writeln!(
        s,
        "        listen_certificate: {},",
        file(&format!("{}/{CERT_FILE}", ids.router))
    );
    let _ = writeln!(
        s,
        "        listen_private_key: {},",
        file(&format!("{}/{KEY_FILE}", ids.router))
    );
    let _ = writeln!(s, "        enable_mtls: true,");
    let _ = writeln!(s, "        close_link_on_expiration: true,");
    let _ = writeln!(s, "      }},");
    let _ = writeln!(
        s,
        "      // No peer makes the router reassemble more than this (bytes)."
    );
    let _ = writeln!(
        s,
        "      rx: {{ max_message_size: {ROUTER_MAX_MESSAGE_BYTES} }},"
    );
    let _ = writeln!(s, "    }},");
    let _ = writeln!(s, "  }},");
    let _ = writeln!(
        s,
        "  // Telemetry samples and thumbnails are small: bigger puts on their keys are dropped here\n  // (payload and attachment together), before they reach the telemetry service."
    );
    let _ = writeln!(s, "  low_pass_filter: [");
    for (id, key, limit) in size_limits() {
        let _ = writeln!(
            s,
            "    {{ id: {}, flows: [\"ingress\"], messages: [\"put\"], key_exprs: [{}], size_limit: {limit} }},",
            q(id),
            q(key),
        );
    }
    let _ = writeln!(s, "  ],");
    let _ = writeln!(s, "  access_control: {{");
    let _ = writeln!(s, "    enabled: true,");
    let _ = writeln!(s, "    default_permission: \"deny\",");
    let rules = rules(ids);
    let _ = writeln!(s, "    rules: [");
    for r in &rules {
        let _ = writeln!(s, "      // {}", r.why);
        let flow = match r.flow {
            Flow::Ingress => "ingress",
            Flow::Egress => "egress",
        };
        let msgs: Vec<String> = r.messages.iter().map(|m| m.to_string()).collect();
        let _ = writeln!(
            s,
            "      {{ id: {}, permission: \"allow\", flows: [\"{flow}\"], messages: {}, key_exprs: {} }},",
            q(&r.id),
            list(&msgs),
            list(&r.key_exprs)
        );
    }
    let _ = writeln!(s, "    ],");
    let _ = writeln!(
        s,
        "    // Identities are certificate common names, over TLS links only."
    );
    let _ = writeln!(s, "    subjects: [");
    for (id, cns) in subjects_with(ids, gens) {
        let _ = writeln!(
            s,
            "      {{ id: {}, cert_common_names: {}, link_protocols: [\"tls\"] }},",
            q(&id),
            list(&cns)
        );
    }
    let _ = writeln!(s, "    ],");
    let _ = writeln!(s, "    policies: [");
    for r in &rules {
        let _ = writeln!(
            s,
            "      {{ rules: [{}], subjects: {} }},",
            q(&r.id),
            list(&r.subjects)
        );
    }
    let _ = writeln!(s, "    ],");
    let _ = writeln!(s, "  }},");
    let _ = writeln!(s, "}}");
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids() -> Identities {
        Identities {
            router: "skylane-router".into(),
            registry: "skylane-registry".into(),
            telemetry: "skylane-telemetry".into(),
            operators: vec!["skylane-operator".into()],
            drones: vec!["drone-1".into(), "drone-2".into()],
        }
    }

    #[test]
    fn the_generated_config_is_a_router_config_zenoh_reads() {
        let text = router_config(&ids(), &RouterPlacement::default()).expect("generate");
        let c = zenoh::Config::from_json5(&text).expect("zenoh reads it");
        assert_eq!(c.get_json("mode").expect("mode"), "\"router\"");
        assert_eq!(
            c.get_json("access_control/default_permission")
                .expect("acl"),
            "\"deny\""
        );
        // Deterministic.
        assert_eq!(
            text,
            router_config(&ids(), &RouterPlacement::default()).expect("again")
        );
    }

    #[test]
    fn each_drone_may_put_only_on_its_own_keys() {
        let r = rules(&ids());
        let puts: Vec<&Rule> = r
            .iter()
            .filter(|r| r.flow == Flow::Ingress && r.messages.contains(&"put"))
            .collect();
        for d in ["drone-1", "drone-2"] {
            let mine: Vec<&String> = puts
                .iter()
                .filter(|r| r.subjects.contains(&drone_subject(d)))
                .flat_map(|r| r.key_exprs.iter())
                .collect();
            assert_eq!(
                mine,
                [&keys::telemetry(d), &keys::thumbnail(d)],
                "{d} puts only on its own keys"
            );
        }
        // No drone rule names a wildcard it could put or declare on.
        assert!(puts
            .iter()
            .filter(|r| r.subjects.iter().any(|s| s.starts_with("drone-")))
            .all(|r| r.key_exprs.iter().all(|k| !k.contains('*'))));
        // Manifests: only the registry puts them.
        let manifest_putters: Vec<&String> = puts
            .iter()
            .filter(|r| r.key_exprs.iter().any(|k| k == keys::MANIFEST_ALL))
            .flat_map(|r| r.subjects.iter())
            .collect();
        assert_eq!(manifest_putters, [SUBJECT_REGISTRY]);
        // Resend requests: only the telemetry service puts them, and each drone hears only
        // its own.
        let resend_putters: Vec<&String> = puts
            .iter()
            .filter(|r| r.key_exprs.iter().any(|k| k.contains("/resend/")))
            .flat_map(|r| r.subjects.iter())
            .collect();
        assert_eq!(resend_putters, [SUBJECT_TELEMETRY]);
        for d in ["drone-1", "drone-2"] {
            let heard: Vec<&String> = r
                .iter()
                .filter(|r| r.flow == Flow::Egress && r.subjects.contains(&drone_subject(d)))
                .filter(|r| r.messages.contains(&"put"))
                .flat_map(|r| r.key_exprs.iter())
                .collect();
            assert_eq!(heard, [&keys::telemetry_resend(d)], "{d}");
        }
        // Receipts: each drone queries only its own key and hears only its answers; only
        // the telemetry service answers them.
        for d in ["drone-1", "drone-2"] {
            let mine = |flow: Flow, msg: &str| -> Vec<&String> {
                r.iter()
                    .filter(|r| r.flow == flow && r.subjects.contains(&drone_subject(d)))
                    .filter(|r| r.messages.contains(&msg))
                    .flat_map(|r| r.key_exprs.iter())
                    .filter(|k| k.contains("/receipt/"))
                    .collect()
            };
            assert_eq!(mine(Flow::Ingress, "query"), [&keys::telemetry_receipt(d)]);
            assert_eq!(mine(Flow::Egress, "reply"), [&keys::telemetry_receipt(d)]);
        }
        let answerers: Vec<&String> = r
            .iter()
            .filter(|r| r.flow == Flow::Ingress && r.messages.contains(&"reply"))
            .filter(|r| r.key_exprs.iter().any(|k| k.contains("/receipt/")))
            .flat_map(|r| r.subjects.iter())
            .collect();
        assert_eq!(answerers, [SUBJECT_TELEMETRY]);
        // Uploads: each drone queries only under its own id; only the telemetry service
        // answers them.
        for d in ["drone-1", "drone-2"] {
            let queries: Vec<&String> = r
                .iter()
                .filter(|r| r.flow == Flow::Ingress && r.subjects.contains(&drone_subject(d)))
                .filter(|r| r.messages.contains(&"query"))
                .flat_map(|r| r.key_exprs.iter())
                .filter(|k| k.contains("/upload/"))
                .collect();
            assert_eq!(queries, [&crate::upload::drone_uploads(d)], "{d}");
        }
        let upload_answerers: Vec<&String> = r
            .iter()
            .filter(|r| r.flow == Flow::Ingress && r.messages.contains(&"reply"))
            .filter(|r| r.key_exprs.iter().any(|k| k.contains("/upload/")))
            .flat_map(|r| r.subjects.iter())
            .collect();
        assert_eq!(upload_answerers, [SUBJECT_TELEMETRY]);
    }

    #[test]
    fn only_the_current_generation_of_a_certificate_is_a_subject() {
        let mut g = Generations::default();
        g.raise("drone-2");
        g.raise("drone-2");
        let s = subjects_with(&ids(), &g);
        let names = |id: &str| -> Vec<String> {
            s.iter()
                .find(|(i, _)| i == id)
                .map(|(_, c)| c.clone())
                .unwrap_or_default()
        };
        assert_eq!(names(&drone_subject("drone-2")), ["drone-2.g2"]);
        assert_eq!(names(&drone_subject("drone-1")), ["drone-1"]);
        assert_eq!(names(SUBJECT_DRONES), ["drone-1", "drone-2.g2"]);
        let text = router_config_with(&ids(), &RouterPlacement::default(), &g).expect("gen");
        assert!(text.contains("\"drone-2.g2\"") && !text.contains("[\"drone-2\"]"));
        zenoh::Config::from_json5(&text).expect("zenoh reads it");
        // Thumbnails are capped like telemetry.
        assert!(text.contains(&format!(
            "key_exprs: [\"{}\"], size_limit: {}",
            keys::THUMBNAIL_ALL,
            skylane_core::wire::THUMBNAIL_MAX_BYTES
        )));
    }

    #[test]
    fn bad_and_duplicate_names_are_refused() {
        let mut i = ids();
        i.drones.push("skylane-registry".into());
        assert!(matches!(
            router_config(&i, &RouterPlacement::default()),
            Err(AclError::Duplicate(_))
        ));
        let mut i = ids();
        i.drones.push("Drone 3".into());
        assert!(matches!(
            router_config(&i, &RouterPlacement::default()),
            Err(AclError::BadName(_))
        ));
    }
}
