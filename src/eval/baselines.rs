//! Classical received-signal-strength (RSS) baselines on the twin's data,
//! scored with the same Eq. 9 metrics as the filter. The paper (Sect. 1)
//! says geometric methods fail under noise; these measure how much.
//!
//! All three assume |s| known (the scenario's `emitter.amplitude`) and the
//! emitter's z known: the prior box's z when `prior_min_m[2] ==
//! prior_max_m[2]`, else the box centre ([`known_z`]). Only the modulus of
//! each sample is used, whatever `filter.likelihood` says (the complex
//! likelihood's 3 m fringes defeat any grid).
//!
//! - `rss_ls_snapshot`: each step on its own. Each sample gives a range
//!   rho_j = k |s| / |d_j| (Eq. 3 inverted); minimise
//!   sum_j (|G - P_j| - rho_j)^2 over (x, y) by Levenberg-Marquardt, started
//!   from the linearised closed-form solution (|G - P|^2 = rho^2 is linear
//!   in (x, y, x^2 + y^2)), else from the previous estimate, else the prior
//!   box centre.
//! - `rss_ls_stacked`: the same over every sample so far, started from the
//!   previous step's estimate and from the stacked linear solution, keeping
//!   the lower cost.
//! - `ml_grid`: the maximum of the amplitude log-likelihood of all data so
//!   far ([`crate::model::measurement`]) over the prior box: a 64 x 64 grid of the
//!   box at steps 1-3 and every 10th step, then a 5 x 5 pattern refined by
//!   halving (re-centred while the best point is on its edge) down to a
//!   spacing under 2 m. At the other steps only the refinement runs, warm
//!   started from the previous estimate at 1/8 of the coarse spacing. The
//!   cost of a step is about (25 x 12 levels + 4096 on grid steps) x 4k
//!   log-likelihood terms at step k: the three baselines take about 0.17 s
//!   for a 100-step paper run on one core.
//!
//! A step where a solver has no answer (fewer than two usable ranges, a
//! geometry that does not identify (x, y), no convergence, no finite
//! likelihood) is counted in `failures`; its estimate is the previous one
//! (or the prior box centre), never NaN. The least-squares ranges are
//! unweighted, as the classical method has them, and inherit the bias of
//! 1/|d| (about r^2 = 0.25 % of the range at 5 % noise).

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::eval::metrics::rmse;
pub use crate::eval::metrics::{BaselineScore, Baselines, Fix};
use crate::model::measurement::{EmitterModel, MeasurementModel, Observation, PreparedSample};
use crate::model::propagation::{gain_linear, Vec3};
use crate::model::scenario::{LikelihoodKind, Scenario};

/// The emitter's z as the baselines take it (module docs).
pub fn known_z(s: &Scenario) -> f64 {
    let (lo, hi) = (s.filter.prior_min_m[2], s.filter.prior_max_m[2]);
    if lo == hi {
        lo
    } else {
        0.5 * (lo + hi)
    }
}

fn box_centre(s: &Scenario) -> [f64; 2] {
    let f = &s.filter;
    [
        0.5 * (f.prior_min_m[0] + f.prior_max_m[0]),
        0.5 * (f.prior_min_m[1] + f.prior_max_m[1]),
    ]
}

/// Run the three baselines on `data` (`data[k-1][i]`, as
/// [`crate::eval::twin::simulate`] returns it) and score them against the truth
/// of `s`.
pub fn run_all(s: &Scenario, data: &[Vec<Observation>]) -> Baselines {
    let ((snapshot, stacked), ml) = rayon::join(
        || (rss_ls_snapshot(s, data), rss_ls_stacked(s, data)),
        || ml_grid(s, data),
    );
    Baselines {
        rss_ls_snapshot: score(s, snapshot),
        rss_ls_stacked: score(s, stacked),
        ml_grid: score(s, ml),
    }
}

/// Score per-step fixes (step k at t = k dt) against the true emitter
/// position with Eq. 9.
pub fn score(s: &Scenario, fixes: Vec<Fix>) -> BaselineScore {
    let truth = s.truth();
    let errors: Vec<[f64; 2]> = fixes
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let g = truth.emitter.position_at(truth.time_of_step(k as u32 + 1));
            [f.position_m[0] - g[0], f.position_m[1] - g[1]]
        })
        .collect();
    let half = errors.len() / 2;
    let last = errors.last().copied().unwrap_or([0.0; 2]);
    BaselineScore {
        rmse_x_m: rmse(errors.iter().map(|e| e[0])),
        rmse_y_m: rmse(errors.iter().map(|e| e[1])),
        rmse_x_m_last50: rmse(errors[half..].iter().map(|e| e[0])),
        rmse_y_m_last50: rmse(errors[half..].iter().map(|e| e[1])),
        final_error_x_m: last[0],
        final_error_y_m: last[1],
        failures: fixes.iter().filter(|f| f.failed).count() as u32,
        fixes,
    }
}

/// A usable RSS range: receiver position and rho = k |s| / |d|, m.
#[derive(Debug, Clone, Copy)]
struct Range {
    p: Vec3,
    rho: f64,
}

/// The ranges of one step's samples; samples with a zero or non-finite
/// modulus give no range and are skipped.
fn ranges(s: &Scenario, obs: &[Observation]) -> Vec<Range> {
    obs.iter()
        .filter_map(|o| {
            let rho = gain_linear(o.rx.lna_gain_db) * s.emitter.amplitude / o.value.norm();
            (rho.is_finite() && rho > 0.0 && o.rx.position_m.iter().all(|x| x.is_finite())).then_some(Range {
                p: o.rx.position_m,
                rho,
            })
        })
        .collect()
}

/// The linearised least-squares solution: |G - P|^2 = rho^2 is linear in
/// (x, y, x^2 + y^2) about the receivers' centroid. `None` when fewer than
/// three ranges or a rank-deficient (e.g. collinear) geometry.
fn linear_fix(rs: &[Range], z0: f64) -> Option<[f64; 2]> {
    if rs.len() < 3 {
        return None;
    }
    let n = rs.len() as f64;
    let cx = rs.iter().map(|r| r.p[0]).sum::<f64>() / n;
    let cy = rs.iter().map(|r| r.p[1]).sum::<f64>() / n;
    // rows [-2 px', -2 py', 1] (x', y', R') = rho^2 - px'^2 - py'^2 - (z0 - pz)^2,
    // scaled by a length L for conditioning: unknowns (x'/L, y'/L, R'/L^2).
    let scale = rs.iter().map(|r| r.rho).fold(0.0, f64::max).max(1.0);
    let mut a = Matrix3::<f64>::zeros();
    let mut b = Vector3::<f64>::zeros();
    for r in rs {
        let (px, py) = ((r.p[0] - cx) / scale, (r.p[1] - cy) / scale);
        let dz = (z0 - r.p[2]) / scale;
        let row = Vector3::new(-2.0 * px, -2.0 * py, 1.0);
        let rhs = (r.rho / scale).powi(2) - px * px - py * py - dz * dz;
        a += row * row.transpose();
        b += row * rhs;
    }
    let eig = a.symmetric_eigenvalues();
    let (lo, hi) = (eig.min(), eig.max());
    // also rejects NaN
    if lo.is_nan() || lo <= 1e-10 * hi {
        return None;
    }
    let sol = a.cholesky()?.solve(&b);
    let fix = [cx + sol[0] * scale, cy + sol[1] * scale];
    fix.iter().all(|x| x.is_finite()).then_some(fix)
}

/// The result of a Levenberg-Marquardt solve.
#[derive(Debug, Clone, Copy)]
struct Solved {
    xy: [f64; 2],
    cost: f64,
    /// Converged to a point where the normal matrix identifies (x, y).
    ok: bool,
}

/// Half the sum of squared range residuals at (x, y), with its gradient,
/// its exact Hessian and the Gauss-Newton part J'J of it.
fn cost_terms(rs: &[Range], z0: f64, xy: [f64; 2]) -> (f64, Vector2<f64>, Matrix2<f64>, Matrix2<f64>) {
    let mut cost = 0.0;
    let mut grad = Vector2::<f64>::zeros();
    let mut jtj = Matrix2::<f64>::zeros();
    let mut hess = Matrix2::<f64>::zeros();
    for r in rs {
        let rel = [xy[0] - r.p[0], xy[1] - r.p[1], z0 - r.p[2]];
        let d = (rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2]).sqrt();
        let res = d - r.rho;
        cost += 0.5 * res * res;
        if d > 1e-9 {
            let j = Vector2::new(rel[0] / d, rel[1] / d);
            let jj = j * j.transpose();
            grad += j * res;
            jtj += jj;
            // d2|G - P| / d(x, y)^2 = (I - e e') / d on the (x, y) block
            hess += jj + (Matrix2::identity() - jj) * (res / d);
        }
    }
    (cost, grad, hess, jtj)
}

/// Minimise sum (|G - P_j| - rho_j)^2 over (x, y) from `start` by
/// Levenberg-Marquardt on the exact Hessian (Newton with Marquardt's
/// damping): the residuals are kilometres at 5 % noise, where plain
/// Gauss-Newton crawls.
fn levenberg_marquardt(rs: &[Range], z0: f64, start: [f64; 2]) -> Solved {
    let mut xy = start;
    let (mut cost, mut grad, mut hess, mut jtj) = cost_terms(rs, z0, xy);
    let mut lambda = 1e-6;
    let mut converged = false;
    for _ in 0..200 {
        let damp = Matrix2::from_diagonal(&Vector2::new(jtj[(0, 0)].max(1e-12), jtj[(1, 1)].max(1e-12)));
        let Some(ch) = (hess + damp * lambda).cholesky() else {
            lambda = (lambda * 10.0).max(1e-6);
            if lambda > 1e16 {
                break;
            }
            continue;
        };
        let delta = ch.solve(&(-grad));
        let cand = [xy[0] + delta[0], xy[1] + delta[1]];
        let (c, g, h, a) = cost_terms(rs, z0, cand);
        if c.is_finite() && c <= cost {
            let small_step = delta.norm() < 1e-4;
            let small_gain = cost - c <= 1e-15 * cost;
            xy = cand;
            (cost, grad, hess, jtj) = (c, g, h, a);
            lambda = (lambda / 10.0).max(1e-12);
            if small_step || small_gain {
                converged = true;
                break;
            }
        } else {
            lambda = (lambda * 10.0).max(1e-6);
            if lambda > 1e16 {
                // no downhill step left: a stationary point
                converged = true;
                break;
            }
        }
    }
    let eig = jtj.symmetric_eigenvalues();
    let identified = eig.min() > 1e-8 * eig.max().max(f64::MIN_POSITIVE);
    let finite = xy.iter().all(|x| x.is_finite()) && cost.is_finite();
    Solved {
        xy,
        cost,
        ok: converged && identified && finite,
    }
}

/// The best of several starts.
fn best_of(rs: &[Range], z0: f64, starts: &[[f64; 2]]) -> Option<Solved> {
    starts
        .iter()
        .filter(|s| s.iter().all(|x| x.is_finite()))
        .map(|s| levenberg_marquardt(rs, z0, *s))
        .filter(|r| r.ok)
        .min_by(|a, b| a.cost.total_cmp(&b.cost))
}

/// RSS least squares on each step's samples alone.
pub fn rss_ls_snapshot(s: &Scenario, data: &[Vec<Observation>]) -> Vec<Fix> {
    let z0 = known_z(s);
    let mut last = box_centre(s);
    data.iter()
        .map(|obs| {
            let rs = ranges(s, obs);
            let solved = if rs.len() >= 2 {
                let starts: Vec<[f64; 2]> = match linear_fix(&rs, z0) {
                    Some(l) => vec![l],
                    None => vec![last, box_centre(s)],
                };
                best_of(&rs, z0, &starts)
            } else {
                None
            };
            carry(&mut last, solved)
        })
        .collect()
}

/// RSS least squares on all samples so far.
pub fn rss_ls_stacked(s: &Scenario, data: &[Vec<Observation>]) -> Vec<Fix> {
    let z0 = known_z(s);
    let mut last = box_centre(s);
    let mut warm: Option<[f64; 2]> = None;
    let mut all: Vec<Range> = Vec::new();
    data.iter()
        .map(|obs| {
            all.extend(ranges(s, obs));
            let solved = if all.len() >= 2 {
                let mut starts: Vec<[f64; 2]> = warm.into_iter().collect();
                if let Some(l) = linear_fix(&all, z0) {
                    starts.push(l);
                }
                if starts.is_empty() {
                    starts.push(box_centre(s));
                }
                best_of(&all, z0, &starts)
            } else {
                None
            };
            let fix = carry(&mut last, solved);
            if !fix.failed {
                warm = Some(fix.position_m);
            }
            fix
        })
        .collect()
}

/// A step's fix: the solution, or the previous estimate flagged as failed.
fn carry(last: &mut [f64; 2], solved: Option<Solved>) -> Fix {
    match solved {
        Some(r) => {
            *last = r.xy;
            Fix {
                position_m: r.xy,
                failed: false,
            }
        }
        None => Fix {
            position_m: *last,
            failed: true,
        },
    }
}

/// Points per axis of the coarse grid of [`ml_grid`].
pub const ML_COARSE: usize = 64;
/// The coarse grid runs at steps 1..=ML_EARLY and every ML_EVERY-th step.
const ML_EARLY: usize = 3;
const ML_EVERY: usize = 10;
/// Refinement stops once both spacings are below this, m.
const ML_FINE_M: f64 = 2.0;

/// The amplitude log-likelihood of the samples at (x, y, z0);
/// `NEG_INFINITY` where it is not finite.
fn log_likelihood(model: &EmitterModel, samples: &[PreparedSample], xy: [f64; 2], z0: f64) -> f64 {
    let l: f64 = samples
        .iter()
        .map(|p| model.log_likelihood_one(p, [xy[0], xy[1], z0], None))
        .sum();
    if l.is_finite() {
        l
    } else {
        f64::NEG_INFINITY
    }
}

/// The prior box in (x, y) and its coarse spacing.
#[derive(Debug, Clone, Copy)]
struct GridBox {
    lo: [f64; 2],
    hi: [f64; 2],
    coarse: [f64; 2],
}

impl GridBox {
    fn clamp(&self, xy: [f64; 2]) -> [f64; 2] {
        [xy[0].clamp(self.lo[0], self.hi[0]), xy[1].clamp(self.lo[1], self.hi[1])]
    }
}

/// The best cell centre of the coarse grid, in parallel over rows.
fn coarse_search(model: &EmitterModel, samples: &[PreparedSample], b: &GridBox, z0: f64) -> ([f64; 2], f64) {
    (0..ML_COARSE)
        .into_par_iter()
        .map(|iy| {
            let y = b.lo[1] + (iy as f64 + 0.5) * b.coarse[1];
            (0..ML_COARSE)
                .map(|ix| {
                    let xy = [b.lo[0] + (ix as f64 + 0.5) * b.coarse[0], y];
                    (xy, log_likelihood(model, samples, xy, z0))
                })
                .fold(([0.0; 2], f64::NEG_INFINITY), |a, c| if c.1 > a.1 { c } else { a })
        })
        .reduce(|| ([0.0; 2], f64::NEG_INFINITY), |a, c| if c.1 > a.1 { c } else { a })
}

/// Pattern refinement: a 5 x 5 pattern at spacing h around the best point,
/// re-centred (at most 8 times) while the best is on its edge, then h
/// halved, until h < ML_FINE_M on both axes.
fn refine(
    model: &EmitterModel,
    samples: &[PreparedSample],
    b: &GridBox,
    z0: f64,
    start: [f64; 2],
    mut h: [f64; 2],
) -> ([f64; 2], f64) {
    let mut best = b.clamp(start);
    let mut best_ll = log_likelihood(model, samples, best, z0);
    loop {
        for _ in 0..8 {
            let centre = best;
            let mut edge = false;
            for iy in -2i32..=2 {
                for ix in -2i32..=2 {
                    if ix == 0 && iy == 0 {
                        continue;
                    }
                    let xy = b.clamp([centre[0] + f64::from(ix) * h[0], centre[1] + f64::from(iy) * h[1]]);
                    let l = log_likelihood(model, samples, xy, z0);
                    if l > best_ll {
                        best_ll = l;
                        best = xy;
                        edge = ix.abs() == 2 || iy.abs() == 2;
                    }
                }
            }
            if !edge {
                break;
            }
        }
        if h[0] < ML_FINE_M && h[1] < ML_FINE_M {
            return (best, best_ll);
        }
        h = [h[0] * 0.5, h[1] * 0.5];
    }
}

/// Maximum-likelihood grid search with the amplitude likelihood of all
/// data so far (module docs for the schedule).
pub fn ml_grid(s: &Scenario, data: &[Vec<Observation>]) -> Vec<Fix> {
    let mut model = EmitterModel::from_scenario(s);
    model.kind = LikelihoodKind::Amplitude;
    let z0 = known_z(s);
    let f = &s.filter;
    let lo = [f.prior_min_m[0], f.prior_min_m[1]];
    let hi = [f.prior_max_m[0], f.prior_max_m[1]];
    let b = GridBox {
        lo,
        hi,
        coarse: [(hi[0] - lo[0]) / ML_COARSE as f64, (hi[1] - lo[1]) / ML_COARSE as f64],
    };
    let mut samples: Vec<PreparedSample> = Vec::new();
    let mut last = box_centre(s);
    let mut have_fix = false;
    data.iter()
        .enumerate()
        .map(|(k, obs)| {
            samples.extend(obs.iter().map(|o| model.prepare(o)));
            let step = k + 1;
            let mut best = ([0.0; 2], f64::NEG_INFINITY);
            if have_fix {
                let h = [b.coarse[0] / 8.0, b.coarse[1] / 8.0];
                best = refine(&model, &samples, &b, z0, last, h);
            }
            if !have_fix || step <= ML_EARLY || step % ML_EVERY == 0 {
                let (c, _) = coarse_search(&model, &samples, &b, z0);
                let h = [b.coarse[0] / 2.0, b.coarse[1] / 2.0];
                let r = refine(&model, &samples, &b, z0, c, h);
                if r.1 > best.1 {
                    best = r;
                }
            }
            let solved = best.1.is_finite().then_some(Solved {
                xy: best.0,
                cost: -best.1,
                ok: true,
            });
            let fix = carry(&mut last, solved);
            have_fix |= !fix.failed;
            fix
        })
        .collect()
}

/// Baseline scores over several runs, as the twin summarises a filter's.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BaselineSummary {
    /// Eq. 9 over all steps, mean over runs, m.
    pub rmse_x_m: f64,
    pub rmse_y_m: f64,
    /// Eq. 9 over steps 51-100, mean over runs, m.
    pub rmse_x_m_last50: f64,
    pub rmse_y_m_last50: f64,
    /// RMS over runs of the last step's error, m.
    pub final_error_x_m: f64,
    pub final_error_y_m: f64,
    /// Failed steps, summed over runs.
    pub failures: u32,
}

/// The three baselines summarised over runs.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BaselinesSummary {
    pub runs: usize,
    pub rss_ls_snapshot: BaselineSummary,
    pub rss_ls_stacked: BaselineSummary,
    pub ml_grid: BaselineSummary,
}

/// Summarise per-run baselines (means of RMSEs, RMS of final errors).
pub fn summarise(runs: &[Baselines]) -> BaselinesSummary {
    let one = |pick: fn(&Baselines) -> &BaselineScore| {
        let n = runs.len().max(1) as f64;
        let mean = |f: fn(&BaselineScore) -> f64| runs.iter().map(|r| f(pick(r))).sum::<f64>() / n;
        let rms = |f: fn(&BaselineScore) -> f64| (runs.iter().map(|r| f(pick(r)).powi(2)).sum::<f64>() / n).sqrt();
        BaselineSummary {
            rmse_x_m: mean(|b| b.rmse_x_m),
            rmse_y_m: mean(|b| b.rmse_y_m),
            rmse_x_m_last50: mean(|b| b.rmse_x_m_last50),
            rmse_y_m_last50: mean(|b| b.rmse_y_m_last50),
            final_error_x_m: rms(|b| b.final_error_x_m),
            final_error_y_m: rms(|b| b.final_error_y_m),
            failures: runs.iter().map(|r| pick(r).failures).sum(),
        }
    };
    BaselinesSummary {
        runs: runs.len(),
        rss_ls_snapshot: one(|b| &b.rss_ls_snapshot),
        rss_ls_stacked: one(|b| &b.rss_ls_stacked),
        ml_grid: one(|b| &b.ml_grid),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use num_complex::Complex64;

    /// The scenario's samples without noise: `[k-1][i]`.
    fn noise_free(s: &Scenario) -> Vec<Vec<Observation>> {
        let truth = s.truth();
        (1..=s.steps)
            .map(|k| {
                let t = truth.time_of_step(k);
                (0..truth.receivers.len())
                    .map(|i| {
                        let (rx, r) = truth.received(i, t);
                        Observation {
                            receiver: truth.receivers[i].id.clone(),
                            seq: u64::from(k),
                            t_s: t,
                            rx,
                            value: r.complex(),
                            noise_sigma: None,
                        }
                    })
                    .collect()
            })
            .collect()
    }

    fn all_finite(fixes: &[Fix]) -> bool {
        fixes.iter().all(|f| f.position_m.iter().all(|x| x.is_finite()))
    }

    /// Without noise every baseline finds the truth: the ranges are exact,
    /// and the likelihood peaks at the truth up to its r^2 bias in ln a
    /// (the variance r a(G) moves with G), negligible at r = 1e-3.
    #[test]
    fn noise_free_data_give_the_truth() {
        let mut s = Scenario::paper();
        s.steps = 30;
        s.noise.relative_sigma = 1e-3;
        let data = noise_free(&s);
        let g = s.emitter.position_m;
        let b = run_all(&s, &data);
        for (name, sc, tol) in [
            ("snapshot", &b.rss_ls_snapshot, 0.5),
            ("stacked", &b.rss_ls_stacked, 0.5),
            ("ml_grid", &b.ml_grid, 3.0),
        ] {
            assert_eq!(sc.fixes.len(), 30);
            assert_eq!(sc.failures, 0, "{name}");
            for (k, f) in sc.fixes.iter().enumerate() {
                let e = [f.position_m[0] - g[0], f.position_m[1] - g[1]];
                assert!(
                    e[0].abs() < tol && e[1].abs() < tol,
                    "{name} step {}: error {e:?}",
                    k + 1
                );
            }
        }
    }

    /// The linearised solution alone is exact on exact ranges.
    #[test]
    fn linear_fix_is_exact_on_exact_ranges() {
        let s = Scenario::paper();
        let data = noise_free(&s);
        let l = linear_fix(&ranges(&s, &data[0]), 0.0).unwrap();
        let g = s.emitter.position_m;
        assert!((l[0] - g[0]).abs() < 1e-3 && (l[1] - g[1]).abs() < 1e-3, "{l:?}");
    }

    /// On the paper scenario with its noise, stacking all snapshots beats
    /// one snapshot at a time by a wide margin, and the ML grid (the right
    /// weights, no 1/|d| range bias) is not worse than stacked least squares.
    #[test]
    fn stacked_beats_snapshot_on_the_paper_scenario() {
        let s = Scenario::paper();
        let runs: Vec<Baselines> = (0..4)
            .map(|r| run_all(&s, &crate::eval::twin::simulate(&s, s.seed + r)))
            .collect();
        let m = summarise(&runs);
        let (snap, stack, ml) = (&m.rss_ls_snapshot, &m.rss_ls_stacked, &m.ml_grid);
        assert!(stack.rmse_x_m < 0.5 * snap.rmse_x_m, "{snap:?} vs {stack:?}");
        assert!(stack.rmse_y_m < 0.5 * snap.rmse_y_m, "{snap:?} vs {stack:?}");
        assert!(
            stack.rmse_y_m_last50 < 0.3 * snap.rmse_y_m_last50,
            "{snap:?} vs {stack:?}"
        );
        assert!(ml.rmse_y_m_last50 < 1.2 * stack.rmse_y_m_last50, "{ml:?} vs {stack:?}");
        // the bound is ~219 m / 1088 m at step 100: nothing beats it by much
        assert!(ml.final_error_y_m > 300.0 && ml.final_error_y_m < 5000.0, "{ml:?}");
        assert_eq!(snap.failures + stack.failures + ml.failures, 0);
    }

    /// All receivers at one point: (x, y) is not identified; the least
    /// squares report failures, nothing panics or returns NaN.
    #[test]
    fn receivers_at_one_point_do_not_panic() {
        let mut s = Scenario::paper();
        s.steps = 12;
        for r in &mut s.receivers {
            r.position_m = [0.0, 100000.0, 12000.0];
            r.velocity_mps = [0.0, 0.0, 0.0];
        }
        let data = crate::eval::twin::simulate(&s, 7);
        let b = run_all(&s, &data);
        for sc in [&b.rss_ls_snapshot, &b.rss_ls_stacked, &b.ml_grid] {
            assert!(all_finite(&sc.fixes));
            assert!(sc.rmse_x_m.is_finite() && sc.rmse_y_m.is_finite());
        }
        assert!(b.rss_ls_snapshot.failures > 0 && b.rss_ls_stacked.failures > 0, "{b:?}");
        // the ML answer lies on the ring of the right radius
        let f = b.ml_grid.fixes.last().unwrap().position_m;
        let d = ((f[0] - 0.0).powi(2) + (f[1] - 100000.0).powi(2) + 12000f64.powi(2)).sqrt();
        let g = s.emitter.position_m;
        let d_true = ((g[0]).powi(2) + (g[1] - 100000.0).powi(2) + 12000f64.powi(2)).sqrt();
        assert!((d - d_true).abs() < 0.05 * d_true, "{d} vs {d_true}");
    }

    /// Zero and NaN moduli, a step with no usable sample, one receiver only,
    /// and no data at all: no panic, no NaN.
    #[test]
    fn bad_samples_do_not_panic_or_nan() {
        let mut s = Scenario::paper();
        s.steps = 10;
        let mut data = crate::eval::twin::simulate(&s, 3);
        data[0][1].value = Complex64::new(0.0, 0.0);
        for o in &mut data[2] {
            o.value = Complex64::new(0.0, 0.0);
        }
        for o in &mut data[4] {
            o.value = Complex64::new(f64::NAN, 0.0);
        }
        data[6].truncate(1);
        let b = run_all(&s, &data);
        for sc in [&b.rss_ls_snapshot, &b.rss_ls_stacked, &b.ml_grid] {
            assert!(all_finite(&sc.fixes), "{:?}", sc.fixes);
            assert!(sc.rmse_x_m.is_finite() && sc.final_error_y_m.is_finite());
        }
        // steps 3 and 5 have no usable range: the snapshot carries over
        assert!(b.rss_ls_snapshot.fixes[2].failed && b.rss_ls_snapshot.fixes[4].failed);
        assert_eq!(
            b.rss_ls_snapshot.fixes[2].position_m,
            b.rss_ls_snapshot.fixes[1].position_m
        );
        // a NaN sample poisons the likelihood of all data so far: ML carries
        assert!(b.ml_grid.fixes[4..].iter().all(|f| f.failed));
        let empty = run_all(&s, &[]);
        assert_eq!(empty.ml_grid.fixes.len(), 0);
        assert_eq!(empty.rss_ls_stacked.rmse_x_m, 0.0);
    }

    #[test]
    fn serialises_scores_without_the_fixes() {
        let mut s = Scenario::paper();
        s.steps = 4;
        let b = run_all(&s, &crate::eval::twin::simulate(&s, 1));
        let v: serde_json::Value = serde_json::to_value(&b).unwrap();
        for name in ["rss_ls_snapshot", "rss_ls_stacked", "ml_grid"] {
            let o = v[name].as_object().unwrap();
            for f in [
                "rmse_x_m",
                "rmse_y_m",
                "rmse_x_m_last50",
                "rmse_y_m_last50",
                "final_error_x_m",
                "final_error_y_m",
                "failures",
            ] {
                assert!(o.contains_key(f), "{name}.{f}");
            }
            assert!(!o.contains_key("fixes"));
        }
        let m = summarise(&[b.clone(), b.clone()]);
        assert_eq!(m.runs, 2);
        approx::assert_relative_eq!(m.ml_grid.final_error_x_m, b.ml_grid.final_error_x_m.abs());
    }
}
