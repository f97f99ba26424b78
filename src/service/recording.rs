//! Recordings: the wire payloads of a scenario in an MCAP file
//! (<https://mcap.dev>), the standard container for pub/sub recordings, so
//! the `mcap` CLI and Foxglove open them too. No zenoh here: bytes in,
//! bytes out; `emloc record` ([`crate::service::record`]) and `emloc twin
//! --record` write them, `emloc replay` and `emloc export` read them.
//!
//! Layout (docs/RECORDING.md):
//!
//! - one channel per zenoh key (the channel's `topic`) and encoding; its
//!   `message_encoding` is `json` for JSON payloads (MCAP's well-known
//!   name, what Foxglove shows) and `emloc-v1-bincode` for bincode; its
//!   metadata holds `zenoh_encoding` (the exact encoding string, put back
//!   on replay) and `message` (`SampleMsg`, `EstimateMsg`, ...). JSON
//!   channels have a `jsonschema` schema named `emloc.<Message>`; bincode
//!   channels have none (the layout is docs/WIRE.md);
//! - each message's data is the payload exactly as it was received (or,
//!   for the twin, as a daemon would publish it): that is what makes a
//!   replay checkable byte for byte;
//! - log time in ns: arrival time since the Unix epoch for `emloc record`,
//!   simulated time (t = k dt) for `emloc twin --record`; which one is in
//!   the `emloc.recording` metadata record (`log_time`); publish time is
//!   the publisher's zenoh timestamp when it sent one, else the log time;
//! - the scenario document, when known, as the attachment `scenario.toml`
//!   (written first, so a cut file still has it);
//! - when that scenario has a geodetic origin, each of its estimates also
//!   as a `foxglove.LocationFix` ([`crate::service::foxglove`]) on the
//!   channel `emloc/v1/<scenario>/estimate/location_fix`
//!   ([`location_fix_topic`]): message encoding `json`, schema encoding
//!   `jsonschema` with Foxglove's published schema, same log and publish
//!   time as the estimate. That channel is not a zenoh key (nothing is
//!   published there) and has no `zenoh_encoding`; without an origin it
//!   is left out, with a note in the log.
//!
//! A recording to `run.mcap` is written to `run.mcap.partial` beside it
//! ([`partial_path`]) and renamed to `run.mcap` when it is finished
//! ([`RecordingWriter::finish`]): a recorder that fails or is killed
//! never truncates an existing `run.mcap`, and a finished file appears
//! whole or not at all. Messages are written unchunked and the file is
//! flushed at least every [`FLUSH_EVERY`]: a killed recorder loses at most
//! that much of its `.partial` file, and every record before the cut is
//! whole. The reader ([`read`]) stops at the last
//! whole record of a file cut short and says where ([`Truncation`]).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mcap::records::{op, MessageHeader, Metadata, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::eval::twin;
use crate::model::geodetic::LocalFrame;
use crate::model::scenario::{Scenario, ScenarioError};
use crate::service::foxglove::{self, LocationFix};
use crate::service::keys::{self, Topic};
use crate::service::wire::{self, EstimateMsg, EstimateStatus, Format, SampleMsg, TruthMsg, BINCODE_ENCODING};

/// The MCAP header's profile.
pub const PROFILE: &str = "emloc";
/// Name of the metadata record that describes the recording.
pub const INFO_METADATA: &str = "emloc.recording";
/// Name of the attachment holding the scenario document (TOML).
pub const SCENARIO_ATTACHMENT: &str = "scenario.toml";
/// Version of this layout (the `version` entry of [`INFO_METADATA`]).
pub const LAYOUT_VERSION: &str = "1";
/// `message_encoding` of bincode channels.
pub const BINCODE_MESSAGE_ENCODING: &str = "emloc-v1-bincode";
/// `message_encoding` of JSON channels (MCAP's well-known name).
pub const JSON_MESSAGE_ENCODING: &str = "json";
/// Longest time written messages stay in the process's buffer.
pub const FLUSH_EVERY: Duration = Duration::from_millis(100);

/// Why a recording cannot be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error(
        "{partial} exists: another recorder is writing {path}, or one was killed while it did \
         (that file reads up to its last whole record: rename it to keep it, or remove it)"
    )]
    PartialExists { path: String, partial: String },
    #[error("{path}: mcap: {message}")]
    Mcap { path: String, message: String },
    #[error("{path} is not an MCAP file (its first bytes are not the MCAP magic)")]
    NotMcap { path: String },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("{path}: the recorded scenario: {source}")]
    Scenario { path: String, source: ScenarioError },
}

/// What the log times of a recording count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogClock {
    /// Arrival time at the recorder, ns since the Unix epoch.
    Arrival,
    /// Simulated time t = k dt, ns (the twin).
    Simulated,
}

impl LogClock {
    pub fn as_str(self) -> &'static str {
        match self {
            LogClock::Arrival => "arrival_unix_ns",
            LogClock::Simulated => "simulated_ns",
        }
    }
}

/// What the `emloc.recording` metadata record says.
#[derive(Debug, Clone)]
pub struct RecordingInfo {
    /// `record` or `twin`.
    pub source: &'static str,
    pub clock: LogClock,
    /// The scenario recorded, when one was named.
    pub scenario: Option<String>,
    /// The run seed (the twin's; the daemon's when known).
    pub seed: Option<u64>,
}

/// The message type carried on a key, for channel names.
fn message_name(key: &str) -> &'static str {
    match keys::parse(key) {
        Some(Topic::Sample { .. }) => "SampleMsg",
        Some(Topic::Estimate { .. }) => "EstimateMsg",
        Some(Topic::Truth { .. }) => "TruthMsg",
        Some(Topic::Health { .. }) => "HealthMsg",
        Some(Topic::Cloud { .. }) => "CloudMsg",
        None => "unknown",
    }
}

/// The file a recording to `path` is written to until it is finished:
/// `<path>.partial`, in the same directory (so the final rename stays on
/// one file system).
pub fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    path.with_file_name(name)
}

/// The MCAP topic of a scenario's `foxglove.LocationFix` channel:
/// `emloc/v1/<scenario>/estimate/location_fix` (next to the estimate's
/// channel in a topic list; not a zenoh key).
pub fn location_fix_topic(estimate_key: &str) -> String {
    format!("{estimate_key}/location_fix")
}

/// The estimates of one scenario, turned into `foxglove.LocationFix`.
#[derive(Debug)]
struct LocationFixes {
    scenario: String,
    frame: LocalFrame,
    channel: Option<u16>,
    written: u64,
}

/// Writes a recording to [`partial_path`]; [`RecordingWriter::finish`]
/// completes it and renames it to its path, [`RecordingWriter::abandon`]
/// removes it. Dropping it without either leaves the `.partial` file
/// (complete: the mcap writer finishes it on drop) and the path untouched.
pub struct RecordingWriter {
    path: PathBuf,
    partial: PathBuf,
    inner: Option<mcap::Writer<BufWriter<File>>>,
    channels: HashMap<(String, String), u16>,
    sequence: HashMap<u16, u32>,
    messages: u64,
    fixes: Option<LocationFixes>,
    flushed: Instant,
}

impl std::fmt::Debug for RecordingWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordingWriter")
            .field("path", &self.path)
            .field("messages", &self.messages)
            .finish_non_exhaustive()
    }
}

impl RecordingWriter {
    /// Create [`partial_path`]`(path)` (never `path` itself: an existing
    /// `path` is replaced only by [`RecordingWriter::finish`]) and write the
    /// header, the `emloc.recording` metadata and, when given, the
    /// scenario document.
    ///
    /// # Errors
    /// [`RecordingError::PartialExists`] when the `.partial` file is
    /// there already; [`RecordingError::Io`] or [`RecordingError::Mcap`]
    /// naming the file.
    pub fn create(path: &Path, info: &RecordingInfo, scenario_toml: Option<&str>) -> Result<Self, RecordingError> {
        let partial = partial_path(path);
        let file = File::options()
            .write(true)
            .create_new(true)
            .open(&partial)
            .map_err(|source| match source.kind() {
                std::io::ErrorKind::AlreadyExists => RecordingError::PartialExists {
                    path: path.display().to_string(),
                    partial: partial.display().to_string(),
                },
                _ => RecordingError::Io {
                    path: partial.display().to_string(),
                    source,
                },
            })?;
        let options = mcap::WriteOptions::new()
            .profile(PROFILE)
            .compression(None)
            .use_chunks(false);
        let mut w = Self {
            path: path.to_path_buf(),
            partial,
            inner: None,
            channels: HashMap::new(),
            sequence: HashMap::new(),
            messages: 0,
            fixes: None,
            flushed: Instant::now(),
        };
        let inner = options.create(BufWriter::new(file)).map_err(|e| w.mcap(e))?;
        w.inner = Some(inner);
        let mut meta = BTreeMap::new();
        meta.insert("version".to_string(), LAYOUT_VERSION.to_string());
        meta.insert("source".to_string(), info.source.to_string());
        meta.insert("log_time".to_string(), info.clock.as_str().to_string());
        if let Some(s) = &info.scenario {
            meta.insert("scenario".to_string(), s.clone());
        }
        if let Some(seed) = info.seed {
            meta.insert("seed".to_string(), seed.to_string());
        }
        meta.insert("emloc_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
        let metadata = Metadata {
            name: INFO_METADATA.to_string(),
            metadata: meta,
        };
        let r = w.writer().write_metadata(&metadata);
        r.map_err(|e| w.mcap(e))?;
        if let Some(text) = scenario_toml {
            let attachment = mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: SCENARIO_ATTACHMENT.to_string(),
                media_type: "application/toml".to_string(),
                data: std::borrow::Cow::Borrowed(text.as_bytes()),
            };
            let r = w.writer().attach(&attachment);
            r.map_err(|e| w.mcap(e))?;
        }
        w.fixes = location_fixes(&w.path, scenario_toml);
        w.flush()?;
        Ok(w)
    }

    /// How many `foxglove.LocationFix` messages were written; `None` when
    /// the recording has no such channel (no scenario with an origin).
    pub fn location_fixes(&self) -> Option<u64> {
        self.fixes.as_ref().map(|f| f.written)
    }

    fn mcap(&self, e: mcap::McapError) -> RecordingError {
        RecordingError::Mcap {
            path: self.partial.display().to_string(),
            message: e.to_string(),
        }
    }

    fn writer(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        self.inner.as_mut().expect("the writer is there until finish")
    }

    fn channel(&mut self, key: &str, encoding: &str) -> Result<u16, RecordingError> {
        if let Some(&id) = self.channels.get(&(key.to_string(), encoding.to_string())) {
            return Ok(id);
        }
        let message = message_name(key);
        let format = Format::from_encoding(encoding).ok();
        let message_encoding = match format {
            Some(Format::Json) => JSON_MESSAGE_ENCODING,
            Some(Format::Bincode) => BINCODE_MESSAGE_ENCODING,
            None => encoding,
        }
        .to_string();
        let schema = match format {
            Some(Format::Json) => {
                let schema = serde_json::json!({
                    "$schema": "https://json-schema.org/draft/2020-12/schema",
                    "title": format!("emloc.{message}"),
                    "description": format!("emloc {message}, wire version 1: fields in docs/WIRE.md"),
                    "type": "object",
                });
                let name = format!("emloc.{message}");
                let r = self
                    .writer()
                    .add_schema(&name, "jsonschema", schema.to_string().as_bytes());
                r.map_err(|e| self.mcap(e))?
            }
            _ => 0,
        };
        let mut meta = BTreeMap::new();
        meta.insert("zenoh_encoding".to_string(), encoding.to_string());
        meta.insert("message".to_string(), message.to_string());
        let r = self.writer().add_channel(schema, key, &message_encoding, &meta);
        let id = r.map_err(|e| self.mcap(e))?;
        self.channels.insert((key.to_string(), encoding.to_string()), id);
        Ok(id)
    }

    /// Append one payload received on `key` with the zenoh encoding
    /// `encoding`; flushes when the last flush is [`FLUSH_EVERY`] old.
    ///
    /// # Errors
    /// [`RecordingError::Mcap`] when the file cannot be written.
    pub fn write(
        &mut self,
        key: &str,
        encoding: &str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<(), RecordingError> {
        let channel_id = self.channel(key, encoding)?;
        self.put(channel_id, payload, log_time_ns, publish_time_ns)?;
        self.messages += 1;
        self.write_location_fix(key, encoding, payload, log_time_ns, publish_time_ns)?;
        if self.flushed.elapsed() >= FLUSH_EVERY {
            self.flush()?;
        }
        Ok(())
    }

    /// Append `data` to a channel, with the channel's next sequence number.
    fn put(
        &mut self,
        channel_id: u16,
        data: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<(), RecordingError> {
        let seq = self.sequence.entry(channel_id).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence: *seq,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        let r = self.writer().write_to_known_channel(&header, data);
        r.map_err(|e| self.mcap(e))
    }

    /// The `foxglove.LocationFix` of an estimate of the scenario with an
    /// origin, on its channel; nothing for other payloads. An estimate that
    /// does not decode, or has non-finite numbers, gets none (it is in the
    /// recording as it came).
    fn write_location_fix(
        &mut self,
        key: &str,
        encoding: &str,
        payload: &[u8],
        log_time_ns: u64,
        publish_time_ns: u64,
    ) -> Result<(), RecordingError> {
        let Some(fixes) = &self.fixes else { return Ok(()) };
        let ours = matches!(keys::parse(key), Some(Topic::Estimate { scenario }) if scenario == fixes.scenario);
        let Some(format) = Format::from_encoding(encoding).ok().filter(|_| ours) else {
            return Ok(());
        };
        let Ok(estimate) = wire::decode::<EstimateMsg>(payload, format) else {
            return Ok(());
        };
        let Some(fix) = LocationFix::from_estimate(&estimate, &fixes.frame, log_time_ns) else {
            return Ok(());
        };
        let channel_id = match fixes.channel {
            Some(id) => id,
            None => {
                let schema = self.writer().add_schema(
                    foxglove::LOCATION_FIX_SCHEMA_NAME,
                    "jsonschema",
                    foxglove::LOCATION_FIX_SCHEMA.as_bytes(),
                );
                let schema = schema.map_err(|e| self.mcap(e))?;
                let mut meta = BTreeMap::new();
                meta.insert("message".to_string(), foxglove::LOCATION_FIX_SCHEMA_NAME.to_string());
                meta.insert("derived_from".to_string(), key.to_string());
                let topic = location_fix_topic(key);
                let r = self.writer().add_channel(schema, &topic, JSON_MESSAGE_ENCODING, &meta);
                let id = r.map_err(|e| self.mcap(e))?;
                if let Some(f) = self.fixes.as_mut() {
                    f.channel = Some(id);
                }
                id
            }
        };
        let data = serde_json::to_vec(&fix).map_err(|e| RecordingError::Invalid {
            path: self.path.display().to_string(),
            message: format!("encoding a location fix: {e}"),
        })?;
        self.put(channel_id, &data, log_time_ns, publish_time_ns)?;
        if let Some(f) = self.fixes.as_mut() {
            f.written += 1;
        }
        Ok(())
    }

    /// Push what is buffered to the file.
    ///
    /// # Errors
    /// [`RecordingError::Mcap`] when the file cannot be written.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        let r = self.writer().flush();
        r.map_err(|e| self.mcap(e))?;
        self.flushed = Instant::now();
        Ok(())
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// The file being written ([`partial_path`] of the recording's path).
    pub fn partial(&self) -> &Path {
        &self.partial
    }

    /// Write the summary and footer, sync the file and rename it to its
    /// path (replacing what was there); returns the messages written.
    ///
    /// # Errors
    /// [`RecordingError::Mcap`] or [`RecordingError::Io`] when the file
    /// cannot be written or renamed (it stays at [`RecordingWriter::partial`]).
    pub fn finish(mut self) -> Result<u64, RecordingError> {
        let mut inner = self.inner.take().expect("the writer is there until finish");
        inner.finish().map_err(|e| self.mcap(e))?;
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |source| RecordingError::Io { path, source }
        };
        let file = inner
            .into_inner()
            .into_inner()
            .map_err(|e| e.into_error())
            .map_err(io(&self.partial))?;
        file.sync_all().map_err(io(&self.partial))?;
        std::fs::rename(&self.partial, &self.path).map_err(io(&self.path))?;
        Ok(self.messages)
    }

    /// Give the recording up: close and remove the `.partial` file, leaving
    /// the path as it was (for a recorder that fails before it has recorded
    /// anything).
    ///
    /// # Errors
    /// [`RecordingError::Io`] when the file cannot be removed.
    pub fn abandon(mut self) -> Result<(), RecordingError> {
        drop(self.inner.take());
        std::fs::remove_file(&self.partial).map_err(|source| RecordingError::Io {
            path: self.partial.display().to_string(),
            source,
        })
    }
}

/// The location fixes of the recorded scenario when it has a geodetic
/// origin; otherwise none, with a note in the log saying why.
fn location_fixes(path: &Path, scenario_toml: Option<&str>) -> Option<LocationFixes> {
    let why = match scenario_toml.map(|t| Scenario::from_toml_str(t, "the recorded scenario")) {
        None => "no scenario document (record with --config FILE)".to_string(),
        Some(Err(e)) => format!("the scenario document does not parse: {e}"),
        Some(Ok(s)) => match s.geodetic_frame() {
            Some(frame) => {
                return Some(LocationFixes {
                    scenario: s.name,
                    frame,
                    channel: None,
                    written: 0,
                })
            }
            None => format!("scenario {:?} has no origin_lat_deg / origin_lon_deg", s.name),
        },
    };
    tracing::info!(
        out = %path.display(),
        reason = %why,
        "no foxglove.LocationFix channel: the estimates need a geodetic origin"
    );
    None
}

/// One recorded message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedMessage {
    /// The zenoh key (the channel's topic).
    pub key: String,
    /// The zenoh encoding string (the channel's `zenoh_encoding`).
    pub encoding: String,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub payload: Vec<u8>,
}

impl RecordedMessage {
    /// The payload's format, when it is one of emloc's.
    pub fn format(&self) -> Option<Format> {
        Format::from_encoding(&self.encoding).ok()
    }

    /// The parsed key.
    pub fn topic(&self) -> Option<Topic> {
        keys::parse(&self.key)
    }
}

/// Where a file cut short stops.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Truncation {
    /// Bytes of whole records (from the start of the file).
    pub whole_bytes: u64,
    /// Size of the file.
    pub file_bytes: u64,
    /// Whole records read (MCAP records: header, channels, messages, ...).
    pub records: u64,
    /// What the reader found at the cut.
    pub reason: String,
}

impl std::fmt::Display for Truncation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the file was cut short: {} whole records read, up to byte {} of {} ({})",
            self.records, self.whole_bytes, self.file_bytes, self.reason
        )
    }
}

/// A recording, read.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// The `emloc.recording` metadata (empty for a file of another tool).
    pub info: BTreeMap<String, String>,
    /// The scenario document, when the recording holds one.
    pub scenario_toml: Option<String>,
    /// Every message, in file order (the order they were recorded in).
    pub messages: Vec<RecordedMessage>,
    /// `Some` when the file ends before its footer.
    pub truncated: Option<Truncation>,
}

impl Recording {
    /// The recorded scenario, parsed and validated; `Ok(None)` when the
    /// recording holds none.
    ///
    /// # Errors
    /// [`RecordingError::Scenario`] when the stored document is invalid.
    pub fn scenario(&self, path: &Path) -> Result<Option<Scenario>, RecordingError> {
        let Some(text) = &self.scenario_toml else {
            return Ok(None);
        };
        let origin = format!("{}:{SCENARIO_ATTACHMENT}", path.display());
        Scenario::from_toml_str(text, &origin)
            .map(Some)
            .map_err(|source| RecordingError::Scenario {
                path: path.display().to_string(),
                source,
            })
    }

    /// The messages on sample keys.
    pub fn samples(&self) -> impl Iterator<Item = &RecordedMessage> {
        self.messages
            .iter()
            .filter(|m| matches!(m.topic(), Some(Topic::Sample { .. })))
    }

    /// The messages on estimate keys.
    pub fn estimates(&self) -> impl Iterator<Item = &RecordedMessage> {
        self.messages
            .iter()
            .filter(|m| matches!(m.topic(), Some(Topic::Estimate { .. })))
    }
}

/// The samples the estimates of one scenario used, against the samples
/// recorded: what a replay needs to reproduce those estimates. Fed message
/// by message ([`SampleLedger::add`]); an estimate's tick used a sample of
/// each of its `receivers` at its `seq`, and its `samples_total` less its
/// `samples_tick` counts the samples the daemon had used before it.
#[derive(Debug, Clone, Default)]
pub struct SampleLedger {
    scenarios: BTreeMap<String, ScenarioLedger>,
}

#[derive(Debug, Clone, Default)]
struct ScenarioLedger {
    /// (receiver, seq) of every sample recorded.
    samples: std::collections::HashSet<(String, u64)>,
    /// (receiver, seq) used by a recorded estimate.
    used: std::collections::BTreeSet<(u64, String)>,
    /// The first estimate recorded: its seq and the samples used before it.
    first: Option<(u64, u64)>,
}

/// Samples that the recorded estimates of a scenario used and the
/// recording lacks ([`SampleLedger::gaps`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampleGap {
    pub scenario: String,
    /// (receiver, seq) of each sample a recorded estimate used, not recorded.
    pub missing: Vec<(String, u64)>,
    /// The first recorded estimate's seq, the samples the daemon had used
    /// before its tick, and how many samples of earlier steps the
    /// recording holds; `None` when it holds them all.
    pub before_first: Option<(u64, u64, u64)>,
}

impl std::fmt::Display for SampleGap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut parts = Vec::new();
        if !self.missing.is_empty() {
            let shown: Vec<String> = self
                .missing
                .iter()
                .take(4)
                .map(|(r, k)| format!("{r} seq {k}"))
                .collect();
            let more = self.missing.len().saturating_sub(shown.len());
            parts.push(format!(
                "{} samples its estimates used are not in it ({}{})",
                self.missing.len(),
                shown.join(", "),
                if more > 0 {
                    format!(" and {more} more")
                } else {
                    String::new()
                }
            ));
        }
        if let Some((seq, used, held)) = self.before_first {
            parts.push(format!(
                "its first estimate (seq {seq}) came after the daemon had used {used} samples, of which it holds {held}"
            ));
        }
        write!(f, "{}: {}", self.scenario, parts.join("; "))
    }
}

impl SampleLedger {
    /// Take one recorded payload (other topics, and payloads that do not
    /// decode, are left out).
    pub fn add(&mut self, key: &str, encoding: &str, payload: &[u8]) {
        let Ok(format) = Format::from_encoding(encoding) else {
            return;
        };
        match keys::parse(key) {
            Some(Topic::Sample { scenario, receiver }) => {
                if let Ok(m) = wire::decode::<SampleMsg>(payload, format) {
                    let l = self.scenarios.entry(scenario).or_default();
                    l.samples.insert((receiver, m.seq));
                }
            }
            Some(Topic::Estimate { scenario }) => {
                if let Ok(e) = wire::decode::<EstimateMsg>(payload, format) {
                    let l = self.scenarios.entry(scenario).or_default();
                    l.first
                        .get_or_insert((e.seq, e.samples_total.saturating_sub(u64::from(e.samples_tick))));
                    l.used.extend(e.receivers.into_iter().map(|r| (e.seq, r)));
                }
            }
            _ => {}
        }
    }

    /// Every message of `rec`.
    pub fn of(rec: &Recording) -> Self {
        let mut l = Self::default();
        for m in &rec.messages {
            l.add(&m.key, &m.encoding, &m.payload);
        }
        l
    }

    /// The scenarios whose recorded estimates used samples not recorded.
    pub fn gaps(&self) -> Vec<SampleGap> {
        let mut out = Vec::new();
        for (scenario, l) in &self.scenarios {
            let missing: Vec<(String, u64)> = l
                .used
                .iter()
                .filter(|(k, r)| !l.samples.contains(&(r.clone(), *k)))
                .map(|(k, r)| (r.clone(), *k))
                .collect();
            let before_first = l.first.and_then(|(seq, used)| {
                let held = l.samples.iter().filter(|(_, k)| *k < seq).count() as u64;
                (held < used).then_some((seq, used, held))
            });
            if !missing.is_empty() || before_first.is_some() {
                out.push(SampleGap {
                    scenario: scenario.clone(),
                    missing,
                    before_first,
                });
            }
        }
        out
    }
}

/// Read a recording file. A file cut short (a killed recorder) reads up to
/// its last whole record, with [`Recording::truncated`] saying where.
///
/// # Errors
/// [`RecordingError`] naming the file: not readable, not MCAP, or
/// records that are whole but wrong (e.g. compressed chunks, which this
/// build does not decompress).
pub fn read(path: &Path) -> Result<Recording, RecordingError> {
    let file = File::open(path).map_err(|source| RecordingError::Io {
        path: path.display().to_string(),
        source,
    })?;
    read_from(file, &path.display().to_string())
}

/// [`read`] from any reader; `name` names it in errors.
///
/// # Errors
/// As [`read`].
pub fn read_from(source: impl Read, name: &str) -> Result<Recording, RecordingError> {
    // the magic first, by hand: a file shorter than it would otherwise
    // read as a cut recording; only a prefix of the magic (a recording cut
    // in its first bytes) may be that
    let mut head = Vec::with_capacity(mcap::MAGIC.len());
    let mut source = source;
    (&mut source)
        .take(mcap::MAGIC.len() as u64)
        .read_to_end(&mut head)
        .map_err(|e| RecordingError::Io {
            path: name.to_string(),
            source: e,
        })?;
    if !mcap::MAGIC.starts_with(&head) {
        return Err(RecordingError::NotMcap { path: name.to_string() });
    }
    let mut source = std::io::Cursor::new(head).chain(source);
    let invalid = |message: String| RecordingError::Invalid {
        path: name.to_string(),
        message,
    };
    // whole chunks are handed over and unpacked here, so that every offset
    // counted below is a file offset
    let mut reader = LinearReader::new_with_options(LinearReaderOptions::default().with_emit_chunks(true));
    let mut rec = Recording::default();
    let mut channels: HashMap<u16, (String, String)> = HashMap::new();
    let mut fed: u64 = 0;
    let mut whole: u64 = 0;
    let mut records: u64 = 0;
    let mut magic_done = false;
    let mut finished = false;
    while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(e) => e,
            Err(mcap::McapError::BadMagic) => {
                return Err(RecordingError::NotMcap { path: name.to_string() });
            }
            Err(e) => {
                rec.truncated = Some(Truncation {
                    whole_bytes: whole,
                    file_bytes: fed,
                    records,
                    reason: e.to_string(),
                });
                break;
            }
        };
        match event {
            LinearReadEvent::ReadRequest(need) => {
                let buf = reader.insert(need);
                let n = loop {
                    match source.read(buf) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                        Err(source) => {
                            return Err(RecordingError::Io {
                                path: name.to_string(),
                                source,
                            })
                        }
                    }
                };
                reader.notify_read(n);
                fed += n as u64;
            }
            LinearReadEvent::Record { data, opcode } => {
                if !magic_done {
                    magic_done = true;
                    whole = mcap::MAGIC.len() as u64;
                }
                whole += 9 + data.len() as u64;
                records += 1;
                if opcode == op::FOOTER {
                    finished = true;
                }
                let record = mcap::parse_record(opcode, data)
                    .map_err(|e| invalid(format!("record at byte {}: {e}", whole - 9 - data.len() as u64)))?;
                take(record, &mut rec, &mut channels, &invalid)?;
            }
        }
    }
    if !finished && rec.truncated.is_none() {
        rec.truncated = Some(Truncation {
            whole_bytes: whole,
            file_bytes: fed,
            records,
            reason: "no footer".to_string(),
        });
    }
    Ok(rec)
}

/// Fold one record into the recording.
fn take(
    record: Record<'_>,
    rec: &mut Recording,
    channels: &mut HashMap<u16, (String, String)>,
    invalid: &dyn Fn(String) -> RecordingError,
) -> Result<(), RecordingError> {
    match record {
        Record::Channel(c) => {
            let encoding =
                c.metadata
                    .get("zenoh_encoding")
                    .cloned()
                    .unwrap_or_else(|| match c.message_encoding.as_str() {
                        JSON_MESSAGE_ENCODING => Format::Json.encoding().to_string(),
                        BINCODE_MESSAGE_ENCODING => BINCODE_ENCODING.to_string(),
                        other => other.to_string(),
                    });
            channels.insert(c.id, (c.topic, encoding));
        }
        Record::Message { header, data } => {
            let (key, encoding) = channels.get(&header.channel_id).ok_or_else(|| {
                invalid(format!(
                    "a message on channel {} before its channel record",
                    header.channel_id
                ))
            })?;
            rec.messages.push(RecordedMessage {
                key: key.clone(),
                encoding: encoding.clone(),
                log_time_ns: header.log_time,
                publish_time_ns: header.publish_time,
                payload: data.into_owned(),
            });
        }
        Record::Metadata(m) if m.name == INFO_METADATA => rec.info = m.metadata,
        Record::Attachment { header, data, .. } if header.name == SCENARIO_ATTACHMENT => {
            let text = String::from_utf8(data.into_owned())
                .map_err(|_| invalid(format!("the attachment {SCENARIO_ATTACHMENT} is not UTF-8")))?;
            rec.scenario_toml = Some(text);
        }
        Record::Chunk { header, data } => {
            let inner = mcap::read::ChunkReader::new(header, &data).map_err(|e| invalid(format!("chunk: {e}")))?;
            for r in inner {
                take(r.map_err(|e| invalid(format!("chunk: {e}")))?, rec, channels, invalid)?;
            }
        }
        _ => {}
    }
    Ok(())
}

/// Simulated seconds as log-time nanoseconds.
pub fn simulated_ns(t_s: f64) -> u64 {
    (t_s * 1e9).round().max(0.0) as u64
}

/// What [`record_twin`] wrote.
#[derive(Debug, Clone)]
pub struct TwinRecording {
    pub messages: u64,
    /// `foxglove.LocationFix` messages written besides (`None`: the
    /// scenario has no geodetic origin, so the recording has none).
    pub location_fixes: Option<u64>,
    /// The run's estimates, as a daemon with the same seed publishes them.
    pub estimates: Vec<EstimateMsg>,
}

/// Run the twin of `s` once, with run seed `seed` (the twin's run 0 is
/// `s.seed`), and record it to `path` in the layout of `emloc record`:
/// each step's samples (in the scenario's receiver order), its truth, then
/// its estimate, each as a daemon and its receivers would publish it in
/// `format` (the estimate is the message a daemon with this seed publishes
/// for a run whose ticks all close with every receiver), with log time =
/// publish time = the simulated time t = k dt, ns.
///
/// # Errors
/// [`RecordingError`] when the file cannot be written or a message cannot
/// be encoded (a non-finite number).
pub fn record_twin(s: &Scenario, seed: u64, format: Format, path: &Path) -> Result<TwinRecording, RecordingError> {
    let topics = keys::Topics::new(&s.name).map_err(|e| RecordingError::Invalid {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    let data = twin::simulate(s, seed);
    let run = twin::run_on_data(s, seed, &data);
    let info = RecordingInfo {
        source: "twin",
        clock: LogClock::Simulated,
        scenario: Some(s.name.clone()),
        seed: Some(seed),
    };
    let mut w = RecordingWriter::create(path, &info, Some(&s.to_toml_string()))?;
    match write_twin(&mut w, s, format, &topics, &data, &run.estimates, path) {
        Ok(estimates) => {
            let location_fixes = w.location_fixes();
            Ok(TwinRecording {
                messages: w.finish()?,
                location_fixes,
                estimates,
            })
        }
        Err(e) => {
            // leave `path` as it was, and no half-written file beside it
            let _ = w.abandon();
            Err(e)
        }
    }
}

/// The messages of [`record_twin`], written to `w`.
fn write_twin(
    w: &mut RecordingWriter,
    s: &Scenario,
    format: Format,
    topics: &keys::Topics,
    data: &[Vec<crate::model::measurement::Observation>],
    run_estimates: &[crate::filter::Estimate],
    path: &Path,
) -> Result<Vec<EstimateMsg>, RecordingError> {
    let encode_err = |e: crate::service::wire::WireError| RecordingError::Invalid {
        path: path.display().to_string(),
        message: format!("encoding a message: {e}"),
    };
    let truth = s.truth();
    let mut estimates = Vec::with_capacity(run_estimates.len());
    let mut samples_total = 0u64;
    for (obs, est) in data.iter().zip(run_estimates) {
        let t_ns = simulated_ns(est.t_s);
        for o in obs {
            let key = topics.sample(&o.receiver).map_err(|e| RecordingError::Invalid {
                path: path.display().to_string(),
                message: e.to_string(),
            })?;
            let bytes = wire::encode(&SampleMsg::from_observation(&s.name, o), format).map_err(encode_err)?;
            w.write(&key, format.encoding(), &bytes, t_ns, t_ns)?;
        }
        let t = TruthMsg::new(&s.name, est.step, est.t_s, &truth.emitter);
        let bytes = wire::encode(&t, format).map_err(encode_err)?;
        w.write(&topics.truth(), format.encoding(), &bytes, t_ns, t_ns)?;
        samples_total += u64::from(est.samples);
        let mut receivers: Vec<String> = obs.iter().map(|o| o.receiver.clone()).collect();
        receivers.sort();
        let all = obs.len() == s.receivers.len();
        let status = EstimateStatus::from_filter(est.status, all);
        let e = EstimateMsg::from_estimate(&s.name, est.step, est, samples_total, receivers, status);
        let bytes = wire::encode(&e, format).map_err(encode_err)?;
        w.write(&topics.estimate(), format.encoding(), &bytes, t_ns, t_ns)?;
        estimates.push(e);
    }
    Ok(estimates)
}
