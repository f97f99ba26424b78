//! Simulated receivers (Sect. 5.1): Eq. 5 with complex Gaussian noise and
//! the nuisances of `[noise]` (phase and frequency offsets, reported
//! position errors). The twin and `emloc-rx` draw from the same streams.
//!
//! Seeds: the data of receiver `id` in the run seeded `r` come from their
//! own stream, [`noise_seed`]`(r, id)`, and its nuisances from
//! [`nuisance_seed`]`(r, id)`, so a receiver process that knows only its
//! id and the seed publishes exactly the samples the twin uses.

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::model::measurement::Observation;
use crate::model::propagation::Truth;
use crate::model::scenario::Scenario;

/// Seed of receiver `id`'s noise in the run seeded `run_seed`.
pub fn noise_seed(run_seed: u64, receiver_id: &str) -> u64 {
    run_seed ^ crate::model::propagation::stable_hash(receiver_id)
}

/// Seed of receiver `id`'s nuisance stream (offsets, position error) in the
/// run seeded `run_seed`: separate from its noise stream, so data without
/// nuisances are those of earlier versions bit for bit.
pub fn nuisance_seed(run_seed: u64, receiver_id: &str) -> u64 {
    noise_seed(run_seed, receiver_id) ^ 0x4E55_15A4_CE5E_ED00
}

/// A receiver's nuisances in one run (`[noise]`): what the filter is not
/// told.
#[derive(Debug, Clone)]
pub struct Nuisances {
    /// Constant phase offset, turns in [0, 1).
    pub phase_offset_turns: f64,
    /// Constant frequency offset, Hz.
    pub frequency_offset_hz: f64,
    /// Per-axis standard deviation and AR(1) time constant of the reported
    /// position's error, m and s.
    position_sigma_m: f64,
    position_correlation_s: f64,
    /// The current position error, m, and the time it is for.
    position_error_m: [f64; 3],
    last_t_s: Option<f64>,
    rng: Xoshiro256PlusPlus,
}

impl Nuisances {
    /// Draw receiver `id`'s nuisances for the run seeded `run_seed`.
    pub fn draw(s: &Scenario, run_seed: u64, id: &str) -> Self {
        use rand::Rng;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(nuisance_seed(run_seed, id));
        let phase_offset_turns = match s.noise.phase_offset {
            crate::model::scenario::PhaseOffset::None => 0.0,
            crate::model::scenario::PhaseOffset::Random => rng.random::<f64>(),
        };
        let sf = s.noise.frequency_offset_hz;
        let frequency_offset_hz = if sf > 0.0 {
            let z: f64 = rand_distr::StandardNormal.sample(&mut rng);
            sf * z
        } else {
            0.0
        };
        Self {
            phase_offset_turns,
            frequency_offset_hz,
            position_sigma_m: s.noise.receiver_position_sigma_m,
            position_correlation_s: s.noise.receiver_position_correlation_s,
            position_error_m: [0.0; 3],
            last_t_s: None,
            rng,
        }
    }

    /// The extra phase at time t, turns: offset + df t.
    pub fn phase_turns(&self, t_s: f64) -> f64 {
        crate::model::propagation::frac(
            self.phase_offset_turns + crate::model::propagation::frac_product(self.frequency_offset_hz, t_s),
        )
    }

    /// The error of the reported position at time t (times in increasing
    /// order): stationary AR(1) per axis, e' = rho e + sqrt(1 - rho^2) S n
    /// with rho = exp(-(t - t_prev) / T), the first draw from N(0, S^2).
    pub fn position_error_m(&mut self, t_s: f64) -> [f64; 3] {
        let sd = self.position_sigma_m;
        if sd <= 0.0 {
            return [0.0; 3];
        }
        let rho = match self.last_t_s {
            None => 0.0,
            Some(t0) if self.position_correlation_s > 0.0 => (-(t_s - t0).max(0.0) / self.position_correlation_s).exp(),
            Some(_) => 0.0,
        };
        let innovation = (1.0 - rho * rho).max(0.0).sqrt() * sd;
        for a in 0..3 {
            let z: f64 = rand_distr::StandardNormal.sample(&mut self.rng);
            self.position_error_m[a] = rho * self.position_error_m[a] + innovation * z;
        }
        self.last_t_s = Some(t_s);
        self.position_error_m
    }
}

/// One simulated receiver: its track, its noise stream, its nuisances, its
/// sequence.
#[derive(Debug, Clone)]
pub struct SimulatedReceiver {
    index: usize,
    truth: Truth,
    relative_sigma: f64,
    rng: Xoshiro256PlusPlus,
    nuisances: Nuisances,
    /// Simulated phase jumps: (from step k, extra turns), test hook.
    phase_jumps: Vec<(u32, f64)>,
}

impl SimulatedReceiver {
    /// Receiver `index` of scenario `s` in the run seeded `run_seed`.
    pub fn new(s: &Scenario, index: usize, run_seed: u64) -> Self {
        let truth = Truth::from_scenario(s);
        let id = &truth.receivers[index].id;
        let rng = Xoshiro256PlusPlus::seed_from_u64(noise_seed(run_seed, id));
        let nuisances = Nuisances::draw(s, run_seed, id);
        Self {
            index,
            truth,
            relative_sigma: s.noise.relative_sigma,
            rng,
            nuisances,
            phase_jumps: Vec::new(),
        }
    }

    /// From step `k` on, add `turns` to the phase (a cycle slip or a
    /// receiver that re-tuned): for testing loss of phase lock.
    pub fn add_phase_jump(&mut self, k: u32, turns: f64) {
        self.phase_jumps.push((k, turns));
    }

    /// This run's nuisances of the receiver.
    pub fn nuisances(&self) -> &Nuisances {
        &self.nuisances
    }

    pub fn id(&self) -> &str {
        &self.truth.receivers[self.index].id
    }

    /// The noisy sample of step k (t = k dt): Eq. 5 plus complex Gaussian
    /// noise with sigma = relative_sigma x true amplitude per component.
    /// Steps must be drawn in order 1, 2, ... (one noise stream).
    pub fn sample(&mut self, k: u32) -> Observation {
        let t = self.truth.time_of_step(k);
        let (rx, r) = self.truth.received(self.index, t);
        let sigma = self.relative_sigma * r.amplitude;
        let n = Normal::new(0.0, sigma).expect("sigma is finite and positive");
        let (nr, ni) = (n.sample(&mut self.rng), n.sample(&mut self.rng));
        let extra = self.nuisances.phase_turns(t)
            + self
                .phase_jumps
                .iter()
                .filter(|(from, _)| k >= *from)
                .map(|(_, turns)| turns)
                .sum::<f64>();
        let mut value = if extra != 0.0 {
            let mut r = r;
            r.phase_turns = crate::model::propagation::frac(r.phase_turns + extra);
            r.complex()
        } else {
            r.complex()
        };
        value.re += nr;
        value.im += ni;
        let mut rx = rx;
        if self.nuisances.position_sigma_m > 0.0 {
            let e = self.nuisances.position_error_m(t);
            for a in 0..3 {
                rx.position_m[a] += e[a];
            }
        }
        Observation {
            receiver: self.id().to_string(),
            seq: u64::from(k),
            t_s: t,
            rx,
            value,
        }
    }
}

/// Seed of receiver `id`'s IQ noise in the run seeded `run_seed`: its own
/// stream, apart from the tick samples' noise.
pub fn iq_noise_seed(run_seed: u64, receiver_id: &str) -> u64 {
    noise_seed(run_seed, receiver_id) ^ 0x1A5E_F00D_0000_0001
}

/// One receiver's complex envelope as an SDR would record it (the
/// physical phase model, docs/MODEL.md): Eq. 5's amplitude and the
/// envelope's phase at every IQ sample time, the receiver's nuisances
/// (phase and frequency offset), complex Gaussian noise, and the reported
/// positions with their error. What `emloc twin --sigmf` writes.
#[derive(Debug, Clone)]
pub struct EnvelopeSimulator {
    index: usize,
    truth: Truth,
    nuisances: Nuisances,
    rng: Xoshiro256PlusPlus,
}

impl EnvelopeSimulator {
    /// Receiver `index` of `s` in the run seeded `run_seed`: the same
    /// nuisances as [`SimulatedReceiver::new`]'s, its own noise stream.
    pub fn new(s: &Scenario, index: usize, run_seed: u64) -> Self {
        let truth = Truth::from_scenario(s);
        let id = truth.receivers[index].id.clone();
        Self {
            index,
            nuisances: Nuisances::draw(s, run_seed, &id),
            rng: Xoshiro256PlusPlus::seed_from_u64(iq_noise_seed(run_seed, &id)),
            truth,
        }
    }

    pub fn id(&self) -> &str {
        &self.truth.receivers[self.index].id
    }

    /// The noise-free envelope's amplitude at t (model units).
    pub fn amplitude_at(&self, t_s: f64) -> f64 {
        self.truth.received(self.index, t_s).1.amplitude
    }

    /// `n` samples at `t0_s + m / rate_hz`, with noise `sigma` per part,
    /// appended to `out` (model units).
    pub fn window(&mut self, t0_s: f64, rate_hz: f64, n: usize, sigma: f64, out: &mut Vec<num_complex::Complex64>) {
        let noise = Normal::new(0.0, sigma.max(0.0)).ok();
        for m in 0..n {
            let t = t0_s + m as f64 / rate_hz;
            let (_, r) = self.truth.received(self.index, t);
            let mut r = r;
            r.phase_turns = crate::model::propagation::frac(r.phase_turns + self.nuisances.phase_turns(t));
            let mut v = r.complex();
            if let Some(nd) = &noise {
                v.re += nd.sample(&mut self.rng);
                v.im += nd.sample(&mut self.rng);
            }
            out.push(v);
        }
    }

    /// The position the receiver reports at t (its track plus the
    /// scenario's reported-position error; times in increasing order).
    pub fn reported_position_m(&mut self, t_s: f64) -> [f64; 3] {
        let mut p = self.truth.receivers[self.index].state_at(t_s).position_m;
        if self.nuisances.position_sigma_m > 0.0 {
            let e = self.nuisances.position_error_m(t_s);
            for a in 0..3 {
                p[a] += e[a];
            }
        }
        p
    }
}
