//! The estimate of a tick does not depend on the order in which its
//! samples arrive: the same data through the daemon's pure assimilator in
//! receiver order, shuffled within each tick, and interleaved across ticks
//! (each receiver's own stream kept in order, as zenoh delivers it) give
//! the same estimates to 1e-9 relative, and the same as the offline twin.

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

fn rel(a: f64, b: f64, floor: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(floor)
}

/// Largest relative difference between two estimate streams.
fn max_difference(x: &[EstimateMsg], y: &[EstimateMsg]) -> f64 {
    assert_eq!(x.len(), y.len());
    let mut worst: f64 = 0.0;
    for (a, b) in x.iter().zip(y) {
        assert_eq!(a.seq, b.seq);
        assert_eq!(a.samples_tick, b.samples_tick);
        assert_eq!(a.receivers, b.receivers);
        for i in 0..3 {
            worst = worst.max(rel(a.mean_m[i], b.mean_m[i], 1.0));
            for j in 0..3 {
                let floor = a.cov_m2[i][i].abs().max(a.cov_m2[j][j].abs()).max(1e-12);
                worst = worst.max(rel(a.cov_m2[i][j], b.cov_m2[i][j], floor));
            }
        }
        worst = worst.max(rel(a.ess, b.ess, 1.0));
    }
    worst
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
    for (e, w) in reference.iter().zip(&offline) {
        assert_eq!(e.mean_m, w.mean_m, "tick {}", e.seq);
    }

    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0xD1CE);
    let shuffled = shuffled_within_ticks(&data, &mut rng);
    assert_ne!(shuffled, in_order, "the shuffle moved something");
    let d = max_difference(&reference, &feed(s, seed, &shuffled));
    assert!(d <= 1e-9, "shuffled within ticks: max relative difference {d:e}");

    let merged = interleaved(&data, &mut rng);
    let d = max_difference(&reference, &feed(s, seed, &merged));
    assert!(d <= 1e-9, "interleaved across ticks: max relative difference {d:e}");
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
