//! One filter run of Algorithm 1 with the complex likelihood, for profiling:
//! `cargo build --release --example profile_step && perf record -g target/release/examples/profile_step 1000000`.
use emloc::eval::setup::build_filter;
use emloc::model::scenario::LikelihoodKind;
use emloc::model::simulate::SimulatedReceiver;
use emloc::tools::bench::bench_scenario;
fn main() {
    let n: usize = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(1_000_000);
    let kind = if std::env::args().nth(2).as_deref() == Some("amplitude") {
        LikelihoodKind::Amplitude
    } else {
        LikelihoodKind::Complex
    };
    let s = bench_scenario(n, kind);
    let mut rxs: Vec<SimulatedReceiver> = (0..4).map(|i| SimulatedReceiver::new(&s, i, 1)).collect();
    let obs: Vec<Vec<_>> = (1..=40)
        .map(|k| rxs.iter_mut().map(|r| r.sample(k)).collect())
        .collect();
    let mut f = build_filter(&s, 1);
    for (k, o) in obs.iter().enumerate() {
        f.step((k + 1) as f64, o);
    }
}
