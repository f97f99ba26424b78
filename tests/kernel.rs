//! The fast likelihood pass against the scalar reference, and results
//! independent of the thread count.

use emloc::bench::{bench_scenario, scalar_pass, threads_identical};
use emloc::measurement::{EmitterModel, MeasurementModel};
use emloc::scenario::LikelihoodKind;
use emloc::twin::{build_filter, SimulatedReceiver};

/// Log-weights of the vectorised pass agree with the per-particle libm
/// reference to 1e-9 relative, over a cloud spread across the prior box and
/// one concentrated near the truth, for both likelihoods.
#[test]
fn fast_pass_matches_scalar_reference() {
    for kind in [LikelihoodKind::Complex, LikelihoodKind::Amplitude] {
        let s = bench_scenario(20_000, kind);
        let mut rxs: Vec<SimulatedReceiver> = (0..4).map(|i| SimulatedReceiver::new(&s, i, 5)).collect();
        let ticks: Vec<Vec<_>> = (1..=30)
            .map(|k| rxs.iter_mut().map(|r| r.sample(k)).collect())
            .collect();
        let mut f = build_filter(&s, 5);
        for (k, tick) in ticks.iter().enumerate() {
            if k == 0 || k == 29 {
                f.advance_to((k + 1) as f64);
                let model: EmitterModel = f.model;
                let prepared: Vec<_> = tick.iter().map(|o| model.prepare(o)).collect();
                let mut reference = vec![0.0; f.particles().len()];
                scalar_pass(&model, &prepared, &f.particles().pos, &mut reference);
                f.assimilate_batch(tick);
                let fast = &f.state.pending;
                let mut worst: f64 = 0.0;
                for (a, b) in fast.iter().zip(&reference) {
                    worst = worst.max((a - b).abs() / b.abs().max(1.0));
                }
                assert!(worst < 1e-9, "{kind:?} tick {k}: worst relative difference {worst}");
                f.end_tick();
            } else {
                f.step((k + 1) as f64, tick);
            }
        }
    }
}

/// Same seed, 1 or 2 threads: bit-identical estimates (above the
/// parallel threshold, so the pool really splits the work).
#[test]
fn thread_count_does_not_change_results() {
    assert!(threads_identical(50_000));
}
