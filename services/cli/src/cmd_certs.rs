//! `skylane certs` and `skylane router`: the fleet's certificates and the router's
//! configuration (access control generated from fleet.toml, by `skylane_fleet::certs`),
//! and the router itself.

use anyhow::{Context, Result};
use clap::Subcommand;
use skylane_fleet::certs::{generations, init_certs, write_router_config_for, CertsError};
use skylane_registry::fleet::FleetConfig;
use skylane_zenoh::acl::{router_config_with, RouterPlacement};
use skylane_zenoh::router::RouterArgs;

use std::path::{Path, PathBuf};

/// `skylane certs ...`
#[derive(Debug, Subcommand)]
pub enum CertsCmd {
    /// Make the fleet's CA (once) and a certificate for every identity of fleet.toml that has
    /// none (router, ground services, operators, drones; common name = the id), private keys
    /// 0600 in 0700 folders; then write the router's configuration, its access control
    /// generated from fleet.toml, to fleet.toml's zenoh.router_config. Run it again after
    /// adding a drone.
    Init {
        /// Certificate folder (default: fleet.toml's zenoh.certs); refused inside a git
        /// repository.
        dir: Option<PathBuf>,
        /// fleet.toml (default: $SKYLANE_FLEET_CONFIG or fleet-config/fleet.toml).
        #[arg(long)]
        fleet: Option<PathBuf>,
        /// Another host name or address clients reach the router at (repeatable; the
        /// router's certificate names localhost, 127.0.0.1, ::1 and fleet.toml's
        /// zenoh.router host already).
        #[arg(long = "router-host", value_name = "HOST")]
        router_hosts: Vec<String>,
        /// Re-issue this identity's certificate even if it has one (repeatable). The old
        /// certificate is revoked: its generation is passed, and the router's regenerated
        /// access control admits only the new one.
        #[arg(long, value_name = "NAME")]
        renew: Vec<String>,
        /// Write the router's configuration here instead of fleet.toml's zenoh.router_config.
        #[arg(long, value_name = "FILE")]
        router_config: Option<PathBuf>,
    },
    /// Revoke an identity's certificate (a drone's that was stolen, say): its generation is
    /// raised, its certificate and key leave the folder, and the router's configuration is
    /// regenerated without it; a running `skylane router` reloads it within
    /// skylane_zenoh::defaults::REVOCATION_WITHIN (10 s). `skylane certs init` then issues
    /// the identity a new certificate.
    Revoke {
        /// The identity (e.g. drone-2).
        id: String,
        /// Certificate folder (default: fleet.toml's zenoh.certs).
        #[arg(long)]
        dir: Option<PathBuf>,
        /// fleet.toml (default: $SKYLANE_FLEET_CONFIG or fleet-config/fleet.toml).
        #[arg(long)]
        fleet: Option<PathBuf>,
        /// Write the router's configuration here instead of fleet.toml's zenoh.router_config.
        #[arg(long, value_name = "FILE")]
        router_config: Option<PathBuf>,
    },
    /// Print the router configuration fleet.toml generates (or write it with --out).
    RouterConfig {
        /// fleet.toml.
        #[arg(long)]
        fleet: Option<PathBuf>,
        /// Write it to this file.
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
        /// The certificate folder as the router sees it.
        #[arg(long, value_name = "DIR", default_value = skylane_zenoh::defaults::DEPLOY_CERTS_DIR)]
        certs_dir: String,
        /// Where the router listens (repeatable).
        #[arg(long, value_name = "ENDPOINT", default_values_t = vec![skylane_zenoh::defaults::DEPLOY_LISTEN.to_string()])]
        listen: Vec<String>,
        /// The issuing machine's certificate folder, whose generations (revocations) the
        /// access control follows (default: fleet.toml's zenoh.certs, when it has them).
        #[arg(long, value_name = "DIR")]
        certs: Option<PathBuf>,
    },
}

fn load_fleet(p: Option<&Path>) -> Result<(PathBuf, FleetConfig)> {
    let path = p
        .map(Path::to_path_buf)
        .unwrap_or_else(skylane_registry::fleet::default_fleet_file);
    let f = FleetConfig::load(&path).with_context(|| format!("fleet config {}", path.display()))?;
    Ok((path, f))
}

/// Runs `skylane certs`.
pub fn run(cmd: CertsCmd) -> Result<()> {
    match cmd {
        CertsCmd::Init {
            dir,
            fleet,
            router_hosts: hosts,
            renew,
            router_config: rc,
        } => {
            let (fleet_file, f) = load_fleet(fleet.as_deref())?;
            let dir = dir.unwrap_or_else(|| f.zenoh.certs.clone());
            let r = init_certs(&f, &dir, &hosts, &renew)?;
            println!(
                "fleet CA: {}{}",
                r.ca.display(),
                if r.ca_new { " (new)" } else { "" }
            );
            for i in &r.issued {
                println!(
                    "  {:<20} {} {}",
                    i.name,
                    if i.new { "issued" } else { "kept  " },
                    i.dir.display()
                );
            }
            let out = rc.unwrap_or_else(|| f.zenoh.router_config.clone());
            write_router_config_for(&f, &RouterPlacement::default(), &generations(&dir)?, &out)?;
            println!(
                "router configuration (access control from {}): {}",
                fleet_file.display(),
                out.display()
            );
            println!(
                "a machine needs {} and its identity's folder; the CA's key ({}/ca/) stays here",
                r.ca.display(),
                dir.display()
            );
        }
        CertsCmd::Revoke {
            id,
            dir,
            fleet,
            router_config: rc,
        } => {
            let (_, f) = load_fleet(fleet.as_deref())?;
            let dir = dir.unwrap_or_else(|| f.zenoh.certs.clone());
            let out = rc.unwrap_or_else(|| f.zenoh.router_config.clone());
            let r = match skylane_fleet::certs::revoke(&f, &dir, &id, &out) {
                Err(e @ CertsError::UnknownIdentity(_)) => return Err(e.into()),
                r => r.with_context(|| format!("revoking {id} in {}", dir.display()))?,
            };
            println!(
                "revoked {} (generation {} now; the router admits only {:?}); router configuration: {}",
                r.name,
                r.generation,
                r.common_name,
                out.display()
            );
            println!(
                "a running `skylane router` refuses the old certificate within {} s (zenohd: restart it); `skylane certs init` issues {} a new one",
                skylane_zenoh::defaults::REVOCATION_WITHIN.as_secs(),
                r.name
            );
        }
        CertsCmd::RouterConfig {
            fleet,
            out,
            certs_dir,
            listen,
            certs,
        } => {
            let (_, f) = load_fleet(fleet.as_deref())?;
            let gens = generations(certs.as_deref().unwrap_or(&f.zenoh.certs))?;
            let at = RouterPlacement { listen, certs_dir };
            match out {
                Some(p) => {
                    write_router_config_for(&f, &at, &gens, &p)?;
                    println!("wrote {}", p.display());
                }
                None => print!("{}", router_config_with(&f.identities(), &at, &gens)?),
            }
        }
    }
    Ok(())
}

/// Runs `skylane router` until Ctrl-C / SIGTERM.
pub fn run_router(a: RouterArgs) -> Result<()> {
    let settings = a.settings()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    rt.block_on(async {
        // It reloads its file when the file changes (a revocation regenerates it).
        skylane_zenoh::router::run_reloading(&settings, crate::shutdown_signal(), |r| {
            eprintln!(
                "router {} listening on {} (config {})",
                r.zid(),
                r.listening().join(", "),
                a.config.display()
            );
        })
        .await
        .with_context(|| format!("router from {}", a.config.display()))?;
        anyhow::Ok(())
    })
}
