//! # skylane-zenoh
//!
//! The fleet's Zenoh transport, in one small crate every service can use without pulling
//! anything heavy (it depends on Zenoh, which every service needs anyway, and on the
//! certificate crates Zenoh's TLS links already build):
//!
//! ```text
//!  fleet.toml ──▶ Identities (router, registry, telemetry, operators, drones)
//!                   ├──▶ certs::init ──▶ DIR/ca.pem, DIR/<id>/{cert,key}.pem (0600 in 0700)
//!                   └──▶ acl::router_config ──▶ router.json5 (mTLS only, default-deny ACL)
//!
//!  every process: --zenoh-config FILE, --mode, --connect, --listen, --certs DIR, --identity
//!                   ──▶ config::ZenohSettings::build ──▶ zenoh::Config ──▶ zenoh::open
//!                       (key permissions and TLS files checked first)
//!
//!  skylane router --config router.json5 ──▶ router::Router (what `zenohd -c` runs)
//!
//!  a drone closing a flight ──▶ receipt::ask ──▶ what the telemetry service lacks of it
//!  a drone's flight log ──▶ upload::upload ──▶ verified chunks to the telemetry service
//! ```
//!
//! [`config`] is the only place a `zenoh::Config` is made: the registry, the telemetry
//! service, both drone processes, the command line's clients, the benchmarks and the tests
//! all go through [`ZenohSettings`]. [`defaults`] holds every number and name used here.

pub mod acl;
pub mod certs;
pub mod config;
pub mod defaults;
pub mod receipt;
pub mod router;
pub mod secret;
pub mod upload;

pub use config::{
    check_private_key, wait_for_peers, Mode, TlsIdentity, ZenohArgs, ZenohConfigError,
    ZenohSettings,
};
