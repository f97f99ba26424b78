//! `[noise]`: the data noise of Sect. 5.1 and the realistic errors a
//! simulation can add (shadowing, a ground reflection, interference bursts,
//! oscillator and position errors), with the filter's nuisance readings.

use super::*;

/// Sect. 5.1 data noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSpec {
    /// sigma_m divided by the true received amplitude k|s|/d.
    pub relative_sigma: f64,
    /// A constant phase per receiver that the filter is not told:
    /// `"none"` (default, the paper's data bit for bit) or `"random"`
    /// (uniform on [0, 2 pi), drawn per run and receiver).
    #[serde(default)]
    pub phase_offset: PhaseOffset,
    /// Standard deviation S of a constant frequency offset per receiver,
    /// N(0, S^2) drawn per run, Hz (0: none). The phase gains 2 pi df t.
    #[serde(default)]
    pub frequency_offset_hz: f64,
    /// Standard deviation of the error on the receiver positions that the
    /// samples report, per axis, m (0: exact positions). The signal is
    /// computed at the true position.
    #[serde(default)]
    pub receiver_position_sigma_m: f64,
    /// Time constant of that error, s: a stationary AR(1) process per axis
    /// with correlation exp(-dt / T) between samples; 0 is white noise.
    #[serde(default)]
    pub receiver_position_correlation_s: f64,
    /// Standard deviation of white noise on the reported position, per
    /// axis and sample, on top of the correlated error above, m (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub receiver_position_white_m: f64,
    /// Standard deviation of a constant LNA gain error per receiver,
    /// N(0, S^2) dB drawn per run: the amplitude is x 10^(e / 20) (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub gain_error_db: f64,
    /// Standard deviation of log-normal shadowing per receiver, dB: a
    /// stationary AR(1) (Ornstein-Uhlenbeck) process s in dB, the amplitude
    /// x 10^(s / 20) (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub shadowing_db: f64,
    /// Time constant of the shadowing, s: correlation exp(-dt / T) between
    /// samples; 0 is white.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub shadowing_correlation_s: f64,
    /// Oscillator phase noise per receiver: a Wiener phase whose
    /// increments between samples are N(0, q^2 dt) rad (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub phase_noise_rad_per_sqrt_s: f64,
    /// The receiver's frequency error performs Brownian motion of this
    /// intensity, Hz/sqrt(s), on top of `frequency_offset_hz`; the phase is
    /// its integral (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub frequency_random_walk_hz_per_sqrt_s: f64,
    /// Standard deviation of a constant frequency drift rate per receiver
    /// (oscillator ageing and temperature), N(0, S^2) Hz/s drawn per run:
    /// the phase gains a t^2 / 2 turns (0: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub frequency_drift_hz_per_s: f64,
    /// Probability per sample that interference hits it (Bernoulli).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub interference_rate: f64,
    /// A hit sample gets an added complex value of this amplitude, relative
    /// to the true received amplitude, with a uniform random phase.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub interference_strength: f64,
    /// Flat-ground two-ray reflection; none when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground: Option<GroundSpec>,
    /// An emitter that transmits in bursts; always on when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bursts: Option<BurstSpec>,
}

/// `skip_serializing_if` for the error keys: a scenario that does not set
/// them writes the TOML of earlier versions (its checkpoint hash too).
pub(in crate::model::scenario) fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl NoiseSpec {
    /// Whether any error beyond the thermal noise is simulated: a receiver
    /// nuisance (phase and frequency offsets, frequency random walk and
    /// drift, phase noise, gain error, position error), the channel's
    /// (shadowing, ground reflection, interference) or the emitter's
    /// (bursts). Without one the data are Eq. 5 plus `relative_sigma`.
    pub fn has_nuisances(&self) -> bool {
        self.phase_offset != PhaseOffset::None
            || self.receiver_position_sigma_m > 0.0
            || self.receiver_position_white_m > 0.0
            || self.gain_error_db > 0.0
            || self.shadowing_db > 0.0
            || self.phase_noise_rad_per_sqrt_s > 0.0
            || self.has_frequency_error()
            || self.interference_rate > 0.0
            || self.ground.is_some()
            || self.bursts.is_some()
    }

    /// Whether the receivers' frequency is off: a constant offset, a
    /// random walk or a drift.
    pub fn has_frequency_error(&self) -> bool {
        self.frequency_offset_hz > 0.0
            || self.frequency_random_walk_hz_per_sqrt_s > 0.0
            || self.frequency_drift_hz_per_s > 0.0
    }

    /// A bound of the factor by which the errors can raise a sample's
    /// modulus above the true amplitude (thermal noise aside): 6 sigma of
    /// gain error and shadowing, a ground reflection adding at most |Gamma|
    /// <= 1 (the fixed one, or 1 for a Fresnel coefficient), interference
    /// its strength. 1 when none is on.
    pub fn largest_signal_factor(&self) -> f64 {
        let db = 6.0 * (self.gain_error_db + self.shadowing_db);
        let mut factor = if db > 0.0 { gain_linear(db) } else { 1.0 };
        if let Some(g) = &self.ground {
            factor *= 1.0 + g.reflection_coefficient.map_or(1.0, f64::abs);
        }
        if self.interference_rate > 0.0 {
            factor += self.interference_strength;
        }
        factor
    }
}

/// `[noise.ground]`: a flat ground plane under the emitter that reflects
/// its signal (two-ray model, docs/SCENARIO.md). The reflection is a real
/// `reflection_coefficient`, or the Fresnel coefficient of a ground of
/// `permittivity` and `conductivity_s_per_m` for `polarisation`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundSpec {
    /// Height of the emitter's antenna above the ground plane, m: the
    /// plane is at z = emitter z - height.
    pub emitter_height_m: f64,
    /// A fixed real reflection coefficient Gamma, in [-1, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reflection_coefficient: Option<f64>,
    /// Relative permittivity eps_r of the ground (ITU-R P.527).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub permittivity: Option<f64>,
    /// Conductivity of the ground, S/m (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub conductivity_s_per_m: Option<f64>,
    /// Polarisation of the wave, for the Fresnel coefficient.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub polarisation: Option<Polarisation>,
}

/// The polarisation of the emitter's wave relative to the ground plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Polarisation {
    /// Electric field parallel to the ground (perpendicular to the plane
    /// of incidence).
    Horizontal,
    /// Electric field in the plane of incidence.
    Vertical,
}

/// `[noise.bursts]`: the emitter transmits in bursts and is silent between
/// them; the receivers then record noise only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BurstSpec {
    /// Long-run fraction of ticks the emitter transmits, in (0, 1].
    pub duty_cycle: f64,
    /// [min, max]: each burst lasts a whole number of ticks drawn uniformly
    /// in this range.
    #[serde(deserialize_with = "counts2")]
    pub burst_ticks: [u32; 2],
}

/// The constant phase offset of each receiver in simulated data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseOffset {
    /// No offset: the phase of Eq. 5 as written.
    #[default]
    None,
    /// Uniform on [0, 2 pi), per receiver and run.
    Random,
}

/// Which phase nuisances the filter's phase stages marginalise
/// (docs/MODEL.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseNuisance {
    /// `offset_and_frequency` when the receivers' frequency is off in the
    /// simulation (`noise.frequency_offset_hz`,
    /// `frequency_random_walk_hz_per_sqrt_s` or `frequency_drift_hz_per_s`
    /// above 0), `offset` otherwise.
    #[default]
    Auto,
    /// An unknown constant phase per receiver: the stages go on to the
    /// first-difference stage.
    Offset,
    /// An unknown constant phase and frequency offset per receiver: the
    /// second-difference stage is the finest.
    OffsetAndFrequency,
}
