//! The identical-twin experiment of Sect. 5: simulate the truth, add the
//! noise of Sect. 5.1, run the filter, score it with Eq. 9.
//!
//! Seeds: run r uses `seed + r`. The data of receiver `id` come from their
//! own stream, [`noise_seed`]`(seed + r, id)`, so a receiver process that
//! knows only its id and the seed publishes exactly the samples the twin
//! uses; the filter draws from [`filter_seed`]`(seed + r)`, a separate stream,
//! so two filters can be compared on the same data.

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::filter::{Estimate, Filter, FilterConfig, FilterStatus};
use crate::measurement::{EmitterModel, Observation};
use crate::motion::Motion;
use crate::propagation::Truth;
use crate::scenario::{LikelihoodKind, Scenario};

/// The filter the scenario describes.
pub type EmitterFilter = Filter<Motion, EmitterModel, Xoshiro256PlusPlus>;

/// Seed of receiver `id`'s noise in the run seeded `run_seed`.
pub fn noise_seed(run_seed: u64, receiver_id: &str) -> u64 {
    run_seed ^ crate::propagation::stable_hash(receiver_id)
}

/// Seed of the filter's RNG in the run seeded `run_seed`.
pub fn filter_seed(run_seed: u64) -> u64 {
    run_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5EED_F117_E200_0000
}

/// Build the scenario's filter with its own seeded RNG.
pub fn build_filter(s: &Scenario, run_seed: u64) -> EmitterFilter {
    Filter::new(
        FilterConfig::from_scenario(s),
        Motion::from_scenario(s),
        EmitterModel::from_scenario(s),
        Xoshiro256PlusPlus::seed_from_u64(filter_seed(run_seed)),
    )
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
            crate::scenario::PhaseOffset::None => 0.0,
            crate::scenario::PhaseOffset::Random => rng.random::<f64>(),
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
        crate::propagation::frac(
            self.phase_offset_turns + crate::propagation::frac_product(self.frequency_offset_hz, t_s),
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
            r.phase_turns = crate::propagation::frac(r.phase_turns + extra);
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

/// Every receiver's data for every step of one run: `data[k-1][i]`.
pub fn simulate(s: &Scenario, run_seed: u64) -> Vec<Vec<Observation>> {
    let mut rxs: Vec<SimulatedReceiver> = (0..s.receivers.len())
        .map(|i| SimulatedReceiver::new(s, i, run_seed))
        .collect();
    (1..=s.steps)
        .map(|k| rxs.iter_mut().map(|r| r.sample(k)).collect())
        .collect()
}

/// Scores of one run (Eq. 9 and more).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunResult {
    pub seed: u64,
    pub rmse_x_m: f64,
    pub rmse_y_m: f64,
    pub rmse_x_m_last50: f64,
    pub rmse_y_m_last50: f64,
    pub final_error_x_m: f64,
    pub final_error_y_m: f64,
    /// For a moving emitter: velocity RMSE over steps, m/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rmse_velocity_mps: Option<f64>,
    pub ess_mean: f64,
    pub collapsed_steps: u32,
    pub degenerate_steps: u32,
    /// Per-step errors (x, y), m.
    /// The classical baselines on the same data.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baselines: Option<crate::baselines::Baselines>,
    #[serde(skip)]
    pub errors: Vec<[f64; 2]>,
    #[serde(skip)]
    pub estimates: Vec<Estimate>,
}

/// Eq. 9 over a slice of errors.
pub fn rmse(e: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = e.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    if n == 0 {
        0.0
    } else {
        (s / n as f64).sqrt()
    }
}

/// Score a sequence of estimates against the truth of scenario `s`.
pub fn score(s: &Scenario, seed: u64, estimates: Vec<Estimate>) -> RunResult {
    let truth = Truth::from_scenario(s);
    let errors: Vec<[f64; 2]> = estimates
        .iter()
        .map(|e| {
            let g = truth.emitter.position_at(e.t_s);
            [e.mean_m[0] - g[0], e.mean_m[1] - g[1]]
        })
        .collect();
    let n = errors.len();
    let half = n / 2;
    let vel_err = estimates
        .iter()
        .filter_map(|e| e.velocity_mps)
        .map(|v| {
            let t = truth.emitter.velocity_mps;
            ((v[0] - t[0]).powi(2) + (v[1] - t[1]).powi(2)).sqrt()
        })
        .collect::<Vec<_>>();
    let last = errors.last().copied().unwrap_or([0.0, 0.0]);
    RunResult {
        seed,
        rmse_x_m: rmse(errors.iter().map(|e| e[0])),
        rmse_y_m: rmse(errors.iter().map(|e| e[1])),
        rmse_x_m_last50: rmse(errors[half..].iter().map(|e| e[0])),
        rmse_y_m_last50: rmse(errors[half..].iter().map(|e| e[1])),
        final_error_x_m: last[0],
        final_error_y_m: last[1],
        rmse_velocity_mps: (!vel_err.is_empty()).then(|| rmse(vel_err.into_iter())),
        ess_mean: estimates.iter().map(|e| e.ess).sum::<f64>() / n.max(1) as f64,
        collapsed_steps: estimates.iter().filter(|e| e.status == FilterStatus::Collapsed).count() as u32,
        degenerate_steps: estimates
            .iter()
            .filter(|e| e.status == FilterStatus::Degenerate)
            .count() as u32,
        baselines: None,
        errors,
        estimates,
    }
}

/// Run the filter of `s` on the data of run seed `run_seed`.
pub fn run_once(s: &Scenario, run_seed: u64) -> RunResult {
    let data = simulate(s, run_seed);
    run_on_data(s, run_seed, &data)
}

/// [`run_once`] plus the classical baselines on the same data.
pub fn run_once_with_baselines(s: &Scenario, run_seed: u64) -> RunResult {
    let data = simulate(s, run_seed);
    let mut r = run_on_data(s, run_seed, &data);
    r.baselines = Some(crate::baselines::run_all(s, &data));
    r
}

/// Run the filter of `s` on given data.
pub fn run_on_data(s: &Scenario, run_seed: u64, data: &[Vec<Observation>]) -> RunResult {
    let mut filter = build_filter(s, run_seed);
    let estimates: Vec<Estimate> = data
        .iter()
        .enumerate()
        .map(|(k, obs)| filter.step(s.dt_s * (k + 1) as f64, obs))
        .collect();
    score(s, run_seed, estimates)
}

/// The summary over runs, as `emloc twin --json` prints it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TwinReport {
    pub scenario: String,
    pub method: String,
    pub motion: String,
    pub likelihood: String,
    pub particles: usize,
    pub steps: u32,
    pub runs: usize,
    /// Eq. 9 over all steps, mean over runs.
    pub rmse_x_m: f64,
    pub rmse_y_m: f64,
    pub rmse_x_m_std: f64,
    pub rmse_y_m_std: f64,
    /// Eq. 9 over the second half of the steps (51-100), mean over runs.
    pub rmse_x_m_last50: f64,
    pub rmse_y_m_last50: f64,
    /// RMS over runs of the error at the last step.
    pub final_error_x_m: f64,
    pub final_error_y_m: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rmse_velocity_mps: Option<f64>,
    pub ess_mean: f64,
    pub collapsed_steps_mean: f64,
    /// Cramér-Rao bound after the last step (z known), m: square roots of
    /// the bound's x and y diagonal (`crate::crlb`).
    pub crlb_x_m: f64,
    pub crlb_y_m: f64,
    /// The bound after each step, [x, y] m (null where not yet finite).
    pub crlb_per_step: Vec<[f64; 2]>,
    /// final_error / crlb, per axis.
    pub final_over_crlb: [f64; 2],
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crlb_velocity_mps: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crlb_amplitude_rel: Option<f64>,
    /// Whether the filter weighed the phase of the samples
    /// (`filter.use_phase`; only meaningful with `likelihood = "complex"`).
    pub phase_used: bool,
    /// Complex samples whose phase the filter ignored: the bound the phase
    /// would allow, [x, y] m (the `crlb_*` fields are the modulus-only bound,
    /// the information the filter used).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crlb_with_phase_m: Option<[f64; 2]>,
    /// The classical baselines on the same data, summarised over runs.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub baselines: Option<crate::baselines::BaselinesSummary>,
    /// The phase stages (complex data, `resample_move`), coarse to fine:
    /// each one's bound after the last step and the steps it was in force
    /// (mean over runs). The top-level `crlb_*` are those of the stage in
    /// force at the end (in most runs).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub stages: Vec<StageReport>,
    pub seconds: f64,
    pub per_run: Vec<RunResult>,
}

/// One phase stage in a [`TwinReport`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageReport {
    pub name: String,
    /// The stage's bound after the last step, m ([`crate::crlb::stage_bound`]).
    pub crlb_x_m: f64,
    pub crlb_y_m: f64,
    /// Steps this stage was in force, mean over runs.
    pub steps_in_force: f64,
    /// Runs that ended in this stage.
    pub final_in_runs: usize,
}

/// The name a value has in scenario files (`"resample_move"`).
pub fn serde_name<T: Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        other => format!("{other:?}"),
    }
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

/// Run `runs` seeds (in parallel over runs) and summarise. `progress` is
/// called after each run with the number done.
pub fn run_twin(s: &Scenario, runs: usize, progress: &(dyn Fn(usize) + Sync)) -> TwinReport {
    run_twin_with(s, runs, false, progress)
}

/// [`run_twin`], with the classical baselines on each run's data when
/// `baselines` is set.
pub fn run_twin_with(s: &Scenario, runs: usize, baselines: bool, progress: &(dyn Fn(usize) + Sync)) -> TwinReport {
    let start = std::time::Instant::now();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let per_run: Vec<RunResult> = (0..runs as u64)
        .into_par_iter()
        .map(|r| {
            let seed = s.seed.wrapping_add(r);
            let res = if baselines {
                run_once_with_baselines(s, seed)
            } else {
                run_once(s, seed)
            };
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            res
        })
        .collect();
    summarise(s, per_run, start.elapsed().as_secs_f64())
}

/// Summarise per-run results.
pub fn summarise(s: &Scenario, per_run: Vec<RunResult>, seconds: f64) -> TwinReport {
    let col = |f: fn(&RunResult) -> f64| per_run.iter().map(f).collect::<Vec<f64>>();
    let (rx, rxs) = mean_std(&col(|r| r.rmse_x_m));
    let (ry, rys) = mean_std(&col(|r| r.rmse_y_m));
    let rms = |v: Vec<f64>| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let vel: Vec<f64> = per_run.iter().filter_map(|r| r.rmse_velocity_mps).collect();
    let ladder = FilterConfig::from_scenario(s)
        .phase
        .map(|p| p.ladder)
        .unwrap_or_default();
    let mut stages: Vec<(StageReport, crate::crlb::Bound)> = ladder
        .iter()
        .map(|&st| {
            let b = crate::crlb::stage_bound(s, st);
            let in_force = per_run
                .iter()
                .map(|r| r.estimates.iter().filter(|e| e.stage == Some(st)).count() as f64)
                .sum::<f64>()
                / per_run.len().max(1) as f64;
            let final_in_runs = per_run
                .iter()
                .filter(|r| r.estimates.last().and_then(|e| e.stage) == Some(st))
                .count();
            (
                StageReport {
                    name: st.name().to_string(),
                    crlb_x_m: b.x_m,
                    crlb_y_m: b.y_m,
                    steps_in_force: in_force,
                    final_in_runs,
                },
                b,
            )
        })
        .collect();
    // the bound of what the filter used at the end: the final stage of most
    // runs (the finer on a tie)
    let bound = match stages
        .iter()
        .enumerate()
        .max_by_key(|(i, (r, _))| (r.final_in_runs, *i))
    {
        Some((_, (_, b))) => b.clone(),
        None => crate::crlb::bound(s),
    };
    let stages: Vec<StageReport> = stages.drain(..).map(|(r, _)| r).collect();
    let final_x = rms(col(|r| r.final_error_x_m));
    let final_y = rms(col(|r| r.final_error_y_m));
    let base: Vec<crate::baselines::Baselines> = per_run.iter().filter_map(|r| r.baselines.clone()).collect();
    TwinReport {
        scenario: s.name.clone(),
        method: serde_name(&s.method()),
        motion: serde_name(&s.motion()),
        likelihood: serde_name(&s.filter.likelihood),
        particles: s.filter.particles,
        steps: s.steps,
        runs: per_run.len(),
        rmse_x_m: rx,
        rmse_y_m: ry,
        rmse_x_m_std: rxs,
        rmse_y_m_std: rys,
        rmse_x_m_last50: mean_std(&col(|r| r.rmse_x_m_last50)).0,
        rmse_y_m_last50: mean_std(&col(|r| r.rmse_y_m_last50)).0,
        final_error_x_m: final_x,
        final_error_y_m: final_y,
        rmse_velocity_mps: (!vel.is_empty()).then(|| mean_std(&vel).0),
        ess_mean: mean_std(&col(|r| r.ess_mean)).0,
        collapsed_steps_mean: mean_std(&col(|r| f64::from(r.collapsed_steps))).0,
        crlb_x_m: bound.x_m,
        crlb_y_m: bound.y_m,
        final_over_crlb: [final_x / bound.x_m, final_y / bound.y_m],
        crlb_per_step: bound.per_step,
        crlb_velocity_mps: bound.velocity_mps,
        crlb_amplitude_rel: bound.amplitude_rel,
        phase_used: s.uses_phase(),
        crlb_with_phase_m: (s.filter.likelihood == LikelihoodKind::Complex && !s.uses_phase()).then(|| {
            let b = crate::crlb::bound_for(s, LikelihoodKind::Complex);
            [b.x_m, b.y_m]
        }),
        baselines: (!base.is_empty()).then(|| crate::baselines::summarise(&base)),
        stages,
        seconds,
        per_run,
    }
}
