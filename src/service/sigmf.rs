//! SigMF 1.x recordings (docs/SIGNALS.md): the metadata's serde types, a
//! reader that streams windows of the data file (it seeks and reads what a
//! window needs, never the whole file), and a writer.
//!
//! A recording is a pair `NAME.sigmf-meta` (JSON: `global`, `captures`,
//! `annotations`) and `NAME.sigmf-data` (the samples, interleaved I/Q).
//! The core keys this module reads and writes:
//!
//! - global: `core:datatype` (required: `c` followed by `f32|f64|i32|i16|u32|u16|i8|u8`
//!   and `_le|_be`, no suffix for 8-bit types), `core:version` (required),
//!   `core:sample_rate`, `core:num_channels`, `core:trailing_bytes`, and
//!   the descriptive strings; every other key is kept as it is;
//! - captures: `core:sample_start` (required), `core:frequency`,
//!   `core:datetime` (RFC 3339, any fraction of a second),
//!   `core:header_bytes`, `core:global_index`, `core:geolocation` (a GeoJSON
//!   point: `{"type": "Point", "coordinates": [lon, lat, alt]}`);
//! - annotations: `core:sample_start`, `core:sample_count`, the frequency
//!   edges, `core:label`, `core:comment`, `core:generator`.
//!
//! Integer samples are read as counts, unsigned ones about their middle
//! (cu8: u - 127.5, as rtl_tcp's): a recording's scale is the receiver's
//! business (`emloc-rx --iq-scale`). Real-valued (`r...`) data are refused:
//! they are not a complex envelope.
//!
//! Nothing here panics on a file: every failure is a [`SigmfError`] whose
//! `Display` is one line naming the file and what is wrong.

use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// The SigMF version this module writes.
pub const SIGMF_VERSION: &str = "1.2.0";

/// Largest metadata file read, bytes (a recording's meta is kilobytes to
/// a few megabytes; anything larger is not one).
pub const MAX_META_BYTES: u64 = 256 << 20;

/// Why a recording cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum SigmfError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not SigMF metadata: {message}")]
    Json { path: String, message: String },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("{path}: core:datatype {datatype:?} is not a SigMF datatype ({why})")]
    Datatype {
        path: String,
        datatype: String,
        why: String,
    },
    #[error(
        "{path}: the data file has {bytes} bytes, which disagrees with the meta: {why} (a truncated or wrong data file?)"
    )]
    Size { path: String, bytes: u64, why: String },
}

/// A GeoJSON point (RFC 7946): longitude, latitude in degrees (WGS 84) and
/// optionally the height above the ellipsoid, m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeoPoint {
    #[serde(rename = "type")]
    pub kind: String,
    pub coordinates: Vec<f64>,
}

impl GeoPoint {
    pub fn new(lat_deg: f64, lon_deg: f64, alt_m: f64) -> Self {
        Self {
            kind: "Point".into(),
            coordinates: vec![lon_deg, lat_deg, alt_m],
        }
    }

    /// (lat, lon, alt) in degrees and metres; `None` unless a point with 2
    /// or 3 finite coordinates in range (alt 0 when absent).
    pub fn lat_lon_alt(&self) -> Option<(f64, f64, f64)> {
        if self.kind != "Point" || !(2..=3).contains(&self.coordinates.len()) {
            return None;
        }
        let (lon, lat) = (self.coordinates[0], self.coordinates[1]);
        let alt = self.coordinates.get(2).copied().unwrap_or(0.0);
        let ok = lon.is_finite()
            && lat.is_finite()
            && alt.is_finite()
            && (-90.0..=90.0).contains(&lat)
            && (-180.0..=180.0).contains(&lon);
        ok.then_some((lat, lon, alt))
    }
}

/// `core:extensions` entries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Extension {
    pub name: String,
    pub version: String,
    pub optional: bool,
}

type Extra = serde_json::Map<String, serde_json::Value>;

/// The `global` object.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Global {
    /// Required by the spec; `None` here only so that a missing one gets
    /// this module's message, not serde's.
    #[serde(rename = "core:datatype", default, skip_serializing_if = "Option::is_none")]
    pub datatype: Option<String>,
    #[serde(rename = "core:version", default)]
    pub version: String,
    #[serde(rename = "core:sample_rate", default, skip_serializing_if = "Option::is_none")]
    pub sample_rate: Option<f64>,
    #[serde(rename = "core:num_channels", default, skip_serializing_if = "Option::is_none")]
    pub num_channels: Option<u64>,
    #[serde(rename = "core:offset", default, skip_serializing_if = "Option::is_none")]
    pub offset: Option<u64>,
    #[serde(rename = "core:trailing_bytes", default, skip_serializing_if = "Option::is_none")]
    pub trailing_bytes: Option<u64>,
    #[serde(rename = "core:sha512", default, skip_serializing_if = "Option::is_none")]
    pub sha512: Option<String>,
    #[serde(rename = "core:description", default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    #[serde(rename = "core:author", default, skip_serializing_if = "Option::is_none")]
    pub author: Option<String>,
    #[serde(rename = "core:recorder", default, skip_serializing_if = "Option::is_none")]
    pub recorder: Option<String>,
    #[serde(rename = "core:hw", default, skip_serializing_if = "Option::is_none")]
    pub hw: Option<String>,
    #[serde(rename = "core:license", default, skip_serializing_if = "Option::is_none")]
    pub license: Option<String>,
    #[serde(rename = "core:dataset", default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<String>,
    #[serde(rename = "core:metadata_only", default, skip_serializing_if = "Option::is_none")]
    pub metadata_only: Option<bool>,
    #[serde(rename = "core:geolocation", default, skip_serializing_if = "Option::is_none")]
    pub geolocation: Option<GeoPoint>,
    #[serde(rename = "core:extensions", default, skip_serializing_if = "Vec::is_empty")]
    pub extensions: Vec<Extension>,
    /// Every other key (other namespaces), kept.
    #[serde(flatten)]
    pub other: Extra,
}

/// One `captures` entry: a segment of the data with its own tuning, time
/// and place.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Capture {
    #[serde(rename = "core:sample_start")]
    pub sample_start: u64,
    #[serde(rename = "core:global_index", default, skip_serializing_if = "Option::is_none")]
    pub global_index: Option<u64>,
    #[serde(rename = "core:header_bytes", default, skip_serializing_if = "Option::is_none")]
    pub header_bytes: Option<u64>,
    /// Centre frequency, Hz.
    #[serde(rename = "core:frequency", default, skip_serializing_if = "Option::is_none")]
    pub frequency: Option<f64>,
    /// UTC time of the capture's first sample, RFC 3339.
    #[serde(rename = "core:datetime", default, skip_serializing_if = "Option::is_none")]
    pub datetime: Option<String>,
    #[serde(rename = "core:geolocation", default, skip_serializing_if = "Option::is_none")]
    pub geolocation: Option<GeoPoint>,
    #[serde(flatten)]
    pub other: Extra,
}

/// One `annotations` entry.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Annotation {
    #[serde(rename = "core:sample_start")]
    pub sample_start: u64,
    #[serde(rename = "core:sample_count", default, skip_serializing_if = "Option::is_none")]
    pub sample_count: Option<u64>,
    #[serde(rename = "core:freq_lower_edge", default, skip_serializing_if = "Option::is_none")]
    pub freq_lower_edge: Option<f64>,
    #[serde(rename = "core:freq_upper_edge", default, skip_serializing_if = "Option::is_none")]
    pub freq_upper_edge: Option<f64>,
    #[serde(rename = "core:label", default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    #[serde(rename = "core:comment", default, skip_serializing_if = "Option::is_none")]
    pub comment: Option<String>,
    #[serde(rename = "core:generator", default, skip_serializing_if = "Option::is_none")]
    pub generator: Option<String>,
    #[serde(flatten)]
    pub other: Extra,
}

/// A whole `.sigmf-meta` document.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Meta {
    pub global: Global,
    #[serde(default)]
    pub captures: Vec<Capture>,
    #[serde(default)]
    pub annotations: Vec<Annotation>,
}

/// The scalar type of one I or Q value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scalar {
    F32,
    F64,
    I32,
    I16,
    I8,
    U32,
    U16,
    U8,
}

impl Scalar {
    pub fn bytes(self) -> usize {
        match self {
            Scalar::F64 => 8,
            Scalar::F32 | Scalar::I32 | Scalar::U32 => 4,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I8 | Scalar::U8 => 1,
        }
    }
}

/// A complex `core:datatype`: scalar and byte order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DataType {
    pub scalar: Scalar,
    pub big_endian: bool,
}

impl DataType {
    /// Parse `core:datatype`.
    ///
    /// # Errors
    /// Why it is not a complex SigMF datatype, as one phrase.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (kind, rest) = s.split_at_checked(1).ok_or("empty")?;
        let (scalar, endian) = match rest.split_once('_') {
            Some((a, b)) => (a, Some(b)),
            None => (rest, None),
        };
        let scalar = match scalar {
            "f32" => Scalar::F32,
            "f64" => Scalar::F64,
            "i32" => Scalar::I32,
            "i16" => Scalar::I16,
            "i8" => Scalar::I8,
            "u32" => Scalar::U32,
            "u16" => Scalar::U16,
            "u8" => Scalar::U8,
            _ => {
                return Err(format!(
                    "unknown sample type {scalar:?}: f32, f64, i32, i16, i8, u32, u16 or u8"
                ))
            }
        };
        let big_endian = match (endian, scalar.bytes()) {
            (None, 1) => false,
            (Some("le"), n) if n > 1 => false,
            (Some("be"), n) if n > 1 => true,
            (None, _) => return Err("a multi-byte type needs _le or _be".into()),
            (Some(e), 1) => return Err(format!("an 8-bit type has no byte order, got _{e}")),
            (Some(e), _) => return Err(format!("byte order must be _le or _be, got _{e}")),
        };
        match kind {
            "c" => Ok(Self { scalar, big_endian }),
            "r" => Err("real samples are not a complex envelope: emloc reads complex (c...) data only".into()),
            _ => Err(format!("must start with c (complex) or r (real), got {kind:?}")),
        }
    }

    /// The canonical name (`cf32_le`, `cu8`).
    pub fn name(self) -> String {
        let s = match self.scalar {
            Scalar::F32 => "f32",
            Scalar::F64 => "f64",
            Scalar::I32 => "i32",
            Scalar::I16 => "i16",
            Scalar::I8 => "i8",
            Scalar::U32 => "u32",
            Scalar::U16 => "u16",
            Scalar::U8 => "u8",
        };
        match (self.scalar.bytes(), self.big_endian) {
            (1, _) => format!("c{s}"),
            (_, false) => format!("c{s}_le"),
            (_, true) => format!("c{s}_be"),
        }
    }

    /// Bytes of one complex sample (one channel).
    pub fn sample_bytes(self) -> usize {
        2 * self.scalar.bytes()
    }

    fn value(self, b: &[u8]) -> f64 {
        macro_rules! read {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if self.big_endian {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            }};
        }
        match self.scalar {
            Scalar::F32 => f64::from(read!(f32, 4)),
            Scalar::F64 => read!(f64, 8),
            Scalar::I32 => f64::from(read!(i32, 4)),
            Scalar::I16 => f64::from(read!(i16, 2)),
            Scalar::I8 => f64::from(b[0] as i8),
            Scalar::U32 => f64::from(read!(u32, 4)) - 2_147_483_647.5,
            Scalar::U16 => f64::from(read!(u16, 2)) - 32_767.5,
            Scalar::U8 => f64::from(b[0]) - 127.5,
        }
    }

    /// Decode interleaved I/Q bytes (a whole number of samples of one
    /// channel) into complex values.
    pub fn decode(self, bytes: &[u8], out: &mut Vec<Complex64>) {
        let w = self.scalar.bytes();
        out.extend(
            bytes
                .chunks_exact(2 * w)
                .map(|c| Complex64::new(self.value(&c[..w]), self.value(&c[w..]))),
        );
    }

    /// Encode complex values, rounding and saturating for integer types.
    /// Returns how many parts were clipped.
    pub fn encode(self, values: &[Complex64], out: &mut Vec<u8>) -> u64 {
        let mut clipped = 0;
        let mut put = |v: f64| {
            macro_rules! int {
                ($t:ty, $mid:expr) => {{
                    let x = (v + $mid).round();
                    let (lo, hi) = (<$t>::MIN as f64, <$t>::MAX as f64);
                    if x < lo || x > hi {
                        clipped += 1;
                    }
                    let x = x.clamp(lo, hi) as $t;
                    if self.big_endian {
                        out.extend_from_slice(&x.to_be_bytes())
                    } else {
                        out.extend_from_slice(&x.to_le_bytes())
                    }
                }};
            }
            match self.scalar {
                Scalar::F32 => {
                    let x = v as f32;
                    if self.big_endian {
                        out.extend_from_slice(&x.to_be_bytes())
                    } else {
                        out.extend_from_slice(&x.to_le_bytes())
                    }
                }
                Scalar::F64 => {
                    if self.big_endian {
                        out.extend_from_slice(&v.to_be_bytes())
                    } else {
                        out.extend_from_slice(&v.to_le_bytes())
                    }
                }
                Scalar::I32 => int!(i32, 0.0),
                Scalar::I16 => int!(i16, 0.0),
                Scalar::I8 => int!(i8, 0.0),
                Scalar::U32 => int!(u32, 2_147_483_647.5),
                Scalar::U16 => int!(u16, 32_767.5),
                Scalar::U8 => int!(u8, 127.5),
            }
        };
        for v in values {
            put(v.re);
            put(v.im);
        }
        clipped
    }
}

/// The data file that goes with a meta file: the same stem, `.sigmf-data`.
pub fn data_path(meta: &Path) -> PathBuf {
    let s = meta.to_string_lossy();
    match s.strip_suffix(".sigmf-meta") {
        Some(stem) => PathBuf::from(format!("{stem}.sigmf-data")),
        None => meta.with_extension("sigmf-data"),
    }
}

/// Parse a datetime string (RFC 3339: `Z` or an offset `+HH:MM`, any
/// fraction of a second) as time since the Unix epoch, to the nanosecond:
/// (whole seconds, nanoseconds). Times before 1970 are refused.
pub fn parse_datetime(s: &str) -> Option<(i64, u32)> {
    let s = s.trim();
    let n = s.len();
    let (body, offset_s) = if s.ends_with(['Z', 'z']) {
        (s.get(..n - 1)?, 0i64)
    } else {
        let (body, off) = (s.get(..n.checked_sub(6)?)?, s.get(n - 6..)?.as_bytes());
        let sign = match off[0] {
            b'+' => 1,
            b'-' => -1,
            _ => return None,
        };
        let digits = |a: u8, b: u8| -> Option<i64> {
            (a.is_ascii_digit() && b.is_ascii_digit()).then(|| i64::from(a - b'0') * 10 + i64::from(b - b'0'))
        };
        if off[3] != b':' {
            return None;
        }
        let (h, m) = (digits(off[1], off[2])?, digits(off[4], off[5])?);
        (body, sign * (h * 3600 + m * 60))
    };
    let t = humantime::parse_rfc3339(&format!("{body}Z")).ok()?;
    let d = t.duration_since(std::time::UNIX_EPOCH).ok()?;
    Some((i64::try_from(d.as_secs()).ok()? - offset_s, d.subsec_nanos()))
}

/// Format time since the Unix epoch (whole seconds, nanoseconds) as RFC
/// 3339 UTC with nine fraction digits (times before 1970 as 1970).
pub fn format_datetime(secs: i64, nanos: u32) -> String {
    let d = std::time::Duration::new(u64::try_from(secs).unwrap_or(0), nanos.min(999_999_999));
    humantime::format_rfc3339_nanos(std::time::UNIX_EPOCH + d).to_string()
}

/// A capture placed in the data file and on the clock.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Index into [`Meta::captures`].
    pub capture: usize,
    /// First sample (the recording's sample index) and count.
    pub sample_start: u64,
    pub samples: u64,
    /// Byte offset of its first sample in the data file.
    pub byte_start: u64,
    /// Its first sample's time: whole seconds and nanoseconds since the Unix
    /// epoch when the capture has `core:datetime`, else `None`.
    pub datetime: Option<(i64, u32)>,
    pub frequency_hz: Option<f64>,
}

/// An open recording: its metadata, datatype, and where each capture's
/// samples are in the data file, which is read a window at a time.
#[derive(Debug)]
pub struct Reader {
    pub meta: Meta,
    pub datatype: DataType,
    pub sample_rate_hz: f64,
    pub channels: u64,
    pub segments: Vec<Segment>,
    data: File,
    data_path: String,
    /// Samples in the data file (per channel).
    pub total_samples: u64,
}

impl Reader {
    /// Open `meta_path` and its data file, and check that they agree.
    ///
    /// # Errors
    /// [`SigmfError`] for unreadable files, bad JSON, a missing or unknown
    /// datatype, no sample rate, captures out of order, or a data file
    /// whose size disagrees with the meta.
    pub fn open(meta_path: &Path) -> Result<Self, SigmfError> {
        let path = meta_path.display().to_string();
        let io = |source| SigmfError::Io {
            path: path.clone(),
            source,
        };
        let f = File::open(meta_path).map_err(io)?;
        let mut text = String::new();
        f.take(MAX_META_BYTES + 1).read_to_string(&mut text).map_err(io)?;
        if text.len() as u64 > MAX_META_BYTES {
            return Err(SigmfError::Invalid {
                path,
                message: format!("metadata larger than {MAX_META_BYTES} bytes"),
            });
        }
        let meta = parse_meta(&text, &path)?;
        let data_path = data_path(meta_path);
        Self::with_data(meta, &path, &data_path)
    }

    /// Open a recording whose metadata is already parsed.
    ///
    /// # Errors
    /// As [`Reader::open`].
    pub fn with_data(meta: Meta, meta_name: &str, data_path: &Path) -> Result<Self, SigmfError> {
        let invalid = |message: String| SigmfError::Invalid {
            path: meta_name.to_string(),
            message,
        };
        let name =
            meta.global.datatype.as_deref().ok_or_else(|| {
                invalid("global has no core:datatype (required: e.g. \"cf32_le\", \"ci16_le\")".into())
            })?;
        let datatype = DataType::parse(name).map_err(|why| SigmfError::Datatype {
            path: meta_name.to_string(),
            datatype: name.to_string(),
            why,
        })?;
        let sample_rate_hz = meta
            .global
            .sample_rate
            .ok_or_else(|| invalid("global has no core:sample_rate: the samples' times are unknown".into()))?;
        if !(sample_rate_hz.is_finite() && sample_rate_hz > 0.0) {
            return Err(invalid(format!(
                "core:sample_rate must be > 0 Hz, got {sample_rate_hz}"
            )));
        }
        let channels = meta.global.num_channels.unwrap_or(1);
        if channels == 0 || channels > 1 << 16 {
            return Err(invalid(format!("core:num_channels must be 1 to 65536, got {channels}")));
        }
        if meta.global.metadata_only == Some(true) {
            return Err(invalid(
                "core:metadata_only is true: this recording has no samples".into(),
            ));
        }
        let dpath = data_path.display().to_string();
        let data = File::open(data_path).map_err(|source| SigmfError::Io {
            path: dpath.clone(),
            source,
        })?;
        let bytes = data
            .metadata()
            .map_err(|source| SigmfError::Io {
                path: dpath.clone(),
                source,
            })?
            .len();
        let frame = datatype.sample_bytes() as u64 * channels;
        let headers: u64 = meta.captures.iter().filter_map(|c| c.header_bytes).sum();
        let trailing = meta.global.trailing_bytes.unwrap_or(0);
        let size_error = |why: String| SigmfError::Size {
            path: dpath.clone(),
            bytes,
            why,
        };
        let payload = bytes
            .checked_sub(headers.saturating_add(trailing))
            .ok_or_else(|| size_error(format!("{headers} header and {trailing} trailing bytes alone are more")))?;
        if payload % frame != 0 {
            return Err(size_error(format!(
                "{payload} bytes of samples are not a whole number of {frame}-byte {} samples",
                datatype.name()
            )));
        }
        let total_samples = payload / frame;
        let mut segments = Vec::with_capacity(meta.captures.len().max(1));
        let captures: Vec<Capture> = if meta.captures.is_empty() {
            vec![Capture::default()]
        } else {
            meta.captures.clone()
        };
        let mut byte = 0u64;
        for (i, c) in captures.iter().enumerate() {
            if i > 0 && c.sample_start <= captures[i - 1].sample_start {
                return Err(invalid(format!(
                    "capture {i} starts at sample {}, not after capture {}'s {}: captures must be in order",
                    c.sample_start,
                    i - 1,
                    captures[i - 1].sample_start
                )));
            }
            let end = captures.get(i + 1).map_or(total_samples, |n| n.sample_start);
            if c.sample_start >= total_samples || end > total_samples {
                return Err(size_error(format!(
                    "capture {i} covers samples {} to {end}, but the file holds {total_samples}",
                    c.sample_start
                )));
            }
            byte += c.header_bytes.unwrap_or(0);
            let datetime = match &c.datetime {
                Some(s) => Some(
                    parse_datetime(s)
                        .ok_or_else(|| invalid(format!("capture {i}: core:datetime {s:?} is not an RFC 3339 time")))?,
                ),
                None => None,
            };
            if let Some(f) = c.frequency {
                if !f.is_finite() {
                    return Err(invalid(format!("capture {i}: core:frequency is not finite")));
                }
            }
            if let Some(g) = &c.geolocation {
                if g.lat_lon_alt().is_none() {
                    return Err(invalid(format!(
                        "capture {i}: core:geolocation is not a GeoJSON point [lon, lat(, alt)] in range"
                    )));
                }
            }
            segments.push(Segment {
                capture: i,
                sample_start: c.sample_start,
                samples: end - c.sample_start,
                byte_start: byte + c.sample_start * frame,
                datetime,
                frequency_hz: c.frequency,
            });
        }
        for (i, a) in meta.annotations.iter().enumerate() {
            let end = a.sample_start.saturating_add(a.sample_count.unwrap_or(0));
            if a.sample_start > total_samples || end > total_samples {
                return Err(size_error(format!(
                    "annotation {i} covers samples {} to {end}, but the file holds {total_samples}",
                    a.sample_start
                )));
            }
        }
        Ok(Self {
            meta,
            datatype,
            sample_rate_hz,
            channels,
            segments,
            data,
            data_path: dpath,
            total_samples,
        })
    }

    /// Samples `[start, start + count)` of segment `seg`, channel
    /// `channel`, appended to `out`: one seek and one read.
    ///
    /// # Errors
    /// [`SigmfError::Io`] when the file cannot be read (it shrank), or
    /// [`SigmfError::Invalid`] for a range outside the segment.
    pub fn read(
        &mut self,
        seg: usize,
        start: u64,
        count: u64,
        channel: u64,
        out: &mut Vec<Complex64>,
    ) -> Result<(), SigmfError> {
        let s = self.segments.get(seg).ok_or_else(|| SigmfError::Invalid {
            path: self.data_path.clone(),
            message: format!("no capture {seg}"),
        })?;
        if start.saturating_add(count) > s.samples || channel >= self.channels {
            return Err(SigmfError::Invalid {
                path: self.data_path.clone(),
                message: format!(
                    "samples {start}..{} of capture {seg} (it has {}) channel {channel}",
                    start + count,
                    s.samples
                ),
            });
        }
        let frame = self.datatype.sample_bytes() as u64 * self.channels;
        let io = |source| SigmfError::Io {
            path: self.data_path.clone(),
            source,
        };
        self.data
            .seek(SeekFrom::Start(s.byte_start + start * frame))
            .map_err(io)?;
        let mut buf = vec![0u8; (count * frame) as usize];
        self.data.read_exact(&mut buf).map_err(io)?;
        if self.channels == 1 {
            self.datatype.decode(&buf, out);
        } else {
            let w = self.datatype.sample_bytes();
            let off = channel as usize * w;
            for f in buf.chunks_exact(frame as usize) {
                self.datatype.decode(&f[off..off + w], out);
            }
        }
        Ok(())
    }
}

/// Parse metadata text.
///
/// # Errors
/// [`SigmfError::Json`] naming the JSON path of the first problem.
pub fn parse_meta(text: &str, path: &str) -> Result<Meta, SigmfError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| SigmfError::Json {
        path: path.to_string(),
        message: format!("at {}: {}", e.path(), e.inner()),
    })
}

/// Writes a recording: samples appended to the data file, captures and
/// annotations collected, the meta written by [`Writer::finish`].
pub struct Writer {
    meta: Meta,
    meta_path: PathBuf,
    data_path: String,
    data: BufWriter<File>,
    datatype: DataType,
    samples: u64,
    buf: Vec<u8>,
    /// Integer parts that did not fit the datatype and were saturated.
    pub clipped: u64,
}

impl Writer {
    /// Start `meta_path` (`NAME.sigmf-meta`) and its data file.
    ///
    /// # Errors
    /// [`SigmfError::Io`] when the data file cannot be created.
    pub fn create(meta_path: &Path, datatype: DataType, sample_rate_hz: f64) -> Result<Self, SigmfError> {
        let dpath = data_path(meta_path);
        let data = File::create(&dpath).map_err(|source| SigmfError::Io {
            path: dpath.display().to_string(),
            source,
        })?;
        let meta = Meta {
            global: Global {
                datatype: Some(datatype.name()),
                version: SIGMF_VERSION.into(),
                sample_rate: Some(sample_rate_hz),
                num_channels: Some(1),
                recorder: Some(format!("emloc {}", env!("CARGO_PKG_VERSION"))),
                ..Global::default()
            },
            captures: Vec::new(),
            annotations: Vec::new(),
        };
        Ok(Self {
            meta,
            meta_path: meta_path.to_path_buf(),
            data_path: dpath.display().to_string(),
            data: BufWriter::new(data),
            datatype,
            samples: 0,
            buf: Vec::new(),
            clipped: 0,
        })
    }

    /// The global object, to fill in descriptions.
    pub fn global_mut(&mut self) -> &mut Global {
        &mut self.meta.global
    }

    /// Samples written so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Begin a capture at the next sample (its `core:sample_start` is set
    /// here).
    pub fn capture(&mut self, mut c: Capture) {
        c.sample_start = self.samples;
        self.meta.captures.push(c);
    }

    pub fn annotate(&mut self, a: Annotation) {
        self.meta.annotations.push(a);
    }

    /// Append samples.
    ///
    /// # Errors
    /// [`SigmfError::Io`].
    pub fn write(&mut self, values: &[Complex64]) -> Result<(), SigmfError> {
        self.buf.clear();
        self.clipped += self.datatype.encode(values, &mut self.buf);
        self.data.write_all(&self.buf).map_err(|source| SigmfError::Io {
            path: self.data_path.clone(),
            source,
        })?;
        self.samples += values.len() as u64;
        Ok(())
    }

    /// Flush the data and write the meta file.
    ///
    /// # Errors
    /// [`SigmfError::Io`].
    pub fn finish(mut self) -> Result<Meta, SigmfError> {
        let dpath = self.data_path.clone();
        self.data
            .flush()
            .and_then(|()| self.data.get_ref().sync_all())
            .map_err(|source| SigmfError::Io { path: dpath, source })?;
        self.meta.annotations.sort_by_key(|a| a.sample_start);
        let text = serde_json::to_string_pretty(&self.meta).map_err(|e| SigmfError::Json {
            path: self.meta_path.display().to_string(),
            message: e.to_string(),
        })?;
        std::fs::write(&self.meta_path, text + "\n").map_err(|source| SigmfError::Io {
            path: self.meta_path.display().to_string(),
            source,
        })?;
        Ok(self.meta)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datetimes_parse_to_the_nanosecond() {
        assert_eq!(parse_datetime("2026-01-01T00:00:00Z"), Some((1_767_225_600, 0)));
        assert_eq!(
            parse_datetime("2026-01-01T00:00:01.123456789Z"),
            Some((1_767_225_601, 123_456_789))
        );
        assert_eq!(
            parse_datetime("2026-01-01T02:00:00.5+02:00"),
            Some((1_767_225_600, 500_000_000))
        );
        assert_eq!(format_datetime(1_767_225_601, 5), "2026-01-01T00:00:01.000000005Z");
        for bad in [
            "",
            "2026-01-01",
            "2026-01-01T00:00:00",
            "2026-13-01T00:00:00Z",
            "2026-01-01T00:00:00+0a:00",
            "é2026-01-01T00:00:00Z",
        ] {
            assert_eq!(parse_datetime(bad), None, "{bad}");
        }
    }

    #[test]
    fn datatypes_parse_and_round_trip() {
        for name in [
            "cf32_le", "cf32_be", "cf64_le", "ci32_le", "ci16_le", "ci16_be", "ci8", "cu8", "cu16_le", "cu32_be",
        ] {
            let t = DataType::parse(name).unwrap();
            assert_eq!(t.name(), name);
            let v = [Complex64::new(3.0, -7.0), Complex64::new(-0.5, 100.0)];
            let mut bytes = Vec::new();
            assert_eq!(t.encode(&v, &mut bytes), 0, "{name}");
            assert_eq!(bytes.len(), 2 * t.sample_bytes());
            let mut back = Vec::new();
            t.decode(&bytes, &mut back);
            for (a, b) in v.iter().zip(&back) {
                // integers round to the nearest count (unsigned about 127.5...)
                assert!((a - b).norm() <= 0.71, "{name}: {a} -> {b}");
            }
        }
        for bad in ["", "cf16_le", "ci16", "cu8_le", "rf32_le", "xf32_le", "cf32_xx"] {
            assert!(DataType::parse(bad).is_err(), "{bad}");
        }
        // cu8 saturates and counts
        let t = DataType::parse("cu8").unwrap();
        let mut b = Vec::new();
        assert_eq!(t.encode(&[Complex64::new(300.0, -300.0)], &mut b), 2);
        assert_eq!(b, vec![255, 0]);
    }

    #[test]
    fn a_written_recording_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let meta = dir.path().join("rx.sigmf-meta");
        let t = DataType::parse("ci16_le").unwrap();
        let mut w = Writer::create(&meta, t, 48_000.0).unwrap();
        let a: Vec<Complex64> = (0..100).map(|i| Complex64::new(f64::from(i), -f64::from(i))).collect();
        w.capture(Capture {
            frequency: Some(100e6),
            datetime: Some(format_datetime(1_767_225_600, 500_000_000)),
            geolocation: Some(GeoPoint::new(45.0, 7.0, 120.0)),
            ..Capture::default()
        });
        w.write(&a).unwrap();
        w.capture(Capture {
            datetime: Some(format_datetime(1_767_225_601, 0)),
            ..Capture::default()
        });
        w.write(&a[..10]).unwrap();
        w.annotate(Annotation {
            sample_start: 5,
            sample_count: Some(10),
            label: Some("tone".into()),
            ..Annotation::default()
        });
        w.finish().unwrap();
        let mut r = Reader::open(&meta).unwrap();
        assert_eq!(r.total_samples, 110);
        assert_eq!(r.segments.len(), 2);
        assert_eq!(r.segments[1].sample_start, 100);
        assert_eq!(r.segments[1].samples, 10);
        assert_eq!(r.segments[0].datetime, Some((1_767_225_600, 500_000_000)));
        let mut out = Vec::new();
        r.read(0, 40, 3, 0, &mut out).unwrap();
        assert_eq!(out, a[40..43].to_vec());
        out.clear();
        r.read(1, 0, 10, 0, &mut out).unwrap();
        assert_eq!(out, a[..10].to_vec());
        assert!(r.read(1, 5, 10, 0, &mut out).is_err());
        assert_eq!(
            r.meta.captures[0].geolocation.as_ref().unwrap().lat_lon_alt(),
            Some((45.0, 7.0, 120.0))
        );
    }

    #[test]
    fn bad_recordings_are_one_line_errors() {
        let dir = tempfile::tempdir().unwrap();
        let meta = dir.path().join("x.sigmf-meta");
        let data = dir.path().join("x.sigmf-data");
        std::fs::write(&data, vec![0u8; 80]).unwrap();
        let case = |text: &str| {
            std::fs::write(&meta, text).unwrap();
            Reader::open(&meta).map(|_| ()).unwrap_err().to_string()
        };
        let g = |global: &str, captures: &str| {
            format!(r#"{{"global": {{{global}}}, "captures": [{captures}], "annotations": []}}"#)
        };
        let no_type = case(&g(r#""core:version": "1.2.0", "core:sample_rate": 1000"#, ""));
        assert!(no_type.contains("no core:datatype"), "{no_type}");
        let unknown = case(&g(
            r#""core:datatype": "cf24_le", "core:version": "1.2.0", "core:sample_rate": 1"#,
            "",
        ));
        assert!(
            unknown.contains("cf24_le") && unknown.contains("unknown sample type"),
            "{unknown}"
        );
        // 80 bytes are 10 cf32 samples but 80 / 6 is not whole... ci16 is 4 bytes: 20; cf64 16: 5
        let ok = g(
            r#""core:datatype": "cf64_le", "core:version": "1.2.0", "core:sample_rate": 1"#,
            "",
        );
        std::fs::write(&meta, &ok).unwrap();
        assert_eq!(Reader::open(&meta).unwrap().total_samples, 5);
        std::fs::write(&data, vec![0u8; 81]).unwrap();
        let size = case(&ok);
        assert!(size.contains("81 bytes") && size.contains("disagrees"), "{size}");
        std::fs::write(&data, vec![0u8; 80]).unwrap();
        let truncated = case(&g(
            r#""core:datatype": "cf64_le", "core:version": "1.2.0", "core:sample_rate": 1"#,
            r#"{"core:sample_start": 0}, {"core:sample_start": 9}"#,
        ));
        assert!(
            truncated.contains("capture 0 covers samples 0 to 9") && truncated.contains("holds 5"),
            "{truncated}"
        );
        let json = case("{\"global\": 3}");
        assert!(json.contains("not SigMF metadata"), "{json}");
        for e in [no_type, unknown, json] {
            assert!(!e.contains('\n'), "{e}");
        }
    }
}
