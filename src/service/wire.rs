//! Wire messages and their two encodings. No zenoh here: bytes in, bytes
//! out; [`crate::service::transport`] carries them.
//!
//! The messages, each a plain serde struct whose first field is
//! `version: u16` ([`WIRE_VERSION`]):
//!
//! - [`SampleMsg`]: one receiver's complex sample r_i(t) (Eq. 1/5) with the
//!   receiver's own reported state (a drone reports its GPS track; the
//!   daemon knows no trajectories);
//! - [`EstimateMsg`]: the filter's estimate after a tick (Sect. 4.3: mean
//!   and full covariance), with its health;
//! - [`TruthMsg`]: the simulated emitter position, for scoring only;
//! - [`HealthMsg`]: the daemon's counters, receivers and checkpoints
//!   (published as JSON);
//! - [`DeclaredMsg`] and [`DeclareErrorMsg`]: a daemon's reply to a
//!   declaration of a scenario at run time (JSON, docs/WIRE.md).
//!
//! Encodings ([`Format`]): bincode 2 through serde with
//! `config::standard().with_fixed_int_encoding()` (little-endian,
//! fixed-width integers; strings and sequences are a u64 length then the
//! bytes; `Option` a u8 tag; enums a u32 variant index; fixed arrays have no
//! length), or JSON. `docs/WIRE.md` writes the byte layouts out so a client
//! in another language can decode them.
//!
//! Decoding never panics: every failure is a [`WireError`]. A decoded
//! message has the expected version and finite numbers; an encoded one too
//! (JSON cannot carry NaN, and the daemon must never publish it).

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::filter::{Estimate, FilterStatus};
use crate::model::measurement::Observation;
use crate::model::propagation::ReceiverState;

/// The version of every message but [`SampleMsg`] this build writes and
/// reads.
pub const WIRE_VERSION: u16 = 1;

/// The version of [`SampleMsg`] this build writes (2: the optional
/// `noise_sigma` and `position_sigma_m` at the end); version 1 samples
/// still decode, with both absent.
pub const SAMPLE_VERSION: u16 = 2;

/// Largest message the bincode decoder accepts, bytes; a length prefix
/// beyond it fails instead of allocating.
pub const MAX_MESSAGE_BYTES: usize = 1 << 20;

/// The zenoh encoding string of bincode payloads: MIME type and schema.
pub const BINCODE_ENCODING: &str = "application/octet-stream;emloc-v1-bincode";
/// The zenoh encoding string of JSON payloads.
pub const JSON_ENCODING: &str = "application/json";

fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
        .with_limit::<MAX_MESSAGE_BYTES>()
}

/// Why bytes are not a message, or a message cannot be sent.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("unsupported wire version {got} (this build reads version {want})")]
    Version { got: u16, want: u16 },
    #[error("{0} bytes are too short for a message")]
    Truncated(usize),
    #[error("bincode: {0}")]
    Bincode(#[from] bincode::error::DecodeError),
    #[error("bincode: {0}")]
    BincodeEncode(#[from] bincode::error::EncodeError),
    #[error("{0} bytes left after the message")]
    TrailingBytes(usize),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    #[error("unsupported encoding {0:?} (expected {BINCODE_ENCODING:?} or {JSON_ENCODING:?})")]
    UnknownEncoding(String),
    #[error("field {0} is not finite")]
    NonFinite(&'static str),
}

/// A payload encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// bincode 2, fixed-width little-endian integers (docs/WIRE.md).
    #[default]
    Bincode,
    /// One JSON object, UTF-8.
    Json,
}

impl Format {
    /// The zenoh encoding string to put with a payload of this format.
    pub fn encoding(self) -> &'static str {
        match self {
            Format::Bincode => BINCODE_ENCODING,
            Format::Json => JSON_ENCODING,
        }
    }

    /// The format of a received payload from its zenoh encoding string
    /// (`mime[;schema]`). `application/json` and `text/json` are JSON;
    /// `application/octet-stream` without a schema or with ours, and
    /// `zenoh/bytes`, are bincode.
    ///
    /// # Errors
    /// [`WireError::UnknownEncoding`] for anything else.
    pub fn from_encoding(encoding: &str) -> Result<Self, WireError> {
        let (mime, schema) = match encoding.split_once(';') {
            Some((m, s)) => (m, Some(s)),
            None => (encoding, None),
        };
        match (mime, schema) {
            ("application/json" | "text/json", _) => Ok(Format::Json),
            ("application/octet-stream", None | Some("emloc-v1-bincode")) | ("zenoh/bytes", None) => {
                Ok(Format::Bincode)
            }
            _ => Err(WireError::UnknownEncoding(encoding.to_string())),
        }
    }
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "bincode" => Ok(Format::Bincode),
            "json" => Ok(Format::Json),
            _ => Err(format!("unknown encoding {s:?} (bincode or json)")),
        }
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Format::Bincode => "bincode",
            Format::Json => "json",
        })
    }
}

/// A wire message: versioned, with finite numbers.
pub trait Message: Serialize + DeserializeOwned {
    /// The version this build writes.
    const CURRENT: u16 = WIRE_VERSION;
    /// Older versions this build still reads.
    const OLDER: &'static [u16] = &[];
    /// The message's version field.
    fn version(&self) -> u16;
    /// Every number finite.
    ///
    /// # Errors
    /// [`WireError::NonFinite`] naming the first bad field.
    fn check_finite(&self) -> Result<(), WireError>;
    /// Decode the bincode of `version`, one of [`Message::OLDER`], as the
    /// current message.
    ///
    /// # Errors
    /// [`WireError`]; the default refuses the version.
    fn decode_older_bincode(version: u16, _bytes: &[u8]) -> Result<Self, WireError> {
        Err(WireError::Version {
            got: version,
            want: Self::CURRENT,
        })
    }
    /// Make a message decoded from an older version's JSON the current one
    /// (its new fields took their defaults).
    fn upgrade(&mut self) {}
}

/// Decode exactly `bytes` as one bincode value.
fn bincode_exact<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, WireError> {
    let (msg, used) = bincode::serde::decode_from_slice(bytes, bincode_config())?;
    if used != bytes.len() {
        return Err(WireError::TrailingBytes(bytes.len() - used));
    }
    Ok(msg)
}

fn finite(name: &'static str, values: &[f64]) -> Result<(), WireError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(WireError::NonFinite(name))
    }
}

/// Encode a message.
///
/// # Errors
/// [`WireError::NonFinite`] when a number is NaN or infinite;
/// [`WireError::Version`] when the message's version is not
/// [`WIRE_VERSION`].
pub fn encode<M: Message>(msg: &M, format: Format) -> Result<Vec<u8>, WireError> {
    if msg.version() != M::CURRENT {
        return Err(WireError::Version {
            got: msg.version(),
            want: M::CURRENT,
        });
    }
    msg.check_finite()?;
    match format {
        Format::Bincode => Ok(bincode::serde::encode_to_vec(msg, bincode_config())?),
        Format::Json => Ok(serde_json::to_vec(msg)?),
    }
}

/// Decode a message of the expected type. The version is checked first,
/// so a message of another version fails as such, not as garbage.
///
/// # Errors
/// Any [`WireError`]; never panics, whatever the bytes.
pub fn decode<M: Message>(bytes: &[u8], format: Format) -> Result<M, WireError> {
    let msg: M = match format {
        Format::Bincode => {
            let head: [u8; 2] = bytes
                .get(..2)
                .and_then(|h| h.try_into().ok())
                .ok_or(WireError::Truncated(bytes.len()))?;
            let version = u16::from_le_bytes(head);
            check_version::<M>(version)?;
            if version == M::CURRENT {
                bincode_exact(bytes)?
            } else {
                M::decode_older_bincode(version, bytes)?
            }
        }
        Format::Json => {
            #[derive(Deserialize)]
            struct Head {
                version: u16,
            }
            let head: Head = serde_json::from_slice(bytes)?;
            check_version::<M>(head.version)?;
            let mut msg: M = serde_json::from_slice(bytes)?;
            if head.version != M::CURRENT {
                msg.upgrade();
            }
            msg
        }
    };
    msg.check_finite()?;
    Ok(msg)
}

fn check_version<M: Message>(got: u16) -> Result<(), WireError> {
    if got == M::CURRENT || M::OLDER.contains(&got) {
        Ok(())
    } else {
        Err(WireError::Version { got, want: M::CURRENT })
    }
}

/// A complex value, real and imaginary parts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Iq {
    pub re: f64,
    pub im: f64,
}

/// One receiver's sample at one time: `emloc/v1/<scenario>/rx/<receiver>/sample`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleMsg {
    pub version: u16,
    pub scenario: String,
    pub receiver: String,
    /// Step number k (the tick); the sample is taken at t = k dt.
    pub seq: u64,
    /// Sample time, s.
    pub t_s: f64,
    /// The receiver's own position at `t_s`, m.
    pub position_m: [f64; 3],
    /// The receiver's own velocity at `t_s`, m/s.
    pub velocity_mps: [f64; 3],
    /// Receiver centre frequency f_r, Hz (Eq. 3).
    pub center_frequency_hz: f64,
    /// LNA magnification, dB (Eq. 3).
    pub lna_gain_db: f64,
    /// The complex sample r_i(t) (Eq. 5 plus noise).
    pub value: Iq,
    /// Since version 2: the standard deviation of `value`'s noise per part,
    /// as the receiver measured it (a tone fit's residual); absent: the
    /// scenario's `relative_sigma` of the amplitude.
    #[serde(default)]
    pub noise_sigma: Option<f64>,
    /// Since version 2: the 1-sigma accuracy of `position_m` that the
    /// position source reported, horizontal and vertical, m.
    #[serde(default)]
    pub position_sigma_m: Option<[f64; 2]>,
}

/// The layout of [`SampleMsg`] version 1: the same fields without the two
/// optional ones at the end.
#[derive(Deserialize)]
struct SampleMsgV1 {
    version: u16,
    scenario: String,
    receiver: String,
    seq: u64,
    t_s: f64,
    position_m: [f64; 3],
    velocity_mps: [f64; 3],
    center_frequency_hz: f64,
    lna_gain_db: f64,
    value: Iq,
}

impl SampleMsg {
    /// The message carrying `obs` of scenario `scenario`.
    pub fn from_observation(scenario: &str, obs: &Observation) -> Self {
        Self {
            version: SAMPLE_VERSION,
            scenario: scenario.to_string(),
            receiver: obs.receiver.clone(),
            seq: obs.seq,
            t_s: obs.t_s,
            position_m: obs.rx.position_m,
            velocity_mps: obs.rx.velocity_mps,
            center_frequency_hz: obs.rx.center_frequency_hz,
            lna_gain_db: obs.rx.lna_gain_db,
            value: Iq {
                re: obs.value.re,
                im: obs.value.im,
            },
            noise_sigma: obs.noise_sigma,
            position_sigma_m: None,
        }
    }

    /// The observation the filter assimilates.
    pub fn to_observation(&self) -> Observation {
        Observation {
            receiver: self.receiver.clone(),
            seq: self.seq,
            t_s: self.t_s,
            rx: ReceiverState {
                position_m: self.position_m,
                velocity_mps: self.velocity_mps,
                lna_gain_db: self.lna_gain_db,
                center_frequency_hz: self.center_frequency_hz,
            },
            value: num_complex::Complex64::new(self.value.re, self.value.im),
            noise_sigma: self.noise_sigma,
        }
    }
}

impl Message for SampleMsg {
    const CURRENT: u16 = SAMPLE_VERSION;
    const OLDER: &'static [u16] = &[1];
    fn version(&self) -> u16 {
        self.version
    }
    fn check_finite(&self) -> Result<(), WireError> {
        finite("t_s", &[self.t_s])?;
        finite("position_m", &self.position_m)?;
        finite("velocity_mps", &self.velocity_mps)?;
        finite("center_frequency_hz", &[self.center_frequency_hz])?;
        finite("lna_gain_db", &[self.lna_gain_db])?;
        finite("value", &[self.value.re, self.value.im])?;
        if let Some(s) = self.noise_sigma {
            finite("noise_sigma", &[s])?;
        }
        if let Some(s) = self.position_sigma_m {
            finite("position_sigma_m", &s)?;
        }
        Ok(())
    }
    fn decode_older_bincode(version: u16, bytes: &[u8]) -> Result<Self, WireError> {
        debug_assert_eq!(version, 1);
        let v1: SampleMsgV1 = bincode_exact(bytes)?;
        let _ = v1.version;
        Ok(Self {
            version: SAMPLE_VERSION,
            scenario: v1.scenario,
            receiver: v1.receiver,
            seq: v1.seq,
            t_s: v1.t_s,
            position_m: v1.position_m,
            velocity_mps: v1.velocity_mps,
            center_frequency_hz: v1.center_frequency_hz,
            lna_gain_db: v1.lna_gain_db,
            value: v1.value,
            noise_sigma: None,
            position_sigma_m: None,
        })
    }
    fn upgrade(&mut self) {
        self.version = SAMPLE_VERSION;
    }
}

/// The health of an estimate. The bincode form is the variant index (u32),
/// the JSON form the snake-case name; new variants are only ever appended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EstimateStatus {
    /// 0: a sound update with every expected receiver.
    Ok,
    /// 1: a sound update, but some expected receivers did not deliver this
    /// tick (see `receivers`).
    Degraded,
    /// 2: the daemon considers itself lost: no usable data for a long time,
    /// or the filter diverged (set by the health logic of issue 5).
    Lost,
    /// 3: the weights sat on one or two particles before resampling (ESS < 2).
    Collapsed,
    /// 4: no particle explained the tick's data; they were not applied and
    /// the previous cloud stands.
    Degenerate,
    /// 5: no data this tick; the estimate is the motion model's prediction.
    NoData,
    /// 6: the tick's samples held the receivers' noise alone (the emitter
    /// paused): none was assimilated and the cloud stands.
    EmitterSilent,
    /// 7: the data do not fit the filter's model (their dispersion about
    /// it is above 4); the covariance is inflated by that dispersion.
    Inconsistent,
}

impl EstimateStatus {
    /// Combine the filter's view of a tick with whether every expected
    /// receiver contributed. A filter problem outranks a missing receiver.
    pub fn from_filter(status: FilterStatus, all_receivers: bool) -> Self {
        match status {
            FilterStatus::Degenerate => EstimateStatus::Degenerate,
            FilterStatus::Collapsed => EstimateStatus::Collapsed,
            FilterStatus::NoData => EstimateStatus::NoData,
            FilterStatus::EmitterSilent => EstimateStatus::EmitterSilent,
            FilterStatus::Inconsistent => EstimateStatus::Inconsistent,
            FilterStatus::Ok if all_receivers => EstimateStatus::Ok,
            FilterStatus::Ok => EstimateStatus::Degraded,
        }
    }

    /// The filter status this corresponds to (`degraded` and `lost` are
    /// the daemon's, not the filter's: they map to `ok`).
    pub fn to_filter(self) -> FilterStatus {
        match self {
            EstimateStatus::Ok | EstimateStatus::Degraded | EstimateStatus::Lost => FilterStatus::Ok,
            EstimateStatus::Collapsed => FilterStatus::Collapsed,
            EstimateStatus::Degenerate => FilterStatus::Degenerate,
            EstimateStatus::NoData => FilterStatus::NoData,
            EstimateStatus::EmitterSilent => FilterStatus::EmitterSilent,
            EstimateStatus::Inconsistent => FilterStatus::Inconsistent,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            EstimateStatus::Ok => "ok",
            EstimateStatus::Degraded => "degraded",
            EstimateStatus::Lost => "lost",
            EstimateStatus::Collapsed => "collapsed",
            EstimateStatus::Degenerate => "degenerate",
            EstimateStatus::NoData => "no_data",
            EstimateStatus::EmitterSilent => "emitter_silent",
            EstimateStatus::Inconsistent => "inconsistent",
        }
    }
}

impl std::fmt::Display for EstimateStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Mean and standard deviation of the emitter strength |s|.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AmplitudeEstimate {
    pub mean: f64,
    pub std: f64,
}

/// The estimate after one tick: `emloc/v1/<scenario>/estimate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimateMsg {
    pub version: u16,
    pub scenario: String,
    /// The tick: the step number k of the samples it assimilated.
    pub seq: u64,
    /// The filter's time, s (t = k dt).
    pub t_s: f64,
    /// Posterior mean position, m.
    pub mean_m: [f64; 3],
    /// Full 3x3 posterior covariance, m^2, row-major.
    pub cov_m2: [[f64; 3]; 3],
    /// Effective sample size after this tick's data, before resampling.
    pub ess: f64,
    /// Number of particles N_p.
    pub particles: u64,
    /// Samples assimilated in this tick.
    pub samples_tick: u32,
    /// Samples assimilated since the daemon started.
    pub samples_total: u64,
    /// Receivers whose samples this tick assimilated, sorted.
    pub receivers: Vec<String>,
    pub status: EstimateStatus,
    /// Whether the cloud was resampled this tick.
    pub resampled: bool,
    /// ln p(this tick's data | past data), when finite.
    pub log_evidence: Option<f64>,
    /// Posterior mean velocity, m/s (constant-velocity motion only).
    pub velocity_mps: Option<[f64; 3]>,
    /// Velocity covariance, (m/s)^2.
    pub velocity_cov_m2ps2: Option<[[f64; 3]; 3]>,
    /// Emitter strength |s| when it is estimated.
    pub amplitude: Option<AmplitudeEstimate>,
    /// The phase stage in force this tick (complex data with the phase
    /// stages; docs/MODEL.md), absent otherwise.
    #[serde(default)]
    pub stage: Option<crate::filter::Stage>,
    /// This tick fell back to a coarser stage: a receiver's phase slipped.
    #[serde(default)]
    pub stage_fell_back: bool,
}

impl EstimateMsg {
    /// The message for the filter's `estimate` of tick `seq`. Non-finite
    /// log-evidence (a degenerate tick) becomes `None`.
    pub fn from_estimate(
        scenario: &str,
        seq: u64,
        estimate: &Estimate,
        samples_total: u64,
        receivers: Vec<String>,
        status: EstimateStatus,
    ) -> Self {
        Self {
            version: WIRE_VERSION,
            scenario: scenario.to_string(),
            seq,
            t_s: estimate.t_s,
            mean_m: estimate.mean_m,
            cov_m2: estimate.cov_m2,
            ess: estimate.ess,
            particles: estimate.particles as u64,
            samples_tick: estimate.samples,
            samples_total,
            receivers,
            status,
            resampled: estimate.resampled,
            log_evidence: estimate.log_evidence.is_finite().then_some(estimate.log_evidence),
            velocity_mps: estimate.velocity_mps,
            velocity_cov_m2ps2: estimate.velocity_cov,
            amplitude: estimate.amplitude.map(|[mean, std]| AmplitudeEstimate { mean, std }),
            stage: estimate.stage,
            stage_fell_back: estimate.stage_fell_back,
        }
    }

    /// The filter estimate this message carries (`step` is the tick).
    pub fn to_estimate(&self) -> Estimate {
        Estimate {
            step: self.seq,
            t_s: self.t_s,
            mean_m: self.mean_m,
            cov_m2: self.cov_m2,
            velocity_mps: self.velocity_mps,
            velocity_cov: self.velocity_cov_m2ps2,
            amplitude: self.amplitude.map(|a| [a.mean, a.std]),
            ess: self.ess,
            particles: self.particles as usize,
            samples: self.samples_tick,
            status: self.status.to_filter(),
            log_evidence: self.log_evidence.unwrap_or(f64::NEG_INFINITY),
            resampled: self.resampled,
            stage: self.stage,
            stage_fell_back: self.stage_fell_back,
            consistency: None,
        }
    }
}

impl Message for EstimateMsg {
    fn version(&self) -> u16 {
        self.version
    }
    fn check_finite(&self) -> Result<(), WireError> {
        finite("t_s", &[self.t_s])?;
        finite("mean_m", &self.mean_m)?;
        finite("cov_m2", self.cov_m2.as_flattened())?;
        finite("ess", &[self.ess])?;
        finite("log_evidence", self.log_evidence.as_slice())?;
        finite("velocity_mps", self.velocity_mps.as_ref().map_or(&[][..], |v| &v[..]))?;
        finite(
            "velocity_cov_m2ps2",
            self.velocity_cov_m2ps2.as_ref().map_or(&[][..], |c| c.as_flattened()),
        )?;
        finite("amplitude", &self.amplitude.map_or(Vec::new(), |a| vec![a.mean, a.std]))
    }
}

/// The simulated truth at one step: `emloc/v1/<scenario>/truth`. For
/// scoring only; the daemon never subscribes to it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruthMsg {
    pub version: u16,
    pub scenario: String,
    /// Step number k.
    pub seq: u64,
    /// t = k dt, s.
    pub t_s: f64,
    /// Emitter position at `t_s`, m.
    pub position_m: [f64; 3],
    /// Emitter velocity, m/s.
    pub velocity_mps: [f64; 3],
}

impl TruthMsg {
    /// The truth of `emitter` at step `seq`, time `t_s`.
    pub fn new(scenario: &str, seq: u64, t_s: f64, emitter: &crate::model::propagation::Emitter) -> Self {
        Self {
            version: WIRE_VERSION,
            scenario: scenario.to_string(),
            seq,
            t_s,
            position_m: emitter.position_at(t_s),
            velocity_mps: emitter.velocity_mps,
        }
    }
}

impl Message for TruthMsg {
    fn version(&self) -> u16 {
        self.version
    }
    fn check_finite(&self) -> Result<(), WireError> {
        finite("t_s", &[self.t_s])?;
        finite("position_m", &self.position_m)?;
        finite("velocity_mps", &self.velocity_mps)
    }
}

/// A weighted subsample of the filter's particle cloud:
/// `emloc/v1/<scenario>/cloud`, with the estimate of tick `seq` at most
/// every `daemon.cloud_every_s`. The subsample is every m-th particle
/// (m = particles / `daemon.cloud_particles`, rounded up) with its weight,
/// renormalised over the subsample: deterministic, and drawing nothing
/// from the filter's RNG. For display: the daemon drops it first when a
/// subscriber is slow.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CloudMsg {
    pub version: u16,
    pub scenario: String,
    /// The tick of the estimate it goes with.
    pub seq: u64,
    pub t_s: f64,
    /// Particles in the whole cloud.
    pub particles_total: u64,
    /// Positions of the subsample, m.
    pub positions_m: Vec<[f64; 3]>,
    /// Their weights, summing to 1.
    pub weights: Vec<f64>,
}

impl Message for CloudMsg {
    fn version(&self) -> u16 {
        self.version
    }
    fn check_finite(&self) -> Result<(), WireError> {
        finite("t_s", &[self.t_s])?;
        finite("positions_m", self.positions_m.as_flattened())?;
        finite("weights", &self.weights)
    }
}

/// The daemon's overall health, as [`HealthMsg`] reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HealthStatus {
    /// Every receiver of the scenario active, the filter sound.
    Ok,
    /// Some receivers pending, stale or left out; the filter sound.
    Degraded,
    /// The filter was found lost and is re-converging, or no receiver is
    /// live.
    Lost,
    /// Samples arrive faster than the filter takes them: the oldest one not
    /// yet assimilated is older than `daemon.max_lag_s` (see `overload`).
    Overloaded,
    /// Every receiver of the scenario has been silent for
    /// `daemon.stale_after_s` and the filter is sound: a run that ended
    /// (appended after `overloaded`, as docs/WIRE.md's rules ask).
    Idle,
    /// The last estimate said `inconsistent`: the data do not fit the
    /// filter's model (see `consistency`; appended after `idle`).
    Inconsistent,
    /// The last estimate said `emitter_silent`: the receivers hear their
    /// noise alone and the cloud stands (appended after `inconsistent`).
    EmitterSilent,
}

impl HealthStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            HealthStatus::Ok => "ok",
            HealthStatus::Degraded => "degraded",
            HealthStatus::Lost => "lost",
            HealthStatus::Overloaded => "overloaded",
            HealthStatus::Idle => "idle",
            HealthStatus::Inconsistent => "inconsistent",
            HealthStatus::EmitterSilent => "emitter_silent",
        }
    }
}

impl std::fmt::Display for HealthStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Sample and tick counters since the daemon's first start (they survive
/// a restart from a checkpoint).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HealthCounters {
    /// Samples offered, valid or not.
    pub received: u64,
    /// Samples assimilated (late ones included).
    pub used: u64,
    /// Late samples assimilated (the static model, or within the reorder window).
    pub late_used: u64,
    /// Late samples dropped (beyond the reorder window).
    pub late_dropped: u64,
    /// Valid samples not used: late beyond the window, or of a receiver left out.
    pub dropped: u64,
    /// Every sample not used, by reason (`docs/OPERATIONS.md`).
    pub rejected: std::collections::BTreeMap<String, u64>,
    pub rejected_total: u64,
    /// Ticks closed, by why they closed.
    pub ticks: std::collections::BTreeMap<String, u64>,
    /// Estimates withheld because a number was not finite.
    pub non_finite_estimates: u64,
    /// Times the filter was found lost and re-initialised.
    pub recoveries: u64,
    /// Times a receiver was left out for bad residuals.
    pub exclusions: u64,
}

/// One receiver in [`HealthMsg`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReceiverHealth {
    pub id: String,
    /// One of the scenario's receivers (else admitted by policy).
    pub expected: bool,
    pub state: crate::service::daemon::health::ReceiverState,
    /// Highest step delivered.
    pub last_seq: Option<u64>,
    /// Seconds since its last valid sample (none since this start: null).
    pub last_seen_s_ago: Option<f64>,
    pub used: u64,
    pub rejected: u64,
    pub late: u64,
    /// Times it was left out for bad residuals.
    pub exclusions: u64,
    /// Seconds until it is used again, while left out.
    pub excluded_for_s: Option<f64>,
    /// Its last scored sample against its tick's median, nats (positive: worse).
    pub last_deficit_nats: Option<f64>,
    /// The filter's check of its last window of samples (absent before the
    /// first judged tick and from older daemons).
    #[serde(default)]
    pub consistency: Option<ReceiverConsistencyHealth>,
}

/// One receiver's dispersions in [`ReceiverHealth`]: the long-run
/// variance of its standardised residuals over the filter's window
/// (`filter.consistency_window`), 1 when the data fit the model; above 4
/// the estimate says `inconsistent`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReceiverConsistencyHealth {
    /// Samples judged.
    pub samples: u32,
    /// Of the log-amplitude.
    pub amplitude: f64,
    /// Of the phase about the stage's nuisance, when a phase stage is in force.
    pub phase: Option<f64>,
}

/// The filter's check of itself after the last tick, in [`HealthMsg`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConsistencyHealth {
    /// The last estimate's status.
    pub last_status: EstimateStatus,
    /// The factor the last estimate's covariance was multiplied by (1: none).
    pub inflation: f64,
    /// Samples of the last tick held out as the receivers' noise alone.
    pub silent_samples: u32,
}

/// The divergence monitor in [`HealthMsg`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DivergenceHealth {
    /// Median log-evidence per sample of recent sound ticks, nats.
    pub expectation_per_sample: Option<f64>,
    /// The last tick's, nats.
    pub last_per_sample: Option<f64>,
    /// Suspicious ticks in a row.
    pub suspicious_run: u32,
    /// Re-converging after a recovery (estimates say `lost`).
    pub recovering: bool,
}

/// Checkpoints in [`HealthMsg`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointHealth {
    /// The checkpoint file, if any.
    pub path: Option<String>,
    /// Checkpoints written since this start.
    pub writes: u64,
    /// Failed writes since this start.
    pub failures: u64,
    /// When the last one was written, s since the Unix epoch.
    pub last_unix_s: Option<f64>,
    /// The tick the last one holds.
    pub last_tick: Option<u64>,
    /// The last write error.
    pub last_error: Option<String>,
    /// The tick this start resumed from.
    pub restored_tick: Option<u64>,
    /// Why the checkpoint found at start was refused.
    pub refused: Option<String>,
}

/// The daemon's health: `emloc/v1/<scenario>/health`, JSON, published
/// every `daemon.health_every_s` and as the reply to a query on that key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HealthMsg {
    pub version: u16,
    pub scenario: String,
    pub status: HealthStatus,
    /// Seconds since this process started.
    pub uptime_s: f64,
    /// The last tick closed.
    pub last_tick: Option<u64>,
    /// The filter's time, s.
    pub filter_t_s: f64,
    /// The last estimate's ESS.
    pub ess: Option<f64>,
    pub particles: u64,
    /// Estimates published since this start.
    pub estimates: u64,
    pub counters: HealthCounters,
    pub receivers: Vec<ReceiverHealth>,
    pub divergence: DivergenceHealth,
    pub checkpoint: CheckpointHealth,
    /// The phase stages, when the filter runs them.
    #[serde(default)]
    pub phase: Option<PhaseHealth>,
    /// The load on the filter thread and the publishers.
    #[serde(default)]
    pub overload: OverloadHealth,
    /// Failover (docs/OPERATIONS.md): this daemon's id, role, and whether
    /// and when it took the scenario over from another daemon. Absent when
    /// the daemon runs without failover (the library's `daemon::run`).
    #[serde(default)]
    pub failover: Option<FailoverHealth>,
    /// The zenoh id of the daemon that serves this scenario (one daemon
    /// may serve many, docs/OPERATIONS.md); absent from older daemons'.
    #[serde(default)]
    pub served_by: Option<String>,
    /// The filter's check of itself after the last tick (absent before the
    /// first tick and from older daemons).
    #[serde(default)]
    pub consistency: Option<ConsistencyHealth>,
}

/// Failover in [`HealthMsg`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FailoverHealth {
    /// The daemon's id: the last chunk of its liveliness token
    /// `emloc/v1/<scenario>/daemon/<role>/<id>`.
    pub daemon_id: String,
    /// `primary` while it serves the scenario (the only role that
    /// publishes health), `standby` otherwise.
    pub role: FailoverRole,
    /// Whether it was started with `--standby`.
    #[serde(default)]
    pub started_as_standby: bool,
    /// Times this process took the scenario over after its primary's token
    /// disappeared (0 for a daemon that was primary from its start).
    #[serde(default)]
    pub takeovers: u64,
    /// When it last did, s since the Unix epoch.
    #[serde(default)]
    pub taken_over_at_unix_s: Option<f64>,
    /// The tick of the checkpoint it resumed from when it started serving
    /// (the same as `checkpoint.restored_tick`); `None`: from the prior.
    #[serde(default)]
    pub from_checkpoint_tick: Option<u64>,
    /// Times it stopped serving because another primary with a smaller id
    /// was found serving the same scenario.
    #[serde(default)]
    pub step_downs: u64,
}

/// A daemon's role for one scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailoverRole {
    Primary,
    Standby,
}

impl FailoverRole {
    pub fn as_str(self) -> &'static str {
        match self {
            FailoverRole::Primary => "primary",
            FailoverRole::Standby => "standby",
        }
    }
}

impl std::fmt::Display for FailoverRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Load in [`HealthMsg`]: how far the filter is behind real time, the
/// queue between the zenoh side and the filter thread, and what the
/// overload policy did (docs/OPERATIONS.md).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OverloadHealth {
    /// Age of the oldest sample not yet assimilated, s (0 when the filter
    /// is idle with nothing queued).
    pub lag_s: f64,
    /// The same in ticks of `dt_s`.
    pub lag_ticks: u64,
    /// Samples waiting for the filter thread now, and the queue's size.
    pub queued_samples: u64,
    pub queue_capacity: u64,
    /// Samples refused because the queue was full (also in
    /// `counters.rejected.overflow`).
    pub overflowed: u64,
    /// Ticks whose samples were merged into a later tick's update.
    pub merged_ticks: u64,
    /// The scenario's particle count (`particles` is the count in use),
    /// and how often the policy cut it and restored it.
    pub particles_configured: u64,
    pub particle_cuts: u64,
    pub particle_restores: u64,
    /// Puts of estimates or health that failed (logged; the daemon goes on).
    pub publish_failures: u64,
}

/// The keys of a scenario, in a [`DeclaredMsg`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeclaredKeys {
    /// `emloc/v1/<scenario>/rx/*/sample`: where its receivers publish.
    pub samples: String,
    pub estimate: String,
    pub health: String,
    pub cloud: String,
}

/// The daemon's reply to an accepted declaration on
/// `emloc/v1/<scenario>/declare` (JSON; docs/WIRE.md): the scenario runs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeclaredMsg {
    pub version: u16,
    pub scenario: String,
    /// The filter's run seed.
    pub seed: u64,
    /// The scenario's particle count.
    pub particles: u64,
    /// `true`: started by this declaration; `false`: it was running with
    /// the same document already (a declaration is idempotent).
    pub created: bool,
    /// The zenoh id of the daemon that runs it.
    pub served_by: String,
    pub keys: DeclaredKeys,
}

impl Message for DeclaredMsg {
    fn version(&self) -> u16 {
        self.version
    }
    fn check_finite(&self) -> Result<(), WireError> {
        Ok(())
    }
}

/// Why a declaration was refused ([`DeclareErrorMsg::reason`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeclareRefusal {
    /// The document is not a valid scenario (the message says where), or
    /// the key is not `emloc/v1/<scenario>/declare`.
    Invalid,
    /// The document's `name` is not the key's `<scenario>`.
    NameMismatch,
    /// A scenario of that name runs with another document.
    Exists,
    /// The daemon runs `--max-scenarios` scenarios already.
    Limit,
    /// The document is larger than the daemon takes.
    TooLarge,
    /// The daemon is stopping.
    Stopping,
    /// The scenario was valid but could not be started (zenoh refused a
    /// declaration, the filter did not start).
    Failed,
}

impl DeclareRefusal {
    pub fn as_str(self) -> &'static str {
        match self {
            DeclareRefusal::Invalid => "invalid",
            DeclareRefusal::NameMismatch => "name_mismatch",
            DeclareRefusal::Exists => "exists",
            DeclareRefusal::Limit => "limit",
            DeclareRefusal::TooLarge => "too_large",
            DeclareRefusal::Stopping => "stopping",
            DeclareRefusal::Failed => "failed",
        }
    }
}

impl std::fmt::Display for DeclareRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The daemon's error reply (a zenoh `reply_err`, JSON) to a refused
/// declaration. The daemon's other scenarios are not affected.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeclareErrorMsg {
    pub version: u16,
    /// The key's `<scenario>` (empty when the key is not a declare key).
    pub scenario: String,
    pub reason: DeclareRefusal,
    /// One line for a person: the validation message, naming the field.
    pub message: String,
}

impl Message for DeclareErrorMsg {
    fn version(&self) -> u16 {
        self.version
    }
    fn check_finite(&self) -> Result<(), WireError> {
        Ok(())
    }
}

/// The phase stages in the health message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseHealth {
    /// The stage in force.
    pub stage: crate::filter::Stage,
    /// Ticks each stage of the ladder was in force, coarse to fine.
    pub stage_ticks: Vec<(crate::filter::Stage, u64)>,
    /// Falls back to a coarser stage, and receivers' phase slips found.
    pub fallbacks: u64,
    pub slips: u64,
    /// Phase chain segments over the samples the filter holds: one per
    /// receiver plus one per gap or slip that broke its chain.
    pub segments: u64,
}

impl Message for HealthMsg {
    fn version(&self) -> u16 {
        self.version
    }
    fn check_finite(&self) -> Result<(), WireError> {
        finite("uptime_s", &[self.uptime_s])?;
        finite("filter_t_s", &[self.filter_t_s])?;
        finite("overload.lag_s", &[self.overload.lag_s])?;
        if let Some(f) = &self.failover {
            finite("failover.taken_over_at_unix_s", f.taken_over_at_unix_s.as_slice())?;
        }
        finite("ess", self.ess.as_slice())?;
        for r in &self.receivers {
            finite("receivers.last_seen_s_ago", r.last_seen_s_ago.as_slice())?;
            finite("receivers.excluded_for_s", r.excluded_for_s.as_slice())?;
            finite("receivers.last_deficit_nats", r.last_deficit_nats.as_slice())?;
            if let Some(c) = &r.consistency {
                finite("receivers.consistency.amplitude", &[c.amplitude])?;
                finite("receivers.consistency.phase", c.phase.as_slice())?;
            }
        }
        if let Some(c) = &self.consistency {
            finite("consistency.inflation", &[c.inflation])?;
        }
        let d = &self.divergence;
        finite("divergence.expectation_per_sample", d.expectation_per_sample.as_slice())?;
        finite("divergence.last_per_sample", d.last_per_sample.as_slice())?;
        finite("checkpoint.last_unix_s", self.checkpoint.last_unix_s.as_slice())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The health example of docs/WIRE.md (written before `failover`
    /// existed) parses, and so does it with the documented `failover`.
    #[test]
    fn health_without_failover_parses_and_with_it_round_trips() {
        let doc = include_str!("../../docs/WIRE.md");
        let example = doc
            .lines()
            .find(|l| l.starts_with(r#"{"version":1,"scenario":"paper","status""#))
            .expect("the health example");
        let old: HealthMsg = decode(example.as_bytes(), Format::Json).unwrap();
        assert_eq!(old.failover, None);
        // written as null (like every Option: bincode stays symmetric)
        assert!(String::from_utf8(encode(&old, Format::Json).unwrap())
            .unwrap()
            .contains(r#""failover":null"#));
        let fragment = doc
            .split('`')
            .find(|f| f.starts_with(r#""failover":{"#))
            .expect("the documented failover object");
        let open = example.trim_end().strip_suffix('}').expect("an object");
        let with = format!("{open},{fragment}}}");
        let new: HealthMsg = decode(with.as_bytes(), Format::Json).unwrap();
        let f = new.failover.clone().expect("failover");
        assert_eq!(
            (f.role, f.takeovers, f.from_checkpoint_tick),
            (FailoverRole::Primary, 1, Some(37))
        );
        let again: HealthMsg = decode(&encode(&new, Format::Json).unwrap(), Format::Json).unwrap();
        assert_eq!(again, new);
        let mut bad = new;
        bad.failover.as_mut().unwrap().taken_over_at_unix_s = Some(f64::NAN);
        assert!(encode(&bad, Format::Json).is_err());
    }

    fn sample() -> SampleMsg {
        SampleMsg {
            version: SAMPLE_VERSION,
            scenario: "paper".into(),
            receiver: "drone1".into(),
            seq: 7,
            t_s: 7.0,
            position_m: [-1.5, 2.25, 12000.0],
            velocity_mps: [69.0, 72.4, 0.0],
            center_frequency_hz: 315.425e6,
            lna_gain_db: 160.0,
            value: Iq { re: 1.0e5, im: -2.5e4 },
            noise_sigma: None,
            position_sigma_m: None,
        }
    }

    fn estimate() -> EstimateMsg {
        EstimateMsg {
            version: WIRE_VERSION,
            scenario: "paper".into(),
            seq: 3,
            t_s: 3.0,
            mean_m: [-9960.3, 123686.0, 0.0],
            cov_m2: [[4.0, 1.0, 0.0], [1.0, 9.0, 0.0], [0.0, 0.0, 0.0]],
            ess: 512.5,
            particles: 1000,
            samples_tick: 4,
            samples_total: 12,
            receivers: vec!["drone1".into(), "drone2".into()],
            status: EstimateStatus::Degraded,
            resampled: true,
            log_evidence: Some(-12.5),
            velocity_mps: None,
            velocity_cov_m2ps2: None,
            amplitude: Some(AmplitudeEstimate { mean: 200.0, std: 3.0 }),
            stage: Some(crate::filter::Stage::SecondDifference),
            stage_fell_back: false,
        }
    }

    #[test]
    fn declaration_replies_round_trip_in_json_with_the_documented_names() {
        let ok = DeclaredMsg {
            version: WIRE_VERSION,
            scenario: "gamma".into(),
            seed: 5,
            particles: 1000,
            created: true,
            served_by: "855970dea8164e2f".into(),
            keys: DeclaredKeys {
                samples: "emloc/v1/gamma/rx/*/sample".into(),
                estimate: "emloc/v1/gamma/estimate".into(),
                health: "emloc/v1/gamma/health".into(),
                cloud: "emloc/v1/gamma/cloud".into(),
            },
        };
        let b = encode(&ok, Format::Json).unwrap();
        assert_eq!(decode::<DeclaredMsg>(&b, Format::Json).unwrap(), ok);
        let v: serde_json::Value = serde_json::from_slice(&b).unwrap();
        assert_eq!(v["keys"]["estimate"], "emloc/v1/gamma/estimate");
        for (reason, name) in [
            (DeclareRefusal::Invalid, "invalid"),
            (DeclareRefusal::NameMismatch, "name_mismatch"),
            (DeclareRefusal::Exists, "exists"),
            (DeclareRefusal::Limit, "limit"),
            (DeclareRefusal::TooLarge, "too_large"),
            (DeclareRefusal::Stopping, "stopping"),
            (DeclareRefusal::Failed, "failed"),
        ] {
            let e = DeclareErrorMsg {
                version: WIRE_VERSION,
                scenario: "gamma".into(),
                reason,
                message: "why".into(),
            };
            let b = encode(&e, Format::Json).unwrap();
            let v: serde_json::Value = serde_json::from_slice(&b).unwrap();
            assert_eq!(v["reason"], name);
            assert_eq!(reason.as_str(), name);
            assert_eq!(decode::<DeclareErrorMsg>(&b, Format::Json).unwrap(), e);
        }
    }

    #[test]
    fn sample_bincode_layout_is_fixed_width_little_endian() {
        let b = encode(&sample(), Format::Bincode).unwrap();
        // version, then "paper" as u64 length + bytes
        assert_eq!(&b[..2], &2u16.to_le_bytes());
        assert_eq!(&b[2..10], &5u64.to_le_bytes());
        assert_eq!(&b[10..15], b"paper");
        assert_eq!(&b[15..23], &6u64.to_le_bytes());
        assert_eq!(&b[23..29], b"drone1");
        assert_eq!(&b[29..37], &7u64.to_le_bytes());
        assert_eq!(&b[37..45], &7.0f64.to_le_bytes());
        // 2 + (8+5) + (8+6) + 8 + 8 + 3*8 + 3*8 + 8 + 8 + 2*8 + two absent options
        assert_eq!(b.len(), 2 + 13 + 14 + 8 + 8 + 24 + 24 + 8 + 8 + 16 + 1 + 1);
        assert_eq!(&b[b.len() - 2..], &[0, 0]);
        let mut full = sample();
        full.noise_sigma = Some(12.5);
        full.position_sigma_m = Some([2.5, 4.0]);
        let f = encode(&full, Format::Bincode).unwrap();
        assert_eq!(&f[..125], &b[..125]);
        assert_eq!(f[125], 1);
        assert_eq!(&f[126..134], &12.5f64.to_le_bytes());
        assert_eq!(f[134], 1);
        assert_eq!(f.len(), 135 + 16);
        assert_eq!(decode::<SampleMsg>(&f, Format::Bincode).unwrap(), full);
    }

    #[test]
    fn cloud_bincode_layout_is_as_documented() {
        let c = CloudMsg {
            version: WIRE_VERSION,
            scenario: "paper".into(),
            seq: 9,
            t_s: 9.0,
            particles_total: 1000,
            positions_m: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
            weights: vec![0.25, 0.75],
        };
        let b = encode(&c, Format::Bincode).unwrap();
        assert_eq!(&b[..2], &1u16.to_le_bytes());
        assert_eq!(&b[2..10], &5u64.to_le_bytes());
        assert_eq!(&b[10..15], b"paper");
        assert_eq!(&b[15..23], &9u64.to_le_bytes());
        assert_eq!(&b[23..31], &9.0f64.to_le_bytes());
        assert_eq!(&b[31..39], &1000u64.to_le_bytes());
        assert_eq!(&b[39..47], &2u64.to_le_bytes());
        assert_eq!(&b[47..55], &1.0f64.to_le_bytes());
        assert_eq!(&b[95..103], &2u64.to_le_bytes());
        assert_eq!(&b[103..111], &0.25f64.to_le_bytes());
        // 2 + (8+5) + 8 + 8 + 8 + (8 + 2*24) + (8 + 2*8)
        assert_eq!(b.len(), 119);
        assert_eq!(decode::<CloudMsg>(&b, Format::Bincode).unwrap(), c);
        assert_eq!(
            decode::<CloudMsg>(&encode(&c, Format::Json).unwrap(), Format::Json).unwrap(),
            c
        );
    }

    #[test]
    fn status_is_a_u32_index_and_option_a_u8_tag() {
        let mut e = estimate();
        e.velocity_mps = Some([1.0, 2.0, 3.0]);
        let b = encode(&e, Format::Bincode).unwrap();
        let back: EstimateMsg = decode(&b, Format::Bincode).unwrap();
        assert_eq!(back, e);
        let json = String::from_utf8(encode(&e, Format::Json).unwrap()).unwrap();
        assert!(json.contains("\"status\":\"degraded\""), "{json}");
    }

    #[test]
    fn bad_bytes_are_errors_not_panics() {
        let b = encode(&sample(), Format::Bincode).unwrap();
        for cut in 0..b.len() {
            assert!(decode::<SampleMsg>(&b[..cut], Format::Bincode).is_err(), "cut {cut}");
        }
        let mut long = b.clone();
        long.push(0);
        assert!(matches!(
            decode::<SampleMsg>(&long, Format::Bincode),
            Err(WireError::TrailingBytes(1))
        ));
        let mut v3 = b.clone();
        v3[0] = 3;
        assert!(matches!(
            decode::<SampleMsg>(&v3, Format::Bincode),
            Err(WireError::Version { got: 3, want: 2 })
        ));
        // an estimate is still version 1
        let mut e2 = encode(&estimate(), Format::Bincode).unwrap();
        e2[0] = 2;
        assert!(matches!(
            decode::<EstimateMsg>(&e2, Format::Bincode),
            Err(WireError::Version { got: 2, want: 1 })
        ));
        // a huge string length fails on the limit, without allocating
        let mut huge = b.clone();
        huge[2..10].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(decode::<SampleMsg>(&huge, Format::Bincode).is_err());
        assert!(decode::<SampleMsg>(b"{\"version\":2}", Format::Json).is_err());
        assert!(decode::<SampleMsg>(b"not json", Format::Json).is_err());
    }

    #[test]
    fn non_finite_numbers_are_refused_both_ways() {
        let mut s = sample();
        s.value.re = f64::NAN;
        assert!(matches!(encode(&s, Format::Json), Err(WireError::NonFinite("value"))));
        // a NaN smuggled into bincode bytes is refused on decode
        let good = encode(&sample(), Format::Bincode).unwrap();
        let mut bad = good.clone();
        let at = good.len() - 18;
        bad[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(matches!(
            decode::<SampleMsg>(&bad, Format::Bincode),
            Err(WireError::NonFinite("value"))
        ));
    }

    #[test]
    fn encodings_map_to_formats() {
        assert_eq!(Format::from_encoding(BINCODE_ENCODING).unwrap(), Format::Bincode);
        assert_eq!(
            Format::from_encoding("application/octet-stream").unwrap(),
            Format::Bincode
        );
        assert_eq!(Format::from_encoding("zenoh/bytes").unwrap(), Format::Bincode);
        assert_eq!(Format::from_encoding(JSON_ENCODING).unwrap(), Format::Json);
        assert_eq!(Format::from_encoding("text/json;x").unwrap(), Format::Json);
        assert!(Format::from_encoding("application/cbor").is_err());
        assert!(Format::from_encoding("application/octet-stream;other").is_err());
    }

    #[test]
    fn observation_and_estimate_convert_both_ways() {
        let s = sample();
        assert_eq!(SampleMsg::from_observation("paper", &s.to_observation()), s);
        let e = estimate();
        let back = EstimateMsg::from_estimate(
            "paper",
            e.seq,
            &e.to_estimate(),
            e.samples_total,
            e.receivers.clone(),
            e.status,
        );
        assert_eq!(back, e);
    }

    fn finite_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            -1e12..1e12f64,
            Just(0.0),
            Just(-0.0),
            Just(f64::MAX),
            Just(f64::MIN_POSITIVE)
        ]
    }

    fn name() -> impl Strategy<Value = String> {
        "[A-Za-z0-9_-]{1,16}"
    }

    prop_compose! {
        fn any_sample()(scenario in name(), receiver in name(), seq in any::<u64>(),
                        v in prop::array::uniform10(finite_f64()), re in finite_f64(), im in finite_f64(),
                        noise_sigma in prop::option::of(finite_f64()),
                        position_sigma_m in prop::option::of(prop::array::uniform2(finite_f64()))) -> SampleMsg {
            SampleMsg {
                version: SAMPLE_VERSION, scenario, receiver, seq, t_s: v[0],
                position_m: [v[1], v[2], v[3]], velocity_mps: [v[4], v[5], v[6]],
                center_frequency_hz: v[7], lna_gain_db: v[8], value: Iq { re, im },
                noise_sigma, position_sigma_m,
            }
        }
    }

    prop_compose! {
        fn any_estimate()(scenario in name(), seq in any::<u64>(), v in prop::array::uniform16(finite_f64()),
                          counts in (any::<u64>(), any::<u32>(), any::<u64>()),
                          receivers in prop::collection::vec(name(), 0..6), status in 0usize..6,
                          resampled in any::<bool>(), le in prop::option::of(finite_f64()),
                          vel in prop::option::of(prop::array::uniform3(finite_f64())),
                          amp in prop::option::of((finite_f64(), finite_f64())),
                          stage in prop::option::of(0usize..3), fell_back in any::<bool>()) -> EstimateMsg {
            let statuses = [EstimateStatus::Ok, EstimateStatus::Degraded, EstimateStatus::Lost,
                            EstimateStatus::Collapsed, EstimateStatus::Degenerate, EstimateStatus::NoData];
            EstimateMsg {
                version: WIRE_VERSION, scenario, seq, t_s: v[0], mean_m: [v[1], v[2], v[3]],
                cov_m2: [[v[4], v[5], v[6]], [v[7], v[8], v[9]], [v[10], v[11], v[12]]],
                ess: v[13], particles: counts.0, samples_tick: counts.1, samples_total: counts.2,
                receivers, status: statuses[status], resampled, log_evidence: le,
                velocity_mps: vel, velocity_cov_m2ps2: vel.map(|x| [x, x, x]),
                amplitude: amp.map(|(mean, std)| AmplitudeEstimate { mean, std }),
                stage: stage.map(|i| [crate::filter::Stage::Amplitude, crate::filter::Stage::SecondDifference,
                                      crate::filter::Stage::FirstDifference][i]),
                stage_fell_back: fell_back,
            }
        }
    }

    proptest! {
        #[test]
        fn sample_round_trips(m in any_sample()) {
            for f in [Format::Bincode, Format::Json] {
                let back: SampleMsg = decode(&encode(&m, f).unwrap(), f).unwrap();
                prop_assert_eq!(&back, &m);
            }
        }

        #[test]
        fn estimate_round_trips(m in any_estimate()) {
            for f in [Format::Bincode, Format::Json] {
                let back: EstimateMsg = decode(&encode(&m, f).unwrap(), f).unwrap();
                prop_assert_eq!(&back, &m);
            }
        }

        #[test]
        fn truth_round_trips(seq in any::<u64>(), v in prop::array::uniform7(finite_f64())) {
            let m = TruthMsg { version: WIRE_VERSION, scenario: "s".into(), seq, t_s: v[0],
                               position_m: [v[1], v[2], v[3]], velocity_mps: [v[4], v[5], v[6]] };
            for f in [Format::Bincode, Format::Json] {
                let back: TruthMsg = decode(&encode(&m, f).unwrap(), f).unwrap();
                prop_assert_eq!(&back, &m);
            }
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..300)) {
            let _ = decode::<SampleMsg>(&bytes, Format::Bincode);
            let _ = decode::<EstimateMsg>(&bytes, Format::Bincode);
            let _ = decode::<TruthMsg>(&bytes, Format::Json);
        }
    }
}
