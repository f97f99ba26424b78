//! Validation at the edge: every check a sample passes before it may reach
//! the filter, in one place ([`Admission::admit`]) and in this order: off
//! the network, the key (a sample key of this scenario), the encoding, the
//! wire version, decoding, the key's receiver against the message's; then
//! the scenario, the receiver (admitted, within `daemon.max_receivers`, a
//! valid key chunk), finite numbers, sane ranges (value modulus, position,
//! speed, centre frequency, gain), the time against `seq * dt`, the future
//! horizon, duplicates (a window of [`DEDUP_WINDOW`] recent steps per
//! receiver). Pure: no clock but the one passed in, no I/O; the
//! [`super::Assimilator`] counts and logs what it refuses.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::health::Receivers;
use crate::model::measurement::Observation;
use crate::model::scenario::Scenario;
use crate::service::keys::{self, Topic};
use crate::service::wire::{self, SampleMsg, WireError};

/// Duplicate detection remembers this many recent step numbers per receiver.
pub const DEDUP_WINDOW: u64 = 4096;

/// The centre frequency and gain limits are the scenario's, so that a
/// scenario the twin accepts is never refused sample by sample.
pub use crate::model::scenario::{MAX_CENTER_FREQUENCY_HZ, MAX_LNA_GAIN_DB};

/// Why a sample was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reject {
    /// The zenoh encoding is neither bincode nor JSON.
    Encoding,
    /// Another wire version.
    Version,
    /// Bytes that are not a sample.
    Decode,
    /// A NaN or infinite number.
    NonFinite,
    /// The key's receiver or scenario differs from the message's.
    KeyMismatch,
    /// A sample of another scenario.
    WrongScenario,
    /// A receiver the daemon does not admit.
    UnknownReceiver,
    /// `t_s` is not `seq * dt_s`.
    TimeMismatch,
    /// `t_s` is more than `daemon.max_future_s` ahead of the filter.
    Future,
    /// The same `(receiver, seq)` again.
    Duplicate,
    /// A sample of a closed tick that the motion model cannot take.
    TooLate,
    /// A value, position, speed, centre frequency or gain outside its sane
    /// range.
    OutOfRange,
    /// One receiver more than `daemon.max_receivers`.
    ReceiverLimit,
    /// The receiver is left out for bad residuals.
    Excluded,
    /// The queue to the filter thread was full (`daemon.queue_samples`).
    Overflow,
}

impl Reject {
    pub fn as_str(self) -> &'static str {
        match self {
            Reject::Encoding => "encoding",
            Reject::Version => "version",
            Reject::Decode => "decode",
            Reject::NonFinite => "non_finite",
            Reject::KeyMismatch => "key_mismatch",
            Reject::WrongScenario => "wrong_scenario",
            Reject::UnknownReceiver => "unknown_receiver",
            Reject::TimeMismatch => "time_mismatch",
            Reject::Future => "future",
            Reject::Duplicate => "duplicate",
            Reject::TooLate => "too_late",
            Reject::OutOfRange => "out_of_range",
            Reject::ReceiverLimit => "receiver_limit",
            Reject::Excluded => "excluded",
            Reject::Overflow => "overflow",
        }
    }

    pub fn of_wire(e: &WireError) -> Self {
        match e {
            WireError::UnknownEncoding(_) => Reject::Encoding,
            WireError::Version { .. } => Reject::Version,
            WireError::NonFinite(_) => Reject::NonFinite,
            _ => Reject::Decode,
        }
    }
}

/// The sane ranges of a sample's values (the scenario's `[daemon]` table).
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub max_abs_value: f64,
    pub max_position_m: f64,
    pub max_speed_mps: f64,
    pub max_receivers: usize,
}

/// A sample as it reaches the edge.
#[derive(Debug, Clone, Copy)]
pub enum Raw<'a> {
    /// Off the network: its key, zenoh encoding and bytes.
    Payload {
        key: &'a str,
        encoding: &'a str,
        payload: &'a [u8],
    },
    /// A decoded message (its key already matched).
    Message(&'a SampleMsg),
    /// A typed observation (tests, the offline paths).
    Observation(&'a Observation),
}

/// A sample the edge refused: why, whose as far as the sample says (empty
/// when its key does not name a receiver of this scenario), and the detail
/// a warning logs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub reason: Reject,
    pub receiver: String,
    pub detail: String,
}

/// The admission checks of one scenario, and the duplicate window.
#[derive(Debug, Clone)]
pub struct Admission {
    scenario: String,
    dt_s: f64,
    limits: Limits,
    max_future_s: f64,
    admit_unknown: bool,
    /// Recent ticks delivered, per receiver (duplicate detection).
    seen: HashMap<String, BTreeSet<u64>>,
}

impl Admission {
    pub fn new(scenario: &Scenario) -> Self {
        let d = &scenario.daemon;
        Self {
            scenario: scenario.name.clone(),
            dt_s: scenario.dt_s,
            max_future_s: d.max_future_s,
            limits: Limits {
                max_abs_value: d.max_abs_value,
                max_position_m: d.max_position_m,
                max_speed_mps: d.max_speed_mps,
                max_receivers: d.max_receivers,
            },
            admit_unknown: d.admit_unknown_receivers,
            seen: HashMap::new(),
        }
    }

    /// The duplicate window, for a snapshot.
    pub fn seen_snapshot(&self) -> BTreeMap<String, Vec<u64>> {
        self.seen
            .iter()
            .map(|(k, v)| (k.clone(), v.iter().copied().collect()))
            .collect()
    }

    /// The duplicate window from a snapshot.
    pub fn restore_seen(&mut self, seen: BTreeMap<String, Vec<u64>>) {
        self.seen = seen.into_iter().map(|(k, v)| (k, v.into_iter().collect())).collect();
    }

    /// Numbers finite and within their sane ranges.
    pub fn check_values(&self, obs: &Observation) -> Result<(), (Reject, String)> {
        let rx = &obs.rx;
        let numbers = [
            obs.t_s,
            rx.center_frequency_hz,
            rx.lna_gain_db,
            obs.value.re,
            obs.value.im,
        ];
        let finite = numbers
            .iter()
            .chain(&rx.position_m)
            .chain(&rx.velocity_mps)
            .chain(&obs.noise_sigma)
            .all(|v| v.is_finite());
        if !finite {
            return Err((Reject::NonFinite, format!("seq {}: a number is not finite", obs.seq)));
        }
        if let Some(n) = obs.noise_sigma.filter(|n| *n <= 0.0) {
            return Err((
                Reject::OutOfRange,
                format!("seq {}: noise_sigma {n:e} is not above 0", obs.seq),
            ));
        }
        let l = &self.limits;
        let modulus = obs.value.norm();
        if modulus > l.max_abs_value {
            return Err((
                Reject::OutOfRange,
                format!(
                    "value modulus {modulus:e} above daemon.max_abs_value {:e}",
                    l.max_abs_value
                ),
            ));
        }
        if rx.position_m.iter().any(|p| p.abs() > l.max_position_m) {
            return Err((
                Reject::OutOfRange,
                format!(
                    "position_m {:?} beyond daemon.max_position_m {:e}",
                    rx.position_m, l.max_position_m
                ),
            ));
        }
        let speed = crate::model::propagation::norm(rx.velocity_mps);
        if speed > l.max_speed_mps {
            return Err((
                Reject::OutOfRange,
                format!("speed {speed:e} m/s above daemon.max_speed_mps {:e}", l.max_speed_mps),
            ));
        }
        let f = rx.center_frequency_hz;
        if !(f > 0.0 && f <= MAX_CENTER_FREQUENCY_HZ) {
            return Err((
                Reject::OutOfRange,
                format!("center_frequency_hz {f:e} not in (0, 1e12]"),
            ));
        }
        if rx.lna_gain_db.abs() > MAX_LNA_GAIN_DB {
            return Err((
                Reject::OutOfRange,
                format!("lna_gain_db {} beyond +-{MAX_LNA_GAIN_DB}", rx.lna_gain_db),
            ));
        }
        Ok(())
    }

    /// Every check of a sample at the edge (module docs), once: the
    /// observation to hand on, or why not. An admitted sample is marked
    /// seen (duplicates) for its receiver.
    ///
    /// # Errors
    /// [`Refusal`]: the first check the sample fails.
    pub fn admit(
        &mut self,
        raw: Raw<'_>,
        filter_t_s: f64,
        receivers: &mut Receivers,
        now: Instant,
    ) -> Result<Observation, Refusal> {
        let obs = match raw {
            Raw::Payload { key, encoding, payload } => self.decode(key, encoding, payload)?,
            Raw::Message(msg) => self.of_scenario(msg)?,
            Raw::Observation(obs) => obs.clone(),
        };
        match self.check(&obs, filter_t_s, receivers, now) {
            Ok(()) => Ok(obs),
            Err((reason, detail)) => Err(Refusal {
                reason,
                receiver: obs.receiver.chars().take(64).collect(),
                detail,
            }),
        }
    }

    /// The key, the encoding, the wire version, decoding, the key's
    /// receiver against the message's, the scenario.
    fn decode(&self, key: &str, encoding: &str, payload: &[u8]) -> Result<Observation, Refusal> {
        let key_receiver = match keys::parse(key) {
            Some(Topic::Sample { scenario, receiver }) if scenario == self.scenario => receiver,
            _ => {
                return Err(Refusal {
                    reason: Reject::KeyMismatch,
                    receiver: String::new(),
                    detail: key.chars().take(200).collect(),
                })
            }
        };
        let msg = match wire::Format::from_encoding(encoding).and_then(|f| wire::decode::<SampleMsg>(payload, f)) {
            Ok(m) => m,
            Err(e) => {
                return Err(Refusal {
                    reason: Reject::of_wire(&e),
                    receiver: key_receiver,
                    detail: e.to_string(),
                })
            }
        };
        if msg.receiver != key_receiver {
            let detail = format!("message says {:?}", msg.receiver.chars().take(64).collect::<String>());
            return Err(Refusal {
                reason: Reject::KeyMismatch,
                receiver: key_receiver,
                detail,
            });
        }
        self.of_scenario(&msg)
    }

    /// A decoded message of this scenario, as an observation.
    fn of_scenario(&self, msg: &SampleMsg) -> Result<Observation, Refusal> {
        if msg.scenario != self.scenario {
            return Err(Refusal {
                reason: Reject::WrongScenario,
                receiver: msg.receiver.clone(),
                detail: msg.scenario.chars().take(64).collect(),
            });
        }
        Ok(msg.to_observation())
    }

    /// The checks of a typed observation: the receiver, the numbers, the
    /// time, duplicates.
    pub fn check(
        &mut self,
        obs: &Observation,
        filter_t_s: f64,
        receivers: &mut Receivers,
        now: Instant,
    ) -> Result<(), (Reject, String)> {
        let known = receivers.contains(&obs.receiver);
        if !known && !self.admit_unknown {
            return Err((Reject::UnknownReceiver, format!("seq {}", obs.seq)));
        }
        if !known && receivers.len() >= self.limits.max_receivers {
            return Err((
                Reject::ReceiverLimit,
                format!("{} receivers tracked (daemon.max_receivers)", receivers.len()),
            ));
        }
        if crate::model::scenario::check_key_chunk(&obs.receiver).is_err() {
            return Err((Reject::UnknownReceiver, "receiver id is not a key chunk".into()));
        }
        self.check_values(obs)?;
        let nominal = obs.seq as f64 * self.dt_s;
        if (obs.t_s - nominal).abs() > 1e-6 * self.dt_s.max(nominal.abs()) {
            return Err((
                Reject::TimeMismatch,
                format!("seq {} t_s {} (expected {nominal})", obs.seq, obs.t_s),
            ));
        }
        if obs.t_s > filter_t_s + self.max_future_s {
            return Err((
                Reject::Future,
                format!(
                    "t_s {} beyond filter time {} + daemon.max_future_s",
                    obs.t_s, filter_t_s
                ),
            ));
        }
        let seen = self.seen.entry(obs.receiver.clone()).or_default();
        if !seen.insert(obs.seq) {
            let top = seen.last().copied().unwrap_or(obs.seq);
            return Err((Reject::Duplicate, duplicate_hint(obs.seq, top)));
        }
        let top = *seen.last().expect("just inserted");
        while seen.first().is_some_and(|&f| f + DEDUP_WINDOW < top) {
            seen.pop_first();
        }
        if seen.first().is_some_and(|&f| obs.seq < f) {
            // too old to tell: treat as seen
            return Err((Reject::Duplicate, format!("seq {} older than the window", obs.seq)));
        }
        receivers.seen(&obs.receiver, obs.seq, now);
        Ok(())
    }
}

/// What a duplicate's warning says: the step, what the daemon holds, and
/// the usual cause (a receiver re-run from its first step against a daemon
/// that already has those steps) with its two remedies.
fn duplicate_hint(seq: u64, top: u64) -> String {
    format!(
        "seq {seq} again (this receiver is at seq {top}): a receiver restarted from its first step? \
         restart the daemon (removing its checkpoint), or start the receiver with --first-step {}",
        top + 1
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::twin;

    fn setup() -> (Scenario, Vec<Vec<Observation>>, Admission, Receivers) {
        let s = Scenario::paper();
        let data = twin::simulate(&s, 1);
        let adm = Admission::new(&s);
        let rx = Receivers::new(&s);
        (s, data, adm, rx)
    }

    fn reason(r: Result<(), (Reject, String)>) -> Option<Reject> {
        r.err().map(|e| e.0)
    }

    #[test]
    fn a_sound_sample_is_admitted_once_and_a_rerun_gets_the_hint() {
        let (_, data, mut adm, mut rx) = setup();
        let now = Instant::now();
        for k in 0..3 {
            assert_eq!(adm.check(&data[k][0], 0.0, &mut rx, now), Ok(()));
        }
        assert_eq!(
            adm.check(&data[0][0], 0.0, &mut rx, now).unwrap_err(),
            (
                Reject::Duplicate,
                "seq 1 again (this receiver is at seq 3): a receiver restarted from its first step? \
                 restart the daemon (removing its checkpoint), or start the receiver with --first-step 4"
                    .to_string()
            )
        );
        // another receiver's step 1 is not a duplicate
        assert_eq!(adm.check(&data[0][1], 0.0, &mut rx, now), Ok(()));
    }

    #[test]
    fn the_duplicate_window_is_bounded_and_survives_a_snapshot() {
        let (s, data, mut adm, mut rx) = setup();
        let now = Instant::now();
        let mut obs = data[0][0].clone();
        for k in 1..=(DEDUP_WINDOW + 10) {
            obs.seq = k;
            obs.t_s = k as f64 * s.dt_s;
            assert_eq!(adm.check(&obs, obs.t_s, &mut rx, now), Ok(()), "seq {k}");
        }
        let kept = &adm.seen_snapshot()[&obs.receiver];
        assert!(kept.len() as u64 <= DEDUP_WINDOW + 1, "{}", kept.len());
        // older than the window: cannot tell, refused as a duplicate
        obs.seq = 2;
        obs.t_s = 2.0 * s.dt_s;
        assert_eq!(reason(adm.check(&obs, 1e5, &mut rx, now)), Some(Reject::Duplicate));
        let mut other = Admission::new(&s);
        other.restore_seen(adm.seen_snapshot());
        obs.seq = DEDUP_WINDOW + 5;
        obs.t_s = obs.seq as f64 * s.dt_s;
        assert_eq!(reason(other.check(&obs, 1e5, &mut rx, now)), Some(Reject::Duplicate));
    }

    #[test]
    fn each_check_refuses_for_its_reason() {
        let (s, data, mut adm, mut rx) = setup();
        let now = Instant::now();
        let good = data[4][1].clone();
        let edit = |f: &dyn Fn(&mut Observation)| {
            let mut o = good.clone();
            f(&mut o);
            o
        };
        let cases: Vec<(Observation, Reject)> = vec![
            (edit(&|o| o.receiver = "intruder".into()), Reject::UnknownReceiver),
            (edit(&|o| o.value.re = f64::NAN), Reject::NonFinite),
            (edit(&|o| o.rx.position_m[1] = f64::INFINITY), Reject::NonFinite),
            (edit(&|o| o.value.im = 1e13), Reject::OutOfRange),
            (edit(&|o| o.rx.position_m[0] = 2e8), Reject::OutOfRange),
            (edit(&|o| o.rx.velocity_mps = [2e4, 0.0, 0.0]), Reject::OutOfRange),
            (edit(&|o| o.rx.center_frequency_hz = 0.0), Reject::OutOfRange),
            (edit(&|o| o.rx.center_frequency_hz = 2e12), Reject::OutOfRange),
            (edit(&|o| o.rx.lna_gain_db = -401.0), Reject::OutOfRange),
            (edit(&|o| o.noise_sigma = Some(f64::NAN)), Reject::NonFinite),
            (edit(&|o| o.noise_sigma = Some(0.0)), Reject::OutOfRange),
            (edit(&|o| o.noise_sigma = Some(-1.0)), Reject::OutOfRange),
            (edit(&|o| o.t_s += 0.5 * s.dt_s), Reject::TimeMismatch),
            (
                edit(&|o| {
                    o.seq = 10_000;
                    o.t_s = 10_000.0 * s.dt_s;
                }),
                Reject::Future,
            ),
        ];
        for (obs, want) in cases {
            assert_eq!(reason(adm.check(&obs, 0.0, &mut rx, now)), Some(want), "{obs:?}");
        }
        // none of the refused ones took the step: the sound sample still passes
        assert_eq!(adm.check(&good, 0.0, &mut rx, now), Ok(()));
    }

    #[test]
    fn unknown_receivers_are_admitted_by_policy_up_to_the_limit() {
        let mut s = Scenario::paper();
        s.daemon.admit_unknown_receivers = true;
        s.daemon.max_receivers = 5;
        let data = twin::simulate(&s, 1);
        let mut adm = Admission::new(&s);
        let mut rx = Receivers::new(&s);
        let now = Instant::now();
        let mut o = data[0][0].clone();
        o.receiver = "extra1".into();
        assert_eq!(adm.check(&o, 0.0, &mut rx, now), Ok(()));
        o.receiver = "extra2".into();
        assert_eq!(reason(adm.check(&o, 0.0, &mut rx, now)), Some(Reject::ReceiverLimit));
        o.receiver = "bad/id".into();
        assert_eq!(reason(adm.check(&o, 0.0, &mut rx, now)), Some(Reject::ReceiverLimit));
    }
}
