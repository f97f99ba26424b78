//! The fast likelihood pass against the scalar reference, and results
//! independent of the thread count.

use emloc::eval::setup::build_filter;
use emloc::model::measurement::{EmitterModel, MeasurementModel};
use emloc::model::scenario::LikelihoodKind;
use emloc::model::simulate::SimulatedReceiver;
use emloc::tools::bench::{bench_scenario, scalar_pass, threads_identical};

/// Log-weights of the vectorised pass agree with the per-particle libm
/// reference to 1e-9 relative, over a cloud spread across the prior box and
/// one concentrated near the truth, for both likelihoods, with the
/// scenario's noise level and with samples that carry their measured noise
/// (each receiver its own, 2 to 20 % of the amplitude).
#[test]
fn fast_pass_matches_scalar_reference() {
    for (kind, measured) in [
        (LikelihoodKind::Complex, false),
        (LikelihoodKind::Amplitude, false),
        (LikelihoodKind::Complex, true),
        (LikelihoodKind::Amplitude, true),
    ] {
        let s = bench_scenario(20_000, kind);
        let mut rxs: Vec<SimulatedReceiver> = (0..4).map(|i| SimulatedReceiver::new(&s, i, 5)).collect();
        let ticks: Vec<Vec<_>> = (1..=30)
            .map(|k| {
                rxs.iter_mut()
                    .enumerate()
                    .map(|(i, r)| {
                        let mut o = r.sample(k);
                        if measured {
                            o.noise_sigma = Some([0.02, 0.05, 0.1, 0.2][i] * o.value.norm());
                        }
                        o
                    })
                    .collect()
            })
            .collect();
        let mut f = build_filter(&s, 5);
        for (k, tick) in ticks.iter().enumerate() {
            if k == 0 || k == 29 {
                f.advance_to((k + 1) as f64);
                let model: EmitterModel = *f.model();
                let prepared: Vec<_> = tick.iter().map(|o| model.prepare(o)).collect();
                let mut reference = vec![0.0; f.particles().len()];
                scalar_pass(&model, &prepared, &f.particles().pos, &mut reference);
                f.assimilate_batch(tick);
                let fast = &f.state().pending;
                let mut worst: f64 = 0.0;
                for (a, b) in fast.iter().zip(&reference) {
                    worst = worst.max((a - b).abs() / b.abs().max(1.0));
                }
                assert!(
                    worst < 1e-9,
                    "{kind:?} (measured noise {measured}) tick {k}: worst relative difference {worst}"
                );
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

/// The default method's MCMC sweeps run chunk by chunk in parallel, each
/// chunk with its own stream: 1 and 2 threads give the same estimates, bit
/// for bit, static and moving, and the moves do happen.
#[test]
fn resample_move_is_thread_count_independent() {
    use emloc::model::scenario::{MethodKind, MotionKind, Scenario};
    for motion in [None, Some(MotionKind::ConstantVelocity)] {
        let mut s = Scenario::paper();
        s.filter.particles = 20_000;
        s.filter.method = Some(MethodKind::ResampleMove);
        s.filter.motion = motion;
        if motion.is_some() {
            s.filter.prior_velocity_min_mps = [-10.0, -10.0, 0.0];
            s.filter.prior_velocity_max_mps = [10.0, 10.0, 0.0];
        }
        let data = emloc::eval::twin::simulate(&s, 5);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let mut f = build_filter(&s, 5);
                let est: Vec<String> = data
                    .iter()
                    .take(6)
                    .enumerate()
                    .map(|(k, o)| serde_json::to_string(&f.step((k + 1) as f64, o)).unwrap())
                    .collect();
                (est, f.particles().pos[0].clone(), f.state().counters.mcmc_accepts)
            })
        };
        let (a, b) = (run(1), run(2));
        assert_eq!(a.0, b.0, "{motion:?}: estimates differ");
        assert!(a.1.iter().zip(&b.1).all(|(x, y)| x.to_bits() == y.to_bits()));
        assert_eq!(a.2, b.2);
        assert!(a.2 > 1000, "{motion:?}: {} MCMC moves accepted", a.2);
    }
}
