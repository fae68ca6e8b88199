//! The artifact of a model: a model directory (the models crate's manifest JSON plus
//! safetensors weights, any plain files) packed into one deterministic byte string, whose
//! sha256 is the model's identity.
//!
//! Format (all integers little-endian):
//! ```text
//! magic  "SKYLANE-MODEL-ARCHIVE v1\n"
//! entry* (sorted by path, byte order):
//!   u32 path length, path (UTF-8, '/'-separated, relative, no "." / ".." / empty parts),
//!   u64 file size, file bytes
//! ```
//! Only file paths and contents enter the identity: no times, owners or modes, so the same
//! directory packs to the same bytes on every machine, and an unpacked artifact packs back
//! to exactly the bytes it came from (that is how a drone re-checks its cached model).

use crate::error::{ArchiveError, IoError};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Component, Path, PathBuf};

/// The first bytes of every archive.
pub const MAGIC: &[u8] = b"SKYLANE-MODEL-ARCHIVE v1\n";

/// Lowercase hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// True when `s` looks like a lowercase hex sha256 (64 hex digits).
pub fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

fn collect(
    root: &Path,
    dir: &Path,
    out: &mut BTreeMap<String, PathBuf>,
) -> Result<(), ArchiveError> {
    let rd = std::fs::read_dir(dir).map_err(|e| IoError::new("read dir", dir, e))?;
    for entry in rd {
        let entry = entry.map_err(|e| IoError::new("read dir", dir, e))?;
        let path = entry.path();
        let ft = entry
            .file_type()
            .map_err(|e| IoError::new("stat", &path, e))?;
        if ft.is_dir() {
            collect(root, &path, out)?;
        } else if ft.is_file() {
            let rel = path.strip_prefix(root).unwrap_or(&path);
            let mut parts = Vec::new();
            for c in rel.components() {
                match c {
                    Component::Normal(s) => parts.push(
                        s.to_str()
                            .ok_or_else(|| ArchiveError::BadName(s.to_string_lossy().into()))?
                            .to_string(),
                    ),
                    _ => return Err(ArchiveError::BadName(rel.display().to_string())),
                }
            }
            out.insert(parts.join("/"), path);
        } else {
            return Err(ArchiveError::NotPlain(path));
        }
    }
    Ok(())
}

/// Packs every plain file under `dir` into the deterministic archive.
pub fn pack_dir(dir: &Path) -> Result<Vec<u8>, ArchiveError> {
    let mut files = BTreeMap::new();
    collect(dir, dir, &mut files)?;
    if files.is_empty() {
        return Err(ArchiveError::Empty(dir.to_path_buf()));
    }
    let mut out = MAGIC.to_vec();
    for (name, path) in files {
        let bytes = std::fs::read(&path).map_err(|e| IoError::new("read", &path, e))?;
        out.extend_from_slice(&(name.len() as u32).to_le_bytes());
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
        out.extend_from_slice(&bytes);
    }
    Ok(out)
}

/// One file of an archive, borrowed from its bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry<'a> {
    /// Relative '/'-separated path.
    pub path: &'a str,
    /// File contents.
    pub bytes: &'a [u8],
}

fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('/')
        && !name.contains('\\')
        && !name.contains('\0')
        && name
            .split('/')
            .all(|p| !p.is_empty() && p != "." && p != "..")
}

/// Parses an archive, checking names, order-independence of duplicates and truncation.
pub fn parse(bytes: &[u8]) -> Result<Vec<Entry<'_>>, ArchiveError> {
    if !bytes.starts_with(MAGIC) {
        return Err(ArchiveError::BadMagic);
    }
    let mut pos = MAGIC.len();
    let mut entries: Vec<Entry<'_>> = Vec::new();
    let take = |pos: &mut usize, n: usize| -> Result<&[u8], ArchiveError> {
        let end = pos.checked_add(n).ok_or(ArchiveError::Truncated(*pos))?;
        let s = bytes.get(*pos..end).ok_or(ArchiveError::Truncated(*pos))?;
        *pos = end;
        Ok(s)
    };
    while pos < bytes.len() {
        let len_b = take(&mut pos, 4)?;
        let len = u32::from_le_bytes([len_b[0], len_b[1], len_b[2], len_b[3]]) as usize;
        let name_b = take(&mut pos, len)?;
        let name = std::str::from_utf8(name_b)
            .map_err(|_| ArchiveError::BadName(String::from_utf8_lossy(name_b).into()))?;
        if !valid_name(name) {
            return Err(ArchiveError::BadName(name.into()));
        }
        let size_b = take(&mut pos, 8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(size_b);
        let size =
            usize::try_from(u64::from_le_bytes(a)).map_err(|_| ArchiveError::Truncated(pos))?;
        let data = take(&mut pos, size)?;
        if let Some(prev) = entries.last() {
            if prev.path == name {
                return Err(ArchiveError::Duplicate(name.into()));
            }
            if prev.path > name {
                // Not the canonical order: it could not hash like the directory it unpacks to.
                return Err(ArchiveError::BadName(format!(
                    "{name} (entries out of order)"
                )));
            }
        }
        entries.push(Entry {
            path: name,
            bytes: data,
        });
    }
    Ok(entries)
}

/// Unpacks an archive into `dest` (which must not exist yet), fsyncing every file.
pub fn unpack(bytes: &[u8], dest: &Path) -> Result<(), ArchiveError> {
    let entries = parse(bytes)?;
    std::fs::create_dir_all(dest).map_err(|e| IoError::new("create dir", dest, e))?;
    for e in entries {
        let path = dest.join(e.path);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|er| IoError::new("create dir", parent, er))?;
        }
        let mut f = std::fs::File::create(&path).map_err(|er| IoError::new("create", &path, er))?;
        f.write_all(e.bytes)
            .and_then(|_| f.sync_all())
            .map_err(|er| IoError::new("write", &path, er))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model_dir() -> tempfile::TempDir {
        let d = tempfile::tempdir().expect("tmp");
        std::fs::write(d.path().join("manifest.json"), b"{}").expect("w");
        std::fs::create_dir(d.path().join("sub")).expect("mk");
        std::fs::write(d.path().join("sub/head.safetensors"), vec![7u8; 1000]).expect("w");
        d
    }

    #[test]
    fn pack_is_deterministic_and_round_trips() {
        let d = model_dir();
        let a = pack_dir(d.path()).expect("pack");
        assert_eq!(a, pack_dir(d.path()).expect("pack"));
        let out = tempfile::tempdir().expect("tmp");
        let dest = out.path().join("m");
        unpack(&a, &dest).expect("unpack");
        assert_eq!(pack_dir(&dest).expect("repack"), a);
        // A changed byte changes the identity.
        std::fs::write(dest.join("sub/head.safetensors"), vec![8u8; 1000]).expect("w");
        assert_ne!(sha256_hex(&pack_dir(&dest).expect("p")), sha256_hex(&a));
    }

    #[test]
    fn truncation_and_bad_names_refused() {
        let d = model_dir();
        let a = pack_dir(d.path()).expect("pack");
        for cut in [a.len() - 1, a.len() - 500, MAGIC.len() + 2] {
            assert!(
                matches!(parse(&a[..cut]), Err(ArchiveError::Truncated(_))),
                "cut {cut}"
            );
        }
        assert!(matches!(parse(b"nope"), Err(ArchiveError::BadMagic)));
        let mut evil = MAGIC.to_vec();
        let name = b"../etc/passwd";
        evil.extend_from_slice(&(name.len() as u32).to_le_bytes());
        evil.extend_from_slice(name);
        evil.extend_from_slice(&1u64.to_le_bytes());
        evil.push(0);
        assert!(matches!(parse(&evil), Err(ArchiveError::BadName(_))));
    }

    #[test]
    fn sha_hex_check() {
        assert!(is_sha256_hex(&sha256_hex(b"x")));
        assert!(!is_sha256_hex("ABC"));
    }
}
