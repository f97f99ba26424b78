//! The [`Assimilator`]: the daemon's filter logic as a pure state machine
//! (module docs of [`super`]): samples in, through the edge
//! ([`Admission::admit`]) and the tick schedule ([`super::ticks::Ticks`]),
//! into the filter; estimates, health and snapshots out.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Instant;

use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};
use tracing::{debug, info, warn};

use super::checkpoint::CheckpointError;
use super::health::{
    DivergenceMonitor, DivergencePolicy, Judgement, ReceiverRecord, ReceiverState, Receivers, Verdict,
};
use super::ticks::{CloseReason, OpenTickSnapshot, Place, Ticks, TicksSnapshot};
use super::warn::Warner;
use super::{Admission, Counters, Raw, Reject, SCORE_PARTICLES};
use crate::eval::setup::EmitterFilter;
use crate::filter::motion::MotionModel;
use crate::filter::{Estimate, Filter, FilterState};
use crate::model::measurement::{MeasurementModel, Observation, PreparedSample};
use crate::model::motion::Motion;
use crate::model::scenario::Scenario;
use crate::service::wire::{
    self, CheckpointHealth, DivergenceHealth, EstimateMsg, EstimateStatus, HealthMsg, HealthStatus, Message,
    ReceiverHealth, SampleMsg,
};

/// Scratch columns for residual scores of a subset of particles.
#[derive(Debug, Default)]
struct ScoreScratch {
    cols: [Vec<f64>; 3],
    log_amp: Vec<f64>,
    logw: Vec<f64>,
    ll: Vec<f64>,
    /// exp() terms of the log-sum-exps.
    w: Vec<f64>,
}

/// The daemon's filter logic, free of I/O: feed it samples and the time,
/// publish what it returns.
pub struct Assimilator {
    scenario: String,
    dt_s: f64,
    filter: EmitterFilter,
    static_motion: bool,
    reorder_window_s: f64,
    /// Which tick is open, what waits for later ticks, in which order
    /// samples are assimilated, when a tick closes.
    ticks: Ticks,
    /// Validation at the edge, duplicates included.
    admission: Admission,
    receivers: Receivers,
    monitor: DivergenceMonitor,
    counters: Counters,
    samples_total: u64,
    last_ess: Option<f64>,
    /// The last estimate's status and the filter's check of itself then,
    /// for health (not checkpointed: the next tick sets them again).
    last_check: Option<(EstimateStatus, crate::filter::consistency::Consistency)>,
    /// Rejections logged, per reason.
    warned: Warner<Reject>,
    scratch: ScoreScratch,
    /// Overload policy: merge ticks into one update while set.
    catch_up: bool,
    /// Ticks closed into the next one's update, not yet weighted.
    merged: Option<Merged>,
    /// The scenario's particle count, and the count the overload policy
    /// asks for (applied between ticks).
    configured_particles: usize,
    particle_target: Option<usize>,
}

/// Most ticks one merged update takes (overload policy).
pub const MAX_MERGED_TICKS: u32 = 8;

/// Ticks closed without their own update while the filter catches up:
/// their samples are assimilated (each at its own time, the weights on the
/// particles' paths) and weighted with the next tick's.
#[derive(Debug, Clone, Default)]
struct Merged {
    ticks: u32,
    all_delivered: bool,
    contributors: BTreeSet<String>,
    scores: Vec<(String, f64)>,
    samples: Vec<Observation>,
}

impl Assimilator {
    /// The scenario's filter seeded for run `run_seed` (the twin's
    /// [`crate::eval::setup::build_filter`]), expecting the scenario's receivers.
    pub fn new(scenario: &Scenario, run_seed: u64) -> Self {
        Self::with_filter(scenario, crate::eval::setup::build_filter(scenario, run_seed))
    }

    /// Around a given filter.
    pub fn with_filter(scenario: &Scenario, filter: EmitterFilter) -> Self {
        let d = &scenario.daemon;
        Self {
            scenario: scenario.name.clone(),
            dt_s: scenario.dt_s,
            static_motion: filter.motion().is_static(),
            filter,
            reorder_window_s: d.reorder_window_s,
            ticks: Ticks::new(scenario),
            admission: Admission::new(scenario),
            receivers: Receivers::new(scenario),
            monitor: DivergenceMonitor::new(DivergencePolicy::from_scenario(scenario)),
            counters: Counters::default(),
            samples_total: 0,
            last_ess: None,
            last_check: None,
            warned: Warner::new(),
            scratch: ScoreScratch::default(),
            catch_up: false,
            merged: None,
            configured_particles: scenario.filter.particles,
            particle_target: None,
        }
    }

    /// Overload policy: run the filter with `n` particles from the next
    /// tick boundary on (clamped to 1..= the scenario's count): fewer
    /// while one update alone takes too long, the scenario's again once
    /// the filter keeps up. The cloud is resampled to the new size
    /// ([`Filter::resize`]).
    pub fn set_particles(&mut self, n: usize) {
        let n = n.clamp(1, self.configured_particles);
        self.particle_target = (n != self.filter.state().particles.len()).then_some(n);
    }

    /// A weighted subsample of at most `k` particles of the cloud (every
    /// m-th, m = ceil(N / k), weights renormalised; see
    /// [`wire::CloudMsg`]) for tick `seq`, or `None` for `k == 0` or a
    /// cloud without a finite weight. Reads the cloud only.
    pub fn cloud(&self, seq: u64, k: usize) -> Option<wire::CloudMsg> {
        let p = &self.filter.state().particles;
        let n = p.len();
        if k == 0 || n == 0 {
            return None;
        }
        let stride = n.div_ceil(k);
        let max = crate::filter::kernel::max_of(&p.logw);
        if !max.is_finite() {
            return None;
        }
        let idx = (0..n).step_by(stride);
        let positions_m: Vec<[f64; 3]> = idx.clone().map(|i| p.position(i)).collect();
        let mut weights: Vec<f64> = idx.map(|i| (p.logw[i] - max).exp()).collect();
        let sum: f64 = weights.iter().sum();
        if !(sum.is_finite() && sum > 0.0) {
            return None;
        }
        weights.iter_mut().for_each(|w| *w /= sum);
        Some(wire::CloudMsg {
            version: wire::WIRE_VERSION,
            scenario: self.scenario.clone(),
            seq,
            t_s: self.filter.time_s(),
            particles_total: n as u64,
            positions_m,
            weights,
        })
    }

    /// The particles the filter runs with now, and the scenario's count.
    pub fn particles(&self) -> (usize, usize) {
        (self.filter.state().particles.len(), self.configured_particles)
    }

    /// Apply a pending particle count (between ticks only).
    fn apply_particle_target(&mut self) {
        if let Some(n) = self.particle_target {
            let from = self.filter.state().particles.len();
            if self.filter.resize(n) {
                self.particle_target = None;
                if n < from {
                    self.counters.particle_cuts += 1;
                } else {
                    self.counters.particle_restores += 1;
                }
                info!(from, to = n, "particle count changed (overload policy)");
            }
        }
    }

    /// Overload policy: while `on` (the driver sets it while the filter is
    /// behind and more samples are queued), a closing tick is merged into
    /// the next (one weighting, resampling and
    /// rejuvenation for both, at most [`MAX_MERGED_TICKS`]), so the cost
    /// per tick falls until the filter has caught up. The merged estimate
    /// carries the last tick's number and all the ticks' samples.
    pub fn set_catch_up(&mut self, on: bool) {
        self.catch_up = on;
    }

    /// Whether ticks are being merged.
    pub fn catching_up(&self) -> bool {
        self.catch_up
    }

    /// Run the filter's deferred work of the last tick ([`Filter::settle`]):
    /// called once its estimate has been handed to the publisher.
    pub fn run_deferred(&mut self) {
        self.filter.settle();
    }

    /// Whether the state can be checkpointed now: not in the middle of a
    /// merged update (the snapshot does not hold one).
    pub fn checkpointable(&self) -> bool {
        self.merged.is_none()
    }

    /// Count `n` samples refused before they reached the daemon's logic
    /// (the queue to the filter thread was full).
    pub fn count_overflow(&mut self, n: u64) {
        if n > 0 {
            self.counters.received += n;
            *self.counters.rejected.entry(Reject::Overflow).or_insert(0) += n;
        }
    }

    pub fn filter(&self) -> &EmitterFilter {
        &self.filter
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The receivers' records (counts, last step).
    pub fn receivers(&self) -> &Receivers {
        &self.receivers
    }

    pub fn monitor(&self) -> &DivergenceMonitor {
        &self.monitor
    }

    /// The state of one receiver at `now`.
    pub fn receiver_state(&self, id: &str, now: Instant) -> Option<ReceiverState> {
        self.receivers.state(id, now)
    }

    /// Samples assimilated since the first start.
    pub fn samples_total(&self) -> u64 {
        self.samples_total
    }

    /// The last tick closed.
    pub fn last_closed(&self) -> Option<u64> {
        self.ticks.last_closed()
    }

    /// The tick open, if any.
    pub fn open_tick(&self) -> Option<u64> {
        self.ticks.open_seq()
    }

    /// When [`Self::poll`] should be called next: the open tick's timeout,
    /// or the moment a receiver it waits for turns stale.
    pub fn deadline(&self, now: Instant) -> Option<Instant> {
        self.ticks.deadline(&self.receivers, now)
    }

    fn reject(&mut self, reason: Reject, receiver: &str, detail: &dyn std::fmt::Display, now: Instant) {
        let n = self.counters.rejected.entry(reason).or_insert(0);
        *n += 1;
        let count = *n;
        if let Some(r) = self.receivers.record_mut(receiver) {
            r.rejected += 1;
        }
        if let Some(suppressed) = self.warned.due(reason, now) {
            warn!(reason = reason.as_str(), receiver, count, suppressed, detail = %detail, "dropped sample");
        }
    }

    /// A sample as it came off the network: key, zenoh encoding, bytes.
    /// Everything is validated at the edge ([`Admission::admit`]).
    pub fn offer_payload(&mut self, key: &str, encoding: &str, payload: &[u8], now: Instant) -> Vec<EstimateMsg> {
        self.offer_raw(Raw::Payload { key, encoding, payload }, now)
    }

    /// A decoded sample message.
    pub fn offer_sample(&mut self, msg: &SampleMsg, now: Instant) -> Vec<EstimateMsg> {
        self.offer_raw(Raw::Message(msg), now)
    }

    /// One observation (the typed entry point; tests use it directly).
    pub fn offer(&mut self, obs: Observation, now: Instant) -> Vec<EstimateMsg> {
        self.offer_raw(Raw::Observation(&obs), now)
    }

    /// Count the sample, admit it or count why not, route it to its tick,
    /// and close what is then due.
    fn offer_raw(&mut self, raw: Raw<'_>, now: Instant) -> Vec<EstimateMsg> {
        self.counters.received += 1;
        match self
            .admission
            .admit(raw, self.filter.time_s(), &mut self.receivers, now)
        {
            Ok(obs) => self.route(obs, now),
            Err(r) => self.reject(r.reason, &r.receiver, &r.detail, now),
        }
        let mut out = Vec::new();
        self.settle(now, &mut out);
        out
    }

    /// An admitted sample: scored and dropped while its receiver is left
    /// out, otherwise to the open tick, as late, or buffered for a later one.
    fn route(&mut self, obs: Observation, now: Instant) {
        let seq = obs.seq;
        if self.receivers.is_excluded(&obs.receiver, now) {
            if self.ticks.place(seq) == Place::Open {
                let score = self.score(&obs);
                self.ticks.add_score(obs.receiver.clone(), score);
            }
            let detail = format!("seq {seq}: left out for bad residuals");
            self.reject(Reject::Excluded, &obs.receiver.clone(), &detail, now);
            return;
        }
        match self.ticks.place(seq) {
            Place::Open => self.deliver(obs, now),
            Place::Late => self.late(obs, now),
            Place::Later => self.ticks.buffer(obs, now),
        }
    }

    /// Close the open tick if it is due (timeout, stale receivers), and any
    /// buffered tick that is then due.
    pub fn poll(&mut self, now: Instant) -> Vec<EstimateMsg> {
        let mut out = Vec::new();
        self.settle(now, &mut out);
        out
    }

    /// Close every tick with data, in order (on shutdown).
    pub fn flush(&mut self, now: Instant) -> Vec<EstimateMsg> {
        let mut out = Vec::new();
        loop {
            if self.ticks.open_seq().is_none() && !self.open_next(now, true) {
                break;
            }
            out.extend(self.close(CloseReason::Shutdown, now));
        }
        // late samples between ticks with no tick after them: a final
        // estimate that repeats the last tick's number
        if self.ticks.open_carried(now) {
            out.extend(self.close(CloseReason::Shutdown, now));
        }
        out
    }

    fn assimilate(&mut self, obs: &Observation) {
        self.filter.assimilate(obs);
        self.counters.assimilated += 1;
        self.samples_total += 1;
        if let Some(r) = self.receivers.record_mut(&obs.receiver) {
            r.used += 1;
        }
    }

    /// ln sum_i w_i p(obs | x_i) over the cloud before the open tick's data
    /// (the weights are those of the last tick), on at most
    /// [`SCORE_PARTICLES`] particles (a systematic subset beyond).
    fn score(&mut self, obs: &Observation) -> f64 {
        let p = &self.filter.state().particles;
        let n = p.len();
        if n == 0 {
            return f64::NEG_INFINITY;
        }
        let prepared: PreparedSample = self.filter.model().prepare(obs);
        let stride = n.div_ceil(SCORE_PARTICLES).max(1);
        let s = &mut self.scratch;
        // the whole cloud when it is small enough: no copy
        let (cols, logw, la): ([&[f64]; 3], &[f64], Option<&[f64]>) = if stride == 1 {
            ([&p.pos[0], &p.pos[1], &p.pos[2]], &p.logw, p.log_amp.as_deref())
        } else {
            let idx = (0..n).step_by(stride);
            for c in 0..3 {
                s.cols[c].clear();
                s.cols[c].extend(idx.clone().map(|i| p.pos[c][i]));
            }
            s.logw.clear();
            s.logw.extend(idx.clone().map(|i| p.logw[i]));
            let la = p.log_amp.as_ref().map(|la| {
                s.log_amp.clear();
                s.log_amp.extend(idx.clone().map(|i| la[i]));
                &s.log_amp[..]
            });
            ([&s.cols[0], &s.cols[1], &s.cols[2]], &s.logw, la)
        };
        s.ll.clear();
        s.ll.extend_from_slice(logw); // ln w_i + ln p(obs | x_i)
        crate::filter::kernel::likelihood::add_log_likelihood(
            self.filter.model(),
            &prepared,
            cols[0],
            cols[1],
            cols[2],
            la,
            &mut s.ll,
        );
        let joint = log_sum_exp(&s.ll, &mut s.w);
        let norm = log_sum_exp(logw, &mut s.w);
        let score = joint - norm;
        if score.is_nan() {
            f64::NEG_INFINITY
        } else {
            score
        }
    }

    /// A sample of a tick already closed (or older than the open one).
    fn late(&mut self, obs: Observation, now: Instant) {
        let age_s = self.filter.time_s() - obs.t_s;
        if !self.static_motion && age_s > self.reorder_window_s {
            let detail = format!(
                "seq {} is {age_s} s behind the filter (daemon.reorder_window_s {})",
                obs.seq, self.reorder_window_s
            );
            self.reject(Reject::TooLate, &obs.receiver.clone(), &detail, now);
            return;
        }
        self.assimilate(&obs);
        self.counters.late_assimilated += 1;
        if let Some(r) = self.receivers.record_mut(&obs.receiver) {
            r.late += 1;
        }
        debug!(receiver = %obs.receiver, seq = obs.seq, age_s, "late sample assimilated");
        self.ticks.record(obs);
    }

    /// Open the lowest buffered tick if [`Ticks::open_next`] says so
    /// (always when `force`, if there is one): advance the filter to its
    /// time and deliver its samples. False if none opened.
    fn open_next(&mut self, now: Instant, force: bool) -> bool {
        let Some(opened) = self.ticks.open_next(&self.receivers, now, force) else {
            return false;
        };
        self.filter.advance_to(opened.seq as f64 * self.dt_s);
        for obs in opened.samples {
            self.deliver(obs, now);
        }
        true
    }

    /// A sample of the open tick: score it, hand it to the schedule, and
    /// assimilate whatever that makes ready.
    fn deliver(&mut self, obs: Observation, now: Instant) {
        let score = self.score(&obs);
        self.ticks.deliver(obs, score);
        self.release(now);
    }

    /// Assimilate the held samples whose turn has come.
    fn release(&mut self, now: Instant) {
        for obs in self.ticks.release(&self.receivers, now) {
            self.assimilate(&obs);
            self.ticks.record(obs);
        }
    }

    fn settle(&mut self, now: Instant, out: &mut Vec<EstimateMsg>) {
        loop {
            if self.ticks.open_seq().is_none() && !self.open_next(now, false) {
                return;
            }
            // receivers that turned stale may release held samples
            self.release(now);
            match self.ticks.close_reason(&self.receivers, now) {
                Some(reason) => out.extend(self.close(reason, now)),
                None => return,
            }
        }
    }

    fn close(&mut self, reason: CloseReason, now: Instant) -> Option<EstimateMsg> {
        for obs in self.ticks.release_all() {
            self.assimilate(&obs);
            self.ticks.record(obs);
        }
        let mut o = self.ticks.close()?;
        let mut all = o.all_delivered;
        // the driver sets catch_up only while more samples are queued
        let merge_more = self.catch_up
            && reason != CloseReason::Shutdown
            && self.merged.as_ref().map_or(0, |m| m.ticks) + 1 < MAX_MERGED_TICKS;
        if merge_more {
            let m = self.merged.get_or_insert_with(|| Merged {
                all_delivered: true,
                ..Merged::default()
            });
            m.ticks += 1;
            m.all_delivered &= all;
            m.contributors.append(&mut o.receivers);
            m.scores.append(&mut o.scores);
            m.samples.append(&mut o.samples);
            self.counters.merged_ticks += 1;
            let key = format!("{reason:?}").to_lowercase();
            *self.counters.ticks.entry(key).or_insert(0) += 1;
            debug!(seq = o.seq, close = ?reason, "tick merged into the next (catching up)");
            return None;
        }
        if let Some(mut m) = self.merged.take() {
            all &= m.all_delivered;
            o.receivers.append(&mut m.contributors);
            m.scores.append(&mut o.scores);
            o.scores = m.scores;
            m.samples.append(&mut o.samples);
            o.samples = m.samples;
        }
        let mut estimate = self.filter.end_tick();
        self.apply_particle_target();
        let mut status = EstimateStatus::from_filter(estimate.status, all);
        // When the tick's median residual score is itself far below the
        // expected evidence per sample, the cloud is wrong, not a receiver:
        // nobody is judged, and the divergence monitor decides.
        let finite: Vec<f64> = o.scores.iter().map(|(_, s)| *s).filter(|s| s.is_finite()).collect();
        let cloud_wrong = !finite.is_empty()
            && self
                .monitor
                .expectation()
                .is_some_and(|m| crate::service::daemon::health::median(&finite) < m - self.monitor.policy.nats);
        let judgement = if cloud_wrong {
            Judgement::default()
        } else {
            self.receivers.judge(&o.scores, now)
        };
        for ex in &judgement.exclusions {
            self.counters.exclusions += 1;
            warn!(receiver = %ex.receiver, seq = o.seq, deficit_nats = ex.deficit_nats,
                  for_s = ex.until.saturating_duration_since(now).as_secs_f64(),
                  "receiver left out: persistently bad residuals");
        }
        // a bad receiver explains the tick's surprise: not the filter's
        let verdict = match judgement.bad {
            0 => self
                .monitor
                .observe(estimate.log_evidence, estimate.samples, estimate.ess),
            _ => Verdict::Sound,
        };
        match verdict {
            Verdict::Lost => {
                warn!(seq = o.seq, log_evidence = estimate.log_evidence, ess = estimate.ess,
                      expectation = ?self.monitor.expectation(), "filter lost: re-initialising from the prior and this tick's data");
                estimate = self.recover(&o.samples);
                self.counters.recoveries += 1;
            }
            Verdict::Suspicious => {
                debug!(
                    seq = o.seq,
                    log_evidence = estimate.log_evidence,
                    run = self.monitor.suspicious_run,
                    "suspicious tick"
                );
            }
            Verdict::Sound => {}
        }
        if self.monitor.recovering {
            status = EstimateStatus::Lost;
        }
        self.last_ess = Some(estimate.ess);
        self.last_check = estimate.consistency.clone().map(|c| (status, c));
        let key = format!("{reason:?}").to_lowercase();
        *self.counters.ticks.entry(key).or_insert(0) += 1;
        let msg = EstimateMsg::from_estimate(
            &self.scenario,
            o.seq,
            &estimate,
            self.samples_total,
            o.receivers.into_iter().collect(),
            status,
        );
        if let Err(e) = msg.check_finite() {
            self.counters.non_finite_estimates += 1;
            warn!(seq = o.seq, reason = %e, "estimate not published");
            return None;
        }
        debug!(seq = o.seq, close = ?reason, samples = msg.samples_tick, status = %status, "tick closed");
        Some(msg)
    }

    /// Re-initialise the filter from the prior (a fresh cloud drawn from
    /// the filter's own RNG stream) and assimilate the tick's samples into
    /// it; the filter's time, step and counters carry on.
    fn recover(&mut self, samples: &[Observation]) -> Estimate {
        let estimate = self.filter.reinitialise_with(samples);
        self.monitor.recovered();
        estimate
    }

    /// The health at `now` (uptime, estimates and checkpoints are the
    /// caller's: zero and empty here).
    pub fn health(&self, now: Instant) -> HealthMsg {
        let judged = |id: &str| {
            let chain = crate::model::propagation::stable_hash(id);
            let (_, c) = self.last_check.as_ref()?;
            let r = c.receivers.iter().find(|r| r.chain == chain)?;
            let finite = r.amplitude.is_finite() && r.phase.is_none_or(f64::is_finite);
            finite.then_some(wire::ReceiverConsistencyHealth {
                samples: r.samples,
                amplitude: r.amplitude,
                phase: r.phase,
            })
        };
        let receivers: Vec<ReceiverHealth> = self
            .receivers
            .records()
            .iter()
            .map(|(id, r)| ReceiverHealth {
                id: id.clone(),
                expected: r.expected,
                state: self.receivers.state(id, now).unwrap_or(ReceiverState::Pending),
                last_seq: r.last_seq,
                last_seen_s_ago: r.last_seen.map(|t| now.saturating_duration_since(t).as_secs_f64()),
                used: r.used,
                rejected: r.rejected,
                late: r.late,
                exclusions: r.exclusions,
                excluded_for_s: r
                    .excluded_until
                    .filter(|u| *u > now)
                    .map(|u| u.saturating_duration_since(now).as_secs_f64()),
                last_deficit_nats: r.last_deficit_nats,
                consistency: judged(id),
            })
            .collect();
        let last_status = self.last_check.as_ref().map(|(s, _)| *s);
        let expected: Vec<&ReceiverHealth> = receivers.iter().filter(|r| r.expected).collect();
        let live = expected.iter().filter(|r| r.state.awaited()).count();
        let status = if self.monitor.recovering {
            HealthStatus::Lost
        } else if !expected.is_empty() && expected.iter().all(|r| r.state == ReceiverState::Stale) {
            // every receiver went quiet with the filter sound: a run that
            // ended, not a divergence
            HealthStatus::Idle
        } else if live == 0 {
            HealthStatus::Lost
        } else if last_status == Some(EstimateStatus::Inconsistent) {
            // the receivers deliver, but what they deliver does not fit
            // the model the estimate rests on
            HealthStatus::Inconsistent
        } else if last_status == Some(EstimateStatus::EmitterSilent) {
            HealthStatus::EmitterSilent
        } else if expected.iter().all(|r| r.state == ReceiverState::Active) {
            HealthStatus::Ok
        } else {
            HealthStatus::Degraded
        };
        HealthMsg {
            version: wire::WIRE_VERSION,
            scenario: self.scenario.clone(),
            status,
            uptime_s: 0.0,
            last_tick: self.ticks.last_closed(),
            filter_t_s: self.filter.time_s(),
            ess: self.last_ess.filter(|e| e.is_finite()),
            particles: self.filter.state().particles.len() as u64,
            estimates: 0,
            counters: self.counters.to_health(),
            receivers,
            divergence: DivergenceHealth {
                expectation_per_sample: self.monitor.expectation(),
                last_per_sample: self.monitor.last_per_sample,
                suspicious_run: self.monitor.suspicious_run,
                recovering: self.monitor.recovering,
            },
            checkpoint: CheckpointHealth::default(),
            phase: self
                .filter
                .config()
                .phase
                .as_ref()
                .zip(self.filter.stage())
                .map(|(c, stage)| {
                    let st = self.filter.state();
                    wire::PhaseHealth {
                        stage,
                        stage_ticks: c
                            .ladder
                            .iter()
                            .enumerate()
                            .map(|(i, s)| (*s, st.counters.stage_ticks.get(i).copied().unwrap_or(0)))
                            .collect(),
                        fallbacks: st.counters.stage_fallbacks,
                        slips: st.counters.phase_slips,
                        segments: self.filter.phase_segments() as u64,
                    }
                }),
            failover: None,
            overload: wire::OverloadHealth {
                merged_ticks: self.counters.merged_ticks,
                particles_configured: self.configured_particles as u64,
                particle_cuts: self.counters.particle_cuts,
                particle_restores: self.counters.particle_restores,
                overflowed: self.counters.rejected_for(Reject::Overflow),
                ..Default::default()
            },
            served_by: None,
            consistency: self.last_check.as_ref().map(|(status, c)| wire::ConsistencyHealth {
                last_status: *status,
                inflation: c.inflation.min(f64::MAX),
                silent_samples: c.silent_samples,
            }),
        }
    }

    /// The whole state, for a checkpoint.
    pub fn snapshot(&self) -> Snapshot {
        let TicksSnapshot {
            open,
            buffer,
            last_closed,
            carried,
            carried_samples,
        } = self.ticks.snapshot();
        Snapshot {
            filter: self.filter.state().clone(),
            open,
            buffer,
            last_closed,
            carried,
            carried_samples,
            seen: self.admission.seen_snapshot(),
            receivers: self.receivers.records().clone(),
            monitor: self.monitor.clone(),
            counters: self.counters.clone(),
            samples_total: self.samples_total,
            last_ess: self.last_ess,
        }
    }

    /// Rebuild from a checkpoint's snapshot; the clock restarts at `now`
    /// (every receiver is pending again, an open tick's timeout restarts).
    ///
    /// # Errors
    /// [`CheckpointError::Inconsistent`] when the snapshot does not fit the
    /// scenario's filter (particle count, state columns, non-finite values).
    pub fn restore(scenario: &Scenario, snap: Snapshot, now: Instant) -> Result<Self, CheckpointError> {
        let mut config = crate::eval::setup::filter_config(scenario);
        // a cloud shed by the overload policy has fewer particles
        let held = snap.filter.particles.len();
        if (1..config.particles).contains(&held) {
            config.particles = held;
        }
        let motion = Motion::from_scenario(scenario);
        let model = crate::model::measurement::EmitterModel::from_scenario(scenario);
        let filter = Filter::from_state(config, motion, model, snap.filter)?;
        let mut a = Self::with_filter(scenario, filter);
        let ticks = TicksSnapshot {
            open: snap.open,
            buffer: snap.buffer,
            last_closed: snap.last_closed,
            carried: snap.carried,
            carried_samples: snap.carried_samples,
        };
        a.ticks = Ticks::restore(scenario, ticks, now);
        a.admission.restore_seen(snap.seen);
        a.receivers = Receivers::restore(scenario, snap.receivers);
        a.monitor = snap.monitor;
        a.monitor.policy = DivergencePolicy::from_scenario(scenario);
        a.counters = snap.counters;
        a.samples_total = snap.samples_total;
        a.last_ess = snap.last_ess;
        Ok(a)
    }
}

/// ln sum exp of `v` with the vectorised kernels (`buf`: scratch for the
/// terms); -inf when empty or all -inf; a NaN entry counts as -inf.
fn log_sum_exp(v: &[f64], buf: &mut Vec<f64>) -> f64 {
    let max = crate::filter::kernel::max_of(v);
    if !max.is_finite() {
        return max;
    }
    buf.resize(v.len(), 0.0);
    max + crate::filter::kernel::exp_shifted(v, buf, max).ln()
}

/// The [`Assimilator`]'s whole state: the body of a checkpoint file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    pub filter: FilterState<PreparedSample, Xoshiro256PlusPlus>,
    pub open: Option<OpenTickSnapshot>,
    pub buffer: Vec<(u64, Vec<Observation>)>,
    pub last_closed: Option<u64>,
    pub carried: BTreeSet<String>,
    pub carried_samples: Vec<Observation>,
    pub seen: BTreeMap<String, Vec<u64>>,
    pub receivers: BTreeMap<String, ReceiverRecord>,
    pub monitor: DivergenceMonitor,
    pub counters: Counters,
    pub samples_total: u64,
    pub last_ess: Option<f64>,
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;
    use crate::eval::twin;
    use crate::service::daemon::checkpoint;
    use crate::service::keys::Topics;
    use crate::service::wire::Format;

    fn scenario(static_model: bool) -> Scenario {
        let mut text = crate::model::scenario::PAPER_TOML.to_string();
        if static_model {
            text = text.replace("method = \"paper\"", "method = \"sir\"");
        }
        Scenario::from_toml_str(&text, "test").unwrap()
    }

    #[test]
    fn complete_ticks_close_at_once_and_match_the_twin() {
        let s = scenario(false);
        let data = twin::simulate(&s, 3);
        let want = twin::run_on_data(&s, 3, &data[..5]).estimates;
        let mut a = Assimilator::new(&s, 3);
        let now = Instant::now();
        let mut got = Vec::new();
        for tick in &data[..5] {
            for (i, obs) in tick.iter().enumerate() {
                let out = a.offer(obs.clone(), now);
                assert_eq!(out.len(), usize::from(i == 3), "one estimate, on the last receiver");
                got.extend(out);
            }
        }
        assert_eq!(got.len(), 5);
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.seq, w.step);
            assert_eq!(g.mean_m, w.mean_m);
            assert_eq!(g.status, EstimateStatus::from_filter(w.status, true));
            assert_eq!(g.receivers.len(), 4);
        }
        assert_eq!(got[4].samples_total, 20);
        assert_eq!(a.counters().ticks.get("complete"), Some(&5));
    }

    #[test]
    fn a_missing_receiver_closes_on_timeout_or_when_overtaken() {
        let s = scenario(false);
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let t0 = Instant::now();
        for obs in &data[0][..3] {
            assert!(a.offer(obs.clone(), t0).is_empty());
        }
        assert_eq!(
            a.deadline(t0),
            Some(t0 + Duration::from_secs_f64(s.daemon.tick_timeout_s))
        );
        assert!(a.poll(t0 + Duration::from_millis(100)).is_empty());
        let out = a.poll(t0 + Duration::from_secs(3));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].status, EstimateStatus::Degraded);
        assert_eq!(out[0].receivers, vec!["drone1", "drone2", "drone3"]);
        // tick 2: drone4 goes on to tick 3 without tick 2: overtaken
        for obs in &data[1][..3] {
            assert!(a.offer(obs.clone(), t0).is_empty());
        }
        let out = a.offer(data[2][3].clone(), t0);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].seq, 2);
        assert_eq!(a.counters().ticks.get("overtaken"), Some(&1));
        // drone4's tick 1 is 1 s late: within the random walk's reorder window
        assert!(a.offer(data[0][3].clone(), t0).is_empty());
        assert_eq!(a.counters().late_assimilated, 1);
    }

    #[test]
    fn late_samples_beyond_the_reorder_window_are_dropped_for_a_moving_model() {
        let mut s = scenario(false);
        s.daemon.reorder_window_s = 2.5;
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let t0 = Instant::now();
        // drone4 misses ticks 1-4; the others close them by timeout
        for k in 0..4 {
            for obs in &data[k][..3] {
                a.offer(obs.clone(), t0);
            }
            assert_eq!(a.poll(t0 + Duration::from_secs(3)).len(), 1);
        }
        assert_eq!(a.filter().state().t_s, 4.0);
        // 3 s behind: dropped; 2 s behind: used (between ticks: carried)
        assert!(a.offer(data[0][3].clone(), t0).is_empty());
        assert_eq!(a.counters().rejected_for(Reject::TooLate), 1);
        assert!(a.offer(data[1][3].clone(), t0).is_empty());
        assert_eq!(a.counters().late_assimilated, 1);
        let mut out = Vec::new();
        for obs in &data[4] {
            out.extend(a.offer(obs.clone(), t0));
        }
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].samples_tick, 5);
        assert!(out[0].mean_m.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn late_samples_are_used_with_the_static_model() {
        let s = scenario(true);
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let t0 = Instant::now();
        for obs in &data[0][..3] {
            a.offer(obs.clone(), t0);
        }
        assert_eq!(a.poll(t0 + Duration::from_secs(3)).len(), 1);
        // drone4's tick 1 arrives between ticks: carried into tick 2
        assert!(a.offer(data[0][3].clone(), t0).is_empty());
        let mut out = Vec::new();
        for obs in &data[1] {
            out.extend(a.offer(obs.clone(), t0));
        }
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].samples_tick, 5);
        assert_eq!(out[0].receivers.len(), 4);
        assert_ne!(out[0].status, EstimateStatus::Degraded);
        assert_eq!(a.counters().late_assimilated, 1);
    }

    #[test]
    fn bad_samples_are_counted_and_never_reach_the_filter() {
        let s = scenario(false);
        let obs = twin::simulate(&s, 1)[0][0].clone();
        let mut a = Assimilator::new(&s, 1);
        let now = Instant::now();
        let key = Topics::new("paper").unwrap().sample("drone1").unwrap();
        let good = SampleMsg::from_observation("paper", &obs);
        let bytes = wire::encode(&good, Format::Bincode).unwrap();
        a.offer_payload(&key, "text/plain", &bytes, now);
        a.offer_payload(&key, wire::BINCODE_ENCODING, &bytes[..10], now);
        // a version after this build's (2 is today's sample version)
        let mut future = bytes.clone();
        future[0] = u8::try_from(wire::SAMPLE_VERSION + 1).unwrap();
        a.offer_payload(&key, wire::BINCODE_ENCODING, &future, now);
        let other = Topics::new("paper").unwrap().sample("drone2").unwrap();
        a.offer_payload(&other, wire::BINCODE_ENCODING, &bytes, now);
        let mut m = good.clone();
        m.scenario = "other".into();
        a.offer_sample(&m, now);
        let mut m = good.clone();
        m.receiver = "intruder".into();
        a.offer_sample(&m, now);
        let mut m = good.clone();
        m.t_s += 0.5;
        a.offer_sample(&m, now);
        let mut m = good.clone();
        m.value.re = f64::INFINITY;
        a.offer_sample(&m, now);
        let mut m = good.clone();
        m.value.re = 1e30;
        a.offer_sample(&m, now);
        let mut m = good.clone();
        m.seq = 1_000_000;
        m.t_s = 1_000_000.0;
        a.offer_sample(&m, now);
        a.offer_payload(&key, wire::BINCODE_ENCODING, &bytes, now);
        a.offer_payload(&key, wire::BINCODE_ENCODING, &bytes, now);
        let c = a.counters();
        for r in [
            Reject::Encoding,
            Reject::Decode,
            Reject::Version,
            Reject::KeyMismatch,
            Reject::WrongScenario,
            Reject::UnknownReceiver,
            Reject::TimeMismatch,
            Reject::NonFinite,
            Reject::OutOfRange,
            Reject::Future,
            Reject::Duplicate,
        ] {
            assert_eq!(c.rejected.get(&r), Some(&1), "{r:?}: {c:?}");
        }
        assert_eq!(c.received, 12);
        assert_eq!(c.assimilated, 1);
        assert_eq!(a.filter().state().pending_samples, 1);
        let h = a.health(now);
        assert_eq!(h.counters.rejected.get("out_of_range"), Some(&1));
        assert_eq!(h.counters.rejected_total, 11);
        let d1 = h.receivers.iter().find(|r| r.id == "drone1").unwrap();
        assert_eq!((d1.used, d1.state), (1, ReceiverState::Active));
    }

    #[test]
    fn each_absurd_value_is_out_of_range() {
        let s = scenario(false);
        let obs = twin::simulate(&s, 1)[0][0].clone();
        let now = Instant::now();
        type Edit = (&'static str, fn(&mut SampleMsg));
        let edits: [Edit; 6] = [
            ("value", |m| m.value.im = -2e12),
            ("position", |m| m.position_m[2] = 2e8),
            ("speed", |m| m.velocity_mps = [8e3, 8e3, 0.0]),
            ("frequency 0", |m| m.center_frequency_hz = 0.0),
            ("frequency huge", |m| m.center_frequency_hz = 5e12),
            ("gain", |m| m.lna_gain_db = -500.0),
        ];
        for (what, edit) in edits {
            let mut a = Assimilator::new(&s, 1);
            let mut m = SampleMsg::from_observation("paper", &obs);
            edit(&mut m);
            a.offer_sample(&m, now);
            assert_eq!(a.counters().rejected_for(Reject::OutOfRange), 1, "{what}");
            assert_eq!(a.counters().assimilated, 0, "{what}");
        }
    }

    #[test]
    fn unknown_receivers_are_admitted_by_policy_up_to_the_limit() {
        let mut s = scenario(true);
        s.daemon.admit_unknown_receivers = true;
        s.daemon.max_receivers = 5;
        let obs = twin::simulate(&s, 1)[0][0].clone();
        let mut a = Assimilator::new(&s, 1);
        let now = Instant::now();
        for id in ["extra1", "extra2", "extra3"] {
            let mut o = obs.clone();
            o.receiver = id.into();
            a.offer(o, now);
        }
        assert_eq!(a.counters().rejected_for(Reject::ReceiverLimit), 2);
        assert_eq!(a.receivers().len(), 5);
        // an admitted receiver outside the scenario comes last, at the close
        assert_eq!(a.filter().state().pending_samples, 0);
        let out = a.flush(now);
        assert_eq!(out[0].receivers, vec!["extra1"]);
        assert_eq!(a.counters().assimilated, 1);
        let h = a.health(now);
        let extra = h.receivers.iter().find(|r| r.id == "extra1").unwrap();
        assert!(!extra.expected);
    }

    #[test]
    fn a_sample_that_overtakes_waits_for_the_receivers_before_it() {
        let s = scenario(false);
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let now = Instant::now();
        let pending = |a: &Assimilator| a.filter().state().pending_samples;
        a.offer(data[0][2].clone(), now); // drone3 first: held
        assert_eq!(pending(&a), 0);
        a.offer(data[0][0].clone(), now); // drone1: assimilated
        assert_eq!(pending(&a), 1);
        a.offer(data[0][1].clone(), now); // drone2, then the held drone3
        assert_eq!(pending(&a), 3);
        let out = a.offer(data[0][3].clone(), now);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].samples_tick, 4);
    }

    #[test]
    fn flush_closes_what_is_open() {
        let s = scenario(false);
        let data = twin::simulate(&s, 1);
        let mut a = Assimilator::new(&s, 1);
        let now = Instant::now();
        a.offer(data[0][0].clone(), now);
        a.offer(data[1][0].clone(), now);
        let out = a.flush(now);
        assert_eq!(out.iter().map(|e| e.seq).collect::<Vec<_>>(), vec![1, 2]);
        assert!(out.iter().all(|e| e.status == EstimateStatus::Degraded));
    }

    #[test]
    fn merged_ticks_assimilate_every_sample_into_one_estimate_per_group() {
        let s = scenario(false);
        let data = twin::simulate(&s, 1);
        let now = Instant::now();
        let mut a = Assimilator::new(&s, 1);
        a.set_catch_up(true);
        let mut out = Vec::new();
        for obs in data[..20].iter().flatten() {
            out.extend(a.offer(obs.clone(), now));
        }
        // groups of MAX_MERGED_TICKS ticks: one estimate each, for the last
        let m = MAX_MERGED_TICKS as u64;
        assert_eq!(out.iter().map(|e| e.seq).collect::<Vec<_>>(), vec![m, 2 * m]);
        assert!(out.iter().all(|e| e.samples_tick == 4 * MAX_MERGED_TICKS));
        assert!(
            out.iter()
                .all(|e| e.receivers.len() == 4 && e.status != EstimateStatus::Degraded),
            "{out:?}"
        );
        assert_eq!(a.counters().merged_ticks, 2 * (m - 1) + 4);
        assert!(!a.checkpointable(), "ticks 17-20 wait for their group's update");
        // caught up: the next tick closes the group
        a.set_catch_up(false);
        for obs in &data[20] {
            out.extend(a.offer(obs.clone(), now));
        }
        let last = out.last().unwrap();
        assert_eq!((last.seq, last.samples_tick), (21, 20));
        assert_eq!(a.counters().assimilated, 84);
        assert_eq!(last.samples_total, 84);
        assert!(a.checkpointable());
        // a merged update is still an update of the same filter: the cloud
        // is where the twin's is, at 21 ticks of data
        let twin_at_21 = &twin::run_on_data(&s, 1, &data[..21]).estimates[20];
        for k in 0..2 {
            let sd = twin_at_21.cov_m2[k][k].sqrt();
            assert!((last.mean_m[k] - twin_at_21.mean_m[k]).abs() < 3.0 * sd + 3.0 * last.cov_m2[k][k].sqrt());
        }
    }

    #[test]
    fn the_particle_count_changes_between_ticks_only() {
        let s = scenario(false);
        let data = twin::simulate(&s, 1);
        let now = Instant::now();
        let mut a = Assimilator::new(&s, 1);
        let n = s.filter.particles;
        for obs in data[..3].iter().flatten() {
            a.offer(obs.clone(), now);
        }
        a.set_particles(n / 4);
        a.offer(data[3][0].clone(), now);
        assert_eq!(a.particles(), (n, n), "tick 4 is open: not yet");
        let mut out = Vec::new();
        for obs in &data[3][1..] {
            out.extend(a.offer(obs.clone(), now));
        }
        assert_eq!(
            out[0].particles, n as u64,
            "the tick that applies it ran with the old count"
        );
        assert_eq!(a.particles(), (n / 4, n));
        for obs in &data[4] {
            out.extend(a.offer(obs.clone(), now));
        }
        assert_eq!(out[1].particles, (n / 4) as u64);
        assert!(out[1].cov_m2[0][0].is_finite() && out[1].cov_m2[0][0] > 0.0);
        assert_eq!(a.counters().particle_cuts, 1);
        a.set_particles(10 * n);
        for obs in data[5..7].iter().flatten() {
            a.offer(obs.clone(), now);
        }
        assert_eq!(a.particles(), (n, n), "clamped to the scenario's count");
        assert_eq!(a.counters().particle_restores, 1);
        // a shed cloud checkpoints and restores
        let snap = a.snapshot();
        a.set_particles(n / 8);
        for obs in data[7..9].iter().flatten() {
            a.offer(obs.clone(), now);
        }
        let shed = a.snapshot();
        assert_eq!(shed.filter.particles.len(), n / 8);
        let b = Assimilator::restore(&s, shed, now).expect("a shed cloud restores");
        assert_eq!(b.particles(), (n / 8, n));
        assert!(Assimilator::restore(&s, snap, now).is_ok());
    }

    /// Data that leave the model (every receiver's amplitude swung by
    /// +-3 dB over 20 s, its own phase of the swing: shadowing the filter
    /// does not model): the estimates say `inconsistent`, and health says
    /// so while the last one does, with each active receiver's dispersion
    /// (one the daemon leaves out for its residuals has none); on the
    /// model's own data neither does.
    #[test]
    fn health_carries_the_filters_check_of_itself() {
        let s = scenario(false);
        let clean = twin::simulate(&s, 4);
        let now = Instant::now();
        let run = |data: &[Vec<Observation>]| {
            let mut a = Assimilator::new(&s, 4);
            let mut seen = Vec::new();
            for tick in data {
                for obs in tick {
                    for e in a.offer(obs.clone(), now) {
                        seen.push((e.status, a.health(now)));
                    }
                }
            }
            seen
        };
        let swung: Vec<Vec<Observation>> = clean
            .iter()
            .map(|tick| {
                tick.iter()
                    .enumerate()
                    .map(|(i, o)| {
                        let mut o = o.clone();
                        let phase = std::f64::consts::TAU * (o.t_s / 20.0 + i as f64 / 4.0);
                        o.value *= 10f64.powf(3.0 * phase.sin() / 20.0);
                        o
                    })
                    .collect()
            })
            .collect();
        let seen = run(&swung);
        assert_eq!(seen.len(), clean.len());
        let flagged: Vec<&HealthMsg> = seen
            .iter()
            .filter(|(st, _)| *st == EstimateStatus::Inconsistent)
            .map(|(_, h)| h)
            .collect();
        assert!(
            flagged.len() >= seen.len() / 2,
            "{} of {} ticks inconsistent",
            flagged.len(),
            seen.len()
        );
        for h in &flagged {
            assert_eq!(h.status, HealthStatus::Inconsistent);
            let c = h.consistency.expect("the check in health");
            assert_eq!(c.last_status, EstimateStatus::Inconsistent);
            assert!(c.inflation >= 1.0);
            let worst = h
                .receivers
                .iter()
                .filter_map(|r| r.consistency.map(|c| c.amplitude))
                .fold(0.0, f64::max);
            assert!(
                worst > crate::filter::consistency::INCONSISTENT
                    || c.inflation > crate::filter::consistency::INCONSISTENT,
                "{h:?}"
            );
        }
        let (_, last) = seen.last().unwrap();
        assert!(
            last.receivers
                .iter()
                .filter(|r| r.state == ReceiverState::Active)
                .all(|r| r.consistency.is_some_and(|c| c.samples > 4)),
            "{:?}",
            last.receivers
        );
        // the model's own data: judged, and found to fit
        let fits = run(&clean);
        let bad = fits
            .iter()
            .filter(|(st, _)| *st == EstimateStatus::Inconsistent)
            .count();
        // the false alarms of the threshold: about 1 % of ticks
        assert!(bad <= 5, "{bad} of {} clean ticks inconsistent", fits.len());
        let (st, h) = fits.last().unwrap();
        assert_eq!(*st, EstimateStatus::Ok);
        assert_eq!(h.status, HealthStatus::Ok);
        assert!(h.consistency.is_some_and(|c| c.last_status == EstimateStatus::Ok));
    }

    #[test]
    fn a_stale_receiver_is_not_waited_for_and_is_used_again_when_it_returns() {
        let mut s = scenario(false);
        s.daemon.stale_after_s = 0.5;
        let data = twin::simulate(&s, 2);
        let mut a = Assimilator::new(&s, 2);
        let t0 = Instant::now();
        let ms = |k: u64| t0 + Duration::from_millis(k);
        for obs in &data[0] {
            a.offer(obs.clone(), ms(0));
        }
        // drone2 falls silent: tick 2 waits for it until it is stale
        for obs in [&data[1][0], &data[1][2], &data[1][3]] {
            assert!(a.offer(obs.clone(), ms(100)).is_empty());
        }
        let due = a.deadline(ms(100)).unwrap();
        assert!(due > ms(500) && due < ms(510), "{:?}", due - t0);
        let out = a.poll(due);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].receivers, vec!["drone1", "drone3", "drone4"]);
        assert_eq!(out[0].status, EstimateStatus::Degraded);
        assert_eq!(a.receiver_state("drone2", due), Some(ReceiverState::Stale));
        assert_eq!(a.health(due).status, HealthStatus::Degraded);
        // stale: later ticks close without it, at once, in order
        for obs in [&data[2][2], &data[2][0], &data[2][3]] {
            a.offer(obs.clone(), ms(600));
        }
        assert_eq!(a.last_closed(), Some(3));
        // back: used at once, and waited for again
        let mut out = Vec::new();
        for obs in &data[3] {
            out.extend(a.offer(obs.clone(), ms(700)));
        }
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].receivers.len(), 4);
        assert_eq!(a.receiver_state("drone2", ms(700)), Some(ReceiverState::Active));
        assert_eq!(a.health(ms(700)).status, HealthStatus::Ok);
    }

    #[test]
    fn a_receiver_that_runs_ahead_does_not_make_the_others_late() {
        let s = scenario(false);
        let data = twin::simulate(&s, 5);
        let mut a = Assimilator::new(&s, 5);
        let t0 = Instant::now();
        for obs in &data[0] {
            a.offer(obs.clone(), t0);
        }
        // drone4 returns 10 ticks ahead of the others (the ticks between
        // it has skipped): its samples wait, the others' ticks close as
        // usual, without it (overtaken), and none is late
        for obs in &data[11..16] {
            assert!(a.offer(obs[3].clone(), t0).is_empty());
        }
        assert_eq!(a.open_tick(), None, "tick 12 waits for the three behind it");
        let hold = Duration::from_secs_f64(s.daemon.tick_timeout_s) + Duration::from_millis(1);
        assert_eq!(a.deadline(t0), Some(t0 + hold), "while the three are heard from");
        let mut out = Vec::new();
        for tick in &data[1..16] {
            for obs in &tick[..3] {
                out.extend(a.offer(obs.clone(), t0));
            }
        }
        assert_eq!(out.len(), 15);
        assert_eq!(a.counters().late_assimilated + a.counters().rejected_total(), 0);
        assert!(out[..10].iter().all(|e| e.receivers.len() == 3));
        assert!(out[10..]
            .iter()
            .all(|e| e.receivers.len() == 4 && e.status == EstimateStatus::Ok));
    }

    #[test]
    fn a_silent_receiver_costs_each_tick_the_timeout_until_it_is_stale() {
        let s = scenario(false);
        let data = twin::simulate(&s, 5);
        let mut a = Assimilator::new(&s, 5);
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        for obs in &data[0] {
            a.offer(obs.clone(), at(0));
        }
        // drone4 falls silent; the others go on at one tick per second
        let mut closed = Vec::new();
        for k in 1..8u64 {
            for obs in &data[k as usize][..3] {
                for e in a.offer(obs.clone(), at(1000 * k)) {
                    closed.push((e.seq, 1000 * k));
                }
            }
            // poll every 100 ms up to the next tick's arrival
            for ms in (1000 * k..1000 * (k + 1)).step_by(100) {
                for e in a.poll(at(ms)) {
                    closed.push((e.seq, ms));
                }
            }
        }
        // tick k closes tick_timeout_s (2 s) after its first sample while
        // drone4 is awaited, then (stale after 5 s) at once
        assert_eq!(&closed[..3], &[(2, 3000), (3, 4000), (4, 5000)], "{closed:?}");
        assert_eq!(
            &closed[3..],
            &[(5, 5100), (6, 5100), (7, 6000), (8, 7000)],
            "{closed:?}"
        );
    }

    /// The paper's data, with one receiver's reported gain 20 dB off from
    /// tick `from` on (its samples then say the emitter is 10 times closer).
    fn with_bad_gain(data: &mut [Vec<Observation>], receiver: usize, from: usize) {
        for tick in &mut data[from..] {
            tick[receiver].rx.lna_gain_db -= 20.0;
        }
    }

    #[test]
    fn a_receiver_with_persistently_bad_residuals_is_left_out_for_a_while() {
        let mut s = scenario(false);
        s.daemon.exclude_for_s = 10.0;
        let mut data = twin::simulate(&s, 1);
        with_bad_gain(&mut data, 3, 30);
        let mut a = Assimilator::new(&s, 1);
        let t0 = Instant::now();
        let mut out = Vec::new();
        for (k, tick) in data.iter().enumerate() {
            // one tick per 100 ms of wall clock
            let now = t0 + Duration::from_millis(100 * k as u64);
            for obs in tick {
                out.extend(a.offer(obs.clone(), now));
            }
        }
        assert_eq!(out.len(), data.len());
        assert!(out[..30].iter().all(|e| e.receivers.len() == 4));
        let left_out = out
            .iter()
            .position(|e| e.receivers.len() == 3)
            .expect("drone4 is left out");
        assert!((30..45).contains(&left_out), "left out at tick {}", left_out + 1);
        // 10 s of exclusion = 100 ticks: still out at the end
        assert!(out[left_out..]
            .iter()
            .all(|e| e.receivers == ["drone1", "drone2", "drone3"]));
        // the three bad ticks before it dragged the cloud off: it says so
        // (degraded, or lost while it re-converges), never a silent ok
        assert!(out[30..].iter().all(|e| e.status != EstimateStatus::Ok));
        // (or inconsistent while its misfitting samples are in the check's
        // window)
        assert!(out[left_out..].iter().all(|e| matches!(
            e.status,
            EstimateStatus::Degraded | EstimateStatus::Lost | EstimateStatus::Collapsed | EstimateStatus::Inconsistent
        )));
        assert_eq!(out.last().unwrap().status, EstimateStatus::Degraded);
        let c = a.counters();
        assert_eq!(c.exclusions, 1);
        assert!(c.rejected_for(Reject::Excluded) > 40, "{c:?}");
        let end = t0 + Duration::from_millis(100 * data.len() as u64);
        let h = a.health(end);
        let d4 = h.receivers.iter().find(|r| r.id == "drone4").unwrap();
        assert_eq!(d4.state, ReceiverState::Excluded);
        assert!(d4.last_deficit_nats.unwrap() > s.daemon.bad_residual_nats);
        // the estimate stays in the normal band (the twin's: ~1 km in x)
        let last = out.last().unwrap();
        let truth = s.emitter.position_m;
        assert!((last.mean_m[0] - truth[0]).abs() < 3_000.0, "{:?}", last.mean_m);
        assert!((last.mean_m[1] - truth[1]).abs() < 10_000.0, "{:?}", last.mean_m);
        assert!(c.recoveries <= 1, "{c:?}");
    }

    #[test]
    fn sound_runs_never_diverge_nor_leave_a_receiver_out() {
        for (method, seeds) in [("paper", 1..6), ("sir", 1..3), ("liu_west", 1..3), ("", 1..3)] {
            let text = crate::model::scenario::PAPER_TOML.replace(
                "method = \"paper\"",
                &if method.is_empty() {
                    String::new()
                } else {
                    format!("method = \"{method}\"")
                },
            );
            let s = Scenario::from_toml_str(&text, "t").unwrap();
            for seed in seeds {
                let data = twin::simulate(&s, seed);
                let mut a = Assimilator::new(&s, seed);
                let now = Instant::now();
                for obs in data.iter().flatten() {
                    a.offer(obs.clone(), now);
                }
                let c = a.counters();
                assert_eq!((c.recoveries, c.exclusions), (0, 0), "{method} seed {seed}: {c:?}");
            }
        }
    }

    #[test]
    fn a_lost_filter_is_detected_and_recovers() {
        // a static filter converges on the emitter; then the emitter is
        // somewhere else: the evidence collapses, the filter starts over
        let s = scenario(true);
        let mut moved = s.clone();
        moved.emitter.position_m = [60_000.0, 180_000.0, 0.0];
        let before = twin::simulate(&s, 1);
        let after = twin::simulate(&moved, 1);
        let mut a = Assimilator::new(&s, 1);
        let now = Instant::now();
        let mut out = Vec::new();
        for tick in before[..40].iter().chain(&after[40..]) {
            for obs in tick {
                out.extend(a.offer(obs.clone(), now));
            }
        }
        let c = a.counters();
        assert_eq!(c.recoveries, 1, "{c:?}");
        let lost: Vec<u64> = out
            .iter()
            .filter(|e| e.status == EstimateStatus::Lost)
            .map(|e| e.seq)
            .collect();
        assert!(!lost.is_empty() && lost[0] > 40 && lost[0] <= 44, "{lost:?}");
        assert!(lost.len() >= s.daemon.divergence_warmup_ticks as usize, "{lost:?}");
        assert!(out.iter().all(|e| e.mean_m.iter().all(|v| v.is_finite())));
        // it found the new position
        let last = out.last().unwrap();
        // ok, or inconsistent: a static SIR cloud re-drawn from the prior
        // holds few distinct points after its resamplings, and none of
        // them may fit the data to the noise (its self-check says so)
        assert!(
            matches!(last.status, EstimateStatus::Ok | EstimateStatus::Inconsistent),
            "{:?}",
            last.status
        );
        let err = ((last.mean_m[0] - 60_000.0).powi(2) + (last.mean_m[1] - 180_000.0).powi(2)).sqrt();
        assert!(err < 10_000.0, "error {err} m at {:?}", last.mean_m);
        assert_eq!(a.monitor().divergences, 1);
    }

    #[test]
    fn a_snapshot_restores_the_same_future() {
        let s = scenario(false);
        let data = twin::simulate(&s, 4);
        let now = Instant::now();
        let mut a = Assimilator::new(&s, 4);
        for obs in data[..20].iter().flatten().chain(&data[20][..2]) {
            a.offer(obs.clone(), now);
        }
        let bytes = checkpoint::encode(&s, &a.snapshot()).unwrap();
        let snap: Snapshot = checkpoint::decode(&s, &bytes).unwrap();
        let mut b = Assimilator::restore(&s, snap, now).unwrap();
        let rest: Vec<&Observation> = data[20][2..].iter().chain(data[21..30].iter().flatten()).collect();
        let (mut ea, mut eb) = (Vec::new(), Vec::new());
        for obs in rest {
            ea.extend(a.offer(obs.clone(), now));
            eb.extend(b.offer(obs.clone(), now));
        }
        assert_eq!(ea.len(), 10);
        assert_eq!(ea, eb, "the restored daemon continues exactly");
        assert_eq!(a.counters(), b.counters());
        // a duplicate of a sample before the checkpoint is still one
        b.offer(data[5][0].clone(), now);
        assert_eq!(b.counters().rejected_for(Reject::Duplicate), 1);
    }

    #[test]
    fn a_snapshot_of_another_filter_is_inconsistent() {
        let s = scenario(false);
        let a = Assimilator::new(&s, 1);
        let mut snap = a.snapshot();
        snap.filter.particles.pos[0].pop();
        let e = Assimilator::restore(&s, snap, Instant::now())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("particles.x has 999 values"), "{e}");
        let mut snap = a.snapshot();
        snap.filter.particles.pos[1][3] = f64::NAN;
        assert!(Assimilator::restore(&s, snap, Instant::now()).is_err());
    }

    #[test]
    fn warnings_are_rate_limited_per_reason() {
        let s = scenario(false);
        let mut a = Assimilator::new(&s, 1);
        let t0 = Instant::now();
        for i in 0..50 {
            a.offer_payload(
                "emloc/v1/paper/rx/drone1/sample",
                "text/plain",
                b"x",
                t0 + Duration::from_millis(i * 50),
            );
        }
        let (at, suppressed) = a.warned[&Reject::Encoding];
        assert_eq!(at, t0 + Duration::from_millis(2000), "logged at 0, 1 s, 2 s");
        assert_eq!(suppressed, 9);
    }
}
