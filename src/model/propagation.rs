//! Signal propagation, Eq. 1-5 of the paper: the complex sample r_i(t) that
//! receiver i records from a still (or slowly moving) emitter.
//!
//! r_i(t) = k_i |s| / d_i(t) * exp(j 2 pi [ (f - f_r) + f (t - d_i/c) + D_i ])
//!
//! with d_i(t) = |P_i(t) - G|, k_i = 10^(gain_db / 20) and the Doppler term
//! D_i = v_i f cos(theta_i) / c (Eq. 4, Sect. 3.3), multiplied by t in the
//! `eq1` reading. With `[model] phase = "physical"` it is the complex
//! envelope an SDR tuned to f_r records instead:
//!
//! x_i(t) = k_i |s| / d_i(t) * exp(j 2 pi [ (f - f_r) t - f d_i(t) / c ])
//!
//! (no separate Doppler term: the Doppler is the rate of the range term).
//! The phase reaches ~6e10 rad, so it is computed in turns,
//! each product reduced modulo 1 with an exact two-product, and only then
//! turned into radians. Everything is `f64`.

use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// Speed of light in vacuum, m/s (the paper gives none).
pub const SPEED_OF_LIGHT_MPS: f64 = 299_792_458.0;

/// 3-vectors are plain arrays: the hot loops work on struct-of-arrays.
pub type Vec3 = [f64; 3];

/// Which model of the received phase (docs/MODEL.md, "Two readings of the
/// phase").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseReading {
    /// Eq. 5 as the paper writes it: 2 pi [(f - f_r) + f t - f d / c + D].
    #[default]
    Paper,
    /// The complex envelope: 2 pi [(f - f_r) t - f d(t) / c].
    Physical,
}

impl PhaseReading {
    pub fn is_paper(&self) -> bool {
        *self == PhaseReading::Paper
    }

    pub fn as_str(self) -> &'static str {
        match self {
            PhaseReading::Paper => "paper",
            PhaseReading::Physical => "physical",
        }
    }
}

/// Which reading of the Doppler phase term to use.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DopplerReading {
    #[default]
    Eq5,
    Eq1,
}

#[inline]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
pub fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

/// Convert an LNA gain in dB to the amplitude factor k of Eq. 3.
pub fn gain_linear(gain_db: f64) -> f64 {
    10f64.powf(gain_db / 20.0)
}

/// The fractional part of `a * b` in [0, 1), exact up to the rounding of
/// the final sum: the product's rounding error is recovered with an FMA.
#[inline]
pub fn frac_product(a: f64, b: f64) -> f64 {
    let p = a * b;
    let e = a.mul_add(b, -p); // exact: a*b = p + e
    let f = (p - p.floor()) + e;
    f - f.floor()
}

/// Reduce a value in turns to [0, 1).
#[inline]
pub fn frac(x: f64) -> f64 {
    x - x.floor()
}

/// FNV-1a: a stable 64-bit hash of a name (a receiver id's noise stream,
/// its phase chain).
pub fn stable_hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The emitter of Table 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Emitter {
    pub position_m: Vec3,
    pub velocity_mps: Vec3,
    /// |s| of Eq. 2.
    pub amplitude: f64,
    pub frequency_hz: f64,
}

impl Emitter {
    /// Position at time t (constant velocity; still by default).
    pub fn position_at(&self, t_s: f64) -> Vec3 {
        let p = self.position_m;
        let v = self.velocity_mps;
        [p[0] + v[0] * t_s, p[1] + v[1] * t_s, p[2] + v[2] * t_s]
    }
}

/// One receiver's straight track (Table 2): P_i(t) = P0_i + v_i t.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReceiverTrack {
    pub id: String,
    pub position_m: Vec3,
    pub velocity_mps: Vec3,
    pub lna_gain_db: f64,
    pub center_frequency_hz: f64,
}

impl ReceiverTrack {
    /// The receiver's state at time t: what a drone reports from its GPS.
    pub fn state_at(&self, t_s: f64) -> ReceiverState {
        let p = self.position_m;
        let v = self.velocity_mps;
        ReceiverState {
            position_m: [p[0] + v[0] * t_s, p[1] + v[1] * t_s, p[2] + v[2] * t_s],
            velocity_mps: v,
            lna_gain_db: self.lna_gain_db,
            center_frequency_hz: self.center_frequency_hz,
        }
    }
}

/// A receiver's own state at one sample time: everything the measurement
/// model needs besides the emitter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReceiverState {
    pub position_m: Vec3,
    pub velocity_mps: Vec3,
    pub lna_gain_db: f64,
    pub center_frequency_hz: f64,
}

/// The readings of Eq. 1-5 that are options (docs/MODEL.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Propagation {
    pub speed_of_light_mps: f64,
    pub doppler: DopplerReading,
    pub phase: PhaseReading,
}

impl Default for Propagation {
    fn default() -> Self {
        Self {
            speed_of_light_mps: SPEED_OF_LIGHT_MPS,
            doppler: DopplerReading::Eq5,
            phase: PhaseReading::Paper,
        }
    }
}

/// The parts of Eq. 5 for one emitter position, one receiver state and one
/// time: amplitude and phase (in turns, in [0, 1)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received {
    pub distance_m: f64,
    pub amplitude: f64,
    pub phase_turns: f64,
}

impl Received {
    pub fn complex(&self) -> Complex64 {
        Complex64::from_polar(self.amplitude, std::f64::consts::TAU * self.phase_turns)
    }
}

impl Propagation {
    /// The phase terms that do not depend on the emitter position, in turns:
    /// frac(f - f_r) + frac(f t) in the paper's reading, frac((f - f_r) t)
    /// in the physical one (the envelope's rotation at the tuning offset).
    #[inline]
    pub fn constant_turns(&self, frequency_hz: f64, rx: &ReceiverState, t_s: f64) -> f64 {
        match self.phase {
            PhaseReading::Paper => frac(frac(frequency_hz - rx.center_frequency_hz) + frac_product(frequency_hz, t_s)),
            PhaseReading::Physical => frac_product(frequency_hz - rx.center_frequency_hz, t_s),
        }
    }

    /// The factor that multiplies v_i cos(theta_i) to give the Doppler term
    /// in turns: f / c (Eq. 5) or f t / c (Eq. 1 reading); 0 in the
    /// physical reading, whose Doppler is already in the range term.
    #[inline]
    pub fn doppler_factor(&self, frequency_hz: f64, t_s: f64) -> f64 {
        let f_over_c = frequency_hz / self.speed_of_light_mps;
        match (self.phase, self.doppler) {
            (PhaseReading::Physical, _) => 0.0,
            (PhaseReading::Paper, DopplerReading::Eq5) => f_over_c,
            (PhaseReading::Paper, DopplerReading::Eq1) => f_over_c * t_s,
        }
    }

    /// Noise-free Eq. 5 for an emitter at `g` with strength `k|s|`
    /// (`amplitude_scale`) and frequency f.
    pub fn received(&self, g: Vec3, amplitude_scale: f64, frequency_hz: f64, rx: &ReceiverState, t_s: f64) -> Received {
        let rel = sub(g, rx.position_m);
        let d = norm(rel);
        let speed = norm(rx.velocity_mps);
        // v_i cos(theta_i) with cos(theta) = (G-P).(P(t-dt)-P(t)) / (|G-P| |P(t-dt)-P(t)|)
        // and P(t-dt) - P(t) = -v dt (Sect. 3.3): = -(G-P).v / |G-P|.
        let v_cos = if speed > 0.0 && d > 0.0 {
            -dot(rel, rx.velocity_mps) / d
        } else {
            0.0
        };
        let delay_turns = frac_product(frequency_hz / self.speed_of_light_mps, d);
        let doppler_turns = frac(v_cos * self.doppler_factor(frequency_hz, t_s));
        let phase = frac(self.constant_turns(frequency_hz, rx, t_s) - delay_turns + doppler_turns);
        Received {
            distance_m: d,
            amplitude: amplitude_scale / d,
            phase_turns: phase,
        }
    }
}

/// The whole truth of a scenario: emitter, receiver tracks, propagation.
#[derive(Debug, Clone)]
pub struct Truth {
    pub emitter: Emitter,
    pub receivers: Vec<ReceiverTrack>,
    pub propagation: Propagation,
    pub dt_s: f64,
}

impl Truth {
    /// Time of measurement k (k = 1..N): t = k dt.
    pub fn time_of_step(&self, k: u32) -> f64 {
        f64::from(k) * self.dt_s
    }

    /// The noise-free sample of receiver `i` at time t.
    pub fn received(&self, i: usize, t_s: f64) -> (ReceiverState, Received) {
        let rx = self.receivers[i].state_at(t_s);
        let k = gain_linear(rx.lna_gain_db);
        let r = self.propagation.received(
            self.emitter.position_at(t_s),
            k * self.emitter.amplitude,
            self.emitter.frequency_hz,
            &rx,
            t_s,
        );
        (rx, r)
    }
}

/// x - round(x): a phase difference in turns, in [-0.5, 0.5].
#[inline]
pub fn wrap_turns(x: f64) -> f64 {
    x - x.round()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::scenario::Scenario;
    use approx::assert_relative_eq;

    #[test]
    fn gain_160_db_is_1e8() {
        assert_relative_eq!(gain_linear(160.0), 1e8, max_relative = 1e-14);
    }

    #[test]
    fn frac_product_keeps_small_fractions_of_huge_products() {
        // 1e8 * 100.5 = 10050000000 + 0 exactly; 1e8 * (1 + 2^-30) has a
        // fraction the naive product rounds away.
        assert_eq!(frac_product(1e8, 100.0), 0.0);
        let b = 1.0 + 2f64.powi(-30);
        let want = frac(1e8 * 2f64.powi(-30));
        assert_relative_eq!(frac_product(1e8, b), want, max_relative = 1e-12);
    }

    /// Eq. 5 for drone 1 of Table 2 at t = 1 s, each term worked by hand:
    /// P(1) = (-120272, 111046.4, 12000), G - P = (110311.7, 12639.6, -12000),
    /// d = sqrt(110311.7^2 + 12639.6^2 + 12000^2) = 111680.03691... m,
    /// amplitude = 1e8 * 200 / d = 179083.0354...; f - f_r = -215.425e6 and
    /// f t = 1e8 are whole turns; delay f d / c = 37252.45046... turns;
    /// v cos(theta) = -(G-P).v / d = -(110311.7*69 + 12639.6*72.4)/d.
    #[test]
    fn forward_model_by_hand_paper_drone1_t1() {
        let s = Scenario::paper();
        let truth = s.truth();
        let (rx, r) = truth.received(0, 1.0);
        assert_eq!(rx.position_m, [-120272.0, 111046.4, 12000.0]);
        let gx: f64 = 110311.7;
        let gy: f64 = 12639.6;
        let gz: f64 = -12000.0;
        let d = (gx * gx + gy * gy + gz * gz).sqrt();
        assert_relative_eq!(r.distance_m, d, max_relative = 1e-14);
        assert_relative_eq!(d, 111_680.036_914, epsilon = 1e-5);
        assert_relative_eq!(r.amplitude, 2e10 / d, max_relative = 1e-14);
        assert_relative_eq!(r.amplitude, 179_083.035_363, epsilon = 1e-5);
        let delay = 1e8 * d / SPEED_OF_LIGHT_MPS;
        let vcos = -(gx * 69.0 + gy * 72.4) / d;
        let doppler = 1e8 * vcos / SPEED_OF_LIGHT_MPS;
        let want = frac(-delay + doppler);
        // Hand values (40-digit decimal): delay 37252.450465 turns,
        // doppler -25.467151 turns, so the phase is 0.082384 turns.
        assert_relative_eq!(delay, 37_252.450_465, epsilon = 1e-6);
        assert_relative_eq!(doppler, -25.467_151, epsilon = 1e-6);
        assert_relative_eq!(
            r.phase_turns,
            frac(-37_252.450_464_821_44 - 25.467_151_301_382_35),
            epsilon = 1e-9
        );
        let diff = (r.phase_turns - want).abs();
        assert!(diff.min(1.0 - diff) < 1e-9, "phase {} vs {}", r.phase_turns, want);
    }

    /// The physical reading for drone 1 of Table 2 at t = 1.25 s: the
    /// envelope turns at f - f_r = -215.425 MHz (a quarter turn at 1.25 s:
    /// -269 281 250 turns, whole) less the delay f d / c, and no Doppler
    /// term; and the envelope's phase rate is f_e - f_r plus the Doppler
    /// -f (dd/dt) / c, the closing speed over the wavelength.
    #[test]
    fn physical_phase_is_the_complex_envelope() {
        let mut s = Scenario::paper();
        s.model.phase = PhaseReading::Physical;
        let truth = s.truth();
        let t = 1.25;
        let (rx, r) = truth.received(0, t);
        let f = s.emitter.frequency_hz;
        let d = norm(sub(truth.emitter.position_m, rx.position_m));
        let want = frac((f - rx.center_frequency_hz) * t - f * d / SPEED_OF_LIGHT_MPS);
        let diff = (r.phase_turns - want).abs();
        assert!(diff.min(1.0 - diff) < 1e-6, "phase {} vs {want}", r.phase_turns);
        // and the paper's reading of the same sample differs by its Doppler term
        let (_, paper) = Scenario::paper().truth().received(0, t);
        let vcos = -dot(sub(truth.emitter.position_m, rx.position_m), rx.velocity_mps) / d;
        let gap = wrap_turns(paper.phase_turns - r.phase_turns - f * vcos / SPEED_OF_LIGHT_MPS - frac_product(f, t));
        assert!(gap.abs() < 1e-6, "paper - physical - doppler = {gap}");
        // the rate of the phase over 1 ms is f - f_r + Doppler (mod whole turns per ms)
        let h = 1e-3;
        let (_, r2) = truth.received(0, t + h);
        let (rx2, _) = truth.received(0, t + h);
        let d2 = norm(sub(truth.emitter.position_m, rx2.position_m));
        let doppler_hz = -f * (d2 - d) / h / SPEED_OF_LIGHT_MPS;
        let step = wrap_turns(r2.phase_turns - r.phase_turns - frac_product(f - rx.center_frequency_hz, h));
        assert!((step - doppler_hz * h).abs() < 1e-6, "{step} vs {}", doppler_hz * h);
        assert!(doppler_hz.abs() > 10.0, "the drone moves: {doppler_hz} Hz");
    }

    /// The phase in turns agrees with a double-double (~106-bit) evaluation
    /// of the same formula to 1e-9 turns at times up to 1e4 s, where the
    /// naive radian formula is off by whole radians.
    #[test]
    fn phase_precision_against_double_double() {
        use twofloat::TwoFloat;
        let s = Scenario::paper();
        let truth = s.truth();
        let c = TwoFloat::from(SPEED_OF_LIGHT_MPS);
        let mut worst: f64 = 0.0;
        let mut naive_worst: f64 = 0.0;
        for i in 0..4 {
            for &t in &[1.0, 37.0, 100.0, 1234.5678, 9999.25] {
                let (rx, r) = truth.received(i, t);
                let g = truth.emitter.position_m;
                let tt = TwoFloat::from(t);
                let p: Vec<TwoFloat> = (0..3)
                    .map(|a| {
                        TwoFloat::from(s.receivers[i].position_m[a])
                            + TwoFloat::from(s.receivers[i].velocity_mps[a]) * tt
                    })
                    .collect();
                let rel: Vec<TwoFloat> = (0..3).map(|a| TwoFloat::from(g[a]) - p[a]).collect();
                let d = (rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2]).sqrt();
                let f = TwoFloat::from(s.emitter.frequency_hz);
                let v = rx.velocity_mps;
                let vdot = rel[0] * v[0] + rel[1] * v[1] + rel[2] * v[2];
                let turns = (f - TwoFloat::from(rx.center_frequency_hz)) + f * tt - f * d / c - f * vdot / (d * c);
                let hi: f64 = turns.hi();
                let lo: f64 = turns.lo();
                let want = frac(frac(hi) + lo);
                let diff = (r.phase_turns - want).abs();
                worst = worst.max(diff.min(1.0 - diff));
                // the naive formula: radians straight from f64 products
                let f64f = s.emitter.frequency_hz;
                let vcos = -dot(sub(g, rx.position_m), v) / r.distance_m;
                let naive_rad = std::f64::consts::TAU
                    * ((f64f - rx.center_frequency_hz) + f64f * t - f64f * r.distance_m / SPEED_OF_LIGHT_MPS
                        + f64f * vcos / SPEED_OF_LIGHT_MPS);
                let n = (naive_rad.rem_euclid(std::f64::consts::TAU) / std::f64::consts::TAU - want).abs();
                naive_worst = naive_worst.max(n.min(1.0 - n));
            }
        }
        assert!(worst < 1e-9, "worst phase error {worst} turns");
        // f32 would be hopeless; even the radian f64 formula loses ~1e-6 turns or more
        assert!(naive_worst > 10.0 * worst, "naive {naive_worst} vs {worst}");
    }
}
