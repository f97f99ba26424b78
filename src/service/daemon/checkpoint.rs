//! Checkpoint files: the daemon's whole state (the filter's particles,
//! weights, time, RNG and history, and the daemon's counters and tick
//! bookkeeping) in one file, written atomically and refused whole when it
//! is not this scenario's or not intact.
//!
//! # Layout
//!
//! All integers little-endian.
//!
//! | bytes | field |
//! |---|---|
//! | 8 | magic `EMLOCCKP` |
//! | 2 | format version, u16 ([`CHECKPOINT_VERSION`]) |
//! | 8 | scenario hash, u64 ([`scenario_hash`]) |
//! | 2 + n | scenario name: u16 length, then UTF-8 |
//! | 8 | body length, u64 |
//! | 4 | CRC-32 (IEEE) of the body, u32 |
//! | body | bincode 2 (standard, fixed-width little-endian integers) of the daemon's snapshot |
//!
//! # Writing
//!
//! [`write_atomic`]: the bytes go to a temporary file in the same
//! directory, which is fsynced, renamed over the target, and the directory
//! fsynced, so a crash at any moment leaves the old checkpoint or the new
//! one, never a mixture.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::model::scenario::Scenario;

/// The first eight bytes of every checkpoint.
pub const MAGIC: [u8; 8] = *b"EMLOCCKP";

/// The layout version this build writes and reads (9: the self-check
/// keeps each receiver's recent outliers and the filter counts them; 8:
/// each prepared
/// sample carries its own noise sigma, from the receiver's measured noise
/// when it sent one; 7: the self-check
/// carries its last inflation over ticks without data; 6: the self-check
/// keeps the open tick's samples, to take a silent tick back, and the
/// filter counts silent ticks; 5: the filter state carries its
/// self-check's windows; 4: the filter's
/// counters count the MCMC proposals evaluated exactly; 3: the daemon counts
/// merged ticks; 2: the filter state
/// carries the phase stages and each prepared sample its phase and chain).
pub const CHECKPOINT_VERSION: u16 = 9;

/// Largest body the decoder accepts, bytes (a length beyond it is refused
/// before anything is allocated).
pub const MAX_BODY_BYTES: usize = 1 << 34;

fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
        .with_limit::<MAX_BODY_BYTES>()
}

/// Why a checkpoint was refused or not written. `Display` is one line.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot read {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("cannot write {path}: {source}")]
    Write { path: String, source: std::io::Error },
    #[error("not an emloc checkpoint (bad magic)")]
    Magic,
    #[error("checkpoint format version {got}; this build reads version {want}")]
    Version { got: u16, want: u16 },
    #[error("truncated: {0}")]
    Truncated(&'static str),
    #[error("checkpoint of scenario {got:?}, not {want:?}")]
    Scenario { got: String, want: String },
    #[error("checkpoint of another version of scenario {name:?} (hash {got:016x}, this one {want:016x})")]
    ScenarioHash { name: String, got: u64, want: u64 },
    #[error("corrupt: body checksum {got:08x}, header says {want:08x}")]
    Checksum { got: u32, want: u32 },
    #[error("corrupt: {0} bytes after the body")]
    Trailing(usize),
    #[error("corrupt body: {0}")]
    Body(String),
    #[error("does not fit the scenario's filter: {0}")]
    Inconsistent(#[from] crate::filter::FilterError),
}

/// FNV-1a, 64 bits.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// What a checkpoint is valid for: the scenario less its `[daemon]` table
/// and its geodetic origin (the daemon's policy may change across a restart; the model, the
/// receivers and the filter may not), as canonical TOML, hashed with FNV-1a.
pub fn scenario_hash(s: &Scenario) -> u64 {
    let mut canonical = s.clone();
    canonical.daemon = Default::default();
    // where the frame sits on the Earth changes no filter state
    (
        canonical.origin_lat_deg,
        canonical.origin_lon_deg,
        canonical.origin_alt_m,
    ) = (None, None, None);
    fnv1a(canonical.to_toml_string().as_bytes())
}

/// The file's bytes for `body` of scenario `s`.
///
/// # Errors
/// [`CheckpointError::Body`] when the body does not serialise.
pub fn encode<T: Serialize>(s: &Scenario, body: &T) -> Result<Vec<u8>, CheckpointError> {
    let body =
        bincode::serde::encode_to_vec(body, bincode_config()).map_err(|e| CheckpointError::Body(e.to_string()))?;
    let name = s.name.as_bytes();
    let mut out = Vec::with_capacity(40 + name.len() + body.len());
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&CHECKPOINT_VERSION.to_le_bytes());
    out.extend_from_slice(&scenario_hash(s).to_le_bytes());
    out.extend_from_slice(&(name.len() as u16).to_le_bytes());
    out.extend_from_slice(name);
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
    out.extend_from_slice(&body);
    Ok(out)
}

/// Read the bytes of a checkpoint of scenario `s`.
///
/// # Errors
/// A [`CheckpointError`] saying why it is refused; never panics, whatever
/// the bytes.
pub fn decode<T: DeserializeOwned>(s: &Scenario, bytes: &[u8]) -> Result<T, CheckpointError> {
    let mut r = bytes;
    let mut take = |n: usize, what: &'static str| -> Result<&[u8], CheckpointError> {
        if r.len() < n {
            return Err(CheckpointError::Truncated(what));
        }
        let (head, rest) = r.split_at(n);
        r = rest;
        Ok(head)
    };
    if take(8, "magic")? != MAGIC {
        return Err(CheckpointError::Magic);
    }
    let version = u16::from_le_bytes(take(2, "version")?.try_into().expect("2 bytes"));
    if version != CHECKPOINT_VERSION {
        return Err(CheckpointError::Version {
            got: version,
            want: CHECKPOINT_VERSION,
        });
    }
    let hash = u64::from_le_bytes(take(8, "scenario hash")?.try_into().expect("8 bytes"));
    let name_len = u16::from_le_bytes(take(2, "scenario name")?.try_into().expect("2 bytes"));
    let name = String::from_utf8_lossy(take(usize::from(name_len), "scenario name")?).into_owned();
    if name != s.name {
        return Err(CheckpointError::Scenario {
            got: name,
            want: s.name.clone(),
        });
    }
    let want_hash = scenario_hash(s);
    if hash != want_hash {
        return Err(CheckpointError::ScenarioHash {
            name,
            got: hash,
            want: want_hash,
        });
    }
    let len = u64::from_le_bytes(take(8, "body length")?.try_into().expect("8 bytes"));
    let crc = u32::from_le_bytes(take(4, "checksum")?.try_into().expect("4 bytes"));
    let len = usize::try_from(len).map_err(|_| CheckpointError::Truncated("body"))?;
    let body = take(len, "body")?;
    let got = crc32fast::hash(body);
    if got != crc {
        return Err(CheckpointError::Checksum { got, want: crc });
    }
    if !r.is_empty() {
        return Err(CheckpointError::Trailing(r.len()));
    }
    let (value, used) = bincode::serde::decode_from_slice(body, bincode_config())
        .map_err(|e| CheckpointError::Body(e.to_string().replace('\n', " ")))?;
    if used != body.len() {
        return Err(CheckpointError::Body(format!(
            "{} bytes left in the body",
            body.len() - used
        )));
    }
    Ok(value)
}

/// Read the checkpoint at `path`; `Ok(None)` when there is no file.
///
/// # Errors
/// [`CheckpointError::Read`] for an unreadable file, else as [`decode`].
pub fn read<T: DeserializeOwned>(s: &Scenario, path: &Path) -> Result<Option<T>, CheckpointError> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => {
            return Err(CheckpointError::Read {
                path: path.display().to_string(),
                source,
            })
        }
    };
    decode(s, &bytes).map(Some)
}

/// The temporary file [`write_atomic`] writes first: `.<name>.tmp` in the
/// same directory.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp"))
}

/// Replace the file at `path` with `bytes` atomically: write a temporary
/// file in the same directory, fsync it, rename it over `path`, fsync the
/// directory.
///
/// # Errors
/// [`CheckpointError::Write`]; the old file is then untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let err = |source| CheckpointError::Write {
        path: path.display().to_string(),
        source,
    };
    let tmp = temp_path(path);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)?;
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        std::fs::File::open(dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    struct Body {
        tick: u64,
        values: Vec<f64>,
    }

    fn body() -> Body {
        Body {
            tick: 42,
            values: vec![1.0, -2.5, 1e300],
        }
    }

    /// A fresh directory, removed with what is in it when dropped (a
    /// failing test unwinds through the drop too).
    fn dir() -> tempfile::TempDir {
        tempfile::Builder::new()
            .prefix("emloc-ckpt-unit-")
            .tempdir()
            .expect("a temporary directory")
    }

    #[test]
    fn round_trips_through_a_file() {
        let s = Scenario::paper();
        let dir = dir();
        let path = dir.path().join("a.ckpt");
        write_atomic(&path, &encode(&s, &body()).unwrap()).unwrap();
        assert!(!temp_path(&path).exists());
        let back: Option<Body> = read(&s, &path).unwrap();
        assert_eq!(back, Some(body()));
        // a second write replaces the first
        let b2 = Body {
            tick: 43,
            values: vec![],
        };
        write_atomic(&path, &encode(&s, &b2).unwrap()).unwrap();
        assert_eq!(read::<Body>(&s, &path).unwrap(), Some(b2));
        assert!(read::<Body>(&s, &path.with_extension("none")).unwrap().is_none());
    }

    #[test]
    fn the_header_is_as_documented() {
        let s = Scenario::paper();
        let b = encode(&s, &body()).unwrap();
        assert_eq!(&b[..8], b"EMLOCCKP");
        assert_eq!(&b[8..10], &9u16.to_le_bytes());
        assert_eq!(&b[10..18], &scenario_hash(&s).to_le_bytes());
        assert_eq!(&b[18..20], &5u16.to_le_bytes());
        assert_eq!(&b[20..25], b"paper");
        let len = u64::from_le_bytes(b[25..33].try_into().unwrap()) as usize;
        assert_eq!(b.len(), 37 + len);
        assert_eq!(&b[33..37], &crc32fast::hash(&b[37..]).to_le_bytes());
    }

    #[test]
    fn corrupt_and_foreign_checkpoints_are_refused_with_a_reason() {
        let s = Scenario::paper();
        let good = encode(&s, &body()).unwrap();
        let msg = |bytes: &[u8], s: &Scenario| decode::<Body>(s, bytes).unwrap_err().to_string();
        let mut bad = good.clone();
        bad[0] = b'X';
        assert_eq!(msg(&bad, &s), "not an emloc checkpoint (bad magic)");
        let mut bad = good.clone();
        bad[8] = 8;
        assert!(msg(&bad, &s).contains("version 8"), "{}", msg(&bad, &s));
        let mut bad = good.clone();
        let last = bad.len() - 3;
        bad[last] ^= 0xff;
        assert!(msg(&bad, &s).starts_with("corrupt: body checksum"), "{}", msg(&bad, &s));
        for cut in 0..good.len() {
            let e = msg(&good[..cut], &s);
            assert!(e.contains("truncated") || e.contains("magic"), "cut {cut}: {e}");
        }
        let mut long = good.clone();
        long.push(0);
        assert!(msg(&long, &s).contains("after the body"));
        // another scenario, and another version of this one
        let mut other = s.clone();
        other.name = "other".into();
        assert!(msg(&good, &other).contains("checkpoint of scenario \"paper\", not \"other\""));
        let mut changed = s.clone();
        changed.filter.particles = 999;
        assert!(msg(&good, &changed).contains("another version of scenario"));
        // the daemon table may change
        let mut policy = s.clone();
        policy.daemon.checkpoint_every_s = 1.0;
        assert_eq!(decode::<Body>(&policy, &good).unwrap(), body());
        // a body of another type
        let e = decode::<(u64, String, Vec<u8>)>(&s, &good).unwrap_err().to_string();
        assert!(e.starts_with("corrupt body"), "{e}");
        for m in [msg(&bad, &s), e] {
            assert!(!m.contains('\n'));
        }
    }
}
