//! The errors of real radios that the simulator adds to Eq. 5 (`[noise]`,
//! docs/SCENARIO.md, "Errors of real radios"): the receiver's (gain error,
//! oscillator phase noise, frequency random walk and drift, GNSS white
//! noise), the channel's (log-normal shadowing, a flat-ground reflection,
//! interference) and the emitter's (bursts of transmission).
//!
//! Each error draws from its own random stream: receiver `id`'s nuisance
//! seed (`simulate::nuisance_seed`) XOR a constant of [`stream`], or for the
//! bursts, which are the emitter's and the same at every receiver, the run
//! seed XOR [`stream::BURSTS`]. Enabling one error never changes another's
//! draws, and with all of them off nothing here draws or touches a sample,
//! so the data are those of earlier versions bit for bit.
//!
//! Phases are in turns and reduced modulo 1 as in
//! [`crate::model::propagation`]: the drift's a t^2 / 2 and the path
//! difference f (d_ref - d_dir) / c go through [`frac_product`].

use num_complex::Complex64;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::model::propagation::{frac, frac_product, gain_linear, norm, sub, Vec3};
use crate::model::scenario::{BurstSpec, GroundSpec, NoiseSpec, Polarisation};

/// The constants that make each error's seed (`"GAINERR1"` ... in ASCII).
pub mod stream {
    /// The per-run gain error, XOR the receiver's nuisance seed.
    pub const GAIN: u64 = 0x4741_494E_4552_5231;
    /// The shadowing process.
    pub const SHADOWING: u64 = 0x5348_4144_4F57_5331;
    /// The Wiener phase noise.
    pub const PHASE_NOISE: u64 = 0x5048_4E4F_4953_4531;
    /// The frequency random walk.
    pub const FREQUENCY_WALK: u64 = 0x4652_5157_414C_4B31;
    /// The per-run frequency drift rate.
    pub const DRIFT: u64 = 0x4452_4946_5452_5431;
    /// The white GNSS noise.
    pub const POSITION_WHITE: u64 = 0x474E_5353_5748_5431;
    /// The interference hits.
    pub const INTERFERENCE: u64 = 0x494E_5445_5246_5231;
    /// The burst schedule, XOR the run seed (not a receiver's).
    pub const BURSTS: u64 = 0x4255_5253_5453_4348;
}

fn rng(seed: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed)
}

fn normal(rng: &mut Xoshiro256PlusPlus) -> f64 {
    StandardNormal.sample(rng)
}

/// The time step of a stationary AR(1) (Ornstein-Uhlenbeck) process
/// sampled at increasing times: rho = exp(-(t - t_prev) / T) between
/// successive times, 0 at the first (a draw from the stationary law) and
/// 0 always when T = 0 (white noise).
#[derive(Debug, Clone)]
pub struct Ar1Clock {
    correlation_s: f64,
    last_t_s: Option<f64>,
}

impl Ar1Clock {
    pub fn new(correlation_s: f64) -> Self {
        Self {
            correlation_s,
            last_t_s: None,
        }
    }

    /// rho from the last time to `t_s`, which becomes the last time.
    pub fn rho(&mut self, t_s: f64) -> f64 {
        let rho = match self.last_t_s {
            None => 0.0,
            Some(t0) if self.correlation_s > 0.0 => (-(t_s - t0).max(0.0) / self.correlation_s).exp(),
            Some(_) => 0.0,
        };
        self.last_t_s = Some(t_s);
        rho
    }
}

/// The innovation's standard deviation of a stationary AR(1) of standard
/// deviation `sd`: x' = rho x + sqrt(1 - rho^2) sd n keeps Var x = sd^2.
pub fn ar1_innovation_sd(rho: f64, sd: f64) -> f64 {
    (1.0 - rho * rho).max(0.0).sqrt() * sd
}

/// Log-normal shadowing of one receiver: a stationary AR(1) in dB.
#[derive(Debug, Clone)]
pub struct Shadowing {
    sd_db: f64,
    clock: Ar1Clock,
    value_db: f64,
    rng: Xoshiro256PlusPlus,
}

impl Shadowing {
    pub fn new(sd_db: f64, correlation_s: f64, seed: u64) -> Self {
        Self {
            sd_db,
            clock: Ar1Clock::new(correlation_s),
            value_db: 0.0,
            rng: rng(seed),
        }
    }

    /// The shadowing at time t, dB (times in increasing order).
    pub fn step(&mut self, t_s: f64) -> f64 {
        let rho = self.clock.rho(t_s);
        let z = normal(&mut self.rng);
        self.value_db = rho * self.value_db + ar1_innovation_sd(rho, self.sd_db) * z;
        self.value_db
    }
}

/// Oscillator phase noise of one receiver: a Wiener phase from 0 at t = 0,
/// increments N(0, q^2 dt) rad.
#[derive(Debug, Clone)]
pub struct PhaseNoise {
    q_rad_per_sqrt_s: f64,
    turns: f64,
    last_t_s: f64,
    rng: Xoshiro256PlusPlus,
}

impl PhaseNoise {
    pub fn new(q_rad_per_sqrt_s: f64, seed: u64) -> Self {
        Self {
            q_rad_per_sqrt_s,
            turns: 0.0,
            last_t_s: 0.0,
            rng: rng(seed),
        }
    }

    /// The phase's increment over `dt_s`, rad.
    pub fn increment_rad(&mut self, dt_s: f64) -> f64 {
        self.q_rad_per_sqrt_s * dt_s.max(0.0).sqrt() * normal(&mut self.rng)
    }

    /// The phase at time t, turns in [0, 1) (times in increasing order).
    pub fn step(&mut self, t_s: f64) -> f64 {
        let d = self.increment_rad(t_s - self.last_t_s);
        self.turns = frac(self.turns + d / std::f64::consts::TAU);
        self.last_t_s = t_s;
        self.turns
    }
}

/// The frequency random walk of one receiver's oscillator: its frequency
/// error nu (Hz, from 0 at t = 0) is Brownian with intensity q, and its
/// phase (turns) the integral of nu, simulated exactly in discrete time.
#[derive(Debug, Clone)]
pub struct FrequencyWalk {
    q_hz_per_sqrt_s: f64,
    turns: f64,
    frequency_hz: f64,
    last_t_s: f64,
    rng: Xoshiro256PlusPlus,
}

impl FrequencyWalk {
    pub fn new(q_hz_per_sqrt_s: f64, seed: u64) -> Self {
        Self {
            q_hz_per_sqrt_s,
            turns: 0.0,
            frequency_hz: 0.0,
            last_t_s: 0.0,
            rng: rng(seed),
        }
    }

    /// The random part of the (phase, frequency) increment over `dt_s`, in
    /// (turns, Hz): q times (integral of W over the step, W's increment),
    /// jointly Gaussian with covariance q^2 [[dt^3/3, dt^2/2], [dt^2/2,
    /// dt]], drawn through its Cholesky factor sqrt(dt) [[dt/sqrt(3), 0],
    /// [sqrt(3)/2, 1/2]].
    pub fn increment(&mut self, dt_s: f64) -> (f64, f64) {
        let dt = dt_s.max(0.0);
        let (z1, z2) = (normal(&mut self.rng), normal(&mut self.rng));
        let s = self.q_hz_per_sqrt_s * dt.sqrt();
        let root3 = 3f64.sqrt();
        (s * dt / root3 * z1, s * (0.5 * root3 * z1 + 0.5 * z2))
    }

    /// The phase at time t, turns in [0, 1) (times in increasing order):
    /// phi' = phi + nu dt + (the increment's phase), nu' = nu + (its
    /// frequency).
    pub fn step(&mut self, t_s: f64) -> f64 {
        let dt = (t_s - self.last_t_s).max(0.0);
        let (d_turns, d_hz) = self.increment(dt);
        self.turns = frac(self.turns + frac_product(self.frequency_hz, dt) + d_turns);
        self.frequency_hz += d_hz;
        self.last_t_s = t_s;
        self.turns
    }

    /// The frequency error at the last step, Hz.
    pub fn frequency_hz(&self) -> f64 {
        self.frequency_hz
    }
}

/// The phase of a linear frequency drift of `rate_hz_per_s` at time t,
/// a t^2 / 2 turns reduced to [0, 1): t^2 = p + e exactly (an FMA), and
/// (a / 2) p is reduced with [`frac_product`].
pub fn drift_turns(rate_hz_per_s: f64, t_s: f64) -> f64 {
    let half = 0.5 * rate_hz_per_s;
    let p = t_s * t_s;
    let e = t_s.mul_add(t_s, -p);
    frac(frac_product(half, p) + half * e)
}

/// White noise on one receiver's reported position, per axis and sample.
#[derive(Debug, Clone)]
pub struct PositionWhite {
    sd_m: f64,
    rng: Xoshiro256PlusPlus,
}

impl PositionWhite {
    pub fn new(sd_m: f64, seed: u64) -> Self {
        Self { sd_m, rng: rng(seed) }
    }

    /// The next sample's error, m.
    pub fn step(&mut self) -> [f64; 3] {
        std::array::from_fn(|_| self.sd_m * normal(&mut self.rng))
    }
}

/// Interference outliers of one receiver: each sample is hit with
/// probability `rate` (Bernoulli) and then gets `strength` x the true
/// amplitude with a uniform phase added.
#[derive(Debug, Clone)]
pub struct Interference {
    rate: f64,
    strength: f64,
    rng: Xoshiro256PlusPlus,
}

impl Interference {
    pub fn new(rate: f64, strength: f64, seed: u64) -> Self {
        Self {
            rate,
            strength,
            rng: rng(seed),
        }
    }

    /// The value added to the next sample, whose true amplitude is
    /// `amplitude`: one uniform draw decides the hit, a second its phase.
    pub fn step(&mut self, amplitude: f64) -> Option<Complex64> {
        let u: f64 = self.rng.random();
        if u < self.rate {
            let turns: f64 = self.rng.random();
            Some(Complex64::from_polar(
                self.strength * amplitude,
                std::f64::consts::TAU * turns,
            ))
        } else {
            None
        }
    }
}

/// The complex relative permittivity of a ground, eps_c = eps_r - j 60
/// lambda sigma (ITU-R P.527; the e^{+j w t} convention of Eq. 5).
pub fn complex_permittivity(permittivity: f64, conductivity_s_per_m: f64, wavelength_m: f64) -> Complex64 {
    Complex64::new(permittivity, -60.0 * wavelength_m * conductivity_s_per_m)
}

/// The Fresnel reflection coefficient of a flat ground of complex relative
/// permittivity `eps_c` at grazing angle psi (given by its sine and
/// cosine): Gamma_h = (sin psi - sqrt(eps_c - cos^2 psi)) / (sin psi +
/// sqrt(eps_c - cos^2 psi)), Gamma_v = (eps_c sin psi - sqrt(eps_c - cos^2
/// psi)) / (eps_c sin psi + sqrt(eps_c - cos^2 psi)), principal root.
pub fn fresnel(eps_c: Complex64, sin_psi: f64, cos_psi: f64, polarisation: Polarisation) -> Complex64 {
    let root = (eps_c - cos_psi * cos_psi).sqrt();
    let s = Complex64::new(sin_psi, 0.0);
    match polarisation {
        Polarisation::Horizontal => (s - root) / (s + root),
        Polarisation::Vertical => (eps_c * s - root) / (eps_c * s + root),
    }
}

/// How the ground reflects.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reflection {
    /// A fixed real coefficient.
    Fixed(f64),
    /// The Fresnel coefficient of a ground of this permittivity and
    /// conductivity (S/m) for this polarisation.
    Fresnel {
        permittivity: f64,
        conductivity_s_per_m: f64,
        polarisation: Polarisation,
    },
}

/// A flat ground plane `height_m` below the emitter: the two-ray model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ground {
    pub height_m: f64,
    pub reflection: Reflection,
}

/// The geometry of the reflected ray for one emitter and receiver
/// position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TwoRayGeometry {
    /// |P - G|, m.
    pub direct_m: f64,
    /// |P - G'| with G' the emitter's image in the ground plane, m.
    pub reflected_m: f64,
    /// d_ref - d_dir, m, computed without cancellation.
    pub difference_m: f64,
    /// Sine and cosine of the grazing angle at the ground.
    pub sin_psi: f64,
    pub cos_psi: f64,
}

impl Ground {
    /// `[noise.ground]` as validated by the scenario.
    pub fn from_spec(g: &GroundSpec) -> Self {
        let reflection = match (g.reflection_coefficient, g.permittivity) {
            (Some(gamma), _) => Reflection::Fixed(gamma),
            (None, Some(permittivity)) => Reflection::Fresnel {
                permittivity,
                conductivity_s_per_m: g.conductivity_s_per_m.unwrap_or(0.0),
                polarisation: g.polarisation.unwrap_or(Polarisation::Horizontal),
            },
            (None, None) => Reflection::Fixed(0.0),
        };
        Self {
            height_m: g.emitter_height_m,
            reflection,
        }
    }

    /// The reflected ray from `emitter` to `receiver`; `None` when the
    /// receiver is not above the ground plane. The image is G' = G -
    /// (0, 0, 2 h), so d_ref^2 - d_dir^2 = 4 h (z_P - z_G + h) and d_ref -
    /// d_dir = 4 h (z_P - z_G + h) / (d_ref + d_dir).
    pub fn geometry(&self, emitter: Vec3, receiver: Vec3) -> Option<TwoRayGeometry> {
        let h = self.height_m;
        let rel = sub(receiver, emitter);
        let above = rel[2] + h;
        if above <= 0.0 {
            return None;
        }
        let direct_m = norm(rel);
        let horizontal = (rel[0] * rel[0] + rel[1] * rel[1]).sqrt();
        let up = rel[2] + 2.0 * h;
        let reflected_m = (horizontal * horizontal + up * up).sqrt();
        Some(TwoRayGeometry {
            direct_m,
            reflected_m,
            difference_m: 4.0 * h * above / (reflected_m + direct_m),
            sin_psi: up / reflected_m,
            cos_psi: horizontal / reflected_m,
        })
    }

    /// The reflection coefficient at the grazing angle of `geo`, for a
    /// wavelength of `wavelength_m`.
    pub fn coefficient(&self, geo: &TwoRayGeometry, wavelength_m: f64) -> Complex64 {
        match self.reflection {
            Reflection::Fixed(gamma) => Complex64::new(gamma, 0.0),
            Reflection::Fresnel {
                permittivity,
                conductivity_s_per_m,
                polarisation,
            } => fresnel(
                complex_permittivity(permittivity, conductivity_s_per_m, wavelength_m),
                geo.sin_psi,
                geo.cos_psi,
                polarisation,
            ),
        }
    }

    /// The reflected wave relative to the direct one at `receiver`:
    /// Gamma (d_dir / d_ref) exp(-j 2 pi f (d_ref - d_dir) / c), the path
    /// difference's phase reduced in turns; 0 when the receiver is not
    /// above the ground plane.
    pub fn reflected_over_direct(
        &self,
        emitter: Vec3,
        receiver: Vec3,
        frequency_hz: f64,
        speed_of_light_mps: f64,
    ) -> Complex64 {
        let Some(geo) = self.geometry(emitter, receiver) else {
            return Complex64::new(0.0, 0.0);
        };
        let gamma = self.coefficient(&geo, speed_of_light_mps / frequency_hz);
        let turns = frac_product(frequency_hz / speed_of_light_mps, geo.difference_m);
        gamma * Complex64::from_polar(geo.direct_m / geo.reflected_m, -std::f64::consts::TAU * turns)
    }
}

/// One stretch of the emitter's schedule: `ticks` ticks from `first_tick`
/// on, transmitting or silent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    pub first_tick: u64,
    pub ticks: u64,
    pub transmitting: bool,
}

/// The emitter's bursts (`[noise.bursts]`): alternating stretches of
/// transmission and silence from tick 1 on. A burst lasts a whole number of
/// ticks uniform in [min, max]; a silence lasts round(u (1 - d) / d) ticks,
/// at least 1, with u uniform on [min, max] (real), so that the long-run
/// duty cycle is d; the first stretch transmits with probability d. With
/// d = 1 the emitter never stops. Drawn lazily from the run seed alone:
/// every receiver, in any process, sees the same schedule.
#[derive(Debug, Clone)]
pub struct BurstSchedule {
    duty: f64,
    ticks: [u32; 2],
    rng: Xoshiro256PlusPlus,
    segments: Vec<Segment>,
}

impl BurstSchedule {
    pub fn new(spec: &BurstSpec, run_seed: u64) -> Self {
        Self {
            duty: spec.duty_cycle,
            ticks: spec.burst_ticks,
            rng: rng(run_seed ^ stream::BURSTS),
            segments: Vec::new(),
        }
    }

    fn draw_segment(&mut self) {
        let (first_tick, transmitting) = match self.segments.last() {
            None => (1, self.rng.random::<f64>() < self.duty),
            Some(s) => (s.first_tick + s.ticks, !s.transmitting),
        };
        let [lo, hi] = self.ticks;
        let ticks = if transmitting {
            u64::from(self.rng.random_range(lo..=hi))
        } else {
            let u = self.rng.random_range(f64::from(lo)..=f64::from(hi));
            (u * (1.0 - self.duty) / self.duty).round().max(1.0) as u64
        };
        self.segments.push(Segment {
            first_tick,
            ticks,
            transmitting,
        });
    }

    /// The schedule drawn far enough to cover tick `k`.
    pub fn up_to(&mut self, k: u32) -> &[Segment] {
        if self.duty < 1.0 {
            let k = u64::from(k);
            while self.segments.last().is_none_or(|s| s.first_tick + s.ticks <= k) {
                self.draw_segment();
            }
        }
        &self.segments
    }

    /// Whether the emitter transmits at tick `k` (tick 0, never sampled,
    /// shares tick 1's state).
    pub fn transmitting(&mut self, k: u32) -> bool {
        if self.duty >= 1.0 {
            return true;
        }
        let k = u64::from(k.max(1));
        let segments = self.up_to(k as u32);
        let i = segments.partition_point(|s| s.first_tick + s.ticks <= k);
        segments[i].transmitting
    }
}

/// The errors of `[noise]` beyond the offsets and the correlated position
/// error ([`crate::model::simulate::Nuisances`]) for one receiver in one
/// run: each `None` when off.
#[derive(Debug, Clone)]
pub struct Impairments {
    gain_error_db: Option<f64>,
    shadowing: Option<Shadowing>,
    ground: Option<Ground>,
    phase_noise: Option<PhaseNoise>,
    frequency_walk: Option<FrequencyWalk>,
    drift_hz_per_s: Option<f64>,
    position_white: Option<PositionWhite>,
    interference: Option<Interference>,
    bursts: Option<BurstSchedule>,
}

impl Impairments {
    /// The errors of `noise` for the receiver whose nuisance seed is
    /// `nuisance_seed`, in the run seeded `run_seed` (the bursts').
    pub fn draw(noise: &NoiseSpec, nuisance_seed: u64, run_seed: u64) -> Self {
        let on = |sd: f64| sd > 0.0;
        let seed = |c: u64| nuisance_seed ^ c;
        let constant = |sd: f64, c: u64| on(sd).then(|| sd * normal(&mut rng(seed(c))));
        Self {
            gain_error_db: constant(noise.gain_error_db, stream::GAIN),
            shadowing: on(noise.shadowing_db).then(|| {
                Shadowing::new(
                    noise.shadowing_db,
                    noise.shadowing_correlation_s,
                    seed(stream::SHADOWING),
                )
            }),
            ground: noise.ground.as_ref().map(Ground::from_spec),
            phase_noise: on(noise.phase_noise_rad_per_sqrt_s)
                .then(|| PhaseNoise::new(noise.phase_noise_rad_per_sqrt_s, seed(stream::PHASE_NOISE))),
            frequency_walk: on(noise.frequency_random_walk_hz_per_sqrt_s)
                .then(|| FrequencyWalk::new(noise.frequency_random_walk_hz_per_sqrt_s, seed(stream::FREQUENCY_WALK))),
            drift_hz_per_s: constant(noise.frequency_drift_hz_per_s, stream::DRIFT),
            position_white: on(noise.receiver_position_white_m)
                .then(|| PositionWhite::new(noise.receiver_position_white_m, seed(stream::POSITION_WHITE))),
            interference: (on(noise.interference_rate) && on(noise.interference_strength)).then(|| {
                Interference::new(
                    noise.interference_rate,
                    noise.interference_strength,
                    seed(stream::INTERFERENCE),
                )
            }),
            bursts: noise.bursts.as_ref().map(|b| BurstSchedule::new(b, run_seed)),
        }
    }

    /// This run's gain error of the receiver, dB (0 when off).
    pub fn gain_error_db(&self) -> f64 {
        self.gain_error_db.unwrap_or(0.0)
    }

    /// This run's frequency drift rate of the receiver, Hz/s (0 when off).
    pub fn frequency_drift_hz_per_s(&self) -> f64 {
        self.drift_hz_per_s.unwrap_or(0.0)
    }

    /// What the gain error, the shadowing and the ground reflection do to
    /// the direct path at time t: (amplitude factor, phase in turns), or
    /// `None` when none of them is on. Advances the shadowing (times in
    /// increasing order).
    pub fn signal_factor(
        &mut self,
        t_s: f64,
        emitter: Vec3,
        receiver: Vec3,
        frequency_hz: f64,
        speed_of_light_mps: f64,
    ) -> Option<(f64, f64)> {
        if self.gain_error_db.is_none() && self.shadowing.is_none() && self.ground.is_none() {
            return None;
        }
        let mut db = self.gain_error_db.unwrap_or(0.0);
        if let Some(s) = &mut self.shadowing {
            db += s.step(t_s);
        }
        let mut factor = gain_linear(db);
        let mut turns = 0.0;
        if let Some(g) = &self.ground {
            let m =
                Complex64::new(1.0, 0.0) + g.reflected_over_direct(emitter, receiver, frequency_hz, speed_of_light_mps);
            factor *= m.norm();
            turns = frac(m.arg() / std::f64::consts::TAU);
        }
        Some((factor, turns))
    }

    /// The receiver oscillator's extra phase at time t from phase noise,
    /// frequency random walk and drift, turns; `None` when none is on.
    /// Advances the processes (times in increasing order).
    pub fn oscillator_turns(&mut self, t_s: f64) -> Option<f64> {
        if self.phase_noise.is_none() && self.frequency_walk.is_none() && self.drift_hz_per_s.is_none() {
            return None;
        }
        let mut turns = 0.0;
        if let Some(p) = &mut self.phase_noise {
            turns += p.step(t_s);
        }
        if let Some(w) = &mut self.frequency_walk {
            turns += w.step(t_s);
        }
        if let Some(a) = self.drift_hz_per_s {
            turns += drift_turns(a, t_s);
        }
        Some(frac(turns))
    }

    /// The interference added to the next sample, whose true amplitude is
    /// `amplitude` (`None`: not hit, or no interference).
    pub fn interference(&mut self, amplitude: f64) -> Option<Complex64> {
        self.interference.as_mut().and_then(|i| i.step(amplitude))
    }

    /// The white error of the next sample's reported position, m.
    pub fn position_white_m(&mut self) -> Option<[f64; 3]> {
        self.position_white.as_mut().map(PositionWhite::step)
    }

    /// Whether the emitter transmits at tick `k` (always without bursts).
    pub fn transmitting(&mut self, k: u32) -> bool {
        self.bursts.as_mut().is_none_or(|b| b.transmitting(k))
    }

    /// The emitter's burst schedule, when it has one.
    pub fn bursts(&mut self) -> Option<&mut BurstSchedule> {
        self.bursts.as_mut()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// Mean, variance and lag correlation of paired draws.
    fn moments(x: &[f64]) -> (f64, f64) {
        let n = x.len() as f64;
        let m = x.iter().sum::<f64>() / n;
        (m, x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0))
    }

    fn correlation(x: &[f64], y: &[f64]) -> f64 {
        let (mx, vx) = moments(x);
        let (my, vy) = moments(y);
        let n = x.len() as f64;
        let c = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum::<f64>() / (n - 1.0);
        c / (vx * vy).sqrt()
    }

    /// Over many receivers (seeds), the shadowing at each time has the
    /// stationary variance S^2 from the first sample on, and successive
    /// samples dt apart correlate by exp(-dt / T); with T = 0 not at all.
    #[test]
    fn shadowing_is_a_stationary_ar1_in_db() {
        let (sd, tau, n) = (3.0, 10.0, 20_000);
        let times = [1.0, 2.0, 2.5, 30.0];
        let mut at: Vec<Vec<f64>> = vec![Vec::with_capacity(n); times.len()];
        for seed in 0..n as u64 {
            let mut s = Shadowing::new(sd, tau, seed);
            for (j, &t) in times.iter().enumerate() {
                at[j].push(s.step(t));
            }
        }
        // the variance's standard error is S^2 sqrt(2 / n) = 0.09 dB^2
        for x in &at {
            let (m, v) = moments(x);
            assert!(m.abs() < 4.0 * sd / (n as f64).sqrt(), "mean {m}");
            assert!(
                (v - sd * sd).abs() < 4.0 * sd * sd * (2.0 / n as f64).sqrt(),
                "variance {v}"
            );
        }
        // the correlation's standard error is (1 - rho^2) / sqrt(n)
        for (j, dt) in [(0, 1.0), (1, 0.5)] {
            let rho = (-dt / tau).exp();
            let r = correlation(&at[j], &at[j + 1]);
            assert!(
                (r - rho).abs() < 4.0 * (1.0 - rho * rho) / (n as f64).sqrt(),
                "lag {dt} s: {r} vs {rho}"
            );
        }
        let mut white: Vec<[f64; 2]> = Vec::new();
        for seed in 0..n as u64 {
            let mut s = Shadowing::new(sd, 0.0, seed);
            white.push([s.step(1.0), s.step(2.0)]);
        }
        let (a, b): (Vec<f64>, Vec<f64>) = white.iter().map(|p| (p[0], p[1])).unzip();
        assert!(correlation(&a, &b).abs() < 4.0 / (n as f64).sqrt());
    }

    /// The Wiener phase's increments are N(0, q^2 dt) rad, independent.
    #[test]
    fn phase_noise_increments_have_variance_q2_dt() {
        let (q, n) = (0.2, 100_000);
        for dt in [1.0, 0.25] {
            let mut p = PhaseNoise::new(q, 11);
            let mut last = 0.0;
            let d: Vec<f64> = (1..=n)
                .map(|k| {
                    let now = p.step(k as f64 * dt);
                    let inc = crate::model::propagation::wrap_turns(now - last) * std::f64::consts::TAU;
                    last = now;
                    inc
                })
                .collect();
            let (m, v) = moments(&d);
            let want = q * q * dt;
            assert!(m.abs() < 4.0 * want.sqrt() / (n as f64).sqrt(), "mean {m}");
            assert!(
                (v - want).abs() < 4.0 * want * (2.0 / n as f64).sqrt(),
                "dt {dt}: {v} vs {want}"
            );
            assert!(correlation(&d[1..], &d[..n - 1]).abs() < 4.0 / (n as f64).sqrt());
        }
    }

    /// The (phase, frequency) increment of integrated Brownian motion has
    /// covariance q^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]] in (turns, Hz), and
    /// the stepped process has the exact law at every sample: at t from 0,
    /// Var phase = q^2 t^3 / 3, Var nu = q^2 t, Cov = q^2 t^2 / 2.
    #[test]
    fn frequency_walk_is_integrated_brownian_motion_exactly() {
        let n = 200_000;
        let (q, dt) = (0.3, 2.0);
        let mut w = FrequencyWalk::new(q, 5);
        let (a, b): (Vec<f64>, Vec<f64>) = (0..n).map(|_| w.increment(dt)).unzip();
        let cov = |x: &[f64], y: &[f64]| {
            let (mx, my) = (moments(x).0, moments(y).0);
            x.iter().zip(y).map(|(u, v)| (u - mx) * (v - my)).sum::<f64>() / (x.len() as f64 - 1.0)
        };
        let want = [q * q * dt.powi(3) / 3.0, q * q * dt * dt / 2.0, q * q * dt];
        let got = [cov(&a, &a), cov(&a, &b), cov(&b, &b)];
        for (g, w) in got.iter().zip(want) {
            // each within 2 % (the standard errors are below 0.5 %)
            assert_relative_eq!(*g, w, max_relative = 0.02);
        }
        // the stepped process over 10 steps of 1 s, across seeds
        let (q, t, seeds): (f64, f64, u64) = (0.002, 10.0, 20_000);
        let mut phase = Vec::new();
        let mut freq = Vec::new();
        for seed in 0..seeds {
            let mut w = FrequencyWalk::new(q, 1000 + seed);
            let mut last = 0.0;
            for k in 1..=10 {
                last = w.step(f64::from(k));
            }
            phase.push(crate::model::propagation::wrap_turns(last));
            freq.push(w.frequency_hz());
        }
        assert_relative_eq!(cov(&phase, &phase), q * q * t.powi(3) / 3.0, max_relative = 0.05);
        assert_relative_eq!(cov(&freq, &freq), q * q * t, max_relative = 0.05);
        assert_relative_eq!(cov(&phase, &freq), q * q * t * t / 2.0, max_relative = 0.05);
    }

    /// a t^2 / 2 in turns, against a double-double evaluation, at times
    /// where t^2 is too large for the naive product to keep the fraction.
    #[test]
    fn drift_phase_is_exact_in_turns() {
        use twofloat::TwoFloat;
        for (a, t) in [(0.0137, 123_456.7), (-2.5e-3, 9_999.25), (1.3e-5, 3.7e6)] {
            let tt = TwoFloat::from(t);
            let want = TwoFloat::from(0.5 * a) * tt * tt;
            let want = frac(frac(want.hi()) + want.lo());
            let got = drift_turns(a, t);
            let d = (got - want).abs();
            assert!(d.min(1.0 - d) < 1e-9, "a {a} t {t}: {got} vs {want}");
        }
        assert_eq!(drift_turns(0.25, 3.0), 0.125);
    }

    /// eps_r 15, sigma 1e-3 S/m (ITU-R P.527 medium dry ground) at 100 MHz
    /// and psi = 10 degrees, worked by hand: lambda = 2.99792458 m,
    /// eps_c = 15 - 0.17987547 j; sin psi = 0.17364818, cos^2 psi =
    /// 0.96984631; eps_c - cos^2 psi = 14.03015369 - 0.17987547 j, whose
    /// root is 3.74576163 - 0.02401053 j; so Gamma_h = (0.17364818 -
    /// root) / (0.17364818 + root) = -0.91139 + 0.00054 j and Gamma_v =
    /// (eps_c sin psi - root) / (eps_c sin psi + root) = -0.17965 - 0.00270 j.
    #[test]
    fn fresnel_coefficient_by_hand() {
        let lambda = crate::model::propagation::SPEED_OF_LIGHT_MPS / 100e6;
        let eps = complex_permittivity(15.0, 1e-3, lambda);
        assert_relative_eq!(eps.re, 15.0);
        assert_relative_eq!(eps.im, -0.179_875_474_8, max_relative = 1e-9);
        let psi = 10f64.to_radians();
        let h = fresnel(eps, psi.sin(), psi.cos(), Polarisation::Horizontal);
        let v = fresnel(eps, psi.sin(), psi.cos(), Polarisation::Vertical);
        let root = (eps - psi.cos().powi(2)).sqrt();
        assert_relative_eq!(root.re, 3.745_761_63, epsilon = 1e-8);
        assert_relative_eq!(root.im, -0.024_010_53, epsilon = 1e-8);
        assert_relative_eq!(h.re, -0.911_394, epsilon = 1e-6);
        assert_relative_eq!(h.im, 0.000_543, epsilon = 1e-6);
        assert_relative_eq!(v.re, -0.179_654, epsilon = 1e-6);
        assert_relative_eq!(v.im, -0.002_701, epsilon = 1e-6);
        // lossless ground: Gamma_v vanishes at the Brewster angle, sin^2 psi
        // = 1 / (eps + 1) (30 degrees for eps = 3); at normal incidence
        // Gamma_h = (1 - sqrt(eps)) / (1 + sqrt(eps)); grazing, Gamma_h -> -1
        let e3 = Complex64::new(3.0, 0.0);
        let b = 30f64.to_radians();
        assert!(fresnel(e3, b.sin(), b.cos(), Polarisation::Vertical).norm() < 1e-15);
        let normal = fresnel(e3, 1.0, 0.0, Polarisation::Horizontal);
        assert_relative_eq!(
            normal.re,
            (1.0 - 3f64.sqrt()) / (1.0 + 3f64.sqrt()),
            max_relative = 1e-14
        );
        let graze = fresnel(eps, 1e-6, 1.0, Polarisation::Horizontal);
        assert_relative_eq!(graze.re, -1.0, epsilon = 1e-5);
    }

    /// The two-ray geometry and the reflected wave worked by hand: emitter
    /// at (0, 0, 5) 5 m above the ground (z = 0), receiver at (1000, 0,
    /// 100): d_dir = sqrt(1000^2 + 95^2) = 1004.50236 m, d_ref =
    /// sqrt(1000^2 + 105^2) = 1005.49739 m, sin psi = 105 / d_ref; at
    /// 100 MHz the path difference 0.99502 m is 0.33190 turns.
    #[test]
    fn two_ray_by_hand() {
        let ground = Ground {
            height_m: 5.0,
            reflection: Reflection::Fixed(-0.3),
        };
        let (g, p) = ([0.0, 0.0, 5.0], [1000.0, 0.0, 100.0]);
        let geo = ground.geometry(g, p).unwrap();
        let dd: f64 = (1000f64.powi(2) + 95f64.powi(2)).sqrt();
        let dr: f64 = (1000f64.powi(2) + 105f64.powi(2)).sqrt();
        assert_relative_eq!(geo.direct_m, 1_004.502_364, epsilon = 1e-6);
        assert_relative_eq!(geo.reflected_m, 1_005.497_389, epsilon = 1e-6);
        assert_relative_eq!(geo.difference_m, dr - dd, max_relative = 1e-12);
        assert_relative_eq!(geo.sin_psi, 105.0 / dr, max_relative = 1e-15);
        let c = crate::model::propagation::SPEED_OF_LIGHT_MPS;
        let turns = 100e6 * (dr - dd) / c;
        assert_relative_eq!(turns, 0.331_905, epsilon = 1e-6);
        let want = Complex64::from_polar(-0.3 * dd / dr, -std::f64::consts::TAU * turns);
        let got = ground.reflected_over_direct(g, p, 100e6, c);
        assert_relative_eq!(got.re, want.re, epsilon = 1e-12);
        assert_relative_eq!(got.im, want.im, epsilon = 1e-12);
        // a receiver at or below the plane gets no reflection
        assert!(ground.geometry(g, [1000.0, 0.0, 0.0]).is_none());
        assert_eq!(
            ground.reflected_over_direct(g, [10.0, 0.0, -1.0], 100e6, c),
            Complex64::new(0.0, 0.0)
        );
    }

    fn bursts(duty: f64, ticks: [u32; 2]) -> BurstSpec {
        BurstSpec {
            duty_cycle: duty,
            burst_ticks: ticks,
        }
    }

    /// Over a long schedule the emitter transmits the duty cycle's share of
    /// ticks, in bursts whose lengths are uniform in [min, max].
    #[test]
    fn burst_schedule_keeps_its_duty_cycle_and_burst_lengths() {
        for (duty, ticks) in [(0.3, [5, 20]), (0.8, [20, 60]), (0.1, [1, 5])] {
            let mut b = BurstSchedule::new(&bursts(duty, ticks), 42);
            let n = 2_000_000u32;
            let on = (1..=n).filter(|&k| b.transmitting(k)).count() as f64 / f64::from(n);
            // the rounding of silences to whole ticks biases d = 0.1 with
            // bursts of 1-5 ticks by under 1 %
            assert!((on - duty).abs() < 0.01 * duty.max(0.3), "duty {duty}: {on}");
            let segments = b.up_to(n);
            assert!(segments
                .windows(2)
                .all(|w| w[1].first_tick == w[0].first_tick + w[0].ticks && w[1].transmitting != w[0].transmitting));
            let lengths: Vec<f64> = segments
                .iter()
                .filter(|s| s.transmitting)
                .map(|s| s.ticks as f64)
                .collect();
            let [lo, hi] = ticks.map(f64::from);
            assert!(lengths.iter().all(|l| (lo..=hi).contains(l)));
            let (m, _) = moments(&lengths);
            assert_relative_eq!(m, (lo + hi) / 2.0, max_relative = 0.02);
        }
        let mut always = BurstSchedule::new(&bursts(1.0, [5, 20]), 1);
        assert!((1..1000).all(|k| always.transmitting(k)));
        assert!(always.up_to(1000).is_empty());
    }

    /// The schedule is the run's, not the receiver's: the same from the run
    /// seed alone, whatever the order in which ticks are asked.
    #[test]
    fn burst_schedule_is_a_function_of_the_run_seed() {
        let spec = bursts(0.3, [5, 20]);
        let mut a = BurstSchedule::new(&spec, 9);
        let forward: Vec<bool> = (1..=5000).map(|k| a.transmitting(k)).collect();
        let mut b = BurstSchedule::new(&spec, 9);
        assert_eq!(b.transmitting(4999), forward[4998]);
        let again: Vec<bool> = (1..=5000).map(|k| b.transmitting(k)).collect();
        assert_eq!(forward, again);
        let mut other = BurstSchedule::new(&spec, 10);
        assert_ne!(forward, (1..=5000).map(|k| other.transmitting(k)).collect::<Vec<_>>());
        assert_eq!(a.transmitting(0), a.transmitting(1));
    }

    /// A share p of the samples is hit, each by strength x amplitude with a
    /// uniform phase.
    #[test]
    fn interference_hits_at_its_rate_with_its_strength() {
        let (p, strength, a, n) = (0.05, 2.0, 7.0, 200_000);
        let mut i = Interference::new(p, strength, 3);
        let hits: Vec<Complex64> = (0..n).filter_map(|_| i.step(a)).collect();
        let count = hits.len() as f64;
        let sd = (n as f64 * p * (1.0 - p)).sqrt();
        assert!((count - n as f64 * p).abs() < 4.0 * sd, "{count} hits");
        assert!(hits.iter().all(|h| (h.norm() - strength * a).abs() < 1e-12));
        let mean = hits.iter().map(|h| h / h.norm()).sum::<Complex64>() / count;
        assert!(mean.norm() < 4.0 / count.sqrt(), "phases not uniform: {mean}");
    }

    fn all_on() -> NoiseSpec {
        let mut n = crate::model::scenario::Scenario::paper().noise;
        n.gain_error_db = 1.0;
        n.shadowing_db = 3.0;
        n.shadowing_correlation_s = 10.0;
        n.phase_noise_rad_per_sqrt_s = 0.05;
        n.frequency_random_walk_hz_per_sqrt_s = 0.02;
        n.frequency_drift_hz_per_s = 0.01;
        n.receiver_position_white_m = 0.1;
        n.interference_rate = 0.1;
        n.interference_strength = 2.0;
        n.ground = Some(GroundSpec {
            emitter_height_m: 5.0,
            reflection_coefficient: Some(-0.3),
            permittivity: None,
            conductivity_s_per_m: None,
            polarisation: None,
        });
        n.bursts = Some(bursts(0.3, [5, 20]));
        n
    }

    /// Everything each error draws, over a few steps: its own stream only.
    fn trace(noise: &NoiseSpec) -> Vec<Vec<f64>> {
        let mut e = Impairments::draw(noise, 77, 5);
        let mut out = vec![Vec::new(); 9];
        out[0].push(e.gain_error_db());
        out[1].push(e.frequency_drift_hz_per_s());
        for k in 1..=60u32 {
            let t = f64::from(k);
            if let Some(s) = &mut e.shadowing {
                out[2].push(s.step(t));
            }
            if let Some(p) = &mut e.phase_noise {
                out[3].push(p.step(t));
            }
            if let Some(w) = &mut e.frequency_walk {
                out[4].push(w.step(t));
            }
            if let Some(x) = e.position_white_m() {
                out[5].extend(x);
            }
            if let Some(h) = e.interference(1.0) {
                out[6].extend([t, h.re, h.im]);
            }
            out[7].push(f64::from(u8::from(e.transmitting(k))));
            if let Some(g) = &e.ground {
                let r = g.reflected_over_direct([0.0, 0.0, 5.0], [1000.0 * t, 0.0, 100.0], 1e8, 3e8);
                out[8].extend([r.re, r.im]);
            }
        }
        out
    }

    /// Turning one error off leaves every other error's draws as they were.
    #[test]
    fn each_error_draws_from_its_own_stream() {
        let full = trace(&all_on());
        type TurnOff = (usize, fn(&mut NoiseSpec));
        let offs: [TurnOff; 9] = [
            (0, |n| n.gain_error_db = 0.0),
            (1, |n| n.frequency_drift_hz_per_s = 0.0),
            (2, |n| n.shadowing_db = 0.0),
            (3, |n| n.phase_noise_rad_per_sqrt_s = 0.0),
            (4, |n| n.frequency_random_walk_hz_per_sqrt_s = 0.0),
            (5, |n| n.receiver_position_white_m = 0.0),
            (6, |n| n.interference_rate = 0.0),
            (7, |n| n.bursts = None),
            (8, |n| n.ground = None),
        ];
        for (which, off) in offs {
            let mut n = all_on();
            off(&mut n);
            let t = trace(&n);
            for j in 0..full.len() {
                if j == which {
                    assert_ne!(t[j], full[j], "error {j} should have changed");
                } else {
                    assert_eq!(t[j], full[j], "turning off error {which} changed error {j}'s draws");
                }
            }
        }
        let none = Impairments::draw(&crate::model::scenario::Scenario::paper().noise, 77, 5);
        assert_eq!(none.gain_error_db(), 0.0);
    }
}
