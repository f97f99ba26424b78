//! The estimate of a tick does not depend on the order in which its
//! samples arrive: the same data through the daemon's pure assimilator in
//! receiver order, shuffled within each tick, and interleaved across ticks
//! (each receiver's own stream kept in order, as zenoh delivers it) give
//! the same estimates exactly (every field, every f64 bit for bit), and
//! exactly the offline twin's.

mod common;

use std::time::Instant;

use emloc::eval::twin;
use emloc::model::measurement::Observation;
use emloc::model::scenario::{MotionKind, Scenario};
use emloc::service::daemon::Assimilator;
use emloc::service::wire::EstimateMsg;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

fn feed(s: &Scenario, seed: u64, arrivals: &[Observation]) -> Vec<EstimateMsg> {
    let mut a = Assimilator::new(s, seed);
    let now = Instant::now();
    let mut out = Vec::new();
    for obs in arrivals {
        out.extend(a.offer(obs.clone(), now));
    }
    assert_eq!(a.counters().rejected_total(), 0, "{:?}", a.counters());
    out
}

/// The bits of every f64 of an estimate that the filter computes, so that
/// a signed zero or a NaN payload counts as a difference too.
fn bits(e: &EstimateMsg) -> Vec<u64> {
    let mut v = vec![e.t_s.to_bits(), e.ess.to_bits()];
    v.extend(e.mean_m.iter().chain(e.cov_m2.as_flattened()).map(|x| x.to_bits()));
    v.extend(e.log_evidence.map(f64::to_bits));
    v.extend(e.amplitude.iter().flat_map(|a| [a.mean.to_bits(), a.std.to_bits()]));
    v
}

/// Two estimate streams are the same, message for message and bit for bit.
fn assert_same(x: &[EstimateMsg], y: &[EstimateMsg], what: &str) {
    assert_eq!(x.len(), y.len(), "{what}: number of estimates");
    for (a, b) in x.iter().zip(y) {
        assert_eq!(a, b, "{what}: tick {}", a.seq);
        assert_eq!(bits(a), bits(b), "{what}: tick {} bits", a.seq);
    }
}

/// Each tick's samples in a random order, ticks in sequence.
fn shuffled_within_ticks(data: &[Vec<Observation>], rng: &mut Xoshiro256PlusPlus) -> Vec<Observation> {
    data.iter()
        .flat_map(|tick| {
            let mut t = tick.clone();
            t.shuffle(rng);
            t
        })
        .collect()
}

/// A random merge of the receivers' streams: receiver i's samples stay in
/// step order, but one receiver may run several ticks ahead of another.
fn interleaved(data: &[Vec<Observation>], rng: &mut Xoshiro256PlusPlus) -> Vec<Observation> {
    let n = data[0].len();
    let mut next = vec![0usize; n];
    let mut out = Vec::new();
    while out.len() < data.len() * n {
        let i = rng.random_range(0..n);
        if next[i] < data.len() {
            out.push(data[next[i]][i].clone());
            next[i] += 1;
        }
    }
    out
}

fn check_order_independence(s: &Scenario, seed: u64) {
    let data = twin::simulate(s, seed);
    let in_order: Vec<Observation> = data.iter().flatten().cloned().collect();
    let reference = feed(s, seed, &in_order);
    assert_eq!(reference.len(), s.steps as usize);

    // the reference is the offline twin's stream
    let offline = twin::run_on_data(s, seed, &data).estimates;
    assert_eq!(offline.len(), reference.len());
    for (e, w) in reference.iter().zip(&offline) {
        common::assert_twin(e, w);
    }

    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0xD1CE);
    let shuffled = shuffled_within_ticks(&data, &mut rng);
    assert_ne!(shuffled, in_order, "the shuffle moved something");
    assert_same(&reference, &feed(s, seed, &shuffled), "shuffled within ticks");

    let merged = interleaved(&data, &mut rng);
    assert_ne!(merged, in_order, "the merge moved something");
    assert_same(&reference, &feed(s, seed, &merged), "interleaved across ticks");
}

#[test]
fn shuffled_samples_give_the_same_estimates_static_model() {
    // the paper's geometry and data with the default static method
    let text = emloc::model::scenario::PAPER_TOML.replace("method = \"paper\"", "");
    let s = Scenario::from_toml_str(&text, "static paper").unwrap();
    assert_eq!(s.motion(), MotionKind::Static);
    check_order_independence(&s, 1);
}

#[test]
fn shuffled_samples_give_the_same_estimates_random_walk() {
    // Algorithm 1 as in the paper: the motion is applied once per tick,
    // before its first sample, so arrival order inside a tick is free too
    let s = Scenario::paper();
    assert_eq!(s.motion(), MotionKind::RandomWalk);
    check_order_independence(&s, 2);
}
