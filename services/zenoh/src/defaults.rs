//! Every number and name that defines how skylane's processes use Zenoh, in one place.

use std::time::Duration;

/// How often a session retries a `connect` endpoint that is down, at first (then doubling
/// up to [`CONNECT_RETRY_MAX`]); short, so a restarted router is found again within seconds.
pub const CONNECT_RETRY_INIT: Duration = Duration::from_millis(250);
/// Longest wait between two connection attempts.
pub const CONNECT_RETRY_MAX: Duration = Duration::from_millis(2000);

/// Certificate the router presents unless told otherwise (its common name).
pub const ROUTER_ID: &str = "skylane-router";
/// Certificate the registry service presents unless told otherwise.
pub const REGISTRY_ID: &str = "skylane-registry";
/// Certificate the telemetry service presents unless told otherwise.
pub const TELEMETRY_ID: &str = "skylane-telemetry";
/// Certificate the command line's Zenoh clients (`fleet report`, `registry publish`'s
/// announcement) present unless told otherwise.
pub const OPERATOR_ID: &str = "skylane-operator";

/// Where the router of a deployed fleet finds its certificates (`/etc/skylane/tls`, the
/// layout of `skylane certs init`): what `deploy/zenohd/router.json5` names.
pub const DEPLOY_CERTS_DIR: &str = "/etc/skylane/tls";
/// Where the router of a deployed fleet listens: TLS on every interface, Zenoh's port.
pub const DEPLOY_LISTEN: &str = "tls/0.0.0.0:7447";

/// Validity of the fleet's CA certificate, days.
pub const CA_VALIDITY_DAYS: i64 = 3650;
/// Validity of a router, service, operator or drone certificate, days (re-issue with
/// `skylane certs init --renew NAME`).
pub const CERT_VALIDITY_DAYS: i64 = 825;
/// Certificates start this long before they are made (clocks of a fleet disagree).
pub const CERT_BACKDATE: Duration = Duration::from_secs(3600);

/// Largest message the router accepts, bytes (Zenoh's default is 1 GiB): an artifact chunk
/// is 64 KiB by default, a telemetry sample under 1 KiB; a peer cannot make the router
/// reassemble more than this.
pub const ROUTER_MAX_MESSAGE_BYTES: u64 = 16 * 1024 * 1024;

/// How often a running `skylane router` looks at its configuration file: when the file's
/// text changed (`skylane certs init`, `certs revoke` regenerate it) and still makes a valid
/// configuration, the router closes and opens again with it; a file that does not parse is
/// logged and the running configuration kept.
pub const ROUTER_RELOAD_CHECK: Duration = Duration::from_secs(1);
/// A reloading router retries opening its listeners (the old ones are being released) for
/// up to this.
pub const ROUTER_REOPEN_WITHIN: Duration = Duration::from_secs(5);
/// A certificate revoked (`skylane certs revoke ID`, `certs init --renew ID`) is refused by a
/// running `skylane router` within this of the command: one [`ROUTER_RELOAD_CHECK`], the
/// reopening ([`ROUTER_REOPEN_WITHIN`] at most) and the revoked session's messages being
/// dropped from then on (its link is cut by the reload; reconnecting, it is admitted to
/// nothing). `zenohd` does not reload its file: restart it (deploy/systemd's path unit).
pub const REVOCATION_WITHIN: Duration = Duration::from_secs(10);
