//! The identical-twin experiment end to end: reduced runs whose errors a
//! broken filter would miss, determinism, and the CLI's handling of bad
//! scenario files.

use std::process::Command;

use emloc::eval::twin;
use emloc::filter::FilterStatus;
use emloc::model::scenario::{LikelihoodKind, MethodKind, Scenario};

fn paper_with(method: Option<MethodKind>, particles: usize) -> Scenario {
    let mut s = Scenario::paper();
    s.filter.particles = particles;
    if method != Some(MethodKind::Paper) {
        s.filter.method = method;
        s.filter.motion = None;
    }
    Scenario::from_toml_str(&s.to_toml_string(), "test").unwrap()
}

/// Algorithm 1 on the paper scenario, 5 seeds: RMSE in the band of the
/// paper's own single run (987.76 m, 6476 m), which a filter that does not
/// converge (tens of km) or one without the random walk would miss.
#[test]
fn reduced_paper_twin_lands_in_the_papers_band() {
    let s = paper_with(Some(MethodKind::Paper), 1000);
    let r = twin::run_twin(&s, 5, &|_| {});
    assert!(r.rmse_x_m > 300.0 && r.rmse_x_m < 1500.0, "rmse_x {}", r.rmse_x_m);
    assert!(r.rmse_y_m > 2500.0 && r.rmse_y_m < 9700.0, "rmse_y {}", r.rmse_y_m);
    assert!(r
        .per_run
        .iter()
        .all(|p| p.rmse_x_m.is_finite() && p.rmse_y_m.is_finite()));
}

/// The static resample-move filter beats Algorithm 1 by a wide margin.
#[test]
fn reduced_resample_move_twin_is_near_the_bound() {
    let s = paper_with(None, 500);
    assert_eq!(s.method(), MethodKind::ResampleMove);
    let r = twin::run_twin(&s, 4, &|_| {});
    // bound after 100 steps ~ 219 m / 1091 m; a broken method is far off
    assert!(r.final_error_x_m < 600.0, "final x {}", r.final_error_x_m);
    assert!(r.final_error_y_m < 3000.0, "final y {}", r.final_error_y_m);
    assert!(r.rmse_y_m < 3000.0, "rmse y {}", r.rmse_y_m);
}

/// Eq. 8 taken literally collapses: ESS ~ 1, errors of kilometres, no NaN.
#[test]
fn complex_likelihood_collapses_without_nan() {
    let mut s = paper_with(Some(MethodKind::Paper), 1000);
    s.filter.likelihood = LikelihoodKind::Complex;
    s.steps = 30;
    let r = twin::run_once(&s, 7);
    assert!(r.ess_mean < 3.0, "ess {}", r.ess_mean);
    assert!(r.collapsed_steps > 20);
    assert!(r.rmse_x_m.is_finite() && r.rmse_y_m.is_finite());
    assert!(r.rmse_x_m.hypot(r.rmse_y_m) > 1500.0);
    for e in &r.estimates {
        assert!(e.mean_m.iter().all(|v| v.is_finite()));
        assert!(e.cov_m2.iter().flatten().all(|v| v.is_finite()));
    }
}

/// The default method on complex data runs the phase stages (far below
/// the modulus bound); `use_phase = false` keeps the modulus-only filter:
/// the same estimates as the amplitude likelihood, and the report names the
/// tighter bound the phase would allow. Algorithm 1 (`paper`) with complex
/// data is Eq. 8 and collapses.
#[test]
fn complex_data_use_the_phase_stages_unless_told_not_to() {
    let mut s = paper_with(None, 500);
    s.steps = 40;
    s.filter.likelihood = LikelihoodKind::Complex;
    assert!(s.uses_phase() && s.phase_stages());
    let phase = twin::run_twin(&s, 2, &|_| {});
    assert!(phase.phase_used);
    assert!(phase.crlb_with_phase_m.is_none());
    assert_eq!(phase.stages.len(), 3, "{:?}", phase.stages);
    let last = phase.stages.iter().max_by_key(|st| st.final_in_runs).unwrap();
    assert_eq!(last.name, "phase_first_difference");
    assert_eq!((phase.crlb_x_m, phase.crlb_y_m), (last.crlb_x_m, last.crlb_y_m));
    assert!(
        phase.final_error_x_m < 3.0 * phase.crlb_x_m,
        "{}",
        phase.final_error_x_m
    );

    let mut m = s.clone();
    m.filter.use_phase = Some(false);
    assert!(!m.uses_phase());
    let modulus = twin::run_twin(&m, 2, &|_| {});
    assert!(!modulus.phase_used && modulus.stages.is_empty());
    let [px, py] = modulus.crlb_with_phase_m.expect("the phase's bound is reported");
    assert!(px < 0.01 * modulus.crlb_x_m && py < 0.01 * modulus.crlb_y_m);
    let mut a = m.clone();
    a.filter.likelihood = LikelihoodKind::Amplitude;
    let amplitude = twin::run_twin(&a, 2, &|_| {});
    assert_eq!(modulus.rmse_x_m, amplitude.rmse_x_m);
    assert_eq!(modulus.crlb_x_m, amplitude.crlb_x_m);
    assert!(amplitude.crlb_with_phase_m.is_none());
    assert!(phase.final_error_x_m < 0.01 * modulus.final_error_x_m);

    let mut p = paper_with(Some(MethodKind::Paper), 500);
    p.steps = 40;
    p.filter.likelihood = LikelihoodKind::Complex;
    assert_eq!(p.likelihood_used(), LikelihoodKind::Complex);
    assert!(twin::run_once(&p, 1).ess_mean < 0.5 * twin::run_once(&m, 1).ess_mean);
}

/// Same seed, same output, bit for bit; another seed, another output.
#[test]
fn twin_is_deterministic() {
    for method in [Some(MethodKind::Paper), None, Some(MethodKind::LiuWest)] {
        let mut s = paper_with(method, 300);
        s.steps = 25;
        let a = twin::run_once(&s, 3);
        let b = twin::run_once(&s, 3);
        let c = twin::run_once(&s, 4);
        let bits = |r: &emloc::eval::metrics::RunResult| -> Vec<u64> {
            r.estimates
                .iter()
                .flat_map(|e| {
                    e.mean_m
                        .iter()
                        .chain(e.cov_m2.iter().flatten())
                        .map(|v| v.to_bits())
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        assert_eq!(bits(&a), bits(&b), "{method:?}");
        assert_ne!(bits(&a), bits(&c), "{method:?}");
    }
}

/// Covariance symmetric positive semi-definite at every step, every method.
#[test]
fn covariance_is_symmetric_psd() {
    for method in [
        Some(MethodKind::Paper),
        None,
        Some(MethodKind::LiuWest),
        Some(MethodKind::Sir),
    ] {
        let mut s = paper_with(method, 300);
        s.steps = 40;
        let r = twin::run_once(&s, 11);
        for e in &r.estimates {
            let c = nalgebra::Matrix3::from_fn(|i, j| e.cov_m2[i][j]);
            assert_eq!(c, c.transpose(), "{method:?} step {}", e.step);
            let eig = c.symmetric_eigenvalues();
            let scale = c.abs().max().max(1.0);
            assert!(
                eig.iter().all(|l| *l >= -1e-9 * scale),
                "{method:?} step {}: {eig:?}",
                e.step
            );
            assert_ne!(e.status, FilterStatus::Degenerate);
        }
    }
}

fn emloc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_emloc"))
}

#[test]
fn cli_twin_json_has_the_contract_fields() {
    let out = emloc()
        .args(["twin", "--runs", "2", "--particles", "200", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("exactly one JSON object");
    for key in [
        "runs",
        "rmse_x_m",
        "rmse_y_m",
        "rmse_x_m_std",
        "rmse_y_m_std",
        "rmse_x_m_last50",
        "rmse_y_m_last50",
        "final_error_x_m",
        "final_error_y_m",
        "ess_mean",
        "seconds",
        "per_run",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert_eq!(v["runs"], 2);
    assert_eq!(v["per_run"].as_array().unwrap().len(), 2);
    assert!(v["per_run"][1]["seed"] == 2);
}

/// A bad scenario file gets one line naming the problem and a non-zero
/// exit, never a panic.
#[test]
fn cli_rejects_bad_scenarios_in_one_line() {
    let dir = std::env::temp_dir().join(format!("emloc-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let paper = emloc::model::scenario::PAPER_TOML;
    let no_receivers = {
        let cut = paper.find("[[receivers]]").unwrap();
        let noise = paper.find("[noise]").unwrap();
        format!("{}{}", &paper[..cut], &paper[noise..])
    };
    let cases = [
        ("unknown", paper.replace("[noise]", "[noise]\nfoo = 1"), "foo"),
        ("missing", paper.replace("dt_s = 1.0", ""), "dt_s"),
        (
            "negative",
            paper.replace("particles = 1000", "particles = -3"),
            "filter.particles",
        ),
        ("zero_rx", no_receivers, "receivers"),
        (
            "nan",
            paper.replace("amplitude = 200.0", "amplitude = nan"),
            "emitter.amplitude",
        ),
        ("syntax", "name = \"x\"\n[emitter\n".to_string(), "t.toml"),
    ];
    for (name, text, needle) in cases {
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(&path, text).unwrap();
        let out = emloc().args(["twin", "--config"]).arg(&path).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{name}: {err}");
        let needle = if needle == "t.toml" { name } else { needle };
        assert!(err.contains(needle), "{name}: {err}");
    }
    let out = emloc()
        .args(["twin", "--config", "/nonexistent/x.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    std::fs::remove_dir_all(&dir).ok();
}

/// One receiver noisier than the scenario says (25 % of the amplitude per
/// part where the others have the scenario's 5 %), on the modulus with
/// resample-move, 12 seeds. Each sample carries the noise its receiver
/// measured (`noise_sigma`, as an IQ receiver sends it): the filter weighs
/// that receiver for what it is, so its covariance stays consistent, its
/// error is smaller and its status ok. Without it, the same data are
/// weighed as if all four had 5 %.
#[test]
fn a_samples_measured_noise_sets_its_weight() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let s = paper_with(None, 1000);
    let extra = 0.25f64;
    let (mut told, mut untold) = (Vec::new(), Vec::new());
    for seed in 0..12u64 {
        let mut data = twin::simulate(&s, seed);
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1000 + seed);
        for tick in &mut data {
            for (i, o) in tick.iter_mut().enumerate() {
                let a = o.value.norm();
                if i == 2 {
                    let (nr, ni): (f64, f64) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
                    o.value += num_complex::Complex64::new(nr, ni) * (extra * a);
                }
            }
        }
        let measured: Vec<Vec<_>> = data
            .iter()
            .map(|tick| {
                tick.iter()
                    .enumerate()
                    .map(|(i, o)| {
                        let r = if i == 2 {
                            (extra * extra + 0.05 * 0.05).sqrt()
                        } else {
                            0.05
                        };
                        let mut o = o.clone();
                        o.noise_sigma = Some(r * o.value.norm());
                        o
                    })
                    .collect()
            })
            .collect();
        for (d, out) in [(&measured, &mut told), (&data, &mut untold)] {
            let r = twin::run_on_data(&s, seed, d);
            let n = r.estimates.len();
            let nees: f64 = (n - 50..n)
                .map(|k| {
                    let (e, c) = (r.errors[k], r.estimates[k].cov_m2);
                    let p = nalgebra::Matrix2::new(c[0][0], c[0][1], c[1][0], c[1][1]);
                    let e = nalgebra::Vector2::new(e[0], e[1]);
                    p.try_inverse().map_or(f64::INFINITY, |pi| (e.transpose() * pi * e)[0])
                })
                .sum::<f64>()
                / 50.0;
            let err = r.errors[n - 1][0].hypot(r.errors[n - 1][1]);
            let ok = r.estimates.iter().filter(|e| e.status == FilterStatus::Ok).count();
            out.push((nees, err, ok));
        }
    }
    let median = |v: &[(f64, f64, usize)], f: fn(&(f64, f64, usize)) -> f64| {
        let mut x: Vec<f64> = v.iter().map(f).collect();
        x.sort_by(f64::total_cmp);
        (x[5] + x[6]) / 2.0
    };
    let (nees_told, nees_untold) = (median(&told, |r| r.0), median(&untold, |r| r.0));
    let (err_told, err_untold) = (median(&told, |r| r.1), median(&untold, |r| r.1));
    let ok_told: usize = told.iter().map(|r| r.2).sum();
    let ok_untold: usize = untold.iter().map(|r| r.2).sum();
    eprintln!(
        "told: NEES {nees_told:.2}, final error {err_told:.1} m, ok {ok_told}; \
         untold: NEES {nees_untold:.2}, final error {err_untold:.1} m, ok {ok_untold}"
    );
    // measured on an AMD EPYC: told NEES 0.94, 1.0 km, 1188 of 1200 ok;
    // untold NEES 5.1, 4.3 km, 17 ok (the self-check sees the misfit)
    assert!(nees_told > 0.5 && nees_told < 4.0, "NEES {nees_told}");
    assert!(
        err_told < 0.6 * err_untold,
        "final error {err_told} m, {err_untold} m untold"
    );
    assert!(
        ok_told > told.len() * 100 * 8 / 10,
        "ok {ok_told} of {}",
        told.len() * 100
    );
}

/// Interference (2 % of samples with an added 2x signal of random phase,
/// the typical level of docs/SCENARIO.md) on the paper geometry with the
/// phase stages: the self-check holds the rare outliers out, and the runs
/// keep the phase (6 seeds: median final error of metres; weighed as
/// samples, the hits threw 3 of 6 runs kilometres off, 2.2 km median).
#[test]
fn rare_interference_is_held_out() {
    let mut s = Scenario::from_file("config/scenarios/paper_phase.toml").unwrap();
    s.noise.interference_rate = 0.02;
    s.noise.interference_strength = 2.0;
    let s = Scenario::from_toml_str(&s.to_toml_string(), "test").unwrap();
    let runs: Vec<_> = (1..=6).map(|seed| twin::run_once(&s, seed)).collect();
    assert!(runs
        .iter()
        .all(|r| r.counters.as_ref().is_some_and(|c| c.outlier_samples > 0)));
    let mut errors: Vec<f64> = runs
        .iter()
        .map(|r| r.final_error_x_m.hypot(r.final_error_y_m))
        .collect();
    errors.sort_by(f64::total_cmp);
    let median = 0.5 * (errors[2] + errors[3]);
    assert!(median < 50.0, "median final error {median} m: {errors:?}");
}
