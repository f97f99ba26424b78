//! Simulated receivers (Sect. 5.1): Eq. 5 with complex Gaussian noise and
//! the nuisances of `[noise]` (phase and frequency offsets, reported
//! position errors). The twin and `emloc-rx` draw from the same streams.
//!
//! Seeds: the data of receiver `id` in the run seeded `r` come from their
//! own stream, [`noise_seed`]`(r, id)`, and its nuisances from
//! [`nuisance_seed`]`(r, id)`, so a receiver process that knows only its
//! id and the seed publishes exactly the samples the twin uses. The errors
//! of real radios (gain, shadowing, ground reflection, oscillator noise,
//! GNSS white noise, interference, bursts) are
//! [`crate::model::impairments`], each from its own stream.

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::model::impairments::{ar1_innovation_sd, Ar1Clock, Impairments};
use crate::model::measurement::Observation;
use crate::model::propagation::{Received, ReceiverState, Truth};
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
    /// Per-axis standard deviation of the reported position's error, m,
    /// and its AR(1) clock.
    position_sigma_m: f64,
    position_clock: Ar1Clock,
    /// The current position error, m.
    position_error_m: [f64; 3],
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
            position_clock: Ar1Clock::new(s.noise.receiver_position_correlation_s),
            position_error_m: [0.0; 3],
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
        let rho = self.position_clock.rho(t_s);
        let innovation = ar1_innovation_sd(rho, sd);
        for a in 0..3 {
            let z: f64 = rand_distr::StandardNormal.sample(&mut self.rng);
            self.position_error_m[a] = rho * self.position_error_m[a] + innovation * z;
        }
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
    impairments: Impairments,
    /// Simulated phase jumps: (from step k, extra turns), test hook.
    phase_jumps: Vec<(u32, f64)>,
}

impl SimulatedReceiver {
    /// Receiver `index` of scenario `s` in the run seeded `run_seed`.
    pub fn new(s: &Scenario, index: usize, run_seed: u64) -> Self {
        let truth = s.truth();
        let id = &truth.receivers[index].id;
        let rng = Xoshiro256PlusPlus::seed_from_u64(noise_seed(run_seed, id));
        let nuisances = Nuisances::draw(s, run_seed, id);
        let impairments = Impairments::draw(&s.noise, nuisance_seed(run_seed, id), run_seed);
        Self {
            index,
            truth,
            relative_sigma: s.noise.relative_sigma,
            rng,
            nuisances,
            impairments,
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

    /// This run's errors of real radios at the receiver.
    pub fn impairments(&self) -> &Impairments {
        &self.impairments
    }

    /// Whether the emitter transmits at step k (`[noise.bursts]`; always
    /// without): the same at every receiver of the run.
    pub fn transmitting(&mut self, k: u32) -> bool {
        self.impairments.transmitting(k)
    }

    pub fn id(&self) -> &str {
        &self.truth.receivers[self.index].id
    }

    /// The noisy sample of step k (t = k dt): Eq. 5 plus complex Gaussian
    /// noise with sigma = relative_sigma x true amplitude per component,
    /// and the errors of `[noise]`. Steps must be drawn in order 1, 2, ...
    /// (one noise stream).
    pub fn sample(&mut self, k: u32) -> Observation {
        let t = self.truth.time_of_step(k);
        let (rx, r) = self.truth.received(self.index, t);
        let sigma = self.relative_sigma * r.amplitude;
        let n = Normal::new(0.0, sigma).expect("sigma is finite and positive");
        let (nr, ni) = (n.sample(&mut self.rng), n.sample(&mut self.rng));
        let true_amplitude = r.amplitude;
        let r = self.channel(k, t, &rx, r);
        let mut extra = self.nuisances.phase_turns(t)
            + self
                .phase_jumps
                .iter()
                .filter(|(from, _)| k >= *from)
                .map(|(_, turns)| turns)
                .sum::<f64>();
        if let Some(turns) = self.impairments.oscillator_turns(t) {
            extra += turns;
        }
        let mut value = if extra != 0.0 {
            let mut r = r;
            r.phase_turns = crate::model::propagation::frac(r.phase_turns + extra);
            r.complex()
        } else {
            r.complex()
        };
        value.re += nr;
        value.im += ni;
        if let Some(hit) = self.impairments.interference(true_amplitude) {
            value += hit;
        }
        let mut rx = rx;
        if self.nuisances.position_sigma_m > 0.0 {
            let e = self.nuisances.position_error_m(t);
            for a in 0..3 {
                rx.position_m[a] += e[a];
            }
        }
        if let Some(e) = self.impairments.position_white_m() {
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
            noise_sigma: None,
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
        let truth = s.truth();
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

impl SimulatedReceiver {
    /// The signal of step k at the true receiver state `rx` through the
    /// gain error, the shadowing and the ground reflection, and silent when
    /// the emitter is (`[noise.bursts]`); `r` itself when none is on.
    fn channel(&mut self, k: u32, t_s: f64, rx: &ReceiverState, r: Received) -> Received {
        let mut r = r;
        let p = &self.truth.propagation;
        let e = &self.truth.emitter;
        if let Some((factor, turns)) = self.impairments.signal_factor(
            t_s,
            e.position_at(t_s),
            rx.position_m,
            e.frequency_hz,
            p.speed_of_light_mps,
        ) {
            r.amplitude *= factor;
            r.phase_turns = crate::model::propagation::frac(r.phase_turns + turns);
        }
        if !self.impairments.transmitting(k) {
            r.amplitude = 0.0;
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scenario with every nuisance of earlier versions on: the phase and
    /// frequency offsets and the correlated position error.
    fn with_old_nuisances() -> Scenario {
        let mut s = Scenario::paper();
        s.noise.phase_offset = crate::model::scenario::PhaseOffset::Random;
        s.noise.frequency_offset_hz = 20.0;
        s.noise.receiver_position_sigma_m = 2.0;
        s.noise.receiver_position_correlation_s = 60.0;
        s
    }

    /// (receiver, step, bits of re, im, reported x, reported z).
    type Golden = (usize, u32, u64, u64, u64, u64);

    /// Samples of receivers 0 and 3 in run 7 (value re, im, reported x, z
    /// as IEEE bits), as the simulator of cfb654d wrote them before the
    /// errors of real radios existed: first the paper scenario, then with
    /// the phase and frequency offsets and the correlated position error.
    /// With those errors off the data must stay these bit for bit.
    #[rustfmt::skip]
    const GOLDEN: [[Golden; 8]; 2] = [
        [
            (0, 1, 0x4104d4329bd6bdfc, 0x40f281bb808194d0, 0xc0fd5d0000000000, 0x40c7700000000000),
            (0, 2, 0xc104ca6fa3d90e49, 0xc0ecc9740c24fac8, 0xc0fd58b000000000, 0x40c7700000000000),
            (0, 17, 0x40fca96f72552d39, 0x4100d70e33864b89, 0xc0fd180000000000, 0x40c7700000000000),
            (0, 40, 0x4105598e628de1cf, 0x40f2eab2b5168e1b, 0xc0fcb4d000000000, 0x40c7700000000000),
            (3, 1, 0xc114f1b12e386bcc, 0x40e3b96907258496, 0x40e8704000000000, 0x40c7700000000000),
            (3, 2, 0x41030105456ce065, 0xc1132d67b3662de4, 0x40e8768000000000, 0x40c7700000000000),
            (3, 17, 0x41026681852ac018, 0xc11078d05c5a9751, 0x40e8d44000000000, 0x40c7700000000000),
            (3, 40, 0xc1032df8c5f02998, 0x41102d492c654d45, 0x40e9640000000000, 0x40c7700000000000),
        ],
        [
            (0, 1, 0xc101072b26cf8371, 0x40f2fae5aa3e247e, 0xc0fd5d208f99958f, 0x40c76f2cb63b36bf),
            (0, 2, 0xc0f358f7b3659240, 0x41040d92238a8f53, 0xc0fd58cacfbdad60, 0x40c76f10392679c9),
            (0, 17, 0xc1001a639dd61836, 0x40fab07749a4612e, 0xc0fd17fc1aad75fb, 0x40c76ea181bb091b),
            (0, 40, 0x40c78fe7de38d960, 0x41067de3edecd044, 0xc0fcb4d432426427, 0x40c76fe9fff55b0d),
            (3, 1, 0x40f8c2af5f139ef3, 0xc11286b431b70ac2, 0x40e86fffba4d69ef, 0x40c76f57a2047080),
            (3, 2, 0x41110faa80daa613, 0xc10809e3b3344549, 0x40e87639ba4a01a5, 0x40c76f9aa8d9b798),
            (3, 17, 0x4111902a8f847f79, 0x410445aacecc52ed, 0x40e8d3be766dff80, 0x40c76f20b61c399a),
            (3, 40, 0xc0f14c67e8ae55ca, 0xc1130b71c378b6b6, 0x40e963c3064d356d, 0x40c76f5d61c13e27),
        ],
    ];

    /// The samples of `GOLDEN`'s receivers and steps for scenario `s`.
    fn golden_samples(s: &Scenario) -> Vec<Golden> {
        let mut out = Vec::new();
        for i in [0usize, 3] {
            let mut rx = SimulatedReceiver::new(s, i, 7);
            for k in 1..=40u32 {
                let o = rx.sample(k);
                if [1u32, 2, 17, 40].contains(&k) {
                    out.push((
                        i,
                        k,
                        o.value.re.to_bits(),
                        o.value.im.to_bits(),
                        o.rx.position_m[0].to_bits(),
                        o.rx.position_m[2].to_bits(),
                    ));
                }
            }
        }
        out
    }

    #[test]
    fn data_without_the_new_errors_are_those_of_earlier_versions_bit_for_bit() {
        assert_eq!(golden_samples(&Scenario::paper()), GOLDEN[0]);
        assert_eq!(golden_samples(&with_old_nuisances()), GOLDEN[1]);
    }

    /// The keys written out as zero, a burst table that never stops and a
    /// ground that does not reflect are the same as no keys.
    #[test]
    fn errors_written_as_zero_change_nothing() {
        let zero = "[noise]\ngain_error_db = 0.0\nshadowing_db = 0.0\nphase_noise_rad_per_sqrt_s = 0.0\n\
                    frequency_random_walk_hz_per_sqrt_s = 0.0\nfrequency_drift_hz_per_s = 0.0\n\
                    receiver_position_white_m = 0.0\ninterference_rate = 0.0\ninterference_strength = 0.0\n";
        let tables = "\n[noise.bursts]\nduty_cycle = 1.0\nburst_ticks = [5, 20]\n\
                      [noise.ground]\nemitter_height_m = 5.0\nreflection_coefficient = 0.0\n";
        let text = crate::model::scenario::PAPER_TOML.replace("[noise]", zero);
        let at = text.find("[filter]").unwrap();
        let text = format!("{}{}\n{}", &text[..at], tables, &text[at..]);
        let s = Scenario::from_toml_str(&text, "zero").unwrap();
        assert!(s.noise.bursts.is_some() && s.noise.ground.is_some());
        assert_eq!(golden_samples(&s), GOLDEN[0]);
        let mut n = with_old_nuisances();
        n.noise = crate::model::scenario::NoiseSpec {
            phase_offset: n.noise.phase_offset,
            frequency_offset_hz: n.noise.frequency_offset_hz,
            receiver_position_sigma_m: n.noise.receiver_position_sigma_m,
            receiver_position_correlation_s: n.noise.receiver_position_correlation_s,
            ..s.noise.clone()
        };
        assert_eq!(golden_samples(&n), GOLDEN[1]);
        // and the scenario's TOML (the checkpoint hash's input) is unchanged
        assert!(!Scenario::paper().to_toml_string().contains("gain_error_db"));
    }

    /// The root mean square of zero-mean draws is `sd` within 4 standard
    /// errors (sd / sqrt(2 n)); returns their mean square.
    fn assert_zero_mean_sd(draws: &[f64], sd: f64) -> f64 {
        let n = draws.len() as f64;
        let var = draws.iter().map(|e| e * e).sum::<f64>() / n;
        assert!(
            (var.sqrt() - sd).abs() < 4.0 * sd / (2.0 * n).sqrt(),
            "sd {} vs {sd}",
            var.sqrt()
        );
        var
    }

    fn noise_free(mut s: Scenario) -> Scenario {
        s.noise.relative_sigma = 1e-9;
        s
    }

    /// The gain error scales each receiver's amplitude by a constant 10^(e/20)
    /// drawn per run, N(0, S^2) over runs; the phase is untouched.
    #[test]
    fn gain_error_scales_the_amplitude_by_a_constant() {
        let mut s = noise_free(Scenario::paper());
        s.noise.gain_error_db = 1.5;
        let truth = s.truth();
        let mut errors = Vec::new();
        for seed in 0..4000 {
            let mut rx = SimulatedReceiver::new(&s, 1, seed);
            let e = rx.impairments().gain_error_db();
            errors.push(e);
            if seed < 5 {
                for k in [1u32, 50] {
                    let o = rx.sample(k);
                    let (_, r) = truth.received(1, truth.time_of_step(k));
                    approx::assert_relative_eq!(
                        o.value.norm(),
                        r.amplitude * crate::model::propagation::gain_linear(e),
                        max_relative = 1e-8
                    );
                    approx::assert_relative_eq!(o.value.arg(), r.complex().arg(), epsilon = 1e-8);
                }
            }
        }
        assert_zero_mean_sd(&errors, 1.5);
    }

    /// With a ground, each sample is the direct one times 1 + the reflected
    /// over the direct wave (two_ray_by_hand checks that ratio), on the
    /// same thermal noise.
    #[test]
    fn the_ground_multiplies_the_direct_path() {
        let base = Scenario::paper();
        let mut s = base.clone();
        s.noise.ground = Some(crate::model::scenario::GroundSpec {
            emitter_height_m: 5.0,
            reflection_coefficient: None,
            permittivity: Some(15.0),
            conductivity_s_per_m: Some(1e-3),
            polarisation: Some(crate::model::scenario::Polarisation::Vertical),
        });
        let ground = crate::model::impairments::Ground::from_spec(s.noise.ground.as_ref().unwrap());
        let truth = s.truth();
        for i in 0..4 {
            let (mut a, mut b) = (SimulatedReceiver::new(&base, i, 3), SimulatedReceiver::new(&s, i, 3));
            for k in 1..=100 {
                let (x, y) = (a.sample(k), b.sample(k));
                let t = truth.time_of_step(k);
                let (rx, r) = truth.received(i, t);
                let ratio = ground.reflected_over_direct(
                    truth.emitter.position_at(t),
                    rx.position_m,
                    truth.emitter.frequency_hz,
                    truth.propagation.speed_of_light_mps,
                );
                let want = r.complex() * ratio;
                let got = y.value - x.value;
                assert!(
                    (got - want).norm() < 1e-9 * r.amplitude,
                    "rx {i} step {k}: {got} vs {want}"
                );
                assert_eq!(x.rx, y.rx);
            }
        }
    }

    /// A silent tick holds the thermal noise alone, at the floor of the
    /// true amplitude; every receiver agrees on which ticks are silent.
    #[test]
    fn silent_ticks_record_noise_only_at_every_receiver() {
        let mut s = Scenario::paper();
        s.noise.bursts = Some(crate::model::scenario::BurstSpec {
            duty_cycle: 0.3,
            burst_ticks: [5, 20],
        });
        let base = Scenario::paper();
        let truth = s.truth();
        let mut schedules = Vec::new();
        for i in 0..4 {
            let (mut a, mut b) = (SimulatedReceiver::new(&base, i, 8), SimulatedReceiver::new(&s, i, 8));
            let mut on = Vec::new();
            for k in 1..=100 {
                let (x, y) = (a.sample(k), b.sample(k));
                let transmitting = b.transmitting(k);
                on.push(transmitting);
                let (_, r) = truth.received(i, truth.time_of_step(k));
                if transmitting {
                    assert_eq!(x.value, y.value);
                } else {
                    // the same noise draws, without the signal
                    assert!((x.value - r.complex() - y.value).norm() < 1e-9 * r.amplitude);
                }
            }
            schedules.push(on);
        }
        assert!(schedules.windows(2).all(|w| w[0] == w[1]));
        let silent = schedules[0].iter().filter(|t| !**t).count();
        assert!((20..100).contains(&silent), "{silent} silent ticks of 100");
    }

    /// The reported position carries the AR(1) bias, drawn as before, plus
    /// white noise of its own stream.
    #[test]
    fn gnss_white_noise_adds_to_the_bias() {
        let mut bias = with_old_nuisances();
        bias.noise.receiver_position_correlation_s = 300.0;
        let mut both = bias.clone();
        both.noise.receiver_position_white_m = 0.5;
        let mut d = Vec::new();
        for seed in 0..50 {
            let (mut a, mut b) = (
                SimulatedReceiver::new(&bias, 2, seed),
                SimulatedReceiver::new(&both, 2, seed),
            );
            for k in 1..=100 {
                let (x, y) = (a.sample(k), b.sample(k));
                assert_eq!(x.value, y.value);
                d.extend((0..3).map(|j| y.rx.position_m[j] - x.rx.position_m[j]));
            }
        }
        let var = assert_zero_mean_sd(&d, 0.5);
        let n = d.len() as f64;
        let lag = d.windows(4).map(|w| w[0] * w[3]).sum::<f64>() / (n - 3.0) / var;
        assert!(lag.abs() < 4.0 / n.sqrt(), "lag-1 correlation {lag}");
    }
}
