//! The scores of a run: Eq. 9 (RMSE over steps) and the final errors,
//! once, for the twin, the report and the benchmark.

use serde::{Deserialize, Serialize};

use crate::filter::{Estimate, FilterStatus};
use crate::model::scenario::Scenario;

// The classical baselines' scores live here, beside the filter's, so that
// `eval::baselines` (which computes them) imports this module and not the
// other way round.

/// One baseline's estimate at one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Fix {
    /// Estimated (x, y), m.
    pub position_m: [f64; 2],
    /// The solver had no answer at this step; `position_m` is carried over.
    pub failed: bool,
}

/// One baseline's scores on one run (Eq. 9 and more), as the twin reports
/// a filter's.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BaselineScore {
    /// Eq. 9 over all steps, m.
    pub rmse_x_m: f64,
    pub rmse_y_m: f64,
    /// Eq. 9 over the second half of the steps (51-100 of 100), m.
    pub rmse_x_m_last50: f64,
    pub rmse_y_m_last50: f64,
    /// Signed error at the last step, m.
    pub final_error_x_m: f64,
    pub final_error_y_m: f64,
    /// Steps where the solver failed.
    pub failures: u32,
    /// The per-step estimates (not serialised).
    #[serde(skip)]
    pub fixes: Vec<Fix>,
}

/// The three baselines on one run's data.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Baselines {
    pub rss_ls_snapshot: BaselineScore,
    pub rss_ls_stacked: BaselineScore,
    pub ml_grid: BaselineScore,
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
    pub baselines: Option<Baselines>,
    /// The filter's work over the run (resamplings, tempering stages, MCMC
    /// proposals and acceptances, samples folded), when it ran here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub counters: Option<crate::filter::FilterCounters>,
    /// Whether the emitter transmitted at each estimate's step (truth of
    /// `[noise.bursts]`; absent without bursts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transmitting: Option<Vec<bool>>,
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

/// Whether the emitter transmitted at each estimate's step (step k at
/// t = k dt), with `[noise.bursts]`.
fn transmitting(s: &Scenario, seed: u64, estimates: &[Estimate]) -> Option<Vec<bool>> {
    let b = s.noise.bursts.as_ref()?;
    let mut schedule = crate::model::impairments::BurstSchedule::new(b, seed);
    Some(
        estimates
            .iter()
            .map(|e| schedule.transmitting((e.t_s / s.dt_s).round() as u32))
            .collect(),
    )
}

/// Score a sequence of estimates against the truth of scenario `s`.
pub fn score(s: &Scenario, seed: u64, estimates: Vec<Estimate>) -> RunResult {
    let truth = s.truth();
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
        counters: None,
        transmitting: transmitting(s, seed, &estimates),
        errors,
        estimates,
    }
}
