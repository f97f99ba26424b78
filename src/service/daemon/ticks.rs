//! Tick scheduling: which tick is open, which samples wait for later
//! ticks, in which order the open tick's samples reach the filter, and when
//! the open tick closes. [`Ticks`] does no filter work: it answers
//! questions and hands back samples, and the
//! [`crate::service::daemon::Assimilator`] runs the filter on them (the
//! motion model up to a tick's time, Eq. 8 per sample, the weights at the
//! close). Like the assimilator it has no clock: the caller passes the
//! time, and the receivers' states ([`Receivers`]) it judges by.
//!
//! # Which tick is open
//!
//! A tick is one step number k (`seq` of the samples). The tick open is the
//! lowest one with data that has not been closed; samples of later ticks
//! wait in a buffer (per receiver, zenoh keeps a publisher's order). A
//! buffered tick does not open while a receiver that is heard from may
//! still deliver an earlier one (its last step is more than one behind):
//! a receiver that runs ahead, e.g. one restarted with a later first step,
//! waits in the buffer instead of making the others late.
//!
//! # In which order
//!
//! Samples of the open tick are assimilated in the scenario's receiver
//! order, each as soon as every receiver before it has been assimilated or
//! is not awaited (stale or left out): a sample that arrives in order (the
//! usual case) is assimilated on arrival; one that overtakes an earlier
//! receiver's waits for it or for the tick's close. The likelihood terms of
//! a tick commute anyway, but `resample_move` keeps its samples in arrival
//! order for its bounded history and folds the oldest by a rule that looks
//! at each sample in turn, so a fixed order is what makes a tick's estimate
//! exactly independent of arrival order, and exactly the offline twin's
//! (which assimilates in receiver order). Admitted receivers that are not
//! in the scenario come last, by id.
//!
//! # When it closes
//!
//! The open tick closes as soon as one of these holds ([`CloseReason`]):
//!
//! 1. every awaited receiver (the scenario's that are pending or active,
//!    see [`crate::service::daemon::health`]) has delivered it;
//! 2. every awaited receiver that has not delivered it has delivered a
//!    later tick (so its sample of this tick is lost or will come late);
//! 3. `daemon.tick_timeout_s` (wall clock) has passed since the tick's
//!    first sample arrived, or, while a missing receiver is *coming*
//!    (behind the tick and heard from within `tick_timeout_s`), since the
//!    tick opened;
//! 4. the buffer of later samples is full ([`MAX_BUFFERED_SAMPLES`]).
//!
//! A receiver that falls silent is awaited until it is stale
//! (`daemon.stale_after_s`), then ticks close without it, at once; until
//! then each tick waits `tick_timeout_s` from its first sample (a backlog
//! closes in a cascade, not one timeout after another).
//!
//! # Late samples
//!
//! A sample of a tick already closed is *late*. Whether it is used is the
//! assimilator's decision (it depends on the motion model); one that is
//! used counts in the open tick or, between ticks, is carried into the
//! next one.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::model::measurement::Observation;
use crate::model::scenario::Scenario;
use crate::service::daemon::health::{ReceiverState, Receivers};

/// Most samples of later ticks held while a tick is open.
pub const MAX_BUFFERED_SAMPLES: usize = 65_536;

/// Why a tick closed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CloseReason {
    /// Every awaited receiver delivered.
    Complete,
    /// The missing receivers have moved on to later ticks.
    Overtaken,
    /// `tick_timeout_s` passed.
    Timeout,
    /// The buffer of later samples was full.
    BufferFull,
    /// The daemon is shutting down.
    Shutdown,
}

/// Where an admitted sample goes, by its step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Place {
    /// The open tick's: score it and [`Ticks::deliver`] it.
    Open,
    /// A tick already closed, or one before the open tick.
    Late,
    /// A later tick (or the first, when none is open): [`Ticks::buffer`].
    Later,
}

/// The open tick in a [`crate::service::daemon::Snapshot`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OpenTickSnapshot {
    pub seq: u64,
    pub delivered: BTreeSet<String>,
    pub contributors: BTreeSet<String>,
    pub next_rank: usize,
    pub held: Vec<Observation>,
    pub scores: Vec<(String, f64)>,
    pub samples: Vec<Observation>,
}

/// The scheduler's part of a [`crate::service::daemon::Snapshot`]: its
/// fields of the same names.
#[derive(Debug, Clone, PartialEq)]
pub struct TicksSnapshot {
    pub open: Option<OpenTickSnapshot>,
    pub buffer: Vec<(u64, Vec<Observation>)>,
    pub last_closed: Option<u64>,
    pub carried: BTreeSet<String>,
    pub carried_samples: Vec<Observation>,
}

/// A buffered tick just opened: deliver its samples (arrival order).
#[derive(Debug)]
pub struct Opened {
    pub seq: u64,
    pub samples: Vec<Observation>,
}

/// A tick closed: what its estimate is made of.
#[derive(Debug)]
pub struct ClosedTick {
    pub seq: u64,
    /// Every receiver of the scenario delivered it.
    pub all_delivered: bool,
    /// Receivers whose samples it assimilated, late ones included.
    pub receivers: BTreeSet<String>,
    /// Residual scores of its samples, (receiver, nats).
    pub scores: Vec<(String, f64)>,
    /// Samples assimilated into it (a recovery re-uses them).
    pub samples: Vec<Observation>,
}

#[derive(Debug, Clone)]
struct OpenTick {
    seq: u64,
    /// Arrival of its first sample.
    first_at: Instant,
    /// When it opened (later than `first_at` when its samples waited for
    /// an earlier tick).
    opened_at: Instant,
    /// Receivers that delivered this tick's sample.
    delivered: BTreeSet<String>,
    /// Receivers whose samples this tick assimilates: `delivered` and the
    /// senders of late samples.
    contributors: BTreeSet<String>,
    /// Rank (scenario order) of the next receiver to assimilate.
    next_rank: usize,
    /// Samples that arrived before a receiver ranked earlier, by (rank, id).
    held: BTreeMap<(usize, String), Observation>,
    /// Residual scores of this tick's samples, (receiver, nats).
    scores: Vec<(String, f64)>,
    /// Samples assimilated into this tick (a recovery re-uses them).
    samples: Vec<Observation>,
}

impl OpenTick {
    fn new(seq: u64, first_at: Instant, opened_at: Instant) -> Self {
        Self {
            seq,
            first_at,
            opened_at,
            delivered: BTreeSet::new(),
            contributors: BTreeSet::new(),
            next_rank: 0,
            held: BTreeMap::new(),
            scores: Vec::new(),
            samples: Vec::new(),
        }
    }

    /// Awaited receivers that have not delivered it.
    fn missing<'a>(&'a self, receivers: &'a Receivers, now: Instant) -> impl Iterator<Item = &'a str> + 'a {
        receivers.awaited(now).filter(move |r| !self.delivered.contains(*r))
    }
}

/// The daemon's tick bookkeeping; see the module docs.
#[derive(Debug, Clone)]
pub struct Ticks {
    tick_timeout: Duration,
    /// The scenario's receivers, in order (rank = index).
    order: Vec<String>,
    rank: HashMap<String, usize>,
    open: Option<OpenTick>,
    /// Samples of later ticks, by tick, in arrival order.
    buffer: BTreeMap<u64, Vec<(Observation, Instant)>>,
    buffered: usize,
    last_closed: Option<u64>,
    /// Late samples assimilated between ticks: they count in the next one.
    carried: BTreeSet<String>,
    carried_samples: Vec<Observation>,
}

impl Ticks {
    /// No tick open, nothing buffered, for the scenario's receivers and
    /// `daemon.tick_timeout_s`.
    pub fn new(scenario: &Scenario) -> Self {
        let order: Vec<String> = scenario.receivers.iter().map(|r| r.id.clone()).collect();
        Self {
            tick_timeout: Duration::from_secs_f64(scenario.daemon.tick_timeout_s),
            rank: order.iter().enumerate().map(|(i, id)| (id.clone(), i)).collect(),
            order,
            open: None,
            buffer: BTreeMap::new(),
            buffered: 0,
            last_closed: None,
            carried: BTreeSet::new(),
            carried_samples: Vec::new(),
        }
    }

    /// The last tick closed.
    pub fn last_closed(&self) -> Option<u64> {
        self.last_closed
    }

    /// The tick open, if any.
    pub fn open_seq(&self) -> Option<u64> {
        self.open.as_ref().map(|o| o.seq)
    }

    /// Where a sample of step `seq` goes.
    pub fn place(&self, seq: u64) -> Place {
        match &self.open {
            Some(o) if seq == o.seq => Place::Open,
            Some(o) if seq < o.seq => Place::Late,
            None if self.last_closed.is_some_and(|c| seq <= c) => Place::Late,
            _ => Place::Later,
        }
    }

    /// Keep a sample of a later tick (arrived at `now`) until its tick opens.
    pub fn buffer(&mut self, obs: Observation, now: Instant) {
        self.buffer.entry(obs.seq).or_default().push((obs, now));
        self.buffered += 1;
    }

    /// Open the lowest buffered tick and hand back its samples; `None` if
    /// there is none, or (unless `force`) while an awaited receiver may
    /// still deliver an earlier tick (a receiver that runs ahead does not
    /// make the others late) and the buffer is not full. Late samples
    /// carried since the last close count in it. Only while no tick is
    /// open.
    pub fn open_next(&mut self, receivers: &Receivers, now: Instant, force: bool) -> Option<Opened> {
        debug_assert!(self.open.is_none(), "a tick opens only when none is");
        let (&seq, _) = self.buffer.first_key_value()?;
        if !force && self.buffered <= MAX_BUFFERED_SAMPLES && self.blockers(receivers, seq, now).next().is_some() {
            return None;
        }
        let (seq, items) = self.buffer.pop_first().expect("a buffered tick");
        self.buffered -= items.len();
        let first = items.iter().map(|(_, at)| *at).min().unwrap_or(now);
        let mut o = OpenTick::new(seq, first, now);
        o.contributors = std::mem::take(&mut self.carried);
        o.samples = std::mem::take(&mut self.carried_samples);
        self.open = Some(o);
        Some(Opened {
            seq,
            samples: items.into_iter().map(|(obs, _)| obs).collect(),
        })
    }

    /// A sample of the open tick, with its residual `score`: held until
    /// [`Self::release`] says its turn has come.
    ///
    /// # Panics
    /// If no tick is open.
    pub fn deliver(&mut self, obs: Observation, score: f64) {
        let rank = self.rank.get(&obs.receiver).copied().unwrap_or(usize::MAX);
        let o = self.open.as_mut().expect("a tick is open");
        o.scores.push((obs.receiver.clone(), score));
        o.contributors.insert(obs.receiver.clone());
        o.delivered.insert(obs.receiver.clone());
        o.held.insert((rank, obs.receiver.clone()), obs);
    }

    /// The residual score of an open tick's sample that is not used (its
    /// receiver is left out): it still counts in the tick's median.
    pub fn add_score(&mut self, receiver: String, score: f64) {
        if let Some(o) = self.open.as_mut() {
            o.scores.push((receiver, score));
        }
    }

    /// The held samples whose turn has come at `now`, in receiver order:
    /// every receiver ranked before each has been assimilated, or is not
    /// awaited. Hand each back to [`Self::record`] once assimilated.
    pub fn release(&mut self, receivers: &Receivers, now: Instant) -> Vec<Observation> {
        let mut ready = Vec::new();
        let Some(o) = self.open.as_mut() else {
            return ready;
        };
        loop {
            if let Some(entry) = o.held.first_entry() {
                let rank = entry.key().0;
                if rank <= o.next_rank {
                    ready.push(entry.remove());
                    if rank == o.next_rank {
                        o.next_rank += 1;
                    }
                    continue;
                }
            }
            // skip a receiver that delivered already or is not awaited
            match self.order.get(o.next_rank) {
                Some(id)
                    if o.delivered.contains(id) || !receivers.state(id, now).is_some_and(ReceiverState::awaited) =>
                {
                    o.next_rank += 1;
                }
                _ => break,
            }
        }
        ready
    }

    /// Every sample still held, in receiver order (the tick is closing).
    /// Hand each back to [`Self::record`] once assimilated.
    pub fn release_all(&mut self) -> Vec<Observation> {
        self.open
            .as_mut()
            .map(|o| std::mem::take(&mut o.held).into_values().collect())
            .unwrap_or_default()
    }

    /// A sample the filter has assimilated: it counts in the open tick, or,
    /// between ticks (a late one), in the next tick.
    pub fn record(&mut self, obs: Observation) {
        let (contributors, samples) = match self.open.as_mut() {
            Some(o) => (&mut o.contributors, &mut o.samples),
            None => (&mut self.carried, &mut self.carried_samples),
        };
        if !contributors.contains(&obs.receiver) {
            contributors.insert(obs.receiver.clone());
        }
        samples.push(obs);
    }

    /// Why the open tick should close at `now`, if it should (the rules of
    /// the module docs, in their order).
    pub fn close_reason(&self, receivers: &Receivers, now: Instant) -> Option<CloseReason> {
        let o = self.open.as_ref()?;
        let missing: Vec<&str> = o.missing(receivers, now).collect();
        if missing.is_empty() {
            return Some(CloseReason::Complete);
        }
        let records = receivers.records();
        if missing
            .iter()
            .all(|r| records.get(*r).and_then(|x| x.last_seq).is_some_and(|p| p > o.seq))
        {
            return Some(CloseReason::Overtaken);
        }
        // a silent receiver gets tick_timeout_s from the tick's first
        // sample (so a backlog closes at once); one that is behind and
        // still heard from gets it from the tick's opening (so a receiver
        // that runs ahead does not make the others late)
        let t = self.tick_timeout;
        let coming = missing.iter().any(|r| self.coming(receivers, o, r, now).is_some());
        let due = if coming { o.opened_at + t } else { o.first_at + t };
        if now >= due {
            return Some(CloseReason::Timeout);
        }
        if self.buffered > MAX_BUFFERED_SAMPLES {
            return Some(CloseReason::BufferFull);
        }
        None
    }

    /// When to ask again: the open tick's timeout, or the moment a
    /// receiver it waits for turns stale; with no tick open, the moment a
    /// receiver that holds back the lowest buffered tick is no longer
    /// heard from.
    pub fn deadline(&self, receivers: &Receivers, now: Instant) -> Option<Instant> {
        let Some(o) = self.open.as_ref() else {
            // a buffered tick waits for the receivers behind it while they
            // are heard from
            let (&seq, _) = self.buffer.first_key_value()?;
            return self
                .blockers(receivers, seq, now)
                .filter_map(|r| receivers.records().get(r)?.last_seen)
                .map(|t| t + self.tick_timeout + Duration::from_millis(1))
                .min();
        };
        let t = self.tick_timeout;
        let missing: Vec<&str> = o.missing(receivers, now).collect();
        let mut due = vec![o.first_at + t];
        for r in &missing {
            if let Some(seen) = self.coming(receivers, o, r, now) {
                due.push(o.opened_at + t);
                due.push(seen + t + Duration::from_millis(1));
            }
        }
        due.extend(receivers.next_change(missing.into_iter(), now));
        due.into_iter().filter(|d| *d > now).min()
    }

    /// Close the open tick (its held samples released first, see
    /// [`Self::release_all`]); late samples carried since the last close
    /// count in it. `None` if no tick is open.
    pub fn close(&mut self) -> Option<ClosedTick> {
        let mut o = self.open.take()?;
        let mut receivers = o.contributors;
        receivers.append(&mut self.carried);
        o.samples.append(&mut self.carried_samples);
        self.last_closed = Some(self.last_closed.map_or(o.seq, |c| c.max(o.seq)));
        Some(ClosedTick {
            seq: o.seq,
            all_delivered: self.order.iter().all(|r| o.delivered.contains(r)),
            receivers,
            scores: o.scores,
            samples: o.samples,
        })
    }

    /// On shutdown, with nothing buffered: open a tick for the late samples
    /// carried since the last close (none came after them), repeating the
    /// last tick's number; false when there are none.
    pub fn open_carried(&mut self, now: Instant) -> bool {
        if self.carried.is_empty() {
            return false;
        }
        self.open = Some(OpenTick::new(self.last_closed.unwrap_or(0), now, now));
        true
    }

    /// When `r`, missing from the open tick, was last heard from, if it is
    /// *coming*: behind the tick and heard from within `tick_timeout_s`.
    fn coming(&self, receivers: &Receivers, o: &OpenTick, r: &str, now: Instant) -> Option<Instant> {
        let rec = receivers.records().get(r)?;
        let seen = rec.last_seen?;
        let behind = rec.last_seq.is_some_and(|l| l < o.seq);
        (behind && now.saturating_duration_since(seen) < self.tick_timeout).then_some(seen)
    }

    /// Awaited receivers that may still deliver a tick before `seq`: their
    /// last step is below `seq - 1` (zenoh keeps each publisher's order, so
    /// a receiver's next sample is after its last one), and they were heard
    /// from within `tick_timeout_s` (one that has gone silent holds nothing
    /// back).
    fn blockers<'a>(&self, receivers: &'a Receivers, seq: u64, now: Instant) -> impl Iterator<Item = &'a str> {
        let records = receivers.records();
        let timeout = self.tick_timeout;
        receivers.awaited(now).filter(move |r| {
            records.get(*r).is_some_and(|x| {
                x.last_seq.is_some_and(|l| l.saturating_add(1) < seq)
                    && x.last_seen.is_some_and(|t| now.saturating_duration_since(t) < timeout)
            })
        })
    }

    /// Everything but the arrival times (an `Instant` means nothing to
    /// another process).
    pub fn snapshot(&self) -> TicksSnapshot {
        TicksSnapshot {
            open: self.open.as_ref().map(|o| OpenTickSnapshot {
                seq: o.seq,
                delivered: o.delivered.clone(),
                contributors: o.contributors.clone(),
                next_rank: o.next_rank,
                held: o.held.values().cloned().collect(),
                scores: o.scores.clone(),
                samples: o.samples.clone(),
            }),
            buffer: self
                .buffer
                .iter()
                .map(|(k, v)| (*k, v.iter().map(|(o, _)| o.clone()).collect()))
                .collect(),
            last_closed: self.last_closed,
            carried: self.carried.clone(),
            carried_samples: self.carried_samples.clone(),
        }
    }

    /// Rebuild from a snapshot; every arrival time, and an open tick's
    /// timeout, restarts at `now`.
    pub fn restore(scenario: &Scenario, snap: TicksSnapshot, now: Instant) -> Self {
        let mut t = Self::new(scenario);
        t.open = snap.open.map(|o| {
            let mut tick = OpenTick::new(o.seq, now, now);
            tick.delivered = o.delivered;
            tick.contributors = o.contributors;
            tick.next_rank = o.next_rank;
            tick.held = o
                .held
                .into_iter()
                .map(|obs| {
                    let rank = t.rank.get(&obs.receiver).copied().unwrap_or(usize::MAX);
                    ((rank, obs.receiver.clone()), obs)
                })
                .collect();
            tick.scores = o.scores;
            tick.samples = o.samples;
            tick
        });
        for (seq, items) in snap.buffer {
            t.buffered += items.len();
            t.buffer.insert(seq, items.into_iter().map(|o| (o, now)).collect());
        }
        t.last_closed = snap.last_closed;
        t.carried = snap.carried;
        t.carried_samples = snap.carried_samples;
        t
    }
}

#[cfg(test)]
mod tests {
    use num_complex::Complex64;

    use super::*;
    use crate::model::propagation::ReceiverState as RxState;

    const ALL: [&str; 4] = ["drone1", "drone2", "drone3", "drone4"];

    fn sample(receiver: &str, seq: u64) -> Observation {
        Observation {
            receiver: receiver.into(),
            seq,
            t_s: seq as f64,
            rx: RxState {
                position_m: [0.0; 3],
                velocity_mps: [0.0; 3],
                lna_gain_db: 0.0,
                center_frequency_hz: 1e9,
            },
            value: Complex64::new(1.0, 0.0),
            noise_sigma: None,
        }
    }

    /// The assimilator's use of [`Ticks`], with a log in place of the
    /// filter (the paper's scenario: drone1-4, `tick_timeout_s` 2 s,
    /// `stale_after_s` 5 s).
    struct Driver {
        ticks: Ticks,
        receivers: Receivers,
        /// (receiver, seq) in the order the filter would assimilate them.
        assimilated: Vec<(String, u64)>,
        closed: Vec<(CloseReason, ClosedTick)>,
    }

    impl Driver {
        fn new() -> Self {
            let s = Scenario::paper();
            Self {
                ticks: Ticks::new(&s),
                receivers: Receivers::new(&s),
                assimilated: Vec::new(),
                closed: Vec::new(),
            }
        }

        /// An admitted sample of `id` at `now` (admission marks the
        /// receiver heard from), placed, then whatever is due closes.
        fn offer(&mut self, id: &str, seq: u64, now: Instant) -> Place {
            self.receivers.seen(id, seq, now);
            let obs = sample(id, seq);
            let place = self.ticks.place(seq);
            match place {
                Place::Open => self.deliver(obs, now),
                Place::Late => self.assimilate(obs),
                Place::Later => self.ticks.buffer(obs, now),
            }
            self.settle(now);
            place
        }

        fn deliver(&mut self, obs: Observation, now: Instant) {
            self.ticks.deliver(obs, 0.0);
            for obs in self.ticks.release(&self.receivers, now) {
                self.assimilate(obs);
            }
        }

        fn assimilate(&mut self, obs: Observation) {
            self.assimilated.push((obs.receiver.clone(), obs.seq));
            self.ticks.record(obs);
        }

        fn settle(&mut self, now: Instant) {
            loop {
                if self.ticks.open_seq().is_none() {
                    let Some(opened) = self.ticks.open_next(&self.receivers, now, false) else {
                        return;
                    };
                    for obs in opened.samples {
                        self.deliver(obs, now);
                    }
                }
                for obs in self.ticks.release(&self.receivers, now) {
                    self.assimilate(obs);
                }
                let Some(why) = self.ticks.close_reason(&self.receivers, now) else {
                    return;
                };
                for obs in self.ticks.release_all() {
                    self.assimilate(obs);
                }
                let tick = self.ticks.close().expect("a tick is open");
                self.closed.push((why, tick));
            }
        }

        fn closed(&self) -> Vec<(u64, CloseReason)> {
            self.closed.iter().map(|(why, t)| (t.seq, *why)).collect()
        }

        fn deadline(&self, now: Instant) -> Option<Instant> {
            self.ticks.deadline(&self.receivers, now)
        }
    }

    fn log(pairs: &[(&str, u64)]) -> Vec<(String, u64)> {
        pairs.iter().map(|(id, k)| (id.to_string(), *k)).collect()
    }

    const TIMEOUT: Duration = Duration::from_secs(2);
    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn a_complete_tick_closes_at_once() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        assert_eq!(
            d.offer("drone1", 1, t0),
            Place::Later,
            "nothing open: the first sample opens its tick"
        );
        assert_eq!(d.ticks.open_seq(), Some(1));
        for id in &ALL[1..3] {
            assert_eq!(d.offer(id, 1, t0), Place::Open);
        }
        assert!(d.closed.is_empty());
        assert_eq!(d.deadline(t0), Some(t0 + TIMEOUT));
        d.offer("drone4", 1, t0);
        assert_eq!(d.closed(), [(1, CloseReason::Complete)]);
        let tick = &d.closed[0].1;
        assert!(tick.all_delivered);
        assert_eq!(tick.receivers.iter().collect::<Vec<_>>(), ALL);
        assert_eq!(tick.samples.len(), 4);
        assert_eq!(tick.scores.len(), 4);
        assert_eq!(d.ticks.last_closed(), Some(1));
        assert_eq!((d.ticks.open_seq(), d.deadline(t0)), (None, None));
        assert_eq!(d.ticks.place(1), Place::Late);
    }

    #[test]
    fn a_missing_receiver_closes_on_timeout_or_when_overtaken() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        for id in &ALL[..3] {
            d.offer(id, 1, t0);
        }
        assert_eq!(d.deadline(t0), Some(t0 + TIMEOUT));
        d.settle(t0 + TIMEOUT - MS);
        assert!(d.closed.is_empty());
        d.settle(t0 + TIMEOUT);
        assert_eq!(d.closed(), [(1, CloseReason::Timeout)]);
        assert!(!d.closed[0].1.all_delivered);
        assert_eq!(d.closed[0].1.receivers.iter().collect::<Vec<_>>(), ALL[..3]);
        // tick 2: drone4 goes on to tick 3 without tick 2
        let t1 = t0 + TIMEOUT;
        for id in &ALL[..3] {
            d.offer(id, 2, t1);
        }
        assert_eq!(d.closed.len(), 1);
        assert_eq!(d.offer("drone4", 3, t1), Place::Later);
        assert_eq!(d.closed()[1], (2, CloseReason::Overtaken));
        assert_eq!(d.ticks.open_seq(), Some(3), "nobody is behind tick 3 by more than one");
        // drone4's tick 1 comes after all: late, it counts in tick 3
        assert_eq!(d.offer("drone4", 1, t1), Place::Late);
        for id in &ALL[..3] {
            d.offer(id, 3, t1);
        }
        let (why, tick) = &d.closed[2];
        assert_eq!((tick.seq, *why), (3, CloseReason::Complete));
        assert_eq!(tick.samples.len(), 5);
        assert_eq!(tick.samples[0].seq, 1, "a late sample is assimilated on arrival");
    }

    #[test]
    fn a_missing_receiver_that_is_coming_gets_the_timeout_from_the_opening() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        for id in ALL {
            d.offer(id, 1, t0);
        }
        // drone4 runs ahead; its tick 12 arrived at t0 but opens only when
        // the others have closed tick 11, 3 s later
        d.offer("drone4", 12, t0);
        let t1 = t0 + Duration::from_secs(3);
        for k in 2..=11 {
            for id in &ALL[..3] {
                d.offer(id, k, t1);
            }
        }
        assert_eq!(d.closed.len(), 11);
        assert_eq!(d.ticks.open_seq(), Some(12));
        // drone1-3 are behind it and heard from: the timeout runs from the
        // opening, not from drone4's sample (which would make them late)
        assert_eq!(d.deadline(t1), Some(t1 + TIMEOUT));
        d.settle(t1 + TIMEOUT - MS);
        assert_eq!(d.closed.len(), 11);
        d.settle(t1 + TIMEOUT);
        assert_eq!(d.closed()[11], (12, CloseReason::Timeout));
    }

    #[test]
    fn a_sample_that_overtakes_is_held_until_the_receivers_ranked_before_it() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        d.offer("drone3", 1, t0);
        assert!(d.assimilated.is_empty(), "drone3 waits for drone1 and drone2");
        d.offer("drone1", 1, t0);
        assert_eq!(d.assimilated, log(&[("drone1", 1)]));
        d.offer("drone2", 1, t0);
        assert_eq!(d.assimilated, log(&[("drone1", 1), ("drone2", 1), ("drone3", 1)]));
        d.offer("drone4", 1, t0);
        assert_eq!(d.closed(), [(1, CloseReason::Complete)]);
        // a tick that closes with samples held assimilates them in order
        let t1 = t0 + Duration::from_secs(1);
        d.offer("drone4", 2, t1);
        d.offer("drone3", 2, t1);
        assert_eq!(d.assimilated.len(), 4);
        d.settle(t1 + TIMEOUT);
        assert_eq!(d.closed()[1], (2, CloseReason::Timeout));
        assert_eq!(d.assimilated[4..], log(&[("drone3", 2), ("drone4", 2)]));
    }

    #[test]
    fn a_receiver_that_turns_stale_is_no_longer_waited_for_in_the_order() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        for id in ALL {
            d.offer(id, 1, t0);
        }
        // drone1 falls silent: tick 2 holds drone2-4 for it
        let t1 = t0 + Duration::from_secs(1);
        for id in &ALL[1..] {
            d.offer(id, 2, t1);
        }
        assert_eq!(d.assimilated.len(), 4);
        // coming (behind, heard from) until 2 s after its last sample,
        // then the tick's own timeout
        assert_eq!(d.deadline(t1), Some(t0 + TIMEOUT + MS));
        d.settle(t0 + TIMEOUT + MS);
        assert_eq!(d.deadline(t0 + TIMEOUT + MS), Some(t1 + TIMEOUT));
        d.settle(t1 + TIMEOUT);
        assert_eq!(d.closed()[1], (2, CloseReason::Timeout));
        assert_eq!(d.assimilated.len(), 7, "held samples are assimilated at the close");
        // stale 5 s after its last sample: from then on ticks close at
        // once and samples are assimilated on arrival
        let stale = t0 + Duration::from_secs(5) + MS;
        for id in &ALL[1..] {
            d.offer(id, 3, stale - MS);
        }
        assert_eq!(d.assimilated.len(), 7);
        assert_eq!(d.deadline(stale - MS), Some(stale));
        d.settle(stale);
        assert_eq!(d.assimilated.len(), 10);
        assert_eq!(d.closed()[2], (3, CloseReason::Complete));
    }

    #[test]
    fn a_receiver_that_runs_ahead_does_not_make_the_others_late() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        for id in ALL {
            d.offer(id, 1, t0);
        }
        // drone4 returns 10 ticks ahead of the others: its samples wait
        for k in 12..=16 {
            assert_eq!(d.offer("drone4", k, t0), Place::Later);
        }
        assert_eq!(d.ticks.open_seq(), None, "tick 12 waits for the three behind it");
        assert_eq!(d.deadline(t0), Some(t0 + TIMEOUT + MS), "while they are heard from");
        for k in 2..=16 {
            for id in &ALL[..3] {
                assert_ne!(d.offer(id, k, t0), Place::Late, "tick {k} of {id}");
            }
        }
        let closed = d.closed();
        assert_eq!(closed.len(), 16);
        assert!(
            closed[1..11].iter().all(|c| c.1 == CloseReason::Overtaken),
            "{closed:?}"
        );
        assert!(closed[11..].iter().all(|c| c.1 == CloseReason::Complete), "{closed:?}");
        assert!(d.closed[11..].iter().all(|(_, t)| t.all_delivered));
    }

    #[test]
    fn a_tick_held_back_opens_when_the_receivers_behind_it_fall_silent() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        for id in ALL {
            d.offer(id, 1, t0);
        }
        d.offer("drone4", 12, t0);
        let due = d.deadline(t0).unwrap();
        d.settle(t0 + TIMEOUT - MS);
        assert_eq!(d.ticks.open_seq(), None);
        assert_eq!(d.closed.len(), 1);
        // it opens, and its sample has waited past the timeout: it closes
        // without them at once
        d.settle(due);
        assert_eq!(d.closed(), [(1, CloseReason::Complete), (12, CloseReason::Timeout)]);
        assert_eq!(d.closed[1].1.receivers.iter().collect::<Vec<_>>(), ["drone4"]);
    }

    #[test]
    fn a_full_buffer_closes_the_open_tick() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        // tick 1 waits for drone2-4 (pending: awaited, never heard from)
        d.offer("drone1", 1, t0);
        for k in 2..=MAX_BUFFERED_SAMPLES as u64 + 1 {
            d.offer("drone1", k, t0);
        }
        assert!(d.closed.is_empty(), "a full buffer is not yet an overfull one");
        d.offer("drone1", MAX_BUFFERED_SAMPLES as u64 + 2, t0);
        assert_eq!(d.closed(), [(1, CloseReason::BufferFull)]);
        assert_eq!(d.ticks.open_seq(), Some(2));
    }

    #[test]
    fn a_full_buffer_opens_a_tick_held_back() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        for id in ALL {
            d.offer(id, 1, t0);
        }
        // drone4 runs ahead until the buffer overflows: its lowest tick
        // opens although the others are heard from and behind
        for k in 0..=MAX_BUFFERED_SAMPLES as u64 {
            d.offer("drone4", 12 + k, t0);
        }
        assert_eq!(d.ticks.open_seq(), Some(12));
    }

    #[test]
    fn late_samples_between_ticks_are_carried_into_the_next() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        for id in &ALL[..3] {
            d.offer(id, 1, t0);
        }
        d.settle(t0 + TIMEOUT);
        let t1 = t0 + TIMEOUT;
        assert_eq!(d.offer("drone4", 1, t1), Place::Late);
        assert_eq!(d.ticks.open_seq(), None);
        for id in &ALL[..3] {
            d.offer(id, 2, t1);
        }
        d.settle(t1 + TIMEOUT);
        let tick = &d.closed[1].1;
        assert_eq!(tick.seq, 2);
        assert_eq!(
            tick.receivers.iter().collect::<Vec<_>>(),
            ALL,
            "drone4's late sample counts in it"
        );
        assert!(!tick.all_delivered, "drone4 did not deliver tick 2");
        assert_eq!(tick.samples.len(), 4);
        assert_eq!((tick.samples[0].receiver.as_str(), tick.samples[0].seq), ("drone4", 1));
        // carried with no tick after it: on shutdown, a tick of its own
        // that repeats the last tick's number
        assert_eq!(d.offer("drone4", 2, t1 + TIMEOUT), Place::Late);
        assert!(d.ticks.open_carried(t1 + TIMEOUT));
        let tick = d.ticks.close().expect("open");
        assert_eq!((tick.seq, tick.samples.len()), (2, 1));
        assert!(!d.ticks.open_carried(t1 + TIMEOUT), "nothing left to carry");
    }

    #[test]
    fn a_snapshot_restores_the_same_schedule() {
        let mut d = Driver::new();
        let t0 = Instant::now();
        for id in &ALL[..3] {
            d.offer(id, 1, t0);
        }
        d.settle(t0 + TIMEOUT);
        let t1 = t0 + TIMEOUT;
        d.offer("drone4", 1, t1); // carried
        d.offer("drone3", 2, t1); // opens tick 2, held
        d.offer("drone1", 3, t1); // buffered
        let snap = d.ticks.snapshot();
        assert_eq!(
            snap.open.as_ref().map(|o| (o.seq, o.held.len(), o.samples.len())),
            Some((2, 1, 1))
        );
        assert_eq!(snap.buffer.len(), 1);
        let mut restored = Ticks::restore(&Scenario::paper(), snap.clone(), t1);
        assert_eq!(restored.snapshot(), snap);
        // the held sample keeps its rank: released after drone1 and drone2
        d.ticks.deliver(sample("drone1", 2), 0.0);
        restored.deliver(sample("drone1", 2), 0.0);
        let ids = |v: Vec<Observation>| v.into_iter().map(|o| o.receiver).collect::<Vec<_>>();
        assert_eq!(ids(restored.release(&d.receivers, t1)), ["drone1"]);
        assert_eq!(ids(d.ticks.release(&d.receivers, t1)), ["drone1"]);
        restored.deliver(sample("drone2", 2), 0.0);
        assert_eq!(ids(restored.release(&d.receivers, t1)), ["drone2", "drone3"]);
    }
}
