//! Each method on a reduced twin, with bounds that a broken method would
//! miss, and the bounded-history summary of resample_move.

use emloc::eval::twin;
use emloc::model::scenario::{MethodKind, Scenario};

fn load(path: &str, edit: impl Fn(&mut Scenario)) -> Scenario {
    let mut s = Scenario::from_file(path).unwrap();
    edit(&mut s);
    Scenario::from_toml_str(&s.to_toml_string(), path).unwrap()
}

fn paper(method: Option<MethodKind>, edit: impl Fn(&mut Scenario)) -> Scenario {
    load("config/paper.toml", |s| {
        s.filter.method = method;
        s.filter.motion = None;
        edit(s);
    })
}

/// Liu-West beats Algorithm 1 in y (no 6 km random walk), and stays finite.
#[test]
fn liu_west_reduced_twin() {
    let s = paper(Some(MethodKind::LiuWest), |_| {});
    let r = twin::run_twin(&s, 6, &|_| {});
    assert!(r.rmse_y_m < 4500.0, "rmse y {}", r.rmse_y_m);
    assert!(
        r.final_error_x_m < 2000.0 && r.final_error_y_m < 8000.0,
        "{} {}",
        r.final_error_x_m,
        r.final_error_y_m
    );
}

/// The history summary: a 32-sample window plus the Taylor summary gives
/// the same accuracy as the full history, and folds samples.
#[test]
fn folded_history_matches_the_full_history() {
    let full = paper(None, |s| s.filter.particles = 500);
    let folded = paper(None, |s| {
        s.filter.particles = 500;
        s.filter.history_window = 32;
    });
    let a = twin::run_twin(&full, 6, &|_| {});
    let b = twin::run_twin(&folded, 6, &|_| {});
    for (x, y) in [
        (a.final_error_x_m, b.final_error_x_m),
        (a.final_error_y_m, b.final_error_y_m),
    ] {
        assert!((x - y).abs() < 0.25 * x.max(y), "full {x} vs folded {y}");
    }
    let mut f = emloc::eval::setup::build_filter(&folded, 1);
    for (k, tick) in twin::simulate(&folded, 1).iter().enumerate() {
        f.step((k + 1) as f64, tick);
    }
    assert!(
        f.state().counters.folded_samples > 100,
        "folded {}",
        f.state().counters.folded_samples
    );
    assert!(f.state().history.raw_len() <= 8 * 32);
    assert!(f.state().history.summary.is_some());
}

/// Unknown emitter strength: position near the bound and |s| recovered.
#[test]
fn unknown_amplitude_is_estimated() {
    let s = load("config/scenarios/paper_unknown_amplitude.toml", |s| {
        s.filter.particles = 500
    });
    let r = twin::run_once(&s, 3);
    let last = r.estimates.last().unwrap();
    let [amp, sd] = last.amplitude.expect("amplitude is a state");
    assert!(
        (amp - 200.0).abs() < 5.0 * sd.max(1.0) && (amp - 200.0).abs() < 20.0,
        "|s| {amp} +- {sd}"
    );
    assert!(r.final_error_x_m.abs() < 1500.0 && r.final_error_y_m.abs() < 6000.0);
}

/// A constant-velocity emitter is tracked: error converges, velocity near truth.
#[test]
fn moving_emitter_is_tracked() {
    let s = load("config/scenarios/moving.toml", |s| s.filter.particles = 500);
    let r = twin::run_twin(&s, 3, &|_| {});
    let first: f64 = r.per_run.iter().map(|p| p.errors[2][1].abs()).sum::<f64>() / 3.0;
    assert!(r.final_error_y_m < 4000.0, "final y {}", r.final_error_y_m);
    assert!(
        r.final_error_y_m < first,
        "no convergence: {first} -> {}",
        r.final_error_y_m
    );
    assert!(
        r.rmse_velocity_mps.unwrap() < 12.0,
        "velocity rmse {:?}",
        r.rmse_velocity_mps
    );
}

/// The prior box bounds the state at t = 0: an emitter that drives out of
/// it (here after about 50 s, east at 60 m/s) is still followed to within
/// the bound's band. (The MCMC moves check a particle's position where its
/// track was at t = 0; checking the current position, as before, did as
/// well here: 0.82 / 0.62 of the bound over 20 seeds, against 0.95 / 0.60.)
#[test]
fn a_moving_emitter_that_leaves_the_prior_box_is_followed() {
    let s = load("config/scenarios/moving.toml", |s| {
        s.filter.particles = 500;
        s.emitter.velocity_mps = [60.0, -50.0, 0.0];
        s.filter.prior_min_m = [-150_000.0, 121_186.0, 0.0];
        s.filter.prior_max_m = [-6_960.0, 200_000.0, 0.0];
        s.filter.prior_velocity_min_mps = [-80.0, -80.0, 0.0];
        s.filter.prior_velocity_max_mps = [80.0, 80.0, 0.0];
    });
    let r = twin::run_twin(&s, 4, &|_| {});
    // the final emitter x (-3960 m) is outside the box's x range
    assert!(s.emitter.position_m[0] + 100.0 * s.emitter.velocity_mps[0] > s.filter.prior_max_m[0]);
    assert!(
        r.final_error_x_m < 2.5 * r.crlb_x_m && r.final_error_y_m < 2.5 * r.crlb_y_m,
        "final {} {} vs bound {} {}",
        r.final_error_x_m,
        r.final_error_y_m,
        r.crlb_x_m,
        r.crlb_y_m
    );
}

/// The bound is reported and the default method is near it on the paper
/// scenario (reduced: 8 seeds, so a wide band).
#[test]
fn twin_report_carries_the_bound() {
    let s = paper(None, |s| s.filter.particles = 500);
    let r = twin::run_twin(&s, 8, &|_| {});
    assert!((r.crlb_x_m - 219.0).abs() < 5.0 && (r.crlb_y_m - 1090.0).abs() < 20.0);
    assert_eq!(r.crlb_per_step.len(), 100);
    assert!(
        r.final_over_crlb[0] < 1.8 && r.final_over_crlb[1] < 1.8,
        "{:?}",
        r.final_over_crlb
    );
}
