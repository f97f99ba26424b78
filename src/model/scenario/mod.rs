//! Scenario files: the TOML schema that describes an emitter, its receivers,
//! the noise of Sect. 5.1 and the filter of Sect. 4.3, with validation.
//!
//! The schema is a contract read by other tools: field names carry their
//! units (`position_m`, `dt_s`, `frequency_hz`) and never change meaning.
//! Every table is `deny_unknown_fields`; a bad file gets a one-line
//! [`ScenarioError`] naming the offending field.

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::model::geodetic::{Geodetic, LocalFrame};
use crate::model::propagation::{gain_linear, norm, Emitter, Propagation, ReceiverTrack, Truth, SPEED_OF_LIGHT_MPS};
pub use crate::model::propagation::{DopplerReading, PhaseReading};

mod daemon;
mod filter;
mod noise;
mod parse;
mod unused;
mod validate;

pub use daemon::*;
pub use filter::*;
pub use noise::*;
use parse::*;
pub use unused::UnusedKey;
pub use validate::check_key_chunk;

/// The built-in paper scenario (Tables 1-2, Sect. 5.1), as shipped in
/// `config/paper.toml`.
pub const PAPER_TOML: &str = include_str!("../../../config/paper.toml");

/// A whole scenario: truth for the twin experiment plus the filter set-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Scenario name; one key-expression chunk (`[A-Za-z0-9_-]+`).
    pub name: String,
    /// Sampling period of the receivers, s.
    pub dt_s: f64,
    /// Number of measurement steps; measurement k is taken at t = k dt.
    pub steps: u32,
    /// Base seed; twin run r uses `seed + r`.
    pub seed: u64,
    /// Latitude of the frame's origin, degrees (WGS 84). With
    /// `origin_lon_deg`, positions read as east-north-up metres about this
    /// point ([`crate::model::geodetic`]); the map and the exports then
    /// show latitude and longitude. Without it the frame is only local.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin_lat_deg: Option<f64>,
    /// Longitude of the frame's origin, degrees (WGS 84, east positive).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin_lon_deg: Option<f64>,
    /// Height of the frame's origin above the WGS 84 ellipsoid, m
    /// (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin_alt_m: Option<f64>,
    pub emitter: EmitterSpec,
    pub receivers: Vec<ReceiverSpec>,
    pub noise: NoiseSpec,
    pub filter: FilterSpec,
    /// Readings of the paper's ambiguous equations (docs/MODEL.md).
    #[serde(default)]
    pub model: ModelSpec,
    /// Streaming-daemon policy (time, order, health, checkpoints).
    #[serde(default)]
    pub daemon: DaemonSpec,
}

/// Table 1: the emitter (truth for the twin experiment).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmitterSpec {
    /// Position at t = 0, m.
    #[serde(deserialize_with = "vec3")]
    pub position_m: [f64; 3],
    /// Constant velocity, m/s; default still.
    #[serde(default)]
    #[serde(deserialize_with = "vec3")]
    pub velocity_mps: [f64; 3],
    /// Signal amplitude |s| (the paper's "200 W").
    pub amplitude: f64,
    /// Carrier frequency f, Hz.
    pub frequency_hz: f64,
}

/// Table 2: one receiver on a straight, constant-speed track.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReceiverSpec {
    /// Receiver id; one key-expression chunk.
    pub id: String,
    /// Position at t = 0, m.
    #[serde(deserialize_with = "vec3")]
    pub position_m: [f64; 3],
    /// Velocity, m/s.
    #[serde(deserialize_with = "vec3")]
    pub velocity_mps: [f64; 3],
    /// LNA magnification, dB (amplitude gain 10^(dB/20)).
    pub lna_gain_db: f64,
    /// Receiver centre frequency f_r, Hz.
    pub center_frequency_hz: f64,
}

/// Readings of the paper's ambiguities that are options (docs/MODEL.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// Speed of light, m/s (the paper gives none).
    #[serde(default = "default_c")]
    pub speed_of_light_mps: f64,
    /// `eq5`: Doppler phase 2 pi f_i as written in Eq. 5 (no factor t);
    /// `eq1`: 2 pi f_i t as in Eq. 1. Only the `paper` phase reads it.
    #[serde(default)]
    pub doppler: DopplerReading,
    /// `paper`: Eq. 5's phase as written (docs/MODEL.md); `physical`: the
    /// complex envelope an SDR tuned to f_r records, 2 pi (f - f_r) t -
    /// 2 pi f d(t) / c, whose Doppler is the rate of the range term.
    /// Written to TOML only when not `paper`, so the scenario hash (and the
    /// checkpoints) of existing scenarios are unchanged.
    #[serde(default, skip_serializing_if = "PhaseReading::is_paper")]
    pub phase: PhaseReading,
}

fn default_c() -> f64 {
    SPEED_OF_LIGHT_MPS
}

impl Default for ModelSpec {
    fn default() -> Self {
        Self {
            speed_of_light_mps: SPEED_OF_LIGHT_MPS,
            doppler: DopplerReading::Eq5,
            phase: PhaseReading::Paper,
        }
    }
}

/// Upper bound of the daemon's wall-clock periods, s (about 11.6 days).
pub const MAX_DAEMON_SECONDS: f64 = 1e6;

/// Highest receiver centre frequency, Hz: the scenario's limit and the
/// daemon's for every sample (`service::daemon` mirrors it).
pub const MAX_CENTER_FREQUENCY_HZ: f64 = 1e12;

/// Most steps of a scenario (the twin keeps an estimate per step).
pub const MAX_STEPS: u32 = 10_000_000;

/// Largest LNA gain magnitude, dB: the scenario's limit and the daemon's
/// for every sample (`service::daemon` mirrors it).
pub const MAX_LNA_GAIN_DB: f64 = 400.0;

/// Largest magnitude of a vector component (positions, velocities, priors,
/// process noise) in a scenario.
pub const MAX_COMPONENT: f64 = 1e9;

/// Largest standard deviation of the gain error and the shadowing, dB.
pub const MAX_ERROR_DB: f64 = 20.0;

/// Longest burst of `[noise.bursts]`, ticks.
pub const MAX_BURST_TICKS: u32 = 1_000_000;

/// A scenario file that cannot be used. `Display` is one line.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read {path}: {reason}")]
    Io { path: String, reason: String },
    #[error("{origin}:{line}: {field}: {message}")]
    Parse {
        origin: String,
        line: usize,
        field: String,
        message: String,
    },
    #[error("{origin}: {field}: {message}")]
    Invalid {
        origin: String,
        field: String,
        message: String,
    },
}

impl Scenario {
    /// The built-in paper scenario.
    pub fn paper() -> Self {
        Self::from_toml_str(PAPER_TOML, "config/paper.toml").expect("built-in paper scenario is valid")
    }

    /// Read and validate a scenario file.
    ///
    /// # Errors
    /// [`ScenarioError`] naming the file, the field and the problem.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ScenarioError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parse and validate a scenario from TOML text; `origin` names it in
    /// errors.
    ///
    /// # Errors
    /// [`ScenarioError`] naming the field and the problem.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let de = toml::Deserializer::new(text);
        let scenario: Scenario = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let line = inner.span().map(|s| line_of(text, s.start)).unwrap_or(0);
            parse_error(origin, line, path, inner.message())
        })?;
        scenario.validate(origin)?;
        Ok(scenario)
    }

    /// The scenario as TOML text (round-trips through [`Self::from_toml_str`]).
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a scenario always serialises")
    }

    /// The assimilation method in force (explicit or default).
    pub fn method(&self) -> MethodKind {
        self.filter.method.unwrap_or_else(|| match self.motion() {
            MotionKind::RandomWalk => MethodKind::Sir,
            _ => MethodKind::ResampleMove,
        })
    }

    /// Whether the filter weighs the phase of complex samples (explicit or
    /// default: `paper` (Eq. 8) and `resample_move` (the phase stages) do,
    /// `sir` and `liu_west` weigh the modulus only).
    pub fn uses_phase(&self) -> bool {
        self.filter.likelihood == LikelihoodKind::Complex
            && self
                .filter
                .use_phase
                .unwrap_or(matches!(self.method(), MethodKind::Paper | MethodKind::ResampleMove))
    }

    /// Whether the filter runs the coarse-to-fine phase stages
    /// (docs/MODEL.md): complex data, the phase used, `resample_move`.
    pub fn phase_stages(&self) -> bool {
        self.uses_phase() && self.method() == MethodKind::ResampleMove
    }

    /// Whether the phase stages also marginalise a frequency offset per
    /// receiver (`filter.phase_nuisance`).
    pub fn phase_marginalises_frequency(&self) -> bool {
        match self.filter.phase_nuisance {
            PhaseNuisance::Auto => self.noise.has_frequency_error(),
            PhaseNuisance::Offset => false,
            PhaseNuisance::OffsetAndFrequency => true,
        }
    }

    /// The per-sample likelihood the filter evaluates: `filter.likelihood`,
    /// except that `complex` is the modulus-only `amplitude` likelihood of
    /// the same complex Gaussian noise unless Eq. 8 itself is used (`paper`,
    /// or `use_phase = true` with `sir` / `liu_west`). The phase stages of
    /// `resample_move` weigh the modulus per sample and the phase through
    /// their chains ([`Scenario::phase_stages`]).
    pub fn likelihood_used(&self) -> LikelihoodKind {
        match self.filter.likelihood {
            LikelihoodKind::Complex if !self.uses_phase() || self.phase_stages() => LikelihoodKind::Amplitude,
            k => k,
        }
    }

    /// The motion model in force (explicit or default).
    pub fn motion(&self) -> MotionKind {
        self.filter.motion.unwrap_or(match self.filter.method {
            Some(MethodKind::Paper) => MotionKind::RandomWalk,
            _ => MotionKind::Static,
        })
    }

    /// The east-north-up frame about the scenario's geodetic origin, when
    /// it has one (`origin_lat_deg` and `origin_lon_deg`).
    pub fn geodetic_frame(&self) -> Option<LocalFrame> {
        Some(LocalFrame::new(Geodetic {
            lat_deg: self.origin_lat_deg?,
            lon_deg: self.origin_lon_deg?,
            alt_m: self.origin_alt_m.unwrap_or(0.0),
        }))
    }

    /// Whether the emitter moves in truth.
    pub fn emitter_moves(&self) -> bool {
        self.emitter.velocity_mps.iter().any(|v| *v != 0.0)
    }

    /// Check a scenario built or edited in code with the rules a file
    /// gets (errors name `origin`): [`Self::validate_values`], then the
    /// keys that the filter in force would ignore ([`Self::unused_keys`])
    /// and that are errors.
    ///
    /// # Errors
    /// [`ScenarioError::Invalid`] naming the first field that is wrong.
    pub fn validate(&self, origin: &str) -> Result<(), ScenarioError> {
        self.validate_values(origin)?;
        match self.unused_keys().into_iter().find(|u| u.error) {
            Some(u) => Err(ScenarioError::Invalid {
                origin: origin.to_string(),
                field: u.field.to_string(),
                message: u.message,
            }),
            None => Ok(()),
        }
    }
}

/// The physics of a scenario, as typed parameters: built here, on the
/// schema's side, so that `propagation` never names the file schema.
impl Scenario {
    /// The propagation model of `[model]`.
    pub fn propagation(&self) -> Propagation {
        Propagation {
            speed_of_light_mps: self.model.speed_of_light_mps,
            doppler: self.model.doppler,
            phase: self.model.phase,
        }
    }

    /// The whole truth of the scenario: emitter, receiver tracks,
    /// propagation.
    pub fn truth(&self) -> Truth {
        Truth {
            emitter: Emitter {
                position_m: self.emitter.position_m,
                velocity_mps: self.emitter.velocity_mps,
                amplitude: self.emitter.amplitude,
                frequency_hz: self.emitter.frequency_hz,
            },
            receivers: self.receivers.iter().map(ReceiverTrack::from).collect(),
            propagation: self.propagation(),
            dt_s: self.dt_s,
        }
    }
}

impl From<&ReceiverSpec> for ReceiverTrack {
    fn from(r: &ReceiverSpec) -> Self {
        Self {
            id: r.id.clone(),
            position_m: r.position_m,
            velocity_mps: r.velocity_mps,
            lna_gain_db: r.lna_gain_db,
            center_frequency_hz: r.center_frequency_hz,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_scenario_parses_and_holds_tables_1_2() {
        let s = Scenario::paper();
        assert_eq!(s.name, "paper");
        assert_eq!(s.receivers.len(), 4);
        assert_eq!(s.emitter.position_m, [-9960.3, 123686.0, 0.0]);
        assert_eq!(s.receivers[3].velocity_mps, [50.0, 35.0, 0.0]);
        assert_eq!(s.filter.particles, 1000);
        assert_eq!(s.method(), MethodKind::Paper);
        assert_eq!(s.motion(), MotionKind::RandomWalk);
    }

    #[test]
    fn round_trips_through_toml() {
        let s = Scenario::paper();
        let again = Scenario::from_toml_str(&s.to_toml_string(), "x").unwrap();
        assert_eq!(s, again);
    }

    fn err_of(edit: impl Fn(&str) -> String) -> String {
        let text = edit(PAPER_TOML);
        let e = Scenario::from_toml_str(&text, "t.toml").unwrap_err().to_string();
        assert!(!e.contains('\n'), "error is one line: {e}");
        e
    }

    #[test]
    fn unknown_key_is_named() {
        let e = err_of(|t| t.replace("[noise]", "[noise]\nbogus_key = 1"));
        assert!(e.contains("bogus_key"), "{e}");
    }

    #[test]
    fn missing_field_is_named() {
        let e = err_of(|t| t.replace("amplitude = 200.0", ""));
        assert!(e.contains("amplitude"), "{e}");
    }

    #[test]
    fn negative_particles_is_named() {
        let e = err_of(|t| t.replace("particles = 1000", "particles = -5"));
        assert!(e.contains("filter.particles"), "{e}");
    }

    #[test]
    fn zero_receivers_rejected() {
        let cut = PAPER_TOML.find("[[receivers]]").unwrap();
        let noise = PAPER_TOML.find("[noise]").unwrap();
        let text = format!("{}{}", &PAPER_TOML[..cut], &PAPER_TOML[noise..]);
        let e = Scenario::from_toml_str(&text, "t").unwrap_err().to_string();
        assert!(e.contains("receivers"), "{e}");
    }

    #[test]
    fn nan_rejected() {
        let e = err_of(|t| t.replace("relative_sigma = 0.05", "relative_sigma = nan"));
        assert!(e.contains("noise.relative_sigma"), "{e}");
        let e = err_of(|t| t.replacen("lna_gain_db = 160.0", "lna_gain_db = inf", 1));
        assert!(e.contains("receivers[0].lna_gain_db"), "{e}");
    }

    #[test]
    fn duplicate_receiver_and_bad_name_rejected() {
        let e = err_of(|t| t.replace("id = \"drone2\"", "id = \"drone1\""));
        assert!(e.contains("already the id of receivers[0]"), "{e}");
        let e = err_of(|t| t.replace("name = \"paper\"", "name = \"a/b\""));
        assert!(e.contains("name"), "{e}");
    }
}
