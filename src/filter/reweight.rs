//! The methods that weight and resample without moves: `paper`, `sir`
//! and `liu_west` (its kernel-shrinkage jitter). `resample_move` uses the
//! same resampling step between its tempering stages.

use super::*;

impl<M, L, R> Filter<M, L, R>
where
    M: MotionModel + Clone,
    L: MeasurementModel,
    L::Prepared: Serialize,
    R: RngCore + Clone,
{
    /// `paper`, `sir` and `liu_west`: w_k = w_{k-1} p(d | m).
    pub(in crate::filter) fn end_tick_reweight(&mut self, method: Method) -> (f64, f64, bool) {
        use crate::filter::kernel::{add_pending, exp_shifted2, rescale};
        let p = &mut self.state.particles;
        let n = p.len();
        let par = n >= PAR_MIN;
        // logw += pending (pending cleared), then unnormalised weights: two
        // passes; the third (normalising logw) only when no resampling
        // follows, since resampling resets the weights anyway.
        let (logw, pending) = (&mut p.logw, &mut self.state.pending);
        let maxes: Vec<f64> = if par {
            logw.par_chunks_mut(CHUNK)
                .zip(pending.par_chunks_mut(CHUNK))
                .map(|(l, q)| add_pending(l, q))
                .collect()
        } else {
            logw.chunks_mut(CHUNK)
                .zip(pending.chunks_mut(CHUNK))
                .map(|(l, q)| add_pending(l, q))
                .collect()
        };
        let max = maxes.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if !max.is_finite() {
            // the data ruled out every particle that still had weight:
            // restart the weights on the same cloud rather than keep -inf
            let uniform = -(n as f64).ln();
            logw.iter_mut().for_each(|l| *l = uniform);
            self.weights_valid = false;
            return (0.0, f64::NEG_INFINITY, false);
        }
        self.weights.resize(n, 0.0);
        let w = &mut self.weights;
        let sums: Vec<(f64, f64)> = if par {
            logw.par_chunks(CHUNK)
                .zip(w.par_chunks_mut(CHUNK))
                .map(|(l, w)| exp_shifted2(l, w, max))
                .collect()
        } else {
            logw.chunks(CHUNK)
                .zip(w.chunks_mut(CHUNK))
                .map(|(l, w)| exp_shifted2(l, w, max))
                .collect()
        };
        let sum: f64 = sums.iter().map(|s| s.0).sum();
        let sum2: f64 = sums.iter().map(|s| s.1).sum();
        let log_evidence = max + sum.ln();
        let ess = sum * sum / sum2;
        let must = match method {
            Method::Paper => true,
            _ => ess < self.config.ess_threshold * n as f64,
        };
        let scale = 1.0 / sum;
        if must {
            // systematic resampling takes unnormalised weights; the others
            // want them normalised
            if self.config.resampling != Resampling::Systematic {
                if par {
                    w.par_chunks_mut(CHUNK)
                        .for_each(|c| c.iter_mut().for_each(|x| *x *= scale));
                } else {
                    w.iter_mut().for_each(|x| *x *= scale);
                }
            }
            self.resample();
            if method == Method::LiuWest {
                self.liu_west_jitter();
            }
        } else {
            if par {
                logw.par_chunks_mut(CHUNK)
                    .zip(w.par_chunks_mut(CHUNK))
                    .for_each(|(l, w)| {
                        rescale(l, w, log_evidence, scale);
                    });
            } else {
                logw.chunks_mut(CHUNK).zip(w.chunks_mut(CHUNK)).for_each(|(l, w)| {
                    rescale(l, w, log_evidence, scale);
                });
            }
            self.weights_valid = true;
        }
        (ess, log_evidence, must)
    }

    /// Resample the cloud from `self.weights` (already normalised).
    pub(in crate::filter) fn resample(&mut self) {
        let n = self.config.particles;
        resample::resample(
            self.config.resampling,
            &self.weights,
            n,
            &mut self.state.rng,
            &mut self.ancestors,
        );
        let uniform = self.uniform_columns();
        self.state
            .particles
            .gather(&self.ancestors, &mut self.scratch, &uniform);
        if let Some(running) = &mut self.phase_running {
            if self.ancestors.iter().all(|&a| (a as usize) < running.len()) {
                running.gather(&self.ancestors);
            } else {
                self.phase_running = None;
            }
        }
        // uniform after resampling
        particles::fill_column(&mut self.weights, n, 1.0 / n as f64);
        self.weights_valid = true;
        if !self.state.ll_past.is_empty() {
            for col in [&mut self.state.ll_past, &mut self.state.pending] {
                self.scratch.resize(n, 0.0);
                for (s, &a) in self.scratch.iter_mut().zip(&self.ancestors) {
                    *s = col[a as usize];
                }
                std::mem::swap(col, &mut self.scratch);
            }
        }
        self.state.counters.resamples += 1;
    }

    /// The state columns whose value every particle shares, now and after
    /// any tick: a zero-width prior that neither the motion's noise nor (for
    /// a position) a spread velocity moves. MCMC moves and Liu-West touch
    /// only the columns with prior width, and a restart draws from the prior.
    pub(in crate::filter) fn uniform_columns(&self) -> Vec<bool> {
        let b = self.config.prior.bounds();
        let fixed = |c: usize| b[c].1 <= b[c].0;
        let has_vel = self.state.particles.vel.is_some();
        let motion_cols = if has_vel { 6 } else { 3 };
        (0..b.len())
            .map(|c| {
                if c >= motion_cols {
                    return fixed(c); // ln|s|: no motion
                }
                let axis = c % 3;
                let velocity_fixed = c >= 3 || !has_vel || fixed(3 + axis);
                fixed(c) && velocity_fixed && !self.motion.adds_noise(axis)
            })
            .collect()
    }

    /// Liu-West shrinkage: theta <- a theta + (1 - a) mean + h N(0, cov),
    /// a = (3 delta - 1) / (2 delta), h^2 = 1 - a^2, delta = 0.98. Mean and
    /// covariance of the cloud are kept; only the active columns move.
    pub(in crate::filter) fn liu_west_jitter(&mut self) {
        let delta: f64 = 0.98;
        let a = (3.0 * delta - 1.0) / (2.0 * delta);
        let h = (1.0 - a * a).sqrt();
        let (mean, chol, active) = self.cloud_gaussian();
        let n = self.state.particles.len();
        let mut rngs = chunk_rngs(&mut self.state.rng, n);
        let k = active.len();
        let mut z = vec![0.0; k];
        let mut cols = self.state.particles.columns_mut();
        for i in 0..n {
            let rng = &mut rngs[i / CHUNK];
            for v in z.iter_mut() {
                *v = StandardNormal.sample(rng);
            }
            for (r, &c) in active.iter().enumerate() {
                let noise: f64 = (0..=r).map(|s| chol[r][s] * z[s]).sum();
                let x = &mut cols[c][i];
                *x = a * *x + (1.0 - a) * mean[r] + h * noise;
            }
        }
    }

    /// Mean and Cholesky factor of the (uniformly weighted) cloud over its
    /// active columns (those whose prior has width), and those columns.
    pub(in crate::filter) fn cloud_gaussian(&self) -> (Vec<f64>, Vec<Vec<f64>>, Vec<usize>) {
        let bounds = self.config.prior.bounds();
        let active: Vec<usize> = bounds
            .iter()
            .enumerate()
            .filter(|(_, (l, h))| h > l)
            .map(|(i, _)| i)
            .collect();
        let cols = self.state.particles.columns();
        let n = self.state.particles.len() as f64;
        let k = active.len();
        let mean: Vec<f64> = active.iter().map(|&c| cols[c].iter().sum::<f64>() / n).collect();
        let mut cov = vec![vec![0.0; k]; k];
        for r in 0..k {
            for s in 0..=r {
                let v = cols[active[r]]
                    .iter()
                    .zip(cols[active[s]].iter())
                    .map(|(x, y)| (x - mean[r]) * (y - mean[s]))
                    .sum::<f64>()
                    / (n - 1.0).max(1.0);
                cov[r][s] = v;
                cov[s][r] = v;
            }
        }
        (mean, cholesky_jittered(&cov, &bounds, &active), active)
    }
}
