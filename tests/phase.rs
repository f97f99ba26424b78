//! The phase stages (issue 9) end to end through the twin: the bounds
//! reached with unknown phase and frequency offsets, a phase slip that the
//! filter falls back from and relocks after, determinism and thread-count
//! independence.

use emloc::eval::setup::build_filter;
use emloc::eval::twin;
use emloc::filter::{FilterStatus, Stage};
use emloc::model::scenario::{LikelihoodKind, PhaseOffset, Scenario};
use emloc::model::simulate::SimulatedReceiver;

/// The paper scenario with complex data, the default method and a random
/// phase offset per receiver (plus a frequency offset of sd `df` Hz).
fn paper_offsets(df: f64, particles: usize) -> Scenario {
    let text = emloc::model::scenario::PAPER_TOML
        .replace("method = \"paper\"", "")
        .replace("likelihood = \"amplitude\"", "likelihood = \"complex\"");
    let mut s = Scenario::from_toml_str(&text, "paper, complex").unwrap();
    s.noise.phase_offset = PhaseOffset::Random;
    s.noise.frequency_offset_hz = df;
    s.filter.particles = particles;
    assert!(s.phase_stages());
    s
}

/// Issue 9's targets on a reduced set of seeds: within 2x of the offset
/// bound (0.24 m / 0.06 m) and, with 20 Hz frequency offsets, of the
/// offset-and-frequency bound (6.6 m / 5.8 m). A filter that stayed on the
/// modulus would be near 220 m / 1090 m.
#[test]
fn paper_with_offsets_reaches_the_stage_bounds() {
    for (df, finest) in [(0.0, "phase_first_difference"), (20.0, "phase_second_difference")] {
        let s = paper_offsets(df, 1000);
        let r = twin::run_twin(&s, 8, &|_| {});
        let names: Vec<&str> = r.stages.iter().map(|st| st.name.as_str()).collect();
        assert_eq!(names.last(), Some(&finest), "{names:?}");
        let fin = r.stages.last().unwrap();
        assert_eq!(fin.final_in_runs, 8, "every run ends in {finest}: {:?}", r.stages);
        assert_eq!((r.crlb_x_m, r.crlb_y_m), (fin.crlb_x_m, fin.crlb_y_m));
        eprintln!(
            "df {df} Hz: final {:.3} / {:.3} m, bound {:.3} / {:.3} m",
            r.final_error_x_m, r.final_error_y_m, r.crlb_x_m, r.crlb_y_m
        );
        assert!(
            r.final_over_crlb[0] < 2.0 && r.final_over_crlb[1] < 2.0,
            "df {df}: final / bound {:?}",
            r.final_over_crlb
        );
        // the stage switches were driven by the cloud, not by a step number
        let amp = &r.stages[0];
        assert!(amp.steps_in_force >= 1.0 && amp.steps_in_force < 20.0, "{amp:?}");
    }
}

/// A receiver whose phase jumps by half a turn mid-run (a cycle slip):
/// the filter notices it, falls back to the coarser stage and says so,
/// breaks that receiver's chain there and locks again; no NaN, and the
/// final error stays near the bound.
#[test]
fn a_phase_jump_falls_back_and_relocks() {
    let s = paper_offsets(0.0, 1000);
    let mut rxs: Vec<SimulatedReceiver> = (0..s.receivers.len())
        .map(|i| SimulatedReceiver::new(&s, i, s.seed))
        .collect();
    rxs[1].add_phase_jump(60, 0.5);
    let mut f = build_filter(&s, s.seed);
    let mut est = Vec::new();
    for k in 1..=s.steps {
        let obs: Vec<_> = rxs.iter_mut().map(|r| r.sample(k)).collect();
        est.push(f.step(s.dt_s * f64::from(k), &obs));
    }
    let before = est[58].stage;
    assert_eq!(before, Some(Stage::FirstDifference), "locked before the jump");
    let fell: Vec<u64> = est.iter().filter(|e| e.stage_fell_back).map(|e| e.step).collect();
    assert!(
        !fell.is_empty() && fell.iter().all(|k| (60..=62).contains(k)),
        "fell back at {fell:?}"
    );
    let at = fell[0] as usize - 1;
    assert!(est[at].stage < before, "coarser after the slip: {:?}", est[at].stage);
    assert_eq!(est.last().unwrap().stage, Some(Stage::FirstDifference), "relocked");
    assert!(f.state().counters.phase_slips >= 1 && f.state().counters.stage_fallbacks >= 1);
    for e in &est {
        assert!(e.mean_m.iter().chain(e.cov_m2.iter().flatten()).all(|v| v.is_finite()));
        assert!(matches!(e.status, FilterStatus::Ok | FilterStatus::Collapsed));
    }
    let r = emloc::eval::metrics::score(&s, s.seed, est);
    let bound = emloc::eval::crlb::stage_bound(&s, Stage::FirstDifference);
    eprintln!(
        "after a slip: final error {:.3} / {:.3} m, bound {:.3} / {:.3} m",
        r.final_error_x_m, r.final_error_y_m, bound.x_m, bound.y_m
    );
    assert!(r.final_error_x_m.abs() < 5.0 * bound.x_m && r.final_error_y_m.abs() < 5.0 * bound.y_m);
}

/// Same seed, same estimates bit for bit, on 1 and on 2 threads, with
/// enough particles (20 000) that the phase passes run in parallel.
#[test]
fn phase_stages_are_deterministic_and_thread_count_independent() {
    let mut s = paper_offsets(20.0, 20_000);
    s.steps = 12;
    let data = twin::simulate(&s, 5);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let mut f = build_filter(&s, 5);
            let est: Vec<String> = data
                .iter()
                .enumerate()
                .map(|(k, o)| serde_json::to_string(&f.step((k + 1) as f64, o)).unwrap())
                .collect();
            (est, f.particles().pos[0].clone(), f.state().counters.clone())
        })
    };
    let (a, b, c) = (run(1), run(2), run(2));
    assert_eq!(a.0, b.0, "estimates differ between 1 and 2 threads");
    assert_eq!(b.0, c.0, "estimates differ between two runs");
    assert!(a.1.iter().zip(&b.1).all(|(x, y)| x.to_bits() == y.to_bits()));
    assert_eq!(a.2, b.2);
    assert!(
        a.0.iter().any(|e| e.contains("phase_second_difference")),
        "{:?}",
        a.0.last()
    );
}

/// Samples from a scenario without nuisances are those of earlier versions
/// bit for bit: the nuisances draw from their own stream.
#[test]
fn no_nuisances_keep_the_data_and_offsets_change_only_the_phase() {
    let base = paper_offsets(0.0, 100);
    let mut none = base.clone();
    none.noise.phase_offset = PhaseOffset::None;
    let mut amp = none.clone();
    amp.filter.likelihood = LikelihoodKind::Amplitude;
    let (a, b) = (twin::simulate(&none, 3), twin::simulate(&amp, 3));
    assert_eq!(a, b);
    // with offsets: the same noise added to the truth turned by each
    // receiver's offset
    let c = twin::simulate(&base, 3);
    let truth = base.truth();
    for i in 0..base.receivers.len() {
        let offset = SimulatedReceiver::new(&base, i, 3).nuisances().phase_offset_turns;
        assert!((0.0..1.0).contains(&offset));
        for (ka, kc) in a.iter().zip(&c) {
            let (oa, oc) = (&ka[i], &kc[i]);
            assert_eq!(oa.rx, oc.rx);
            let clean = truth.received(i, oa.t_s).1.complex();
            let noise = oa.value - clean;
            let turned = clean * num_complex::Complex64::from_polar(1.0, std::f64::consts::TAU * offset);
            assert!(
                (oc.value - (turned + noise)).norm() < 1e-9 * clean.norm(),
                "{i} {}",
                oa.t_s
            );
        }
    }
    // a position error moves the reported positions only
    let mut p = none.clone();
    p.noise.receiver_position_sigma_m = 2.0;
    p.noise.receiver_position_correlation_s = 30.0;
    let d = twin::simulate(&p, 3);
    let mut moved = 0.0f64;
    for (ka, kd) in a.iter().zip(&d) {
        for (oa, od) in ka.iter().zip(kd) {
            assert_eq!(oa.value, od.value);
            moved = moved.max((oa.rx.position_m[0] - od.rx.position_m[0]).abs());
        }
    }
    assert!(moved > 0.5 && moved < 20.0, "{moved}");
}

/// The physical phase model (`[model] phase = "physical"`, the complex
/// envelope an SDR records) with unknown phase offsets: the twin simulates
/// it, the phase stages filter with it, and over 20 seeds the final error
/// reaches that model's own first-difference bound as the paper's reading
/// does (docs/ACCURACY.md, "Phase-aided localization": paper, phase
/// offset, 20 seeds: 1.07 / 0.79 of the bound). The two readings' bounds
/// differ only by the paper's Doppler term, a few parts in 1e4 of the
/// delay's gradient, so they agree to 1 %.
#[test]
fn the_physical_phase_model_reaches_its_stage_bound() {
    use emloc::eval::crlb;
    use emloc::model::scenario::PhaseReading;
    let mut s = paper_offsets(0.0, 1000);
    s.model.phase = PhaseReading::Physical;
    s.validate("physical").unwrap();
    let r = twin::run_twin(&s, 20, &|_| {});
    let fin = r.stages.last().unwrap();
    assert_eq!(fin.name, "phase_first_difference", "{:?}", r.stages);
    assert_eq!(
        fin.final_in_runs, 20,
        "every run ends in first differences: {:?}",
        r.stages
    );
    let own = crlb::stage_bound(&s, Stage::FirstDifference);
    assert_eq!(
        (r.crlb_x_m, r.crlb_y_m),
        (own.x_m, own.y_m),
        "the report's bound is the physical model's"
    );
    let paper = crlb::stage_bound(&paper_offsets(0.0, 1000), Stage::FirstDifference);
    for (a, b) in [(own.x_m, paper.x_m), (own.y_m, paper.y_m)] {
        assert!((a / b - 1.0).abs() < 0.01, "physical bound {a} vs paper reading's {b}");
    }
    eprintln!(
        "physical, 20 seeds: final {:.3} / {:.3} m, bound {:.3} / {:.3} m, ratio {:.2} / {:.2}, steps per stage {:?}",
        r.final_error_x_m,
        r.final_error_y_m,
        r.crlb_x_m,
        r.crlb_y_m,
        r.final_over_crlb[0],
        r.final_over_crlb[1],
        r.stages.iter().map(|st| st.steps_in_force).collect::<Vec<_>>()
    );
    // the paper reading's row is 1.07 / 0.79 over 20 seeds; with 20 runs
    // the RMS's own spread is about 16 %, so 1.5 is a miss, not noise
    assert!(
        r.final_over_crlb[0] < 1.5 && r.final_over_crlb[1] < 1.5,
        "final / bound {:?}",
        r.final_over_crlb
    );
}
