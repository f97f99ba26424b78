//! The Metropolis moves of `resample_move`: random-walk sweeps over the
//! cloud against the whole history's log-likelihood, and delayed
//! acceptance, which screens each proposal by a quadratic (the history's
//! Taylor summary; under a phase stage, one fitted to the cloud's exact
//! target values) and evaluates the exact target only for those that pass.

use super::*;

impl<M, L, R> Filter<M, L, R>
where
    M: MotionModel + Clone,
    L: MeasurementModel,
    L::Prepared: Serialize,
    R: RngCore + Clone,
{
    /// Random-walk Metropolis sweeps targeting prior x exp(ll_past + phi
    /// ll_open_tick), with a proposal from the cloud's covariance.
    pub(in crate::filter) fn mcmc_moves(&mut self, phi: f64, target: &Target<L::Prepared>) {
        let screen = self
            .delayed_acceptance_screen(target)
            .map(|quad| Screen { quad, whole: false });
        self.mcmc_sweeps(phi, target, screen);
    }

    /// [`Filter::mcmc_moves`] with the delayed-acceptance screen given
    /// (`None`: a phase target's is fitted before each sweep,
    /// [`Filter::fitted_screen`]; otherwise every proposal is evaluated
    /// exactly).
    pub(in crate::filter) fn mcmc_sweeps(&mut self, phi: f64, target: &Target<L::Prepared>, screen: Option<Screen>) {
        let sweeps = self.config.mcmc_moves;
        if sweeps == 0 {
            return;
        }
        let bounds = self.config.prior.bounds();
        let n = self.state.particles.len();
        let t_now = self.state.t_s;
        if self.state.particles.vel.is_some() {
            // process noise moved the particles off the tracks their cached
            // log-likelihood was computed on
            self.refresh_ll_past(target);
        }
        let moving = self.state.particles.vel.is_some();
        let has_log_amp = self.state.particles.log_amp.is_some();
        let dim = self.state.particles.dim();
        // the cloud as the resampling left it, to see how far the sweeps
        // have carried it away from its copies: on a systematic subset of at
        // most MIXING_PROBE particles (a correlation's estimate, not a copy
        // of the cloud)
        let stride = n.div_ceil(MIXING_PROBE).max(1);
        let probe = |cols: &[&Vec<f64>]| -> Vec<Vec<f64>> {
            cols.iter()
                .map(|c| c.iter().step_by(stride).copied().collect())
                .collect()
        };
        let start = probe(&self.state.particles.columns());
        let stop_at = self.config.mcmc_mixed_correlation;
        for done in 0..sweeps {
            let (_, chol, active) = self.cloud_gaussian();
            // a phase target: a screen fitted to the cloud as it stands
            // (fixed during the sweep)
            let fitted = match &screen {
                None if target.has_phase() => self
                    .fitted_screen(phi, &active)
                    .map(|quad| Screen { quad, whole: true }),
                _ => None,
            };
            let screen = fitted.as_ref().or(screen.as_ref());
            let whole_screen = screen.is_some_and(|s| s.whole);
            let scale = self.state.mcmc_scale;
            let rngs = chunk_rngs(&mut self.state.rng, n);
            // Proposals, their log-likelihoods and the accept step chunk by
            // chunk, each chunk with its own stream (in parallel and
            // deterministic) and its own slices of the columns.
            // the moved particles' phase rows, where the target is the
            // tick's own (its rows are the running ones)
            let rows_target = target.same && target.with_pending && target.from.degree().is_some() && !moving;
            let mut row_chunks: Vec<Option<phase::RowsChunk<'_>>> = match &mut self.phase_running {
                Some(r) if rows_target && r.len() == n => r.chunks_mut(CHUNK).into_iter().map(Some).collect(),
                _ => (0..rngs.len()).map(|_| None).collect(),
            };
            row_chunks.resize_with(rngs.len(), || None);
            let st = &mut self.state;
            let (history, model) = (&st.history, &self.model);
            let mut columns = st.particles.columns_mut();
            let mut per_chunk: Vec<Vec<&mut [f64]>> = (0..rngs.len()).map(|_| Vec::with_capacity(dim)).collect();
            for col in columns.iter_mut() {
                for (c, slice) in col.chunks_mut(CHUNK).enumerate() {
                    per_chunk[c].push(slice);
                }
            }
            let plan = SweepPlan {
                chol: &chol,
                active: &active,
                scale,
                bounds: &bounds,
                moving,
                t_now,
                screen: screen.map(|s| &s.quad),
                data: DelayedChunk {
                    history,
                    model,
                    target,
                    phi,
                    dim,
                    has_log_amp,
                    whole_screen,
                },
            };
            let sweep = |chunk: SweepChunk<'_>, buf: &mut SweepScratch| sweep_chunk(&plan, chunk, buf);
            let add = |a: (u64, u64), b: (u64, u64)| (a.0 + b.0, a.1 + b.1);
            let slots = rayon::current_num_threads() + 1;
            if self.sweep_scratch.len() < slots {
                self.sweep_scratch.resize_with(slots, Default::default);
            }
            let bufs = &self.sweep_scratch;
            // the running thread's buffers (a fresh set if they are in use,
            // as by a chunk that waits on this thread for a nested job)
            let sweep = |chunk: SweepChunk<'_>| -> (u64, u64) {
                let slot = rayon::current_thread_index().map_or(0, |i| i + 1);
                match bufs.get(slot).and_then(|b| b.try_lock().ok()) {
                    Some(mut buf) => sweep(chunk, &mut buf),
                    None => sweep(chunk, &mut SweepScratch::default()),
                }
            };
            // a sweep costs a pass over every raw sample per particle: worth
            // the threads long before a tick's pass is (the chunks and their
            // streams are the same either way)
            let work = n * (history.raw_len() + history.pending.len() + 1);
            let (accepted, exact): (u64, u64) = if n >= PAR_MIN || (n > CHUNK && work >= SWEEP_PAR_WORK) {
                per_chunk
                    .into_par_iter()
                    .zip(st.ll_past.par_chunks_mut(CHUNK))
                    .zip(st.pending.par_chunks_mut(CHUNK))
                    .zip(rngs)
                    .zip(row_chunks)
                    .map(sweep)
                    .reduce(|| (0, 0), add)
            } else {
                per_chunk
                    .into_iter()
                    .zip(st.ll_past.chunks_mut(CHUNK))
                    .zip(st.pending.chunks_mut(CHUNK))
                    .zip(rngs)
                    .zip(row_chunks)
                    .map(sweep)
                    .fold((0, 0), add)
            };
            let rate = accepted as f64 / n as f64;
            self.state.counters.mcmc_proposals += n as u64;
            self.state.counters.mcmc_accepts += accepted;
            self.state.counters.mcmc_exact_evaluations += exact;
            // keep the acceptance rate near 0.2-0.45
            if rate < 0.15 {
                self.state.mcmc_scale *= 0.7;
            } else if rate > 0.45 {
                self.state.mcmc_scale = (self.state.mcmc_scale * 1.3).min(3.0);
            }
            // mixed: on every moving coordinate, the particles' correlation
            // with where the resampling put them is down to the threshold
            let now = probe(&self.state.particles.columns());
            let memory = active
                .iter()
                .map(|&k| correlation(&start[k], &now[k]))
                .fold(0.0f64, f64::max);
            if done + 1 < sweeps && memory <= stop_at {
                self.state.counters.mcmc_early_stops += 1;
                break;
            }
        }
    }

    /// The screen of delayed acceptance for this move, when it applies: a
    /// still emitter, the amplitude target (no phase parts), at least
    /// [`SCREEN_MIN_RAW`] raw samples, and a cloud whose rms spread is below
    /// [`SCREEN_SPREAD`] of every raw sample's range, where the completed
    /// ticks' log-likelihood is close to its second-order expansion at the
    /// cloud's mean (which is the screen). Outside those conditions every
    /// proposal is evaluated exactly, as without the option.
    pub(in crate::filter) fn delayed_acceptance_screen(
        &self,
        target: &Target<L::Prepared>,
    ) -> Option<history::TaylorSummary> {
        let h = &self.state.history;
        let p = &self.state.particles;
        if !self.config.mcmc_delayed_acceptance || target.has_phase() || p.vel.is_some() || h.raw_len() < SCREEN_MIN_RAW
        {
            return None;
        }
        let n = p.len() as f64;
        let mut theta0 = [0.0; history::SUMMARY_DIM];
        for (t, c) in theta0.iter_mut().zip(&p.pos) {
            *t = c.iter().sum::<f64>() / n;
        }
        if let Some(la) = &p.log_amp {
            theta0[3] = la.iter().sum::<f64>() / n;
        }
        let var: f64 = (0..3)
            .map(|k| p.pos[k].iter().map(|v| (v - theta0[k]).powi(2)).sum::<f64>() / n)
            .sum();
        let spread = var.max(0.0).sqrt();
        let centre = [theta0[0], theta0[1], theta0[2]];
        let concentrated = h.raw.iter().all(|s| {
            self.model.receiver_position(s).is_some_and(|rp| {
                spread < SCREEN_SPREAD * crate::model::propagation::norm(crate::model::propagation::sub(centre, rp))
            })
        });
        if !concentrated || !spread.is_finite() {
            return None;
        }
        h.expansion(&self.model, &theta0, p.log_amp.is_some())
    }
}

impl<M, L, R> Filter<M, L, R>
where
    M: MotionModel + Clone,
    L: MeasurementModel,
    L::Prepared: Serialize,
    R: RngCore + Clone,
{
    /// The screen of delayed acceptance for a phase target: a quadratic in
    /// the moving coordinates fitted by least squares to the tempered
    /// target's exact values at the cloud (each particle's cached
    /// `ll_past + phi pending`; a systematic subset of at most
    /// [`SCREEN_FIT_POINTS`]), around the cloud's mean. `None` (every
    /// proposal evaluated exactly) for a moving state, a cloud too small
    /// for the fit, or a fit whose rms error exceeds [`SCREEN_FIT_RMS`]:
    /// the screen is used only where the target is close to a quadratic
    /// at the cloud's scale, as a locked phase stage's is. Whatever the
    /// screen, the second stage keeps the target exact.
    pub(in crate::filter) fn fitted_screen(&self, phi: f64, active: &[usize]) -> Option<history::TaylorSummary> {
        let p = &self.state.particles;
        let dims = if p.log_amp.is_some() { 4 } else { 3 };
        if !self.config.mcmc_delayed_acceptance || p.vel.is_some() || active.iter().any(|&k| k >= dims) {
            return None;
        }
        let d = active.len();
        let m = 1 + d + d * (d + 1) / 2;
        let n = p.len();
        let cols = p.columns();
        let stride = n.div_ceil(SCREEN_FIT_POINTS).max(1);
        let pts: Vec<(usize, f64)> = (0..n)
            .step_by(stride)
            .map(|i| (i, self.state.ll_past[i] + phi * nan_to_neg_inf(self.state.pending[i])))
            .filter(|(_, y)| y.is_finite())
            .collect();
        if d == 0 || pts.len() < 4 * m {
            return None;
        }
        let cnt = pts.len() as f64;
        let mean: Vec<f64> = active
            .iter()
            .map(|&k| pts.iter().map(|&(i, _)| cols[k][i]).sum::<f64>() / cnt)
            .collect();
        let sd: Vec<f64> = active
            .iter()
            .zip(&mean)
            .map(|(&k, mu)| (pts.iter().map(|&(i, _)| (cols[k][i] - mu).powi(2)).sum::<f64>() / cnt).sqrt())
            .collect();
        if sd.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return None;
        }
        let y_mean = pts.iter().map(|&(_, y)| y).sum::<f64>() / cnt;
        // features: 1, u_a, u_a u_b (a <= b), u = (theta - mean) / sd
        let features = |i: usize, f: &mut [f64]| {
            let u: Vec<f64> = active
                .iter()
                .zip(mean.iter().zip(&sd))
                .map(|(&k, (mu, s))| (cols[k][i] - mu) / s)
                .collect();
            f[0] = 1.0;
            f[1..=d].copy_from_slice(&u);
            let mut at = d + 1;
            for a in 0..d {
                for b in a..d {
                    f[at] = u[a] * u[b];
                    at += 1;
                }
            }
        };
        let mut ata = nalgebra::DMatrix::<f64>::zeros(m, m);
        let mut aty = nalgebra::DVector::<f64>::zeros(m);
        let mut f = vec![0.0; m];
        for &(i, y) in &pts {
            features(i, &mut f);
            for r in 0..m {
                aty[r] += f[r] * (y - y_mean);
                for c in 0..=r {
                    ata[(r, c)] += f[r] * f[c];
                }
            }
        }
        for r in 0..m {
            for c in 0..r {
                ata[(c, r)] = ata[(r, c)];
            }
        }
        let beta = ata.cholesky()?.solve(&aty);
        let mut sse = 0.0;
        for &(i, y) in &pts {
            features(i, &mut f);
            let fit: f64 = f.iter().zip(beta.iter()).map(|(a, b)| a * b).sum();
            sse += (y - y_mean - fit).powi(2);
        }
        let rms = (sse / (cnt - m as f64)).sqrt();
        if rms.is_nan() || rms > SCREEN_FIT_RMS {
            return None;
        }
        let mut q = history::TaylorSummary {
            c: y_mean + beta[0],
            ..Default::default()
        };
        for (a, &k) in active.iter().enumerate() {
            q.theta0[k] = mean[a];
            q.g[k] = beta[1 + a] / sd[a];
        }
        let mut at = d + 1;
        for a in 0..d {
            for b in a..d {
                let (ka, kb) = (active[a], active[b]);
                let h = beta[at] / (sd[a] * sd[b]);
                if a == b {
                    q.h[ka][ka] = 2.0 * h;
                } else {
                    q.h[ka][kb] = h;
                    q.h[kb][ka] = h;
                }
                at += 1;
            }
        }
        Some(q)
    }
}

/// A delayed-acceptance screen: a quadratic in the state, standing for the
/// completed ticks with the open tick evaluated exactly (`whole` false: the
/// history's expansion), or for the whole tempered target (`whole` true: a
/// phase target's fit).
#[derive(Debug, Clone)]
pub(in crate::filter) struct Screen {
    pub(in crate::filter) quad: history::TaylorSummary,
    pub(in crate::filter) whole: bool,
}

/// What every chunk of one sweep shares: the proposal (the cloud's
/// Cholesky factor over its moving coordinates, scaled), the prior box and
/// the target with its data.
pub(in crate::filter) struct SweepPlan<'a, L: MeasurementModel> {
    chol: &'a [Vec<f64>],
    active: &'a [usize],
    scale: f64,
    bounds: &'a [(f64, f64)],
    moving: bool,
    t_now: f64,
    screen: Option<&'a history::TaylorSummary>,
    data: DelayedChunk<'a, L>,
}

/// One chunk of a Metropolis sweep ([`Filter::mcmc_sweeps`]): Gaussian
/// random-walk proposals from the chunk's own stream, those that leave the
/// prior refused, then the accept step against the exact target, or
/// [`delayed_acceptance`] when the plan has a screen. Returns (accepted,
/// exact evaluations).
pub(in crate::filter) fn sweep_chunk<L: MeasurementModel>(
    plan: &SweepPlan<'_, L>,
    ((((mut cols, ll_past), pending), mut rng), mut rows): SweepChunk<'_>,
    buf: &mut SweepScratch,
) -> (u64, u64)
where
    L::Prepared: Copy + Sync,
{
    let (chol, active, bounds, scale) = (plan.chol, plan.active, plan.bounds, plan.scale);
    let (moving, t_now, d) = (plan.moving, plan.t_now, plan.data);
    let len = ll_past.len();
    let SweepScratch {
        theta,
        step,
        keep,
        z,
        log_u,
        past,
        cur,
        ..
    } = &mut *buf;
    theta.resize_with(cols.len(), Vec::new);
    for (t, c) in theta.iter_mut().zip(cols.iter()) {
        t.clear();
        t.extend_from_slice(c);
    }
    // the proposals' normals, a column per moving coordinate
    // (vectorised draws), and the uniforms of the accept step
    // (both written whole by the fills)
    z.resize(active.len() * len, 0.0);
    crate::filter::kernel::fill_normals(&mut rng, z);
    log_u.resize(len, 0.0);
    crate::filter::kernel::fill_log_uniforms(&mut rng, log_u);
    // theta_k += scale * sum_{s <= r} L[r][s] z_s, a column at a
    // time (the sum in the same order as per particle)
    step.resize(len, 0.0);
    for (r, &k) in active.iter().enumerate() {
        step.fill(0.0);
        for (s, lrs) in chol[r].iter().take(r + 1).enumerate() {
            for (acc, zs) in step.iter_mut().zip(&z[s * len..(s + 1) * len]) {
                *acc += lrs * zs;
            }
        }
        for (t, d) in theta[k].iter_mut().zip(step.iter()) {
            *t += scale * d;
        }
    }
    // The prior is on the state at t = 0: a moving particle's
    // position is checked where its track was then (the target
    // follows samples back along the track, exact for q = 0),
    // so an emitter that has left the initial box is still
    // reachable.
    keep.clear();
    keep.resize(len, true);
    for &k in active.iter() {
        let (b_lo, b_hi) = bounds[k];
        if moving && k < 3 {
            let (p, v) = (&theta[k], &theta[3 + k]);
            for ((kp, x), u) in keep.iter_mut().zip(p).zip(v) {
                let at0 = x - u * t_now;
                *kp &= at0 >= b_lo && at0 <= b_hi;
            }
        } else {
            for (kp, x) in keep.iter_mut().zip(&theta[k]) {
                *kp &= *x >= b_lo && *x <= b_hi;
            }
        }
    }
    if let Some(screen) = plan.screen {
        return delayed_acceptance(screen, d, (&mut cols, ll_past, pending, rows.as_mut()), buf, &mut rng);
    }
    past.resize(len, 0.0);
    cur.resize(len, 0.0);
    let evaluated = {
        let pos = [&theta[0][..], &theta[1][..], &theta[2][..]];
        let la = d.has_log_amp.then(|| &theta[d.dim - 1][..]);
        if moving {
            let track = Some(([&theta[3][..], &theta[4][..], &theta[5][..]], t_now));
            d.target.columns(d.history, d.model, pos, la, track, past, cur);
            None
        } else {
            exact_columns(d, pos, la, past, cur, rows.is_some())
        }
    };
    // the accept step as selects, column by column (the
    // decisions are coin flips: a branch per particle would
    // mispredict half the time)
    for j in 0..len {
        let old = ll_past[j] + d.phi * nan_to_neg_inf(pending[j]);
        let new = past[j] + d.phi * cur[j];
        keep[j] &= new.is_finite() && log_u[j] < new - old;
    }
    let accepted = keep.iter().filter(|&&a| a).count() as u64;
    if let (Some(rows), Some(from)) = (rows.as_mut(), evaluated.as_ref()) {
        for j in (0..len).filter(|&j| keep[j]) {
            rows.take(j, from, j, [theta[0][j], theta[1][j], theta[2][j]]);
        }
    }
    for (col, t) in cols.iter_mut().zip(theta.iter()) {
        select_into(col, t, keep);
    }
    select_into(ll_past, past, keep);
    select_into(pending, cur, keep);
    (accepted, len as u64)
}

/// One chunk of an MCMC sweep: its slices of the state columns, of the
/// completed ticks' and of the open tick's log-likelihoods, its stream, and
/// its particles' running phase rows when the target is the tick's own.
pub(in crate::filter) type SweepChunk<'a> = (
    (((Vec<&'a mut [f64]>, &'a mut [f64]), &'a mut [f64]), Xoshiro256PlusPlus),
    Option<phase::RowsChunk<'a>>,
);

/// The exact target (`Target::columns`) at points of a still emitter; with
/// `rows`, for the tick's own phase target, through [`phase::Running`],
/// whose rows it returns (the same numbers bit for bit) for the particles
/// that are moved there.
fn exact_columns<L: MeasurementModel>(
    d: DelayedChunk<'_, L>,
    pos: [&[f64]; 3],
    la: Option<&[f64]>,
    past: &mut [f64],
    cur: &mut [f64],
    rows: bool,
) -> Option<phase::Running>
where
    L::Prepared: Copy + Sync,
{
    let t = d.target;
    let degree = t.from.degree().filter(|_| rows && t.same && t.with_pending);
    let Some(degree) = degree else {
        t.columns(d.history, d.model, pos, la, None, past, cur);
        return None;
    };
    // Target::columns, its phase part by the running sums
    d.history.log_likelihood_columns(d.model, pos, la, None, past, cur);
    let m = past.len();
    let (mut from_past, mut from_all) = (vec![0.0; m], vec![0.0; m]);
    let out = phase::Running::add_log_likelihood(
        None,
        d.model,
        &t.plan_from,
        degree,
        t.noise,
        pos,
        &mut from_past,
        &mut from_all,
    );
    for i in 0..m {
        past[i] += from_past[i];
        cur[i] += from_all[i] - from_past[i];
    }
    out
}

/// The buffers of a chunk of an MCMC sweep (see [`Filter::mcmc_sweeps`]
/// and [`delayed_acceptance`]): sized at each use, reused by the chunks a
/// thread runs and across sweeps, so that a move allocates nothing once the
/// first has run and they hold a chunk's worth per thread.
#[derive(Debug, Default)]
pub(in crate::filter) struct SweepScratch {
    /// The proposals, a column per state coordinate.
    theta: Vec<Vec<f64>>,
    step: Vec<f64>,
    keep: Vec<bool>,
    z: Vec<f64>,
    log_u: Vec<f64>,
    past: Vec<f64>,
    cur: Vec<f64>,
    cur_new: Vec<f64>,
    q_new: Vec<f64>,
    q_old: Vec<f64>,
    ratio: Vec<f64>,
    passed: Vec<usize>,
    gathered: Vec<Vec<f64>>,
    log_u2: Vec<f64>,
}

/// What a chunk of a delayed-acceptance sweep reads.
pub(in crate::filter) struct DelayedChunk<'a, L: MeasurementModel> {
    history: &'a History<L::Prepared>,
    model: &'a L,
    target: &'a Target<L::Prepared>,
    phi: f64,
    dim: usize,
    has_log_amp: bool,
    /// The screen stands for the whole tempered target (a phase target's
    /// fit, [`Filter::fitted_screen`]), not for the completed ticks with the
    /// open tick exact.
    whole_screen: bool,
}

// by hand: a derive would ask L: Copy, and only references are copied
impl<L: MeasurementModel> Clone for DelayedChunk<'_, L> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<L: MeasurementModel> Copy for DelayedChunk<'_, L> {}

/// What a delayed-acceptance chunk changes: its state columns, its
/// completed ticks' and open tick's log-likelihoods, its phase rows.
pub(in crate::filter) type DelayedState<'a, 'r> = (
    &'a mut [&'r mut [f64]],
    &'a mut [f64],
    &'a mut [f64],
    Option<&'a mut phase::RowsChunk<'r>>,
);

/// One chunk of a Metropolis sweep with delayed acceptance (Christen & Fox
/// 2005). With the exact log-target t = ll_past + phi ll_open and the screen
/// s = q + phi ll_open (q: the quadratic expansion of the completed ticks,
/// `screen`; the open tick exact), a proposal passes the first stage with
/// probability min(1, exp(s' - s)) and is then accepted with probability
/// min(1, exp((t' - t) - (s' - s))): the product is a Metropolis-Hastings
/// kernel with the same invariant target, as the screen is a fixed function
/// during the sweep. Only the proposals that pass are evaluated on the raw
/// history (gathered into dense columns). `theta` holds the proposals,
/// `keep` whether they are inside the prior, `log_u` the first stage's
/// uniforms; the second stage's are drawn here. Returns (accepted, proposals
/// evaluated exactly).
pub(in crate::filter) fn delayed_acceptance<L: MeasurementModel>(
    screen: &history::TaylorSummary,
    c: DelayedChunk<'_, L>,
    (cols, ll_past, pending, mut rows): DelayedState<'_, '_>,
    buf: &mut SweepScratch,
    rng: &mut Xoshiro256PlusPlus,
) -> (u64, u64)
where
    L::Prepared: Copy + Sync,
{
    let len = ll_past.len();
    let SweepScratch {
        theta,
        keep,
        log_u,
        past,
        cur,
        cur_new,
        q_new,
        q_old,
        ratio,
        passed,
        gathered,
        log_u2,
        ..
    } = buf;
    let la_new = c.has_log_amp.then(|| &theta[c.dim - 1][..]);
    let pos_new = [&theta[0][..], &theta[1][..], &theta[2][..]];
    // every element written below (the columns' passes add into zeros)
    let zeroed = |v: &mut Vec<f64>, n: usize| {
        v.clear();
        v.resize(n, 0.0);
    };
    zeroed(cur_new, len);
    if c.target.with_pending && !c.whole_screen {
        c.history.pending_columns(c.model, pos_new, la_new, cur_new);
    }
    zeroed(q_new, len);
    screen.add_columns(pos_new, la_new, q_new);
    zeroed(q_old, len);
    {
        let la_old = c.has_log_amp.then(|| &cols[c.dim - 1][..]);
        screen.add_columns([&cols[0][..], &cols[1][..], &cols[2][..]], la_old, q_old);
    }
    // first stage: the screen's ratio
    passed.clear();
    ratio.resize(len, 0.0);
    for j in 0..len {
        let d = if c.whole_screen {
            q_new[j] - q_old[j]
        } else {
            (q_new[j] + c.phi * cur_new[j]) - (q_old[j] + c.phi * nan_to_neg_inf(pending[j]))
        };
        ratio[j] = d;
        if keep[j] && cur_new[j].is_finite() && log_u[j] < d {
            passed.push(j);
        }
    }
    if passed.is_empty() {
        return (0, 0);
    }
    // second stage: the exact target at the proposals that passed
    let m = passed.len();
    gathered.resize_with(theta.len(), Vec::new);
    for (g, t) in gathered.iter_mut().zip(theta.iter()) {
        g.clear();
        g.extend(passed.iter().map(|&j| t[j]));
    }
    past.resize(m, 0.0);
    let mut evaluated = None;
    {
        let pos = [&gathered[0][..], &gathered[1][..], &gathered[2][..]];
        let la = c.has_log_amp.then(|| &gathered[c.dim - 1][..]);
        if c.whole_screen {
            // the whole target at the survivors, phase parts included
            cur.clear();
            cur.resize(m, 0.0);
            evaluated = exact_columns(c, pos, la, &mut past[..m], &mut cur[..m], rows.is_some());
        } else {
            // (the open tick's terms at the survivors are the screen's:
            // the amplitude target has no phase parts, so
            // `Target::columns` would add only the completed ticks to them)
            debug_assert!(!c.target.has_phase());
            c.history.past_columns(c.model, pos, la, &mut past[..m]);
            cur.clear();
            cur.extend(passed.iter().map(|&j| cur_new[j]));
        }
    }
    log_u2.resize(m, 0.0);
    crate::filter::kernel::fill_log_uniforms(rng, &mut log_u2[..m]);
    let mut accepted = 0;
    for (i, &j) in passed.iter().enumerate() {
        let old = ll_past[j] + c.phi * nan_to_neg_inf(pending[j]);
        let new = past[i] + c.phi * cur[i];
        // an old point outside the target (old = -inf) passes the screen
        // with an infinite ratio: any finite proposal is then accepted
        let correction = if old == f64::NEG_INFINITY {
            0.0
        } else {
            (new - old) - ratio[j]
        };
        if new.is_finite() && log_u2[i] < correction {
            if let (Some(rows), Some(from)) = (rows.as_deref_mut(), evaluated.as_ref()) {
                rows.take(j, from, i, [theta[0][j], theta[1][j], theta[2][j]]);
            }
            for (col, t) in cols.iter_mut().zip(theta.iter()) {
                col[j] = t[j];
            }
            ll_past[j] = past[i];
            pending[j] = cur[i];
            accepted += 1;
        }
    }
    (accepted, m as u64)
}
