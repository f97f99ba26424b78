//! The identical-twin experiment of Sect. 5: simulate the truth, add the
//! noise of Sect. 5.1 ([`crate::model::simulate`]), run the filter
//! ([`crate::eval::setup`]), score it with Eq. 9 ([`crate::eval::metrics`]).
//!
//! Seeds: run r uses `seed + r`. The data of receiver `id` come from their
//! own stream, `noise_seed(seed + r, id)`, so a receiver process that knows
//! only its id and the seed publishes exactly the samples the twin uses;
//! the filter draws from `filter_seed(seed + r)`, a separate stream, so two
//! filters can be compared on the same data.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::eval::metrics::{score, RunResult};
use crate::eval::setup::{build_filter, EmitterFilter};
use crate::filter::Estimate;
use crate::model::measurement::Observation;
use crate::model::scenario::{LikelihoodKind, Scenario};
use crate::model::simulate::SimulatedReceiver;

/// Every receiver's data for every step of one run: `data[k-1][i]`.
pub fn simulate(s: &Scenario, run_seed: u64) -> Vec<Vec<Observation>> {
    let mut rxs: Vec<SimulatedReceiver> = (0..s.receivers.len())
        .map(|i| SimulatedReceiver::new(s, i, run_seed))
        .collect();
    (1..=s.steps)
        .map(|k| rxs.iter_mut().map(|r| r.sample(k)).collect())
        .collect()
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
    r.baselines = Some(crate::eval::baselines::run_all(s, &data));
    r
}

/// Run the filter of `s` on given data.
pub fn run_on_data(s: &Scenario, run_seed: u64, data: &[Vec<Observation>]) -> RunResult {
    run_observed(s, run_seed, data, &mut ())
}

/// Sees the filter between the calls of a tick in [`run_observed`], by
/// reading its state: the filter itself stays a pure function of its
/// inputs (the paper's figures are drawn this way, `eval::figures`).
pub trait Observer {
    /// The cloud before the first tick.
    fn start(&mut self, _filter: &EmitterFilter) {}
    /// Whether to see tick `k` (1-based) open.
    fn wants_open(&self, _k: u64) -> bool {
        false
    }
    /// Tick `k` open: the motion applied and the tick's data assimilated
    /// (the per-particle log-likelihood in `state().pending`), nothing yet
    /// weighted, resampled or moved.
    fn open(&mut self, _k: u64, _filter: &EmitterFilter) {}
    /// Tick `k` closed, with its estimate.
    fn closed(&mut self, _k: u64, _filter: &EmitterFilter, _estimate: &Estimate) {}
}

/// The observer that sees nothing.
impl Observer for () {}

/// [`run_on_data`] with an observer. A tick the observer wants open runs
/// as `advance_to`, `assimilate_batch`, `end_tick` instead of `step`: the
/// same arithmetic on the same random streams, so the same estimates.
pub fn run_observed(s: &Scenario, run_seed: u64, data: &[Vec<Observation>], observer: &mut dyn Observer) -> RunResult {
    let mut filter = build_filter(s, run_seed);
    observer.start(&filter);
    let estimates: Vec<Estimate> = data
        .iter()
        .enumerate()
        .map(|(k, obs)| {
            let (tick, t_s) = (k as u64 + 1, s.dt_s * (k + 1) as f64);
            let e = if observer.wants_open(tick) {
                filter.advance_to(t_s);
                filter.assimilate_batch(obs);
                observer.open(tick, &filter);
                filter.end_tick()
            } else {
                filter.step(t_s, obs)
            };
            observer.closed(tick, &filter, &e);
            e
        })
        .collect();
    let mut r = score(s, run_seed, estimates);
    r.counters = Some(filter.counters().clone());
    r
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
    /// the bound's x and y diagonal (`crate::eval::crlb`).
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
    pub baselines: Option<crate::eval::baselines::BaselinesSummary>,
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
    /// The stage's bound after the last step, m ([`crate::eval::crlb::stage_bound`]).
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
    let ladder = crate::eval::setup::filter_config(s)
        .phase
        .map(|p| p.ladder)
        .unwrap_or_default();
    let mut stages: Vec<(StageReport, crate::eval::crlb::Bound)> = ladder
        .iter()
        .map(|&st| {
            let b = crate::eval::crlb::stage_bound(s, st);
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
        None => crate::eval::crlb::bound(s),
    };
    let stages: Vec<StageReport> = stages.drain(..).map(|(r, _)| r).collect();
    let final_x = rms(col(|r| r.final_error_x_m));
    let final_y = rms(col(|r| r.final_error_y_m));
    let base: Vec<crate::eval::baselines::Baselines> = per_run.iter().filter_map(|r| r.baselines.clone()).collect();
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
            let b = crate::eval::crlb::bound_for(s, LikelihoodKind::Complex);
            [b.x_m, b.y_m]
        }),
        baselines: (!base.is_empty()).then(|| crate::eval::baselines::summarise(&base)),
        stages,
        seconds,
        per_run,
    }
}
