//! `resample_move`: each tick's data enter by adaptive tempering, each
//! stage followed by resampling and Metropolis moves whose target is the
//! posterior of all the data so far ([`Target`]). The phase stages
//! (their prelude, plan and increments) and the history's folding into a
//! Taylor summary live here; the moves themselves are in [`mcmc`].

mod mcmc;

use super::*;
pub(in crate::filter) use mcmc::*;

impl<M, L, R> Filter<M, L, R>
where
    M: MotionModel + Clone,
    L: MeasurementModel,
    L::Prepared: Serialize,
    R: RngCore + Clone,
{
    /// `resample_move`: the phase stage for this tick (switching, with its
    /// own tempering, when it changes), then adaptive tempering of the open
    /// tick's likelihood; the history is committed and folded after it.
    pub(in crate::filter) fn end_tick_resample_move(&mut self) -> (f64, f64, bool) {
        self.fell_back = false;
        let target = if self.config.phase.is_some() {
            let (target, switched) = self.phase_prelude();
            let n = self.state.particles.len();
            let mut cur = vec![0.0; n];
            if switched {
                // the cloud moved: the open tick's terms again, whole
                let mut past = vec![0.0; n];
                self.target_columns_all(&target, &mut past, &mut cur);
                self.state.pending = cur;
            } else {
                self.phase_increment(&target, &mut cur);
                for (p, c) in self.state.pending.iter_mut().zip(&cur) {
                    *p += c;
                }
            }
            target
        } else {
            Target::amplitude()
        };
        // without phase stages, a tick that needs a move but keeps enough
        // ESS is estimated now and moved later (`settle`)
        let defer = self.config.phase.is_none();
        let out = self.temper(&target, defer);
        if !self.state.moves_deferred {
            self.state.history.commit_pending();
            self.fold_history();
        }
        out
    }

    /// Decide the stage of this tick from the cloud as it stands (module
    /// [`phase`]): fall back on a slip, lock on when the next finer stage's
    /// test passes. When the stage or the chains change, the cloud is
    /// tempered from the old target to the new over the completed ticks (its
    /// evidence is not the tick's). Returns the tick's target and whether a
    /// switch happened.
    pub(in crate::filter) fn phase_prelude(&mut self) -> (Target<L::Prepared>, bool) {
        let cfg = self.config.phase.clone().expect("phase stages");
        let ladder = &cfg.ladder;
        self.state.counters.stage_ticks.resize(ladder.len(), 0);
        let old = self.state.stage.min(ladder.len() - 1);
        let plan_old = self.phase_plan();
        let n = self.state.particles.len();
        let w = self.weights_or(&vec![1.0 / n as f64; n]);
        let p = &self.state.particles;
        let (mean, _) = weighted_moments([&p.pos[0][..], &p.pos[1][..], &p.pos[2][..]], &w);
        let t_now = self.state.t_s;
        let track_mean = p.vel.as_ref().map(|v| {
            let (m, _) = weighted_moments([&v[0][..], &v[1][..], &v[2][..]], &w);
            (m, t_now)
        });
        let mut new = old;
        let mut new_breaks = Vec::new();
        if let Some(deg) = ladder[old].degree() {
            // the noise the chains show under the stage in force: more than
            // the stage can unwrap (an error on the receiver positions, a
            // drifting oscillator) sends it back, and keeps it out for a
            // while (doubling at each repeat)
            let (sd, nu) = phase::noise_at(&self.model, &plan_old, deg, &cfg, mean, track_mean);
            let diff_sd = sd * cfg.difference_noise_turns(deg) / cfg.sigma_turns;
            let unwrap_sd = sd * cfg.unwrap_noise_turns(deg) / cfg.sigma_turns;
            if nu >= 20.0 && unwrap_sd > phase::MAX_DIFFERENCE_NOISE_TURNS {
                new = old - 1;
                self.fell_back = true;
                self.state.counters.stage_fallbacks += 1;
                self.state.counters.phase_noisy += 1;
                let doublings = (self.state.counters.phase_noisy - 1).min(10) as u32;
                self.state.phase_hold_until = self.state.step + (phase::NOISY_HOLD_TICKS << doublings);
            } else {
                let threshold = phase::slip_threshold(if nu >= 20.0 { diff_sd } else { 0.0 });
                let slips = phase::slips_at(&self.model, &plan_old, deg, mean, track_mean, threshold);
                if !slips.is_empty() {
                    new_breaks = slips;
                    new = old - 1;
                    self.fell_back = true;
                    self.state.counters.stage_fallbacks += 1;
                }
            }
        }
        if !self.fell_back
            && old + 1 < ladder.len()
            && cfg.usable(ladder[old + 1])
            && self.state.step >= self.state.phase_hold_until
        {
            let deg = ladder[old + 1].degree().expect("a phase stage");
            let cols = [&p.pos[0][..], &p.pos[1][..], &p.pos[2][..]];
            let track = p.vel.as_ref().map(|v| ([&v[0][..], &v[1][..], &v[2][..]], t_now));
            if phase::lockable(&self.model, &plan_old, deg, cols, track, &w) {
                // the first lock from the modulus: the chains must not show
                // more noise than the stage can unwrap (finer locks follow a
                // stage whose noise is already watched; from its cloud the
                // finer stage's noise at the mean would read high)
                let quiet = ladder[old].degree().is_some() || {
                    let (sd, nu) = phase::noise_at(&self.model, &plan_old, deg, &cfg, mean, track_mean);
                    nu < 20.0 || sd * cfg.unwrap_noise_turns(deg) / cfg.sigma_turns <= phase::MAX_DIFFERENCE_NOISE_TURNS
                };
                let threshold = phase::slip_threshold(cfg.difference_noise_turns(deg));
                let slips = phase::slips_at(&self.model, &plan_old, deg, mean, track_mean, threshold);
                if !quiet {
                    // stays coarser this tick
                } else if slips.is_empty() {
                    new = old + 1;
                } else if ladder[old].degree().is_none() {
                    // slips seen before any phase is in force: cut there
                    new_breaks = slips;
                }
            }
        }
        self.state.counters.phase_slips += new_breaks.len() as u64;
        let chains_changed = !new_breaks.is_empty();
        for b in &new_breaks {
            let model = &self.model;
            self.state.monitor.cut(b.chain, |s| model.sample_time(s) >= b.t_s);
        }
        self.state.phase_breaks.extend(new_breaks);
        self.prune_breaks();
        self.state.stage = new;
        self.state.counters.stage_ticks[new] += 1;
        let plan_new = if chains_changed {
            self.phase_plan()
        } else {
            plan_old.clone()
        };
        let (s_old, s_new) = (ladder[old], ladder[new]);
        let switched = (new != old || chains_changed) && (s_old != Stage::Amplitude || s_new != Stage::Amplitude);
        if switched {
            let sw = Target {
                from: s_old,
                to: s_new,
                plan_from: plan_old,
                plan_to: plan_new.clone(),
                same: false,
                with_pending: false,
                noise: cfg.noise(),
            };
            let mut inc = vec![0.0; n];
            self.phase_increment(&sw, &mut inc);
            let tick = std::mem::replace(&mut self.state.pending, inc);
            self.temper(&sw, false);
            self.state.pending = tick;
        }
        let target = Target {
            from: s_new,
            to: s_new,
            plan_from: plan_new.clone(),
            plan_to: plan_new,
            same: true,
            with_pending: true,
            noise: cfg.noise(),
        };
        (target, switched)
    }

    /// Phase stages: the chain segments over the samples the filter holds
    /// (one per receiver, plus one per gap or slip that broke a chain), for
    /// health; 0 without phase stages.
    pub fn phase_segments(&self) -> usize {
        if self.config.phase.is_none() {
            return 0;
        }
        self.phase_plan().segments.len()
    }

    /// The chains of every sample the phase stages may read: those kept for
    /// the phase beyond the window, the raw window, the open tick's.
    pub(in crate::filter) fn phase_plan(&self) -> phase::Plan<L::Prepared> {
        let h = &self.state.history;
        let max_gap = self.config.phase.as_ref().map_or(f64::INFINITY, |c| c.max_gap_s);
        phase::Plan::new(
            &self.model,
            h.phase_only
                .iter()
                .chain(h.raw.iter())
                .map(|s| (*s, false))
                .chain(h.pending.iter().map(|s| (*s, true))),
            max_gap,
            &self.state.phase_breaks,
        )
    }

    /// Forget breaks older than every sample the chains still hold.
    pub(in crate::filter) fn prune_breaks(&mut self) {
        let h = &self.state.history;
        let oldest = h
            .phase_only
            .front()
            .or(h.raw.front())
            .or(h.pending.first())
            .map(|s| self.model.sample_time(s));
        if let Some(t0) = oldest {
            self.state.phase_breaks.retain(|b| b.t_s >= t0);
        }
    }

    /// `out[i] = phase_to(G_i) - phase_from(G_i)` for the current particles:
    /// the phase part of the target's step beyond the cached past.
    ///
    /// The tick's own target (one stage, with the open tick) of a still
    /// emitter continues each particle's running sums of the last tick
    /// ([`phase::Running`]): the same numbers, at the cost of the new
    /// samples for every particle the moves left where it was.
    pub(in crate::filter) fn phase_increment(&mut self, target: &Target<L::Prepared>, out: &mut [f64]) {
        let n = out.len();
        out.iter_mut().for_each(|v| *v = 0.0);
        if let (true, true, Some(degree), None) = (
            target.same,
            target.with_pending,
            target.from.degree(),
            &self.state.particles.vel,
        ) {
            let p = &self.state.particles;
            let (mut past, mut all) = (vec![0.0; n], vec![0.0; n]);
            self.phase_running = phase::Running::add_log_likelihood(
                self.phase_running.as_ref(),
                &self.model,
                &target.plan_from,
                degree,
                target.noise,
                [&p.pos[0][..], &p.pos[1][..], &p.pos[2][..]],
                &mut past,
                &mut all,
            );
            for ((o, a), p) in out.iter_mut().zip(&all).zip(&past) {
                *o += a - p;
            }
            return;
        }
        let p = &self.state.particles;
        let t_now = self.state.t_s;
        let model = &self.model;
        let run = |(c, out): (usize, &mut [f64])| {
            let r = c * CHUNK..c * CHUNK + out.len();
            let pos = [&p.pos[0][r.clone()], &p.pos[1][r.clone()], &p.pos[2][r.clone()]];
            let track = p
                .vel
                .as_ref()
                .map(|v| ([&v[0][r.clone()], &v[1][r.clone()], &v[2][r.clone()]], t_now));
            let mut past = vec![0.0; out.len()];
            target.phase_columns(model, pos, track, &mut past, out);
        };
        if n >= PAR_MIN {
            out.par_chunks_mut(CHUNK).enumerate().for_each(run);
        } else {
            out.chunks_mut(CHUNK).enumerate().for_each(run);
        }
    }

    /// The target's (past, cur) for every current particle.
    pub(in crate::filter) fn target_columns_all(
        &self,
        target: &Target<L::Prepared>,
        past: &mut [f64],
        cur: &mut [f64],
    ) {
        let n = past.len();
        let p = &self.state.particles;
        let t_now = self.state.t_s;
        let history = &self.state.history;
        let model = &self.model;
        let run = |(c, (past, cur)): (usize, (&mut [f64], &mut [f64]))| {
            let r = c * CHUNK..c * CHUNK + past.len();
            let pos = [&p.pos[0][r.clone()], &p.pos[1][r.clone()], &p.pos[2][r.clone()]];
            let la = p.log_amp.as_ref().map(|l| &l[r.clone()]);
            let track = p
                .vel
                .as_ref()
                .map(|v| ([&v[0][r.clone()], &v[1][r.clone()], &v[2][r.clone()]], t_now));
            target.columns(history, model, pos, la, track, past, cur);
        };
        if n >= PAR_MIN {
            past.par_chunks_mut(CHUNK)
                .zip(cur.par_chunks_mut(CHUNK))
                .enumerate()
                .for_each(run);
        } else {
            past.chunks_mut(CHUNK)
                .zip(cur.chunks_mut(CHUNK))
                .enumerate()
                .for_each(run);
        }
    }

    /// Adaptive tempering of `pending` onto the cached `ll_past`, each
    /// stage followed by resampling and MCMC moves towards `target`; at the
    /// end `pending` is added to `ll_past` and cleared.
    /// With `defer`, a tick whose whole step leaves the ESS below the target
    /// but at least [`DEFER_ESS`] N stops after that step: the weights are
    /// its importance weights (for the estimate), the log-weights are put
    /// back, and `moves_deferred` is set for [`Filter::settle`].
    pub(in crate::filter) fn temper(&mut self, target: &Target<L::Prepared>, defer: bool) -> (f64, f64, bool) {
        let n = self.config.particles;
        let target_ess = self.config.ess_threshold * n as f64;
        let mut phi = 0.0f64;
        let mut log_evidence = 0.0;
        let mut ess_first = f64::NAN;
        let mut resampled = false;
        for stage in 0..MAX_TEMPER_STAGES {
            let remaining = 1.0 - phi;
            // the whole remaining step first: its normalisation gives its ESS
            // (most ticks stop here, without a separate ESS pass); the
            // stage's start is kept in the resampling's scratch column
            // (the step is tried in the scratch column: the log-weights
            // stay at the stage's start until it is taken)
            let mut saved = std::mem::take(&mut self.scratch);
            let mut norm = normalise_tempered(
                &self.state.particles.logw,
                &self.state.pending,
                remaining,
                &mut saved,
                &mut self.weights,
            );
            let full = norm.map_or(0.0, |(_, e)| e);
            if ess_first.is_nan() {
                ess_first = full;
                if defer && full < target_ess && full >= DEFER_ESS * n as f64 {
                    if let Some((lse, _)) = norm {
                        self.scratch = saved;
                        self.weights_valid = true;
                        self.state.moves_deferred = true;
                        return (full, lse, true);
                    }
                }
            }
            let delta = if full >= target_ess || stage + 1 == MAX_TEMPER_STAGES {
                std::mem::swap(&mut self.state.particles.logw, &mut saved);
                remaining
            } else {
                // too far: a bracketed search from the stage's start for
                // ESS(delta) = target, ESS(lo) >= target kept, to within 2 %
                // of the target's ESS or 1e-4 of the step (the tried step's
                // column serves as the search's scratch)
                let (logw, pending) = (&self.state.particles.logw, &self.state.pending);
                let w_scratch = &mut self.weights;
                let mut ess_at = |delta: f64| tempered_ess(logw, pending, delta, &mut saved, w_scratch);
                // f = ln(ESS / target): f(lo) >= 0 > f(hi). ESS(0) is at most
                // N (the guess at lo until a point is tried there).
                let gap = |e: f64| (e / target_ess).ln();
                let (mut lo, mut hi) = (0.0, remaining);
                let (mut f_lo, mut f_hi) = (gap(n as f64), gap(full));
                for _ in 0..50 {
                    let mid = next_temper_point(lo, hi, f_lo, f_hi);
                    let e = ess_at(mid);
                    if e >= target_ess {
                        lo = mid;
                        f_lo = gap(e);
                        if e <= 1.02 * target_ess {
                            break;
                        }
                    } else {
                        hi = mid;
                        f_hi = gap(e);
                    }
                    if hi - lo <= 1e-4 * remaining {
                        break;
                    }
                }
                let delta = lo.max(remaining * 1e-9);
                norm = normalise_tempered(
                    &self.state.particles.logw,
                    &self.state.pending,
                    delta,
                    &mut saved,
                    &mut self.weights,
                );
                std::mem::swap(&mut self.state.particles.logw, &mut saved);
                delta
            };
            self.scratch = saved;
            self.weights_valid = norm.is_some();
            let (lse, ess) = norm.unwrap_or((f64::NEG_INFINITY, 0.0));
            log_evidence += lse;
            phi += delta;
            self.state.counters.temper_stages += 1;
            if ess < target_ess || phi < 1.0 {
                self.resample();
                resampled = true;
                self.mcmc_moves(phi, target);
            }
            if phi >= 1.0 {
                break;
            }
        }
        for (past, cur) in self.state.ll_past.iter_mut().zip(&self.state.pending) {
            *past += nan_to_neg_inf(*cur);
        }
        self.state.pending.iter_mut().for_each(|l| *l = 0.0);
        (ess_first, log_evidence, resampled)
    }

    /// The target of the completed ticks as they stand: the stage in force
    /// over the current chains.
    pub(in crate::filter) fn past_target(&self) -> Target<L::Prepared> {
        match (&self.config.phase, self.stage()) {
            (Some(cfg), Some(stage)) => {
                let plan = if stage == Stage::Amplitude {
                    phase::Plan::default()
                } else {
                    self.phase_plan()
                };
                Target {
                    from: stage,
                    to: stage,
                    plan_from: plan.clone(),
                    plan_to: plan,
                    same: true,
                    with_pending: true,
                    noise: cfg.noise(),
                }
            }
            _ => Target::amplitude(),
        }
    }

    /// Fold raw samples beyond the window into the Taylor summary once the
    /// cloud is concentrated (see [`history`]).
    pub(in crate::filter) fn fold_history(&mut self) {
        let window = self.config.history_window;
        if self.state.history.raw_len() <= window {
            return;
        }
        let phase_keep = self.config.phase.as_ref().map_or(0, |c| c.window);
        if self.state.particles.vel.is_some() {
            // a moving state has no fixed-point expansion: keep a window (the
            // cached ll_past is refreshed before the next moves: the
            // prediction's kicks move the particles off it anyway)
            let dropped = self.state.history.drop_beyond(window, phase_keep);
            self.state.counters.folded_samples += dropped as u64;
            return;
        }
        // the tick's normalised weights when they are current (no second
        // normalisation), else those of the log-weights or uniform ones
        let fallback;
        let ww: &[f64] = if self.weights_valid {
            &self.weights
        } else {
            let n = self.state.particles.len();
            fallback = self.weights_or(&vec![1.0 / n as f64; n]);
            &fallback
        };
        let pos = &self.state.particles.pos;
        let (mean, cov) = weighted_moments([&pos[0][..], &pos[1][..], &pos[2][..]], ww);
        let spread = (cov[0][0] + cov[1][1] + cov[2][2]).max(0.0).sqrt();
        let mut theta0 = mean.to_vec();
        if let Some(la) = &self.state.particles.log_amp {
            theta0.push(la.iter().zip(ww.iter()).map(|(a, b)| a * b).sum());
        }
        let chains_before = self.config.phase.is_some().then(|| self.chains_fingerprint());
        let h = &self.state.history;
        let candidates: Vec<L::Prepared> = h.raw.iter().take(h.raw_len() - window).copied().collect();
        let (before, dropped_before) = (h.summary.clone(), h.dropped);
        let folded = self
            .state
            .history
            .fold(&self.model, window, &theta0, spread, phase_keep);
        if folded == 0 {
            return;
        }
        self.state.counters.folded_samples += folded as u64;
        // the summary replaces raw terms: the cached ll_past follows, so that
        // moves compare like with like (the phase stages' part of it stays
        // as it is while their chains do: the folded samples stay in them,
        // kept for the phase)
        let same_chains = chains_before.is_none_or(|c| c == self.chains_fingerprint());
        if same_chains && self.state.history.dropped == dropped_before {
            // each particle's past changes by the new terms' expansion less
            // their exact terms: one pass per folded sample, not per kept one
            if !self.fold_into_ll_past(&candidates[..folded], before.as_ref()) {
                self.refresh_ll_past(&self.past_target());
            }
        } else {
            // samples dropped, or phase chains that changed with them
            self.refresh_ll_past(&self.past_target());
        }
    }

    /// The phase stages' chains link by link (segment, chain, time, and
    /// the sample's residual at the origin for its value): what a fold must
    /// leave alone for the phase part of `ll_past` to stand.
    fn chains_fingerprint(&self) -> Vec<(usize, u64, u64, bool, u64)> {
        let plan = self.phase_plan();
        let model = &self.model;
        plan.segments
            .iter()
            .enumerate()
            .flat_map(|(k, seg)| {
                seg.iter().map(move |l| {
                    (
                        k,
                        model.phase_chain(&l.sample).unwrap_or(u64::MAX),
                        l.t_s.to_bits(),
                        l.pending,
                        model.phase_residual_turns(&l.sample, [0.0; 3]).to_bits(),
                    )
                })
            })
            .collect()
    }

    /// `ll_past_i += (summary - before)(theta_i) - sum_s ll_s(theta_i)` over
    /// the samples `folded` just left the raw window for the summary; false
    /// (and `ll_past` to be refreshed) when a term was not finite.
    pub(in crate::filter) fn fold_into_ll_past(
        &mut self,
        folded: &[L::Prepared],
        before: Option<&history::TaylorSummary>,
    ) -> bool {
        let Some(after) = self.state.history.summary.as_ref() else {
            return false;
        };
        let added = after.since(before);
        let p = &self.state.particles;
        let model = &self.model;
        let run = |(c, past): (usize, &mut [f64])| {
            let r = c * CHUNK..c * CHUNK + past.len();
            let (x, y, z) = (&p.pos[0][r.clone()], &p.pos[1][r.clone()], &p.pos[2][r.clone()]);
            let la = p.log_amp.as_ref().map(|l| &l[r.clone()]);
            let mut exact = vec![0.0; past.len()];
            for s in folded {
                crate::filter::kernel::likelihood::add_log_likelihood(model, s, x, y, z, la, &mut exact);
            }
            let mut summary = vec![0.0; past.len()];
            added.add_columns([x, y, z], la, &mut summary);
            let mut finite = true;
            for ((v, e), q) in past.iter_mut().zip(&exact).zip(&summary) {
                *v += q - e;
                finite &= v.is_finite();
            }
            finite
        };
        let n = self.state.ll_past.len();
        let ll_past = &mut self.state.ll_past;
        if n >= PAR_MIN {
            ll_past
                .par_chunks_mut(CHUNK)
                .enumerate()
                .map(run)
                .reduce(|| true, |a, b| a && b)
        } else {
            // every chunk is updated: no short-circuit
            let finite: Vec<bool> = ll_past.chunks_mut(CHUNK).enumerate().map(run).collect();
            finite.into_iter().all(|f| f)
        }
    }

    pub(in crate::filter) fn weights_or(&self, fallback: &[f64]) -> Vec<f64> {
        let mut w = Vec::new();
        let mut lw = self.state.particles.logw.clone();
        match normalise(&mut lw, &mut w) {
            Some(_) => w,
            None => fallback.to_vec(),
        }
    }

    /// Recompute the cached `ll_past` of every particle: the amplitude
    /// history and the phase of `target`'s past stage.
    pub(in crate::filter) fn refresh_ll_past(&mut self, target: &Target<L::Prepared>) {
        let mut past = std::mem::take(&mut self.state.ll_past);
        let mut cur = vec![0.0; past.len()];
        self.target_columns_all(target, &mut past, &mut cur);
        self.state.ll_past = past;
    }
}

/// What the cached `ll_past` and the `pending` column stand for while a
/// tick (or a stage switch) is tempered: the phase stage of the past
/// (`from`, a polynomial degree, `None` for amplitude only) over its chains,
/// and the stage of the target (`to`) over its chains, with or without the
/// open tick's samples.
#[derive(Debug, Clone)]
pub(in crate::filter) struct Target<P> {
    from: Stage,
    to: Stage,
    plan_from: phase::Plan<P>,
    plan_to: phase::Plan<P>,
    /// `from` and `to` are one stage over one plan: one pass serves both.
    same: bool,
    with_pending: bool,
    noise: phase::PhaseNoise,
}

impl<P: Copy + Sync> Target<P> {
    /// Whether either end of the target weighs the phase.
    pub(in crate::filter) fn has_phase(&self) -> bool {
        self.from != Stage::Amplitude || self.to != Stage::Amplitude
    }

    /// No phase: the amplitude history and the open tick.
    pub(in crate::filter) fn amplitude() -> Self {
        Self {
            from: Stage::Amplitude,
            to: Stage::Amplitude,
            plan_from: phase::Plan::default(),
            plan_to: phase::Plan::default(),
            same: true,
            with_pending: true,
            noise: phase::PhaseNoise::known(1.0),
        }
    }

    /// The phase parts: `past += from's past`, `cur += to - from's past`.
    pub(in crate::filter) fn phase_columns<L: MeasurementModel<Prepared = P>>(
        &self,
        model: &L,
        pos: [&[f64]; 3],
        track: Option<([&[f64]; 3], f64)>,
        past: &mut [f64],
        cur: &mut [f64],
    ) {
        if !self.has_phase() {
            return;
        }
        let n = past.len();
        // (past, all) of a stage over a plan; zero for the amplitude
        let eval = |degree: Option<usize>, plan: &phase::Plan<P>| {
            let (mut p, mut a) = (vec![0.0; n], vec![0.0; n]);
            if let Some(d) = degree {
                phase::add_log_likelihood(model, plan, d, self.noise, pos, track, &mut p, &mut a);
            }
            (p, a)
        };
        let (from_past, from_all) = eval(self.from.degree(), &self.plan_from);
        let (to_past, to_all) = if self.same {
            (from_past.clone(), from_all)
        } else {
            eval(self.to.degree(), &self.plan_to)
        };
        let to_val = if self.with_pending { to_all } else { to_past };
        for i in 0..n {
            past[i] += from_past[i];
            cur[i] += to_val[i] - from_past[i];
        }
    }

    /// The log-likelihood of the target's past (`past`) and of its step
    /// beyond it (`cur`) at a block of points: the amplitude history
    /// ([`History::log_likelihood_columns`]) plus the phase parts.
    #[allow(clippy::too_many_arguments)]
    pub(in crate::filter) fn columns<L: MeasurementModel<Prepared = P>>(
        &self,
        history: &History<P>,
        model: &L,
        pos: [&[f64]; 3],
        log_amp: Option<&[f64]>,
        track: Option<([&[f64]; 3], f64)>,
        past: &mut [f64],
        cur: &mut [f64],
    ) {
        history.log_likelihood_columns(model, pos, log_amp, track, past, cur);
        if !self.with_pending {
            cur.iter_mut().for_each(|v| *v = 0.0);
        }
        self.phase_columns(model, pos, track, past, cur);
    }
}
