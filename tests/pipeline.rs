//! The streaming service end to end, in-process: four receiver tasks and
//! the daemon task, each with its own zenoh session on loopback, run
//! faster than real time; a watcher session reads the estimates.

mod common;

use common::{run_pipeline, Pipeline};
use emloc::eval::twin;
use emloc::model::scenario::Scenario;
use emloc::service::wire::{self, EstimateMsg, EstimateStatus, Format, JSON_ENCODING};
use nalgebra::Matrix3;

/// Checks every streamed run must pass, and the comparison with the
/// offline twin for the same scenario and seed (one code path).
fn check_against_twin(s: &Scenario, seed: u64, run: &Pipeline) -> emloc::eval::metrics::RunResult {
    let n = s.steps as usize;
    let offline = twin::run_once(s, seed);
    assert_eq!(run.estimates.len(), n);
    for (k, (e, raw)) in run.estimates.iter().enumerate() {
        // one estimate per tick, in order, from all four receivers
        assert_eq!(e.seq, k as u64 + 1, "estimates arrive each tick, in order");
        assert_eq!(e.scenario, s.name);
        assert_eq!(e.samples_tick, 4);
        assert_eq!(e.samples_total, 4 * (k as u64 + 1));
        assert_eq!(e.receivers, vec!["drone1", "drone2", "drone3", "drone4"]);
        assert_ne!(e.status, EstimateStatus::Degraded);
        assert_eq!(e.particles, s.filter.particles as u64);
        // the covariance is symmetric positive semi-definite
        let c = Matrix3::from_fn(|i, j| e.cov_m2[i][j]);
        assert_eq!(c, c.transpose(), "tick {}: covariance not symmetric", e.seq);
        let eig = c.symmetric_eigen().eigenvalues;
        let tol = 1e-9 * c.trace().abs().max(1.0);
        assert!(eig.iter().all(|&l| l >= -tol), "tick {}: eigenvalues {eig:?}", e.seq);
        // the same estimate as the offline twin
        let w = &offline.estimates[k];
        assert_eq!(w.step, e.seq);
        assert_eq!(w.t_s, e.t_s);
        // exactly: the same filter on the same data in the same order, and
        // both encodings carry an f64 bit for bit (bincode as its 8 bytes,
        // JSON through serde_json's `float_roundtrip`)
        assert_eq!(e.mean_m, w.mean_m, "tick {} mean", e.seq);
        assert_eq!(e.cov_m2, w.cov_m2, "tick {} covariance", e.seq);
        // and bit for bit (a signed zero too)
        assert_eq!(
            e.mean_m.map(f64::to_bits),
            w.mean_m.map(f64::to_bits),
            "tick {} mean bits",
            e.seq
        );
        assert_eq!(
            e.cov_m2.as_flattened().iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            w.cov_m2.as_flattened().iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            "tick {} covariance bits",
            e.seq
        );
        assert_eq!(e.ess, w.ess, "tick {} ess", e.seq);
        assert_eq!(e.t_s, w.t_s, "tick {} time", e.seq);
        assert_eq!(e.resampled, w.resampled, "tick {} resampled", e.seq);
        assert_eq!(e.samples_tick, w.samples, "tick {} samples", e.seq);
        let le = w.log_evidence.is_finite().then_some(w.log_evidence);
        assert_eq!(e.log_evidence, le, "tick {} log evidence", e.seq);
        assert_eq!(e.velocity_mps, w.velocity_mps, "tick {} velocity", e.seq);
        assert_eq!(
            e.velocity_cov_m2ps2, w.velocity_cov,
            "tick {} velocity covariance",
            e.seq
        );
        assert_eq!(
            e.amplitude.map(|a| [a.mean, a.std]),
            w.amplitude,
            "tick {} amplitude",
            e.seq
        );
        assert_eq!(e.stage, w.stage, "tick {} stage", e.seq);
        assert_eq!(e.stage_fell_back, w.stage_fell_back, "tick {} stage fell back", e.seq);
        assert_eq!(EstimateStatus::from_filter(w.status, true), e.status);
        // the payload is byte for byte the encoding of the twin's estimate
        let twin_msg = EstimateMsg::from_estimate(&s.name, w.step, w, e.samples_total, e.receivers.clone(), e.status);
        assert_eq!(&twin_msg, e, "tick {}", e.seq);
        let format = raw.format().expect("a known encoding");
        assert_eq!(
            wire::encode(&twin_msg, format).expect("the twin's estimate encodes"),
            raw.payload,
            "tick {}: {format} payload",
            e.seq
        );
    }
    let c = &run.daemon.counters;
    assert_eq!(c.assimilated, 4 * n as u64);
    assert_eq!(c.rejected_total(), 0, "{c:?}");
    assert_eq!(run.daemon.estimates, n as u64);
    let streamed: Vec<_> = run.estimates.iter().map(|(e, _)| e.to_estimate()).collect();
    emloc::eval::metrics::score(s, seed, streamed)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn four_receivers_and_the_daemon_stream_the_twin_estimates() {
    let s = Scenario::paper();
    let run = run_pipeline(&s, 1, Format::Bincode, 200.0).await;
    let score = check_against_twin(&s, 1, &run);
    for (e, raw) in &run.estimates {
        assert_eq!(raw.encoding, emloc::service::wire::BINCODE_ENCODING, "tick {}", e.seq);
    }
    // Bounds a broken pipeline would miss. With no data the filter stays at
    // the prior: mean 15 km off in x, sd ~70 km; Algorithm 1 with these
    // data ends within ~1 km in x (seed 1: 883 m) and a few km in y.
    let last = &run.estimates.last().unwrap().0;
    assert!(
        score.final_error_x_m.abs() < 2_000.0,
        "final x error {}",
        score.final_error_x_m
    );
    assert!(
        score.final_error_y_m.abs() < 8_000.0,
        "final y error {}",
        score.final_error_y_m
    );
    assert!(
        score.rmse_x_m_last50 < 2_000.0,
        "RMSE x, second half {}",
        score.rmse_x_m_last50
    );
    assert!(
        last.cov_m2[0][0].sqrt() < 5_000.0,
        "posterior sd x {}",
        last.cov_m2[0][0].sqrt()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn json_samples_and_a_static_filter_stream_the_twin_estimates() {
    // the paper's geometry with the default static method (resample_move)
    let text = emloc::model::scenario::PAPER_TOML
        .replace("method = \"paper\"", "")
        .replace("steps = 100", "steps = 40");
    let s = Scenario::from_toml_str(&text, "static paper").unwrap();
    assert_eq!(s.motion(), emloc::model::scenario::MotionKind::Static);
    let run = run_pipeline(&s, 7, Format::Json, 200.0).await;
    let score = check_against_twin(&s, 7, &run);
    for (e, raw) in &run.estimates {
        assert_eq!(raw.encoding, JSON_ENCODING, "tick {}", e.seq);
        assert_eq!(raw.payload.first(), Some(&b'{'));
    }
    assert!(
        score.final_error_x_m.hypot(score.final_error_y_m) < 5_000.0,
        "{score:?}"
    );
}

/// The phase stages streamed: complex samples with unknown phase and
/// frequency offsets, the daemon's estimates equal to the twin's exactly
/// (every f64 and the stage in force), the stage reported in each message.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn phase_stages_stream_the_twin_estimates_exactly() {
    let text = emloc::model::scenario::PAPER_TOML
        .replace("method = \"paper\"", "")
        .replace("likelihood = \"amplitude\"", "likelihood = \"complex\"")
        .replace("steps = 100", "steps = 40")
        .replace(
            "relative_sigma = 0.05",
            "relative_sigma = 0.05\nphase_offset = \"random\"\nfrequency_offset_hz = 20.0",
        );
    let s = Scenario::from_toml_str(&text, "phase paper").unwrap();
    assert!(s.phase_stages());
    let run = run_pipeline(&s, 3, Format::Bincode, 100.0).await;
    check_against_twin(&s, 3, &run);
    let offline = twin::run_once(&s, 3);
    for ((e, _), w) in run.estimates.iter().zip(&offline.estimates) {
        assert_eq!(e.mean_m, w.mean_m, "tick {}", e.seq);
        assert_eq!(e.cov_m2, w.cov_m2, "tick {}", e.seq);
        assert_eq!(e.stage, w.stage, "tick {}", e.seq);
        assert!(e.stage.is_some());
    }
    let last = &run.estimates.last().unwrap().0;
    assert_eq!(last.stage, Some(emloc::filter::Stage::SecondDifference));
}

/// The errors of real radios streamed: each receiver task draws its gain
/// error, shadowing, ground reflection, oscillator noise and GNSS noise
/// from its own streams (the run seed and its id), so the daemon sees the
/// twin's data and publishes the twin's estimates exactly.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn receivers_with_the_errors_of_real_radios_stream_the_twin_estimates() {
    let text = emloc::model::scenario::PAPER_TOML
        .replace("method = \"paper\"", "")
        .replace("likelihood = \"amplitude\"", "likelihood = \"complex\"")
        .replace("steps = 100", "steps = 30")
        .replace(
            "relative_sigma = 0.05",
            "relative_sigma = 0.05\nphase_offset = \"random\"\ngain_error_db = 0.5\nshadowing_db = 0.5\n\
             shadowing_correlation_s = 10.0\nphase_noise_rad_per_sqrt_s = 0.01\n\
             frequency_random_walk_hz_per_sqrt_s = 0.002\nfrequency_drift_hz_per_s = 0.001\n\
             receiver_position_white_m = 0.05\n[noise.ground]\nemitter_height_m = 5.0\nreflection_coefficient = -0.1\n",
        );
    let s = Scenario::from_toml_str(&text, "realistic paper").unwrap();
    assert!(s.noise.has_nuisances() && s.phase_stages());
    let run = run_pipeline(&s, 5, Format::Bincode, 100.0).await;
    check_against_twin(&s, 5, &run);
}
