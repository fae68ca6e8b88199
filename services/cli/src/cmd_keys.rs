//! `skylane keys`: the fleet's signing keys (an offline root key, signing keys it lists,
//! rotation and re-signing).

use crate::cmd_client::{report_skipped, unix_date};
use anyhow::{Context, Result};
use clap::Subcommand;
use skylane_registry::defaults::{KEY_LIST_EXPIRY, MANIFEST_EXPIRY};
use skylane_registry::signing::{default_root_dir, init_keys, load_signer, rotate_keys};
use skylane_registry::Store;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// `skylane keys ...`
#[derive(Debug, Subcommand)]
pub enum KeysCmd {
    /// Create the fleet's keys: an offline root key (in --root) and a first signing key
    /// with the root-signed key list naming it (in DIR). Refused inside a git repository.
    Init {
        /// Key folder for the publishing machine: root.pub (give it to every drone and to
        /// the registry), signing.key (secret) and keylist.json.
        dir: PathBuf,
        /// Folder for the root's secret (root.key): keep it offline, apart from DIR
        /// (default: DIR-root beside DIR; move it to removable media afterwards).
        #[arg(long)]
        root: Option<PathBuf>,
        /// How long the key list stays valid, e.g. 365d (default: a year; rotate before).
        #[arg(long, value_parser = humantime::parse_duration)]
        list_expires_in: Option<Duration>,
    },
    /// Retire the signing key: a new signing key and a new key list (one version higher,
    /// naming only it), signed with the root key. Drones that see the new list refuse the
    /// old key's manifests, so re-sign the routes' current versions (--store does it).
    Rotate {
        /// The key folder (as for `keys init`).
        dir: PathBuf,
        /// The root key folder (default: DIR-root).
        #[arg(long)]
        root: Option<PathBuf>,
        /// How long the new key list stays valid (default: a year).
        #[arg(long, value_parser = humantime::parse_duration)]
        list_expires_in: Option<Duration>,
        /// Re-sign every route's current version in this registry store with the new key
        /// (new versions, same artifacts), so drones move to the new key at once.
        #[arg(long)]
        store: Option<PathBuf>,
        /// Validity of the re-signed manifests (default: 30 days).
        #[arg(long, value_parser = humantime::parse_duration)]
        expires_in: Option<Duration>,
    },
    /// Replace the root key itself (TUF's root rotation): a new root key, a link signed by
    /// the old root and the new one, and the key list re-signed by the new root (one
    /// version higher, the same signing keys) carrying every link; the old root's secret
    /// is replaced. Drones keep their root.pub and follow the chain; re-sign the routes
    /// (--store) so that every manifest carries it.
    RotateRoot {
        /// The key folder (as for `keys init`).
        dir: PathBuf,
        /// The root key folder (default: DIR-root).
        #[arg(long)]
        root: Option<PathBuf>,
        /// How long the new key list stays valid (default: a year).
        #[arg(long, value_parser = humantime::parse_duration)]
        list_expires_in: Option<Duration>,
        /// Re-sign every route's current version in this registry store (new versions,
        /// same artifacts), so drones follow the rotation at once.
        #[arg(long)]
        store: Option<PathBuf>,
        /// Validity of the re-signed manifests (default: 30 days).
        #[arg(long, value_parser = humantime::parse_duration)]
        expires_in: Option<Duration>,
    },
}

/// Runs `skylane keys`.
pub fn run_keys(cmd: KeysCmd) -> Result<()> {
    match cmd {
        KeysCmd::Init {
            dir,
            root,
            list_expires_in,
        } => {
            let root = root.unwrap_or_else(|| default_root_dir(&dir));
            let k = init_keys(&dir, &root, list_expires_in.unwrap_or(KEY_LIST_EXPIRY))?;
            println!(
                "root key:    {} (id {}): keep it offline; it is needed only for `skylane keys rotate`",
                k.root_secret.display(),
                k.root_key_id
            );
            println!(
                "trust anchor: {} (give it to every drone and to the registry)",
                k.root_public.display()
            );
            println!(
                "signing key: {} (id {}), on the publishing machine only",
                k.signing_secret.display(),
                k.signing_key_id
            );
            println!(
                "key list:    {} (version 1, valid until {})",
                k.key_list.display(),
                unix_date(k.list_expires_unix_s)
            );
        }
        KeysCmd::Rotate {
            dir,
            root,
            list_expires_in,
            store,
            expires_in,
        } => {
            let root = root.unwrap_or_else(|| default_root_dir(&dir));
            let r = rotate_keys(&dir, &root, list_expires_in.unwrap_or(KEY_LIST_EXPIRY))?;
            let expires_in = expires_in.unwrap_or(MANIFEST_EXPIRY);
            println!(
                "key list version {} (valid until {}): signing key {}; retired {}",
                r.list_version,
                unix_date(r.list_expires_unix_s),
                r.new_key_id,
                if r.retired.is_empty() {
                    "none".to_string()
                } else {
                    r.retired.join(", ")
                }
            );
            resign_store(&dir, store.as_deref(), expires_in)?;
        }
        KeysCmd::RotateRoot {
            dir,
            root,
            list_expires_in,
            store,
            expires_in,
        } => {
            let root = root.unwrap_or_else(|| default_root_dir(&dir));
            let r = skylane_registry::signing::rotate_root(
                &dir,
                &root,
                list_expires_in.unwrap_or(KEY_LIST_EXPIRY),
            )?;
            println!(
                "root version {} (key {}), signed by root {}: key list version {} (valid until {}); the old root's secret in {} is replaced",
                r.root_version,
                r.new_root_key_id,
                r.previous_root_key_id,
                r.list_version,
                unix_date(r.list_expires_unix_s),
                root.display()
            );
            resign_store(
                &dir,
                store.as_deref(),
                expires_in.unwrap_or(MANIFEST_EXPIRY),
            )?;
        }
    }
    Ok(())
}

/// Re-signs every route's current version of `store` with the signer of `dir` (after a
/// rotation), or says how to.
fn resign_store(dir: &Path, store: Option<&Path>, expires_in: Duration) -> Result<()> {
    match store {
        Some(s) => {
            let signer = load_signer(dir)?;
            let store = Store::open(s).with_context(|| format!("store {}", s.display()))?;
            let listing = store.list()?;
            report_skipped(&listing.skipped);
            for rv in &listing.routes {
                let b = store.resign(&rv.route, &signer, expires_in)?;
                println!(
                    "route {}: re-signed as version {} (model of version {})",
                    b.route,
                    b.version,
                    b.rollback_of.unwrap_or(b.version)
                );
            }
            println!("a running registry announces them at its next rescan");
        }
        None => println!(
            "drones take the new key list with the next manifest that carries it: \
             re-sign each route (`skylane registry resign --route R`)"
        ),
    }
    Ok(())
}
