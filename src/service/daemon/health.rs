//! The daemon's judgement of its inputs and of itself, so that a
//! receiver gone silent or gone wrong and a filter that has lost the
//! emitter are noticed and handled instead of trusted: which receivers are
//! live, which are left out for bad residuals, and whether the filter has
//! lost the emitter. Pure state machines like the
//! [`crate::service::daemon::Assimilator`] that owns them: no I/O, and the caller
//! passes the wall-clock `Instant`.
//!
//! # Receivers
//!
//! A receiver of the scenario is *pending* until its first sample, *active*
//! while it has sent a valid sample within `daemon.stale_after_s`, *stale*
//! after that, and *excluded* while it is left out for bad residuals. A
//! pending receiver is waited for until `stale_after_s` after the first
//! sample of any receiver (the stream's start), then it counts as stale. A
//! stale receiver that sends again is active at once.
//!
//! Residuals (mlat-server's idea): each sample of a tick is scored by its
//! log predictive density under the cloud before the tick,
//! ln sum_i w_i p(d | x_i). A sample is *bad* when its score is more than
//! `daemon.bad_residual_nats` below the median score of its tick (with at
//! least three receivers scored; the median of the others is the
//! expectation, whatever the model and the noise level). After
//! `daemon.bad_residual_samples` bad samples in a row the receiver is left
//! out for `daemon.exclude_for_s`, unless that would leave no majority of
//! the live receivers; then it is used again, and judged afresh. A tick
//! with a bad sample is not judged for divergence: its surprise is that
//! receiver's, not the filter's.
//!
//! # Divergence
//!
//! [`DivergenceMonitor`] keeps the log-evidence per sample of the last
//! [`EVIDENCE_WINDOW`] sound ticks. A tick is *suspicious* when its value is
//! more than `daemon.divergence_nats` below their median (once
//! `divergence_warmup_ticks` are known), or is not finite (no particle
//! explains the data), or when the ESS collapsed (< 2) with a value more
//! than half that margin below. `daemon.divergence_ticks` suspicious ticks
//! in a row mean the filter is lost; the daemon re-initialises it, and its
//! estimates say `lost` until `divergence_warmup_ticks` sound ticks have
//! passed.

use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::model::scenario::Scenario;

/// Sound ticks whose log-evidence per sample the divergence monitor keeps.
pub const EVIDENCE_WINDOW: usize = 64;

/// Fewest receivers scored in a tick for its residuals to be judged.
pub const MIN_SCORED_FOR_JUDGEMENT: usize = 3;

/// A receiver's state, as the health topic reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReceiverState {
    /// No sample yet; waited for until the stream is `stale_after_s` old.
    Pending,
    /// A valid sample within `stale_after_s`.
    Active,
    /// Silent for `stale_after_s` (or never heard from).
    Stale,
    /// Left out for bad residuals until its exclusion ends.
    Excluded,
}

impl ReceiverState {
    pub fn as_str(self) -> &'static str {
        match self {
            ReceiverState::Pending => "pending",
            ReceiverState::Active => "active",
            ReceiverState::Stale => "stale",
            ReceiverState::Excluded => "excluded",
        }
    }

    /// Whether ticks wait for this receiver.
    pub fn awaited(self) -> bool {
        matches!(self, ReceiverState::Pending | ReceiverState::Active)
    }
}

impl std::fmt::Display for ReceiverState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The receiver policy of the scenario's `[daemon]` table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReceiverPolicy {
    pub stale_after: Duration,
    pub bad_residual_nats: f64,
    pub bad_residual_samples: u32,
    pub exclude_for: Duration,
}

impl ReceiverPolicy {
    pub fn from_scenario(s: &Scenario) -> Self {
        let d = &s.daemon;
        Self {
            stale_after: Duration::from_secs_f64(d.stale_after_s),
            bad_residual_nats: d.bad_residual_nats,
            bad_residual_samples: d.bad_residual_samples,
            exclude_for: Duration::from_secs_f64(d.exclude_for_s),
        }
    }
}

/// What the daemon knows of one receiver. The counts survive a checkpoint;
/// the times do not (an `Instant` means nothing to another process).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReceiverRecord {
    /// One of the scenario's receivers (else admitted by policy).
    pub expected: bool,
    /// Highest step delivered.
    pub last_seq: Option<u64>,
    /// Samples assimilated.
    pub used: u64,
    /// Samples rejected or dropped (every reason).
    pub rejected: u64,
    /// Late samples assimilated.
    pub late: u64,
    /// Bad samples in a row.
    pub bad_run: u32,
    /// Times it was left out.
    pub exclusions: u64,
    /// Its last scored sample's deficit against its tick's median, nats.
    pub last_deficit_nats: Option<f64>,
    #[serde(skip)]
    pub last_seen: Option<Instant>,
    #[serde(skip)]
    pub excluded_until: Option<Instant>,
}

/// A tick's residuals, judged.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Judgement {
    /// Receivers left out now.
    pub exclusions: Vec<Exclusion>,
    /// Samples of the tick found bad (left out or not yet).
    pub bad: usize,
}

/// One receiver left out.
#[derive(Debug, Clone, PartialEq)]
pub struct Exclusion {
    pub receiver: String,
    pub deficit_nats: f64,
    pub until: Instant,
}

/// Every receiver the daemon tracks.
#[derive(Debug, Clone)]
pub struct Receivers {
    policy: ReceiverPolicy,
    records: BTreeMap<String, ReceiverRecord>,
    /// The first valid sample of any receiver: pending receivers are
    /// waited for until `stale_after` after it.
    stream_start: Option<Instant>,
}

impl Receivers {
    /// The scenario's receivers, all pending.
    pub fn new(s: &Scenario) -> Self {
        let records = s
            .receivers
            .iter()
            .map(|r| {
                let rec = ReceiverRecord {
                    expected: true,
                    ..Default::default()
                };
                (r.id.clone(), rec)
            })
            .collect();
        Self {
            policy: ReceiverPolicy::from_scenario(s),
            records,
            stream_start: None,
        }
    }

    /// Around records restored from a checkpoint: every receiver pending
    /// again, counts kept.
    pub fn restore(s: &Scenario, records: BTreeMap<String, ReceiverRecord>) -> Self {
        let mut r = Self::new(s);
        for (id, mut rec) in records {
            rec.last_seen = None;
            rec.excluded_until = None;
            rec.bad_run = 0;
            rec.expected = r.records.contains_key(&id);
            r.records.insert(id, rec);
        }
        r
    }

    pub fn records(&self) -> &BTreeMap<String, ReceiverRecord> {
        &self.records
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    pub fn contains(&self, id: &str) -> bool {
        self.records.contains_key(id)
    }

    pub fn record_mut(&mut self, id: &str) -> Option<&mut ReceiverRecord> {
        self.records.get_mut(id)
    }

    /// A valid sample of `id` (admitted: tracked from now on) at `now`.
    pub fn seen(&mut self, id: &str, seq: u64, now: Instant) {
        self.stream_start.get_or_insert(now);
        let rec = self.records.entry(id.to_string()).or_default();
        rec.last_seen = Some(now);
        rec.last_seq = Some(rec.last_seq.map_or(seq, |s| s.max(seq)));
    }

    /// The state of `id` at `now` (`None` for a receiver never tracked).
    pub fn state(&self, id: &str, now: Instant) -> Option<ReceiverState> {
        self.records.get(id).map(|r| self.state_of(r, now))
    }

    fn state_of(&self, r: &ReceiverRecord, now: Instant) -> ReceiverState {
        if r.excluded_until.is_some_and(|u| now < u) {
            return ReceiverState::Excluded;
        }
        match r.last_seen {
            Some(t) if now.saturating_duration_since(t) <= self.policy.stale_after => ReceiverState::Active,
            Some(_) => ReceiverState::Stale,
            None => match self.stream_start {
                Some(t) if now.saturating_duration_since(t) > self.policy.stale_after => ReceiverState::Stale,
                _ => ReceiverState::Pending,
            },
        }
    }

    /// Whether `id` is left out at `now`; an exclusion that has ended is
    /// cleared (the receiver is judged afresh).
    pub fn is_excluded(&mut self, id: &str, now: Instant) -> bool {
        let Some(r) = self.records.get_mut(id) else {
            return false;
        };
        match r.excluded_until {
            Some(u) if now < u => true,
            Some(_) => {
                r.excluded_until = None;
                r.bad_run = 0;
                false
            }
            None => false,
        }
    }

    /// The scenario's receivers that ticks wait for at `now`.
    pub fn awaited(&self, now: Instant) -> impl Iterator<Item = &str> {
        self.records
            .iter()
            .filter(move |(_, r)| r.expected && self.state_of(r, now).awaited())
            .map(|(id, _)| id.as_str())
    }

    /// When the next awaited receiver (among `ids`) stops being awaited,
    /// if nothing is heard from it.
    pub fn next_change<'a>(&self, ids: impl Iterator<Item = &'a str>, now: Instant) -> Option<Instant> {
        ids.filter_map(|id| {
            let r = self.records.get(id)?;
            if !self.state_of(r, now).awaited() {
                return None;
            }
            let since = r.last_seen.or(self.stream_start)?;
            Some(since + self.policy.stale_after + Duration::from_millis(1))
        })
        .min()
    }

    /// Judge a closed tick's residuals: `scores` are (receiver, log
    /// predictive density) of its samples.
    pub fn judge(&mut self, scores: &[(String, f64)], now: Instant) -> Judgement {
        let finite: Vec<f64> = scores.iter().map(|(_, s)| *s).filter(|s| s.is_finite()).collect();
        let mut out = Judgement::default();
        if finite.len() < MIN_SCORED_FOR_JUDGEMENT || self.policy.bad_residual_samples == 0 {
            return out;
        }
        let median = median(&finite);
        let mut live = self
            .records
            .values()
            .filter(|r| r.expected && self.state_of(r, now) == ReceiverState::Active)
            .count();
        let mut excluded_now = self
            .records
            .values()
            .filter(|r| r.expected && self.state_of(r, now) == ReceiverState::Excluded)
            .count();
        for (id, score) in scores {
            let Some(r) = self.records.get_mut(id) else {
                continue;
            };
            // a non-finite score: no particle explains the sample at all;
            // reported as f64::MAX so that the health message stays finite
            let deficit = if score.is_finite() {
                median - score
            } else {
                f64::INFINITY
            };
            r.last_deficit_nats = Some(if deficit.is_finite() { deficit } else { f64::MAX });
            if r.excluded_until.is_some_and(|u| now < u) {
                continue;
            }
            if deficit <= self.policy.bad_residual_nats {
                r.bad_run = 0;
                continue;
            }
            out.bad += 1;
            r.bad_run += 1;
            // leave out only while a strict majority of the live ones stays
            let keeps_majority = 2 * (excluded_now + 1) < live + excluded_now;
            if r.bad_run >= self.policy.bad_residual_samples && keeps_majority {
                let until = now + self.policy.exclude_for;
                r.excluded_until = Some(until);
                r.exclusions += 1;
                r.bad_run = 0;
                excluded_now += 1;
                live -= 1;
                out.exclusions.push(Exclusion {
                    receiver: id.clone(),
                    deficit_nats: deficit,
                    until,
                });
            }
        }
        out
    }
}

/// The median of a non-empty slice.
pub fn median(values: &[f64]) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The divergence policy of the scenario's `[daemon]` table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DivergencePolicy {
    pub nats: f64,
    pub ticks: u32,
    pub warmup_ticks: u32,
}

impl DivergencePolicy {
    pub fn from_scenario(s: &Scenario) -> Self {
        Self {
            nats: s.daemon.divergence_nats,
            ticks: s.daemon.divergence_ticks,
            warmup_ticks: s.daemon.divergence_warmup_ticks,
        }
    }
}

/// The monitor's view of one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Nothing to judge (no data), or within expectation.
    Sound,
    /// Far below expectation, not yet for long enough.
    Suspicious,
    /// Lost: recover now.
    Lost,
}

/// Running expectation of the log-evidence per sample, and the verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DivergenceMonitor {
    pub policy: DivergencePolicy,
    window: VecDeque<f64>,
    /// Suspicious ticks in a row.
    pub suspicious_run: u32,
    /// Since the last recovery, until `warmup_ticks` sound ticks.
    pub recovering: bool,
    sound_since_recovery: u32,
    /// Times the filter was found lost.
    pub divergences: u64,
    /// The last tick's log-evidence per sample.
    pub last_per_sample: Option<f64>,
}

impl DivergenceMonitor {
    pub fn new(policy: DivergencePolicy) -> Self {
        Self {
            policy,
            window: VecDeque::with_capacity(EVIDENCE_WINDOW),
            suspicious_run: 0,
            recovering: false,
            sound_since_recovery: 0,
            divergences: 0,
            last_per_sample: None,
        }
    }

    /// The expectation: the median per-sample log-evidence of recent sound
    /// ticks, once `warmup_ticks` are known.
    pub fn expectation(&self) -> Option<f64> {
        if self.window.is_empty() || self.window.len() < self.policy.warmup_ticks as usize {
            return None;
        }
        let v: Vec<f64> = self.window.iter().copied().collect();
        Some(median(&v))
    }

    /// Judge a closed tick: its log-evidence, sample count and ESS.
    pub fn observe(&mut self, log_evidence: f64, samples: u32, ess: f64) -> Verdict {
        if samples == 0 || self.policy.ticks == 0 {
            return Verdict::Sound;
        }
        let per = log_evidence / f64::from(samples);
        self.last_per_sample = per.is_finite().then_some(per);
        let suspicious = match self.expectation() {
            _ if !per.is_finite() => true,
            Some(m) => per < m - self.policy.nats || (ess < 2.0 && per < m - 0.5 * self.policy.nats),
            None => false,
        };
        if suspicious {
            self.suspicious_run += 1;
            if self.suspicious_run >= self.policy.ticks {
                self.suspicious_run = 0;
                self.divergences += 1;
                return Verdict::Lost;
            }
            return Verdict::Suspicious;
        }
        self.suspicious_run = 0;
        if self.window.len() == EVIDENCE_WINDOW {
            self.window.pop_front();
        }
        self.window.push_back(per);
        if self.recovering {
            self.sound_since_recovery += 1;
            if self.sound_since_recovery >= self.policy.warmup_ticks {
                self.recovering = false;
            }
        }
        Verdict::Sound
    }

    /// The filter was re-initialised: forget the old expectation.
    pub fn recovered(&mut self) {
        self.window.clear();
        self.suspicious_run = 0;
        self.recovering = self.policy.warmup_ticks > 0;
        self.sound_since_recovery = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario() -> Scenario {
        let mut s = Scenario::paper();
        s.daemon.stale_after_s = 1.0;
        s.daemon.exclude_for_s = 10.0;
        s.daemon.bad_residual_samples = 2;
        s
    }

    #[test]
    fn receivers_go_pending_active_stale_and_back() {
        let s = scenario();
        let mut r = Receivers::new(&s);
        let t0 = Instant::now();
        assert_eq!(r.state("drone1", t0), Some(ReceiverState::Pending));
        assert_eq!(r.awaited(t0).count(), 4);
        r.seen("drone1", 1, t0);
        assert_eq!(r.state("drone1", t0), Some(ReceiverState::Active));
        // the others are waited for until stale_after past the stream start
        let later = t0 + Duration::from_millis(1500);
        assert_eq!(r.state("drone2", later), Some(ReceiverState::Stale));
        assert_eq!(r.state("drone1", later), Some(ReceiverState::Stale));
        assert_eq!(r.awaited(later).count(), 0);
        assert_eq!(
            r.next_change(["drone1"].into_iter(), t0),
            Some(t0 + Duration::from_secs(1) + Duration::from_millis(1))
        );
        r.seen("drone1", 2, later);
        assert_eq!(r.state("drone1", later), Some(ReceiverState::Active));
        assert_eq!(r.records()["drone1"].last_seq, Some(2));
    }

    #[test]
    fn a_persistently_bad_receiver_is_left_out_for_a_while() {
        let s = scenario();
        let mut r = Receivers::new(&s);
        let t0 = Instant::now();
        for id in ["drone1", "drone2", "drone3", "drone4"] {
            r.seen(id, 1, t0);
        }
        let tick = |bad: f64| -> Vec<(String, f64)> {
            vec![
                ("drone1".into(), -10.0),
                ("drone2".into(), -11.0),
                ("drone3".into(), -10.5),
                ("drone4".into(), bad),
            ]
        };
        assert_eq!(r.judge(&tick(-12.0), t0), Judgement::default());
        let one = r.judge(&tick(-100.0), t0);
        assert!(one.exclusions.is_empty(), "one bad sample is not enough");
        assert_eq!(one.bad, 1);
        let out = r.judge(&tick(-100.0), t0).exclusions;
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].receiver, "drone4");
        assert!(r.is_excluded("drone4", t0));
        assert_eq!(r.state("drone4", t0), Some(ReceiverState::Excluded));
        assert_eq!(r.awaited(t0).count(), 3);
        // not a second one: that would leave no majority
        for _ in 0..4 {
            let scores = vec![
                ("drone1".into(), -10.0),
                ("drone2".into(), -10.0),
                ("drone3".into(), -200.0),
                ("drone4".into(), -100.0),
            ];
            assert!(r.judge(&scores, t0).exclusions.is_empty());
        }
        // an excluded receiver's sample that no particle explains (-inf):
        // its deficit stays finite, so the health message can be published
        let scores = vec![
            ("drone1".into(), -10.0),
            ("drone2".into(), -10.0),
            ("drone3".into(), -10.5),
            ("drone4".into(), f64::NEG_INFINITY),
        ];
        r.judge(&scores, t0);
        assert!(r.is_excluded("drone4", t0));
        assert_eq!(r.records()["drone4"].last_deficit_nats, Some(f64::MAX));
        // the exclusion ends: used again, judged afresh
        let after = t0 + Duration::from_secs(11);
        for id in ["drone1", "drone2", "drone3", "drone4"] {
            r.seen(id, 2, after);
        }
        assert!(!r.is_excluded("drone4", after));
        assert_eq!(r.records()["drone4"].exclusions, 1);
        assert_eq!(r.records()["drone4"].bad_run, 0);
    }

    #[test]
    fn two_scores_are_not_judged() {
        let s = scenario();
        let mut r = Receivers::new(&s);
        let t0 = Instant::now();
        for _ in 0..10 {
            let out = r.judge(&[("drone1".into(), -10.0), ("drone2".into(), -1e6)], t0);
            assert_eq!(out, Judgement::default());
        }
    }

    fn monitor() -> DivergenceMonitor {
        DivergenceMonitor::new(DivergencePolicy {
            nats: 10.0,
            ticks: 3,
            warmup_ticks: 4,
        })
    }

    #[test]
    fn low_evidence_for_long_enough_is_lost() {
        let mut m = monitor();
        for _ in 0..6 {
            assert_eq!(m.observe(-40.0, 4, 500.0), Verdict::Sound);
        }
        assert_eq!(m.expectation(), Some(-10.0));
        assert_eq!(m.observe(-4.0 * 25.0, 4, 500.0), Verdict::Suspicious);
        assert_eq!(m.observe(-40.0, 4, 500.0), Verdict::Sound, "the run is broken");
        assert_eq!(m.observe(-4.0 * 25.0, 4, 500.0), Verdict::Suspicious);
        assert_eq!(m.observe(-4.0 * 25.0, 4, 1.0), Verdict::Suspicious);
        assert_eq!(m.observe(-4.0 * 25.0, 4, 500.0), Verdict::Lost);
        assert_eq!(m.divergences, 1);
        m.recovered();
        assert!(m.recovering);
        assert_eq!(m.expectation(), None);
        for _ in 0..4 {
            assert_eq!(m.observe(-80.0, 4, 500.0), Verdict::Sound);
        }
        assert!(!m.recovering);
    }

    #[test]
    fn collapse_with_a_smaller_drop_is_suspicious_and_no_data_is_not() {
        let mut m = monitor();
        for _ in 0..4 {
            m.observe(-10.0, 1, 500.0);
        }
        assert_eq!(m.observe(-16.0, 1, 500.0), Verdict::Sound);
        assert_eq!(m.observe(-16.0, 1, 1.5), Verdict::Suspicious);
        assert_eq!(m.observe(f64::NEG_INFINITY, 0, 0.0), Verdict::Sound);
        assert_eq!(m.observe(f64::NEG_INFINITY, 2, 0.0), Verdict::Suspicious);
    }

    #[test]
    fn non_finite_evidence_counts_before_warm_up() {
        let mut m = monitor();
        for _ in 0..2 {
            assert_eq!(m.observe(f64::NEG_INFINITY, 4, 0.0), Verdict::Suspicious);
        }
        assert_eq!(m.observe(f64::NEG_INFINITY, 4, 0.0), Verdict::Lost);
    }

    #[test]
    fn the_window_is_bounded() {
        let mut m = monitor();
        for i in 0..1000 {
            m.observe(-10.0 - (i % 3) as f64, 1, 100.0);
        }
        assert_eq!(m.window.len(), EVIDENCE_WINDOW);
    }
}
