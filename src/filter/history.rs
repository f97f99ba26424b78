//! The data that `resample_move`'s MCMC moves must re-read, kept bounded.
//!
//! For a still emitter the target of a move is the posterior of all data so
//! far, so a move evaluates the log-likelihood of every past sample. To keep
//! the cost of a long-running daemon bounded, at most `history_window` raw
//! samples are kept; older ones are folded into a second-order Taylor
//! expansion of their summed log-likelihood around the cloud's mean theta0:
//!
//!   l_old(theta) ~ c + g.(theta - theta0) + 1/2 (theta - theta0)' H (theta - theta0)
//!
//! (sufficient statistics: 1 + 4 + 16 numbers whatever the number of
//! samples). A sample is folded only when the cloud's spread is below 2 % of
//! that sample's range to the receiver, where the third-order term is
//! negligible; a hard cap of 8 windows folds regardless. Models without
//! derivatives (the complex likelihood) drop the oldest samples instead.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::model::measurement::MeasurementModel;

/// State vector of the summary: x, y, z, ln|s|.
pub const SUMMARY_DIM: usize = 4;

/// A second-order expansion of a sum of log-likelihood terms.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TaylorSummary {
    pub theta0: [f64; SUMMARY_DIM],
    pub c: f64,
    pub g: [f64; SUMMARY_DIM],
    pub h: [[f64; SUMMARY_DIM]; SUMMARY_DIM],
    pub samples: u64,
}

impl TaylorSummary {
    pub fn eval(&self, theta: &[f64; SUMMARY_DIM]) -> f64 {
        let mut d = [0.0; SUMMARY_DIM];
        for k in 0..SUMMARY_DIM {
            d[k] = theta[k] - self.theta0[k];
        }
        let mut q = 0.0;
        for a in 0..SUMMARY_DIM {
            let row: f64 = (0..SUMMARY_DIM).map(|b| self.h[a][b] * d[b]).sum();
            q += d[a] * row;
        }
        self.c + (0..SUMMARY_DIM).map(|k| self.g[k] * d[k]).sum::<f64>() + 0.5 * q
    }
}

/// Raw samples of completed ticks, the open tick's samples, and the
/// summary of folded ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(bound(serialize = "P: Serialize", deserialize = "P: serde::de::DeserializeOwned"))]
pub struct History<P> {
    pub raw: VecDeque<P>,
    pub pending: Vec<P>,
    pub summary: Option<TaylorSummary>,
    pub dropped: u64,
    /// Samples that left the raw window but are kept for the phase stages'
    /// chains (at most their `window`; oldest first).
    #[serde(default)]
    pub phase_only: VecDeque<P>,
}

impl<P> Default for History<P> {
    fn default() -> Self {
        Self {
            raw: VecDeque::new(),
            pending: Vec::new(),
            summary: None,
            dropped: 0,
            phase_only: VecDeque::new(),
        }
    }
}

impl<P: Copy> History<P> {
    pub fn push_pending(&mut self, p: P) {
        self.pending.push(p);
    }

    pub fn drop_pending(&mut self) {
        self.pending.clear();
    }

    pub fn commit_pending(&mut self) {
        self.raw.extend(self.pending.drain(..));
    }

    pub fn raw_len(&self) -> usize {
        self.raw.len()
    }

    /// The log-likelihood of the completed ticks (`past[i]`) and of the
    /// open tick (`cur[i]`) at each of a block of points given as columns,
    /// through the model's vectorised
    /// [`MeasurementModel::add_log_likelihood`] (one pass per sample over
    /// the block). With `track = Some((velocity columns, t_now))` the
    /// emitter moves at point i's constant velocity: a sample of time t_j
    /// sees it at pos_i - v_i (t_now - t_j).
    pub fn log_likelihood_columns<L: MeasurementModel<Prepared = P>>(
        &self,
        model: &L,
        pos: [&[f64]; 3],
        log_amp: Option<&[f64]>,
        track: Option<([&[f64]; 3], f64)>,
        past: &mut [f64],
        cur: &mut [f64],
    ) {
        let n = past.len();
        past.iter_mut().for_each(|v| *v = 0.0);
        cur.iter_mut().for_each(|v| *v = 0.0);
        // positions along the tracks at a sample's time (moving only)
        let mut shifted: [Vec<f64>; 3] = match track {
            Some(_) => std::array::from_fn(|_| vec![0.0; n]),
            None => Default::default(),
        };
        let mut add = |s: &P, out: &mut [f64]| match track {
            None => {
                crate::filter::kernel::likelihood::add_log_likelihood(model, s, pos[0], pos[1], pos[2], log_amp, out)
            }
            Some((v, t_now)) => {
                let back = t_now - model.sample_time(s);
                for a in 0..3 {
                    for ((d, &p), &w) in shifted[a].iter_mut().zip(pos[a]).zip(v[a]) {
                        *d = p - w * back;
                    }
                }
                crate::filter::kernel::likelihood::add_log_likelihood(
                    model,
                    s,
                    &shifted[0],
                    &shifted[1],
                    &shifted[2],
                    log_amp,
                    out,
                );
            }
        };
        for s in &self.raw {
            add(s, past);
        }
        if let Some(sum) = &self.summary {
            for i in 0..n {
                let mut t = [0.0; SUMMARY_DIM];
                t[0] = pos[0][i];
                t[1] = pos[1][i];
                t[2] = pos[2][i];
                t[3] = log_amp.map_or(0.0, |l| l[i]);
                past[i] += sum.eval(&t);
            }
        }
        for s in &self.pending {
            add(s, cur);
        }
    }

    /// Keep at most `window` raw samples, dropping the oldest (models whose
    /// state moves: the moves then target the posterior of the window).
    pub fn drop_beyond(&mut self, window: usize, phase_keep: usize) -> usize {
        let mut n = 0;
        while self.raw.len() > window {
            if let Some(s) = self.raw.pop_front() {
                self.keep_for_phase(s, phase_keep);
            }
            self.dropped += 1;
            n += 1;
        }
        n
    }

    /// Keep a sample that left the raw window for the phase chains, at most
    /// `cap` of them (0: none).
    fn keep_for_phase(&mut self, s: P, cap: usize) {
        if cap == 0 {
            return;
        }
        self.phase_only.push_back(s);
        while self.phase_only.len() > cap {
            self.phase_only.pop_front();
        }
    }

    /// Fold raw samples beyond `window` into the summary around `theta0`
    /// when the cloud (rms spread `spread_m`) is concentrated; models without
    /// an expansion drop their oldest samples past 8 windows. Returns the
    /// number of samples folded or dropped.
    pub fn fold<L>(&mut self, model: &L, window: usize, theta0: &[f64], spread_m: f64, phase_keep: usize) -> usize
    where
        L: MeasurementModel<Prepared = P>,
    {
        let amplitude_is_state = theta0.len() > 3;
        let mut t0 = [0.0; SUMMARY_DIM];
        t0[..3].copy_from_slice(&theta0[..3]);
        if amplitude_is_state {
            t0[3] = theta0[3];
        }
        let hard_cap = window.saturating_mul(8);
        let mut n = 0;
        while self.raw.len() > window {
            let s = *self.raw.front().expect("non-empty");
            let concentrated = match model.receiver_position(&s) {
                Some(rp) => {
                    spread_m
                        < 0.02
                            * crate::model::propagation::norm(crate::model::propagation::sub([t0[0], t0[1], t0[2]], rp))
                }
                None => false,
            };
            if !concentrated && self.raw.len() <= hard_cap {
                break;
            }
            let summary = self.summary.get_or_insert_with(|| TaylorSummary {
                theta0: t0,
                ..Default::default()
            });
            match model.taylor(&s, &summary.theta0, amplitude_is_state) {
                Some((c, g, h)) => {
                    summary.c += c;
                    for a in 0..SUMMARY_DIM {
                        summary.g[a] += g[a];
                        for b in 0..SUMMARY_DIM {
                            summary.h[a][b] += h[a][b];
                        }
                    }
                    summary.samples += 1;
                }
                None => self.dropped += 1,
            }
            self.raw.pop_front();
            self.keep_for_phase(s, phase_keep);
            n += 1;
        }
        n
    }
}
