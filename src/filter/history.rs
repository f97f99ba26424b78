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

use crate::model::measurement::{MeasurementModel, Taylor};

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
        let Some((v, t_now)) = track else {
            self.past_columns(model, pos, log_amp, past);
            self.pending_columns(model, pos, log_amp, cur);
            return;
        };
        let n = past.len();
        past.iter_mut().for_each(|v| *v = 0.0);
        cur.iter_mut().for_each(|v| *v = 0.0);
        // positions along the tracks at a sample's time
        let mut shifted: [Vec<f64>; 3] = std::array::from_fn(|_| vec![0.0; n]);
        let mut add = |s: &P, out: &mut [f64]| {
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
        };
        for s in &self.raw {
            add(s, past);
        }
        if let Some(sum) = &self.summary {
            sum.add_columns(pos, log_amp, past);
        }
        for s in &self.pending {
            add(s, cur);
        }
    }

    /// The completed ticks' log-likelihood (`past[i]`) alone at a block of
    /// points of a still emitter: [`History::log_likelihood_columns`]'s
    /// `past` without the open tick.
    pub fn past_columns<L: MeasurementModel<Prepared = P>>(
        &self,
        model: &L,
        pos: [&[f64]; 3],
        log_amp: Option<&[f64]>,
        past: &mut [f64],
    ) {
        past.iter_mut().for_each(|v| *v = 0.0);
        for s in &self.raw {
            crate::filter::kernel::likelihood::add_log_likelihood(model, s, pos[0], pos[1], pos[2], log_amp, past);
        }
        if let Some(sum) = &self.summary {
            sum.add_columns(pos, log_amp, past);
        }
    }

    /// The open tick's log-likelihood (`cur[i]`) alone at a block of points
    /// of a still emitter: [`History::log_likelihood_columns`]'s `cur`
    /// without the completed ticks.
    pub fn pending_columns<L: MeasurementModel<Prepared = P>>(
        &self,
        model: &L,
        pos: [&[f64]; 3],
        log_amp: Option<&[f64]>,
        cur: &mut [f64],
    ) {
        cur.iter_mut().for_each(|v| *v = 0.0);
        for s in &self.pending {
            crate::filter::kernel::likelihood::add_log_likelihood(model, s, pos[0], pos[1], pos[2], log_amp, cur);
        }
    }

    /// The second-order expansion of the completed ticks' log-likelihood
    /// at `theta0`: the summary of the folded samples plus each raw sample
    /// expanded at `theta0`. `None` when the model has no expansion of one
    /// of them.
    pub fn expansion<L>(
        &self,
        model: &L,
        theta0: &[f64; SUMMARY_DIM],
        amplitude_is_state: bool,
    ) -> Option<TaylorSummary>
    where
        L: MeasurementModel<Prepared = P>,
    {
        let mut out = self.summary.clone().unwrap_or_else(|| TaylorSummary {
            theta0: *theta0,
            ..Default::default()
        });
        for s in &self.raw {
            out.add(theta0, &model.taylor(s, theta0, amplitude_is_state)?);
        }
        Some(out)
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

    /// Fold raw samples beyond `window` into the summary, oldest first, when
    /// the cloud (rms spread `spread_m` around its mean `theta0`) is
    /// concentrated, or regardless beyond 8 windows; models without an
    /// expansion drop their oldest samples past 8 windows instead. Each
    /// sample is expanded at `theta0`, the cloud's mean at its fold, and
    /// added to the summary re-centred exactly on the summary's own point.
    /// Returns the number of samples folded or dropped.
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
            match model.taylor(&s, &t0, amplitude_is_state) {
                Some(t) => summary.add(&t0, &t),
                None => self.dropped += 1,
            }
            self.raw.pop_front();
            self.keep_for_phase(s, phase_keep);
            n += 1;
        }
        n
    }
}

impl TaylorSummary {
    /// `out[i] += self.eval(theta_i)` over columns of points (x, y, z and,
    /// when the amplitude is a state, ln|s|), in one vectorised pass.
    pub fn add_columns(&self, pos: [&[f64]; 3], log_amp: Option<&[f64]>, out: &mut [f64]) {
        crate::filter::kernel::add_quadratic(
            &self.theta0,
            self.c,
            &self.g,
            &self.h,
            pos[0],
            pos[1],
            pos[2],
            log_amp,
            out,
        );
    }

    /// The terms added since `before` (a summary with the same point): a
    /// summary of its own.
    pub fn since(&self, before: Option<&TaylorSummary>) -> TaylorSummary {
        let mut d = self.clone();
        if let Some(b) = before {
            d.c -= b.c;
            for a in 0..SUMMARY_DIM {
                d.g[a] -= b.g[a];
                for k in 0..SUMMARY_DIM {
                    d.h[a][k] -= b.h[a][k];
                }
            }
            d.samples -= b.samples.min(d.samples);
        }
        d
    }

    /// Add one term expanded at `at`: (c, g, H) of
    /// c + g.(theta - at) + 1/2 (theta - at)' H (theta - at), rewritten
    /// exactly around the summary's point: with d = at - theta0,
    /// c - g.d + 1/2 d'Hd, g - Hd, H.
    pub fn add(&mut self, at: &[f64; SUMMARY_DIM], (c, g, h): &Taylor) {
        let mut d = [0.0; SUMMARY_DIM];
        for k in 0..SUMMARY_DIM {
            d[k] = at[k] - self.theta0[k];
        }
        let mut hd = [0.0; SUMMARY_DIM];
        for a in 0..SUMMARY_DIM {
            hd[a] = (0..SUMMARY_DIM).map(|b| h[a][b] * d[b]).sum();
        }
        let gd: f64 = (0..SUMMARY_DIM).map(|k| g[k] * d[k]).sum();
        let dhd: f64 = (0..SUMMARY_DIM).map(|k| d[k] * hd[k]).sum();
        self.c += c - gd + 0.5 * dhd;
        for a in 0..SUMMARY_DIM {
            self.g[a] += g[a] - hd[a];
            for b in 0..SUMMARY_DIM {
                self.h[a][b] += h[a][b];
            }
        }
        self.samples += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::kernel::likelihood::add_log_likelihood;
    use crate::model::measurement::{EmitterModel, PreparedSample};
    use crate::model::scenario::{LikelihoodKind, Scenario};
    use crate::model::simulate::SimulatedReceiver;

    /// The paper's model and `ticks` ticks of its four receivers' noisy
    /// samples, prepared, in receiver order within each tick.
    fn paper_samples(ticks: u32) -> (Scenario, EmitterModel, Vec<PreparedSample>) {
        let s = Scenario::paper();
        let m = EmitterModel::from_scenario(&s);
        let mut rx: Vec<SimulatedReceiver> = (0..4).map(|i| SimulatedReceiver::new(&s, i, 1)).collect();
        let mut out = Vec::new();
        for k in 1..=ticks {
            for r in &mut rx {
                out.push(m.prepare(&r.sample(k)));
            }
        }
        (s, m, out)
    }

    /// Every sample is 100 km or more from the emitter: a cloud of 100 m
    /// rms is concentrated (below 2 % of every range), one of 1e9 m is not.
    const TIGHT_M: f64 = 100.0;
    const WIDE_M: f64 = 1e9;

    fn theta0(s: &Scenario, amplitude_state: bool) -> Vec<f64> {
        let g = s.emitter.position_m;
        let mut t = vec![g[0], g[1], g[2]];
        if amplitude_state {
            t.push(s.emitter.amplitude.ln());
        }
        t
    }

    /// The summary built by hand: the Taylor terms of `folded` at `t0`,
    /// added in order.
    fn summary_of(m: &EmitterModel, folded: &[PreparedSample], t0: [f64; SUMMARY_DIM], state: bool) -> TaylorSummary {
        let mut sum = TaylorSummary {
            theta0: t0,
            ..Default::default()
        };
        for p in folded {
            let (c, g, h) = m.taylor(p, &t0, state).unwrap();
            sum.c += c;
            for a in 0..SUMMARY_DIM {
                sum.g[a] += g[a];
                for b in 0..SUMMARY_DIM {
                    sum.h[a][b] += h[a][b];
                }
            }
            sum.samples += 1;
        }
        sum
    }

    fn four(t: &[f64]) -> [f64; SUMMARY_DIM] {
        let mut out = [0.0; SUMMARY_DIM];
        out[..t.len()].copy_from_slice(t);
        out
    }

    #[test]
    fn raw_samples_are_kept_up_to_the_window_and_the_oldest_folded_in_order() {
        let (s, m, data) = paper_samples(10);
        for state in [false, true] {
            let t0 = theta0(&s, state);
            let window = 16;
            let mut h = History::default();
            let mut folded = 0;
            for (k, tick) in data.chunks(4).enumerate() {
                for p in tick {
                    h.push_pending(*p);
                }
                h.commit_pending();
                folded += h.fold(&m, window, &t0, TIGHT_M, 0);
                let total = 4 * (k + 1);
                // up to the window nothing is folded; beyond it the oldest are
                let kept = total.min(window);
                assert_eq!(h.raw_len(), kept, "tick {}", k + 1);
                assert_eq!(folded, total - kept);
                assert!(
                    h.raw.iter().eq(data[total - kept..total].iter()),
                    "the newest samples, in order"
                );
                match &h.summary {
                    None => assert_eq!(folded, 0),
                    // the oldest samples, folded one by one in arrival order
                    Some(sum) => assert_eq!(*sum, summary_of(&m, &data[..folded], four(&t0), state)),
                }
            }
            assert_eq!(folded, 40 - window);
            assert_eq!(h.dropped, 0);
            // a later fold expands its samples at the cloud's new mean and
            // adds them re-centred on the summary's point: the summary is
            // the old one plus the new terms, each exact around its own point
            let (_, _, more) = paper_samples(12);
            for p in &more[40..] {
                h.push_pending(*p);
            }
            h.commit_pending();
            let before = h.summary.clone().unwrap();
            let moved: Vec<f64> = t0.iter().map(|v| v + 50.0).collect();
            assert_eq!(h.fold(&m, window, &moved, TIGHT_M, 0), 8);
            let sum = h.summary.as_ref().unwrap();
            assert_eq!(sum.theta0, four(&t0), "the summary keeps its point");
            assert_eq!(sum.samples, (48 - window) as u64);
            let new_terms = summary_of(&m, &more[40 - window..48 - window], four(&moved), state);
            for probe in [
                four(&t0),
                four(&moved),
                four(&moved.iter().map(|v| v + 30.0).collect::<Vec<_>>()),
            ] {
                let want = before.eval(&probe) + new_terms.eval(&probe);
                let got = sum.eval(&probe);
                assert!((got - want).abs() <= 1e-9 * want.abs().max(1.0), "{got} vs {want}");
            }
        }
    }

    #[test]
    fn a_summary_over_columns_is_its_value_at_each_point() {
        let (s, m, data) = paper_samples(10);
        for state in [false, true] {
            let t0 = four(&theta0(&s, state));
            let sum = summary_of(&m, &data, t0, state);
            let pts = points(
                &s,
                &[[0.0; 3], [150.0, -80.0, 3.0], [-2000.0, 900.0, -10.0], [5e4, 1e4, 0.0]],
            );
            let la = state.then(|| &pts[3][..]);
            let mut out = vec![1.5; pts[0].len()];
            sum.add_columns([&pts[0], &pts[1], &pts[2]], la, &mut out);
            for i in 0..out.len() {
                let theta = [pts[0][i], pts[1][i], pts[2][i], la.map_or(0.0, |l| l[i])];
                let want = 1.5 + sum.eval(&theta);
                assert!(
                    (out[i] - want).abs() <= 1e-9 * want.abs().max(1.0),
                    "{} vs {want}",
                    out[i]
                );
            }
            // the terms added since an earlier summary are a summary of their own
            let early = summary_of(&m, &data[..12], t0, state);
            let added = sum.since(Some(&early));
            assert_eq!(added.samples, (data.len() - 12) as u64);
            let probe = [pts[0][2], pts[1][2], pts[2][2], la.map_or(0.0, |l| l[2])];
            let want = sum.eval(&probe) - early.eval(&probe);
            assert!((added.eval(&probe) - want).abs() <= 1e-9 * want.abs().max(1.0));
        }
    }

    #[test]
    fn a_spread_cloud_folds_only_past_eight_windows() {
        let (s, m, data) = paper_samples(20);
        let t0 = theta0(&s, false);
        let window = 8;
        let mut h = History::default();
        for (k, tick) in data.chunks(4).enumerate() {
            for p in tick {
                h.push_pending(*p);
            }
            h.commit_pending();
            let n = h.fold(&m, window, &t0, WIDE_M, 0);
            let total = 4 * (k + 1);
            // not concentrated: raw samples pile up to the hard cap of 8 windows
            assert_eq!(h.raw_len(), total.min(8 * window), "tick {}", k + 1);
            assert_eq!(n, if total > 8 * window { 4 } else { 0 });
        }
        let sum = h.summary.as_ref().unwrap();
        assert_eq!(*sum, summary_of(&m, &data[..80 - 64], four(&t0), false));
        // once the cloud is concentrated, the history goes down to the window
        assert_eq!(h.fold(&m, window, &t0, TIGHT_M, 0), 64 - window);
        assert!(h.raw.iter().eq(data[80 - window..].iter()));
    }

    #[test]
    fn drop_pending_forgets_the_open_tick_and_commit_keeps_its_order() {
        let (_, _, data) = paper_samples(3);
        let mut h = History::default();
        for p in &data[..4] {
            h.push_pending(*p);
        }
        h.commit_pending();
        assert_eq!(h.raw_len(), 4);
        assert!(h.pending.is_empty());
        // an open tick that is given up leaves no trace
        for p in &data[4..8] {
            h.push_pending(*p);
        }
        assert_eq!(h.pending.len(), 4);
        h.drop_pending();
        assert!(h.pending.is_empty());
        assert!(h.raw.iter().eq(data[..4].iter()));
        // the next tick commits after the first, in its arrival order
        for p in data[8..12].iter().rev() {
            h.push_pending(*p);
        }
        h.commit_pending();
        let expect: Vec<PreparedSample> = data[..4].iter().chain(data[8..12].iter().rev()).copied().collect();
        assert!(h.raw.iter().eq(expect.iter()));
        assert_eq!((h.dropped, h.summary.is_none()), (0, true));
    }

    #[test]
    fn drop_beyond_keeps_the_newest_and_the_phase_chains_a_bounded_tail() {
        let (_, _, data) = paper_samples(10);
        let mut h = History::default();
        for p in &data {
            h.push_pending(*p);
        }
        h.commit_pending();
        assert_eq!(h.drop_beyond(12, 5), 28);
        assert!(h.raw.iter().eq(data[28..].iter()));
        assert_eq!(h.dropped, 28);
        // the phase stages keep the most recent of the dropped, oldest first
        assert!(h.phase_only.iter().eq(data[23..28].iter()));
        assert_eq!(h.drop_beyond(12, 5), 0);
        assert!(h.summary.is_none());
    }

    #[test]
    fn a_model_without_an_expansion_drops_instead_of_folding() {
        let (s, mut m, data) = paper_samples(10);
        m.kind = LikelihoodKind::Complex;
        let t0 = theta0(&s, false);
        let mut h = History::default();
        for p in &data {
            h.push_pending(*p);
        }
        h.commit_pending();
        assert_eq!(h.fold(&m, 16, &t0, TIGHT_M, 3), 24);
        assert_eq!(h.raw_len(), 16);
        assert_eq!(h.dropped, 24);
        assert_eq!(h.phase_only.len(), 3);
        // nothing was summarised: the summary adds nothing anywhere
        let sum = h.summary.as_ref().unwrap();
        assert_eq!(sum.samples, 0);
        assert_eq!(sum.eval(&[1.0, 2.0, 3.0, 4.0]), 0.0);
    }

    /// Points around the emitter as columns (x, y, z, ln|s|).
    fn points(s: &Scenario, offsets_m: &[[f64; 3]]) -> [Vec<f64>; 4] {
        let g = s.emitter.position_m;
        let col = |a: usize| offsets_m.iter().map(|o| g[a] + o[a]).collect::<Vec<f64>>();
        let amp = (0..offsets_m.len())
            .map(|i| s.emitter.amplitude.ln() + 0.01 * i as f64 - 0.02)
            .collect();
        [col(0), col(1), col(2), amp]
    }

    /// Each point's log-likelihood summed over `samples` with
    /// `log_likelihood_one` (positions moved back along the track when
    /// `track` is set), and the sum of the terms' magnitudes.
    fn direct(
        m: &EmitterModel,
        samples: &[PreparedSample],
        pts: &[Vec<f64>; 4],
        state: bool,
        track: Option<([&[f64]; 3], f64)>,
    ) -> (Vec<f64>, Vec<f64>) {
        let n = pts[0].len();
        let mut sum = vec![0.0; n];
        let mut mag = vec![0.0; n];
        for p in samples {
            for i in 0..n {
                let mut pos = [pts[0][i], pts[1][i], pts[2][i]];
                if let Some((v, t_now)) = track {
                    for a in 0..3 {
                        pos[a] -= v[a][i] * (t_now - p.t_s);
                    }
                }
                let l = m.log_likelihood_one(p, pos, state.then_some(pts[3][i]));
                sum[i] += l;
                mag[i] += l.abs();
            }
        }
        (sum, mag)
    }

    /// The history's log-likelihood: the raw samples summed through the
    /// vectorised kernel (each sample to 1e-9 of `log_likelihood_one`, the
    /// kernel's accuracy; with the amplitude as a state, the kernel is the
    /// scalar form and the sums are exact), plus the summary exactly, and
    /// the open tick apart; a moving emitter seen at each sample's time.
    #[test]
    fn the_history_log_likelihood_is_the_raw_sum_plus_the_summary() {
        let (s, m, data) = paper_samples(12);
        let offsets = [
            [0.0, 0.0, 0.0],
            [350.0, -120.0, 0.0],
            [-2000.0, 1500.0, 10.0],
            [8000.0, -6000.0, 0.0],
            [-30000.0, 20000.0, 0.0],
        ];
        let pts = points(&s, &offsets);
        let n = offsets.len();
        for state in [false, true] {
            let t0 = theta0(&s, state);
            let mut h = History::default();
            for p in &data[..40] {
                h.push_pending(*p);
            }
            h.commit_pending();
            assert_eq!(h.fold(&m, 24, &t0, TIGHT_M, 0), 16);
            for p in &data[40..] {
                h.push_pending(*p);
            }
            let log_amp = state.then_some(&pts[3][..]);
            for track in [None, Some(([&[1.5; 5][..], &[-2.0; 5][..], &[0.0; 5][..]], 12.0))] {
                let (mut past, mut cur) = (vec![7.0; n], vec![7.0; n]);
                h.log_likelihood_columns(&m, [&pts[0], &pts[1], &pts[2]], log_amp, track, &mut past, &mut cur);
                let (raw, raw_mag) = direct(&m, &data[16..40], &pts, state, track);
                let (open, open_mag) = direct(&m, &data[40..], &pts, state, track);
                let sum = h.summary.as_ref().unwrap();
                for i in 0..n {
                    let t = [pts[0][i], pts[1][i], pts[2][i], if state { pts[3][i] } else { 0.0 }];
                    // the summary is evaluated in a vectorised pass: to
                    // rounding of the terms' magnitudes
                    let q = sum.eval(&t);
                    let want = raw[i] + q;
                    assert!(
                        (past[i] - want).abs() <= 1e-9 * (raw_mag[i] + q.abs()),
                        "point {i}: {} vs {want}",
                        past[i]
                    );
                    if state {
                        assert_eq!(cur[i], open[i], "point {i}");
                    } else {
                        assert!((cur[i] - open[i]).abs() <= 1e-9 * open_mag[i], "point {i}");
                    }
                }
                // and exactly the kernel's sum, sample by sample in order
                if !state && track.is_none() {
                    let mut want = vec![0.0; n];
                    for p in &h.raw {
                        add_log_likelihood(&m, p, &pts[0], &pts[1], &pts[2], None, &mut want);
                    }
                    for i in 0..n {
                        want[i] += sum.eval(&[pts[0][i], pts[1][i], pts[2][i], 0.0]);
                    }
                    assert_eq!(past, want);
                }
            }
        }
    }

    /// The summary against the samples it replaced: at the expansion point
    /// their summed log-likelihood (to rounding), and near it their sum to
    /// within the third-order remainder. A sample's log-likelihood depends
    /// on theta through u = ln(k |s|) - ln d alone, and in u its third
    /// derivative is q (4q - 1) / r^2 (q = |d| e^-u, `amplitude_ll_in_u`),
    /// so an offset that moves u by at most du costs at most
    /// q (4q + 1) / r^2 du^3 / 6 per sample (4q + 1 and du + 10 % cover the
    /// change of q along the offset; the curvature of u itself in the
    /// position, 1 / d^2, is in the Hessian, its third order 2 |l'| / d^3 is
    /// far smaller): the bound below, doubled. And the summary's error is
    /// ten times and more below a first-order expansion's, so the quadratic
    /// term is tested too (a wrong Hessian fails).
    #[test]
    fn the_summary_is_the_second_order_expansion_of_the_folded_samples() {
        let (s, m, data) = paper_samples(24);
        let r = m.amplitude_moments.rel_sd;
        for state in [false, true] {
            let t0 = theta0(&s, state);
            let mut h = History::default();
            for p in &data {
                h.push_pending(*p);
            }
            h.commit_pending();
            assert_eq!(h.fold(&m, 0, &t0, TIGHT_M, 0), 96);
            assert_eq!(h.raw_len(), 0);
            let sum = h.summary.clone().unwrap();
            let at = |o: [f64; 3], dl: f64| {
                let mut pts = points(&s, &[o]);
                pts[3][0] = s.emitter.amplitude.ln() + dl;
                let t = [pts[0][0], pts[1][0], pts[2][0], if state { pts[3][0] } else { 0.0 }];
                let (d, mag) = direct(&m, &data, &pts, state, None);
                (sum.eval(&t), d[0], mag[0], t)
            };
            let (e, d, mag, _) = at([0.0; 3], 0.0);
            assert!((e - d).abs() <= 1e-12 * mag, "at theta0: {e} vs {d}");
            for (o, dl) in [
                ([50.0, 0.0, 0.0], 0.0),
                ([0.0, -40.0, 30.0], 0.001),
                ([400.0, 300.0, 0.0], 0.0),
                ([-300.0, 200.0, -200.0], 0.02),
                ([2000.0, -1500.0, 0.0], 0.0),
            ] {
                let dl = if state { dl } else { 0.0 };
                let (e, d, _, t) = at(o, dl);
                let offset = (o[0] * o[0] + o[1] * o[1] + o[2] * o[2]).sqrt();
                let bound: f64 = data
                    .iter()
                    .map(|p| {
                        let rel = [t0[0] - p.p[0], t0[1] - p.p[1], t0[2] - p.p[2]];
                        let range = (rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2]).sqrt();
                        let q = p.modulus / (p.gain * s.emitter.amplitude / range);
                        let du = 1.1 * (offset / range + dl.abs());
                        2.0 * q * (4.0 * q + 1.0) / (r * r) * du.powi(3) / 6.0
                    })
                    .sum();
                let delta: Vec<f64> = (0..SUMMARY_DIM).map(|k| t[k] - sum.theta0[k]).collect();
                let linear = sum.c + (0..SUMMARY_DIM).map(|k| sum.g[k] * delta[k]).sum::<f64>();
                assert!(
                    (e - d).abs() <= bound,
                    "offset {o:?} {dl}: summary {e} vs samples {d}, beyond the remainder bound {bound:e}"
                );
                assert!(
                    (linear - d).abs() > 10.0 * (e - d).abs(),
                    "offset {o:?} {dl}: the quadratic term matters ({linear} vs {d}, summary {e})"
                );
            }
        }
    }

    /// A daemon's lifetime in miniature: 2000 ticks of four samples. The
    /// raw history never exceeds the window while the cloud is
    /// concentrated, nor 8 windows while it is not; the summary stays 21
    /// numbers; the phase tail its cap. The cost of a move (one pass per
    /// raw and open sample) is therefore bounded whatever the run's length.
    #[test]
    fn the_cost_is_bounded_however_long_the_run() {
        let (s, m, data) = paper_samples(25);
        let t0 = theta0(&s, false);
        let window = 32;
        for spread in [TIGHT_M, WIDE_M] {
            let cap = if spread == TIGHT_M { window } else { 8 * window };
            let mut h = History::default();
            let mut most = 0;
            for k in 0..2000 {
                for j in 0..4 {
                    h.push_pending(data[(4 * k + j) % data.len()]);
                }
                h.commit_pending();
                h.fold(&m, window, &t0, spread, 7);
                most = most.max(h.raw_len());
                assert!(h.raw_len() <= cap, "tick {k}: {} raw samples", h.raw_len());
                assert!(h.phase_only.len() <= 7);
            }
            assert_eq!(most, cap);
            let sum = h.summary.as_ref().unwrap();
            assert_eq!(sum.samples as usize + h.raw_len(), 8000);
        }
    }
}
