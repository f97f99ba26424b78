//! Scenario errors in the reader's words, checked message by message over
//! bad files: one line, the field named once, no Rust type names
//! ("usize", "f64"), limits written readably ("finite", "1e6", never
//! 1.7976931348623157e308). Keys that the filter in force would ignore are
//! errors (but `process_noise_m`, a note), and so are receivers that the
//! daemon would reject sample by sample: a file the twin accepts is one
//! the daemon takes whole.

use std::time::Instant;

use emloc::eval::twin;
use emloc::model::scenario::{Scenario, PAPER_TOML};
use emloc::service::daemon::{Assimilator, Reject};

/// The error of the paper file with `from` replaced by `to` (the first
/// occurrence), read as `t.toml`.
fn err(from: &str, to: &str) -> String {
    assert!(PAPER_TOML.contains(from), "the paper file has no {from:?}");
    let text = PAPER_TOML.replacen(from, to, 1);
    let e = Scenario::from_toml_str(&text, "t.toml")
        .err()
        .unwrap_or_else(|| panic!("{to:?} was accepted"))
        .to_string();
    assert!(!e.contains('\n'), "one line: {e}");
    e
}

/// The error of the paper file with `extra` appended (a `[daemon]` table).
fn err_with(extra: &str) -> String {
    err(
        "prior_max_m = [100000.0, 200000.0, 0.0]",
        &format!("prior_max_m = [100000.0, 200000.0, 0.0]\n{extra}"),
    )
}

/// The words that must never reach a user.
fn assert_plain(e: &str) {
    for word in [
        "usize",
        "u32",
        "u64",
        "f64",
        "1.7976931348623157e308",
        "e308",
        "invalid type",
        "expected struct",
        "sequence",
    ] {
        assert!(!e.contains(word), "{word:?} in {e}");
    }
    // the field is named once: "t.toml[:line]: <field>: <message>"
    let rest = e.split_once(": ").expect("origin: field: message").1;
    let (field, message) = rest.split_once(": ").expect("field: message");
    if field.contains('.') {
        assert!(!message.contains(&format!("{field}:")), "field twice in {e}");
        let last = field.rsplit('.').next().unwrap();
        assert!(!message.starts_with(last), "field twice in {e}");
    }
}

/// Every key of the paper file, misspelt where it stands, is reported on
/// its own line (the span of an unknown key starts its line: counting the
/// lines before it once gave the line above).
#[test]
fn an_unknown_key_names_its_own_line() {
    let lines: Vec<&str> = PAPER_TOML.lines().collect();
    let mut checked = 0;
    for (i, line) in lines.iter().enumerate() {
        let Some((key, _)) = line.split_once(" = ") else {
            continue;
        };
        if key.is_empty() || !key.bytes().all(|b| b.is_ascii_lowercase() || b == b'_') {
            continue;
        }
        let mut text: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
        text[i] = line.replacen(key, &format!("{key}x"), 1);
        let e = Scenario::from_toml_str(&text.join("\n"), "t.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown key"), "{key}: {e}");
        assert!(
            e.starts_with(&format!("t.toml:{}: ", i + 1)),
            "{key} on line {}: {e}",
            i + 1
        );
        checked += 1;
    }
    assert!(checked >= 20, "only {checked} keys in the paper file");
}

#[test]
fn type_errors_name_the_field_once_in_plain_words() {
    let cases = [
        (
            "particles = 1000",
            "particles = 1000.0",
            "t.toml:47: filter.particles: must be a whole number, 0 or more, got 1000.0",
        ),
        (
            "particles = 1000",
            "particles = -5",
            "t.toml:47: filter.particles: must be a whole number, 0 or more, got -5",
        ),
        (
            "steps = 100 ",
            "steps = 99999999999 ",
            "t.toml:5: steps: must be a whole number from 0 to 4294967295, got 99999999999",
        ),
        ("dt_s = 1.0", "dt_s = \"one\"", "t.toml:4: dt_s: must be a number, got \"one\""),
        ("dt_s = 1.0", "dt_s = [1.0]", "t.toml:4: dt_s: must be a number, got an array"),
        (
            "amplitude = 200.0",
            "amplitude = { a = 1 }",
            "t.toml:11: emitter.amplitude: must be a number, got a table",
        ),
        (
            "position_m = [-9960.3, 123686.0, 0.0]",
            "position_m = [-9960.3, 123686.0]",
            "t.toml:9: emitter.position_m: must be an array of 3 numbers, got 2",
        ),
        // a fourth number was dropped without a word
        (
            "position_m = [-9960.3, 123686.0, 0.0]",
            "position_m = [-9960.3, 123686.0, 0.0, 1.0]",
            "t.toml:9: emitter.position_m: must be an array of 3 numbers, got 4",
        ),
        (
            "position_m = [-120341.0, 110974.0, 12000.0]",
            "position_m = [-120341.0, \"x\", 12000.0]",
            "t.toml:16: receivers[0].position_m[1]: must be a number, got \"x\"",
        ),
        (
            "method = \"paper\"",
            "method = \"fast\"",
            "t.toml:46: filter.method: must be one of \"paper\", \"sir\", \"liu_west\", \"resample_move\", got \"fast\"",
        ),
        (
            "method = \"paper\"",
            "method = \"paper\"\namplitude_model = \"x\"",
            "t.toml:47: filter.amplitude_model: must be \"rice\" or \"gaussian\", got \"x\"",
        ),
        (
            "method = \"paper\"",
            "method = \"paper\"\nuse_phase = 1",
            "t.toml:47: filter.use_phase: must be true or false, got 1",
        ),
        (
            "[noise]",
            "[noise]\nbogus = 1",
            "t.toml:43: noise.bogus: unknown key; [noise] takes relative_sigma, phase_offset, \
             frequency_offset_hz, receiver_position_sigma_m, receiver_position_correlation_s, \
             receiver_position_white_m, gain_error_db, shadowing_db, shadowing_correlation_s, \
             phase_noise_rad_per_sqrt_s, frequency_random_walk_hz_per_sqrt_s, frequency_drift_hz_per_s, \
             interference_rate, interference_strength, ground, bursts",
        ),
        (
            // a missing key is reported on the header of its table
            "amplitude = 200.0   # |s|, \"200 W\"",
            "",
            "t.toml:8: emitter.amplitude: missing: this key is required",
        ),
        ("name = \"paper\"", "name = 5", "t.toml:3: name: must be a string in quotes, got 5"),
        ("[noise]", "[noise\n", "t.toml:42: TOML syntax: invalid table header: expected `.`, `]`"),
    ];
    for (from, to, want) in cases {
        let e = err(from, to);
        assert_eq!(e, want, "for {to:?}");
        assert_plain(&e);
    }
}

#[test]
fn range_errors_say_finite_and_write_limits_readably() {
    let cases = [
        (
            "seed = 1 ",
            "seed = 1\norigin_lat_deg = 95.0\norigin_lon_deg = 11.0\n",
            "t.toml: origin_lat_deg: must be a number from -90 to 90 (degrees), got 95",
        ),
        (
            "seed = 1 ",
            "seed = 1\norigin_lat_deg = 48.0\norigin_lon_deg = nan\n",
            "t.toml: origin_lon_deg: must be a number from -180 to 180 (degrees), got nan",
        ),
        (
            "seed = 1 ",
            "seed = 1\norigin_lat_deg = 48.0\n",
            "t.toml: origin_lon_deg: is needed with origin_lat_deg",
        ),
        (
            "seed = 1 ",
            "seed = 1\norigin_alt_m = 500.0\n",
            "t.toml: origin_alt_m: needs origin_lat_deg and origin_lon_deg (the origin it is the height of)",
        ),
        (
            "dt_s = 1.0",
            "dt_s = 0",
            "t.toml: dt_s: must be a finite number above 0, got 0",
        ),
        (
            "dt_s = 1.0",
            "dt_s = inf",
            "t.toml: dt_s: must be a finite number above 0, got inf",
        ),
        (
            "lna_gain_db = 160.0",
            "lna_gain_db = 500",
            "t.toml: receivers[0].lna_gain_db: must be a finite number from -400 to 400, got 500",
        ),
        (
            "center_frequency_hz = 315.425e6",
            "center_frequency_hz = 2e12",
            "t.toml: receivers[0].center_frequency_hz: must be a number above 0 and at most 1e12, got 2e12",
        ),
        (
            "relative_sigma = 0.05",
            "relative_sigma = nan",
            "t.toml: noise.relative_sigma: must be a number between 0 and 1 (both excluded), got nan",
        ),
        (
            "particles = 1000",
            "particles = 1",
            "t.toml: filter.particles: must be a whole number from 2 to 50000000, got 1",
        ),
        (
            "prior_max_m = [100000.0, 200000.0, 0.0]",
            "prior_max_m = [100000.0, 20000.0, 0.0]",
            "t.toml: filter.prior_max_m: is below filter.prior_min_m in y: 20000 < 50000",
        ),
        (
            "position_m = [-120341.0, 110974.0, 12000.0]",
            "position_m = [-120341.0, 110974.0, 1e10]",
            "t.toml: receivers[0].position_m: each of the 3 numbers must be finite and below 1e9 in magnitude, \
             got [-120341, 110974, 1e10]",
        ),
        (
            "id = \"drone2\"",
            "id = \"drone1\"",
            "t.toml: receivers[1].id: \"drone1\" is already the id of receivers[0]; ids must be unique",
        ),
        (
            "name = \"paper\"",
            "name = \"a/b\"",
            "t.toml: name: may hold only letters, digits, '_' and '-', got \"a/b\"",
        ),
        (
            "name = \"paper\"",
            "name = \"\"",
            "t.toml: name: must be 1 to 64 characters long, got 0",
        ),
    ];
    for (from, to, want) in cases {
        let e = err(from, to);
        assert_eq!(e, want, "for {to:?}");
        assert_plain(&e);
    }
    // the daemon's unbounded windows: "finite", not f64::MAX
    for (extra, want) in [
        (
            "[daemon]\nmax_future_s = inf",
            "t.toml: daemon.max_future_s: must be a finite number, 0 or more, got inf",
        ),
        (
            "[daemon]\nreorder_window_s = -1",
            "t.toml: daemon.reorder_window_s: must be a finite number, 0 or more, got -1",
        ),
        (
            "[daemon]\ntick_timeout_s = 1e7",
            "t.toml: daemon.tick_timeout_s: must be a finite number from 0 to 1e6, got 1e7",
        ),
        (
            "[daemon]\nmax_speed_mps = 0",
            "t.toml: daemon.max_speed_mps: must be a finite number above 0, got 0",
        ),
    ] {
        let e = err_with(extra);
        assert_eq!(e, want, "for {extra:?}");
        assert_plain(&e);
    }
}

/// `motion = "constant_velocity"` without a velocity prior box ran a
/// static filter without a word; keys of another method or motion were
/// silently ignored.
#[test]
fn keys_the_filter_in_force_would_ignore_are_errors() {
    let moving = include_str!("../config/scenarios/moving.toml");
    let no_box = moving
        .replace("prior_velocity_min_mps = [-20.0, -20.0, 0.0]\n", "")
        .replace("prior_velocity_max_mps = [20.0, 20.0, 0.0]\n", "");
    let e = Scenario::from_toml_str(&no_box, "t.toml").unwrap_err().to_string();
    assert_eq!(
        e,
        "t.toml: filter.motion: \"constant_velocity\" needs a velocity prior box, prior_velocity_min_mps < \
         prior_velocity_max_mps in x or y (m/s): without one every particle starts with the same velocity and \
         the velocity is not estimated"
    );
    let m = "method = \"paper\"";
    let cases = [
        (
            "method = \"liu_west\"\nmcmc_moves = 3",
            "t.toml: filter.mcmc_moves: not used: only method \"resample_move\" makes MCMC moves, and the method \
             in force is \"liu_west\"",
        ),
        (
            "method = \"liu_west\"\nmcmc_delayed_acceptance = false",
            "t.toml: filter.mcmc_delayed_acceptance: not used: only method \"resample_move\" makes MCMC moves, and \
             the method in force is \"liu_west\"",
        ),
        (
            "method = \"liu_west\"\nmcmc_mixed_correlation = 0.5",
            "t.toml: filter.mcmc_mixed_correlation: not used: only method \"resample_move\" makes MCMC moves, and \
             the method in force is \"liu_west\"",
        ),
        (
            "method = \"sir\"\nmotion = \"random_walk\"\nhistory_window = 64",
            "t.toml: filter.history_window: not used: only method \"resample_move\" reads a history, and the \
             method in force is \"sir\"",
        ),
        (
            "method = \"paper\"\ness_threshold = 0.3",
            "t.toml: filter.ess_threshold: not used: method \"paper\" resamples every step",
        ),
        (
            "method = \"paper\"\namplitude_prior = [10.0, 1000.0]",
            "t.toml: filter.amplitude_prior: not used: it is the prior of |s| when estimate_amplitude = true, \
             which is not set",
        ),
        (
            "method = \"paper\"\nuse_phase = true",
            "t.toml: filter.use_phase: not used with likelihood = \"amplitude\" (the modulus only): set \
             likelihood = \"complex\" to use the phase",
        ),
        (
            "method = \"paper\"\nprocess_noise_mps2 = [0.1, 0.1, 0.0]",
            "t.toml: filter.process_noise_mps2: not used: only motion \"constant_velocity\" reads it, and the \
             motion in force is \"random_walk\"",
        ),
        (
            "method = \"liu_west\"\nprior_velocity_min_mps = [-5.0, -5.0, 0.0]",
            "t.toml: filter.prior_velocity_min_mps: not used: only motion \"constant_velocity\" reads it, and \
             the motion in force is \"static\"",
        ),
        (
            "phase_nuisance = \"offset\"",
            "t.toml: filter.phase_nuisance: not used: only the phase stages read it (complex data, method \
             \"resample_move\", the phase used), and likelihood is \"amplitude\"",
        ),
        (
            "method = \"paper\"\nlikelihood_unused = 1",
            "t.toml:47: filter.likelihood_unused: unknown key; [filter] takes particles, likelihood, resampling, \
             process_noise_m, prior_min_m, prior_max_m, method, motion, process_noise_mps2, \
             prior_velocity_min_mps, prior_velocity_max_mps, ess_threshold, mcmc_moves, mcmc_mixed_correlation, \
             mcmc_delayed_acceptance, estimate_amplitude, \
             amplitude_prior, history_window, use_phase, amplitude_model, phase_nuisance, phase_window, \
             phase_noise_rad_per_sqrt_s, frequency_random_walk_hz_per_sqrt_s, shadowing_db, \
             phase_max_gap_ticks, consistency_window, silence_test",
        ),
    ];
    for (to, want) in cases {
        let e = err(m, to);
        assert_eq!(e, want, "for {to:?}");
        assert_plain(&e);
    }
    let complex = PAPER_TOML
        .replace("likelihood = \"amplitude\"", "likelihood = \"complex\"")
        .replace(m, "method = \"paper\"\namplitude_model = \"gaussian\"");
    assert_eq!(
        Scenario::from_toml_str(&complex, "t.toml").unwrap_err().to_string(),
        "t.toml: filter.amplitude_model: not used: the method in force is \"paper\" with the phase, which weighs \
         the complex residual (Eq. 8), not the modulus"
    );
    assert_eq!(
        err("[noise]", "[noise]\nreceiver_position_correlation_s = 30.0"),
        "t.toml: noise.receiver_position_correlation_s: not used: it is the time constant of the receiver \
         position error, and receiver_position_sigma_m is 0"
    );
    let still = PAPER_TOML.replace("method = \"paper\"", "");
    let still = still.replace("process_noise_m = [498.0, 6184.3, 0.0]", "");
    assert!(Scenario::from_toml_str(&still, "t.toml").is_ok());
    assert_eq!(
        Scenario::from_toml_str(&format!("{still}\n[daemon]\nreorder_window_s = 9.0\n"), "t.toml")
            .unwrap_err()
            .to_string(),
        "t.toml: daemon.reorder_window_s: not used: with motion \"static\" the daemon assimilates late samples \
         whatever their age"
    );
}

/// The random walk's step left in a file whose method is no longer
/// `paper` is a note, not an error: `config/paper.toml` says "drop this
/// line for the best static method", and a shipped file does so.
#[test]
fn a_leftover_random_walk_step_is_a_note_and_the_shipped_files_are_clean() {
    let still = PAPER_TOML.replace("method = \"paper\"", "");
    let s = Scenario::from_toml_str(&still, "t.toml").unwrap();
    let notes = s.unused_keys();
    assert_eq!(notes.len(), 1);
    assert!(!notes[0].error);
    assert_eq!(
        notes[0].to_string(),
        "filter.process_noise_m: not used: it is the random walk's step, and the motion in force is \"static\""
    );
    for f in [
        "config/paper.toml",
        "config/scenarios/moving.toml",
        "config/scenarios/one_side.toml",
        "config/scenarios/distant.toml",
        "config/scenarios/paper_phase.toml",
        "config/scenarios/paper_unknown_amplitude.toml",
    ] {
        let s = Scenario::from_file(f).unwrap_or_else(|e| panic!("{e}"));
        assert!(s.unused_keys().iter().all(|u| !u.error), "{f}");
    }
    let mut realistic = 0;
    for entry in std::fs::read_dir("config/scenarios/realistic").expect("config/scenarios/realistic") {
        let f = entry.unwrap().path();
        let s = Scenario::from_file(&f).unwrap_or_else(|e| panic!("{e}"));
        assert!(s.unused_keys().is_empty(), "{}", f.display());
        assert!(s.noise.has_nuisances(), "{}", f.display());
        realistic += 1;
    }
    assert!(realistic >= 4, "{realistic} realistic scenarios");
}

/// The errors of real radios (`[noise]`, `[noise.ground]`,
/// `[noise.bursts]`): limits, one reflection given one way, receivers above
/// the ground, bursts that can be drawn, and keys that would do nothing.
#[test]
fn the_errors_of_real_radios_are_checked() {
    let noise = |extra: &str| err("[noise]", &format!("[noise]\n{extra}"));
    let cases = [
        (
            noise("gain_error_db = -1.0"),
            "t.toml: noise.gain_error_db: must be a finite number from 0 to 20, got -1",
        ),
        (
            noise("shadowing_db = nan"),
            "t.toml: noise.shadowing_db: must be a finite number from 0 to 20, got nan",
        ),
        (
            noise("phase_noise_rad_per_sqrt_s = -0.1"),
            "t.toml: noise.phase_noise_rad_per_sqrt_s: must be a finite number from 0 to 1000, got -0.1",
        ),
        (
            noise("frequency_random_walk_hz_per_sqrt_s = inf"),
            "t.toml: noise.frequency_random_walk_hz_per_sqrt_s: must be a finite number from 0 to 1e6, got inf",
        ),
        (
            noise("frequency_drift_hz_per_s = -1e-3"),
            "t.toml: noise.frequency_drift_hz_per_s: must be a finite number from 0 to 1e6, got -0.001",
        ),
        (
            noise("receiver_position_white_m = -2.0"),
            "t.toml: noise.receiver_position_white_m: must be a finite number from 0 to 1e6, got -2",
        ),
        (
            noise("interference_rate = 1.5\ninterference_strength = 2.0"),
            "t.toml: noise.interference_rate: must be a finite number from 0 to 1, got 1.5",
        ),
        (
            noise("shadowing_correlation_s = 10.0"),
            "t.toml: noise.shadowing_correlation_s: not used: it is the time constant of the shadowing, and \
             shadowing_db is 0",
        ),
        (
            noise("interference_strength = 2.0"),
            "t.toml: noise.interference_strength: not used: it is the strength of interference hits, and \
             interference_rate is 0",
        ),
        (
            noise("interference_rate = 0.02"),
            "t.toml: noise.interference_rate: not used: a hit adds interference_strength x the amplitude, and \
             interference_strength is 0",
        ),
        (
            err_with("[noise.ground]\nemitter_height_m = 0.0\nreflection_coefficient = -0.3"),
            "t.toml: noise.ground.emitter_height_m: must be a finite number above 0 and at most 1e6 (m), got 0",
        ),
        (
            err_with("[noise.ground]\nemitter_height_m = 5.0"),
            "t.toml: noise.ground: needs reflection_coefficient (a fixed Gamma) or permittivity with polarisation \
             (the Fresnel coefficient)",
        ),
        (
            err_with("[noise.ground]\nemitter_height_m = 5.0\nreflection_coefficient = -0.3\npermittivity = 15.0"),
            "t.toml: noise.ground.permittivity: give either reflection_coefficient (a fixed Gamma) or permittivity \
             (the Fresnel coefficient), not both",
        ),
        (
            err_with("[noise.ground]\nemitter_height_m = 5.0\nreflection_coefficient = -1.5"),
            "t.toml: noise.ground.reflection_coefficient: must be a finite number from -1 to 1, got -1.5",
        ),
        (
            err_with(
                "[noise.ground]\nemitter_height_m = 5.0\nreflection_coefficient = -0.3\npolarisation = \"vertical\"",
            ),
            "t.toml: noise.ground.polarisation: not used: it is for the Fresnel coefficient of a permittivity, and \
             reflection_coefficient is given",
        ),
        (
            err_with(
                "[noise.ground]\nemitter_height_m = 5.0\nreflection_coefficient = -0.3\nconductivity_s_per_m = 0.01",
            ),
            "t.toml: noise.ground.conductivity_s_per_m: not used: it is for the Fresnel coefficient of a \
             permittivity, and reflection_coefficient is given",
        ),
        (
            err_with("[noise.ground]\nemitter_height_m = 5.0\npermittivity = 15.0"),
            "t.toml: noise.ground.polarisation: is needed with permittivity: \"horizontal\" or \"vertical\"",
        ),
        (
            err_with("[noise.ground]\nemitter_height_m = 5.0\npermittivity = 0.5\npolarisation = \"vertical\""),
            "t.toml: noise.ground.permittivity: must be a finite number from 1 to 1e6, got 0.5",
        ),
        (
            err_with(
                "[noise.ground]\nemitter_height_m = 5.0\npermittivity = 15.0\nconductivity_s_per_m = -1.0\n\
                 polarisation = \"vertical\"",
            ),
            "t.toml: noise.ground.conductivity_s_per_m: must be a finite number from 0 to 1e9, got -1",
        ),
        (
            err_with("[noise.bursts]\nduty_cycle = 0.0\nburst_ticks = [5, 20]"),
            "t.toml: noise.bursts.duty_cycle: must be a number above 0 and at most 1, got 0",
        ),
        (
            err_with("[noise.bursts]\nduty_cycle = 1.5\nburst_ticks = [5, 20]"),
            "t.toml: noise.bursts.duty_cycle: must be a number above 0 and at most 1, got 1.5",
        ),
        (
            err_with("[noise.bursts]\nduty_cycle = 0.3\nburst_ticks = [20, 5]"),
            "t.toml: noise.bursts.burst_ticks: must be [min, max] with 1 <= min <= max <= 1000000, got [20, 5]",
        ),
        (
            err_with("[noise.bursts]\nduty_cycle = 0.3\nburst_ticks = [0, 5]"),
            "t.toml: noise.bursts.burst_ticks: must be [min, max] with 1 <= min <= max <= 1000000, got [0, 5]",
        ),
    ];
    for (e, want) in cases {
        assert_eq!(e, want);
        assert_plain(&e);
    }
    // parse errors carry the line: the tables start on line 53, after the
    // file's 52
    let parse = [
        (
            "[noise.ground]\nemitter_height_m = 5.0\npermittivity = 15.0\npolarisation = \"circular\"",
            "t.toml:56: noise.ground.polarisation: must be \"horizontal\" or \"vertical\", got \"circular\"",
        ),
        (
            "[noise.ground]\nemitter_height_m = 5.0\nreflection = -0.3",
            "t.toml:55: noise.ground.reflection: unknown key; [noise.ground] takes emitter_height_m, \
             reflection_coefficient, permittivity, conductivity_s_per_m, polarisation",
        ),
        (
            "[noise.bursts]\nduty_cycle = 0.3\nburst_ticks = [5, 20]\nbursts = 3",
            "t.toml:56: noise.bursts.bursts: unknown key; [noise.bursts] takes duty_cycle, burst_ticks",
        ),
        (
            "[noise.bursts]\nduty_cycle = 0.3\nburst_ticks = [5]",
            "t.toml:55: noise.bursts.burst_ticks: must be an array of 2 whole numbers, got 1",
        ),
        (
            "[noise.bursts]\nduty_cycle = 0.3\nburst_ticks = [5.5, 20]",
            "t.toml:55: noise.bursts.burst_ticks[0]: must be a whole number from 0 to 4294967295, got 5.5",
        ),
        (
            "[noise.bursts]\nburst_ticks = [5, 20]",
            "t.toml:53: noise.bursts.duty_cycle: missing: this key is required",
        ),
    ];
    for (extra, want) in parse {
        let e = err_with(extra);
        assert_eq!(e, want, "for {extra:?}");
        assert_plain(&e);
    }
    // every receiver above the ground plane, at the first and last step
    let below = PAPER_TOML.replacen(
        "position_m = [-120341.0, 110974.0, 12000.0]",
        "position_m = [-120341.0, 110974.0, -10.0]",
        1,
    );
    let e = Scenario::from_toml_str(
        &format!("{below}\n[noise.ground]\nemitter_height_m = 5.0\nreflection_coefficient = -0.3\n"),
        "t.toml",
    )
    .unwrap_err()
    .to_string();
    assert_eq!(
        e,
        "t.toml: receivers[0].position_m: its track is at z = -10 m at step 1, not above the ground plane of \
         [noise.ground] (z = -5 m, emitter_height_m below the emitter)"
    );
    assert_plain(&e);
    let ok = Scenario::from_toml_str(
        &format!("{below}\n[noise.ground]\nemitter_height_m = 20.0\nreflection_coefficient = -0.3\n"),
        "t.toml",
    );
    assert!(ok.is_ok(), "{ok:?}");
}

/// Receivers against `[daemon]`'s limits and the daemon's constants.
#[test]
fn receivers_the_daemon_would_reject_are_errors() {
    for (extra, want) in [
        (
            "[daemon]\nmax_position_m = 1.2e5",
            "t.toml: receivers[0].position_m: its track reaches x = -120272 m at step 1, beyond \
             daemon.max_position_m (120000 m): the daemon would reject those samples as out_of_range",
        ),
        (
            "[daemon]\nmax_speed_mps = 90.0",
            "t.toml: receivers[0].velocity_mps: a speed of 100.0 m/s is above daemon.max_speed_mps (90 m/s): the \
             daemon would reject its samples as out_of_range",
        ),
        (
            "[daemon]\nmax_abs_value = 1e5",
            "t.toml: daemon.max_abs_value: (100000) is below the modulus of receivers[0]'s samples: about \
             2.49e5 at step 100, 104318 m from the emitter (gain x emitter.amplitude / distance, plus 6 sigma of \
             noise); the daemon would reject them as out_of_range",
        ),
        (
            "[daemon]\nmax_future_s = 0.5",
            "t.toml: daemon.max_future_s: is below dt_s (1 s): the daemon would reject every sample as future \
             (each is dt_s ahead of the filter)",
        ),
    ] {
        let e = err_with(extra);
        assert_eq!(e, want, "for {extra:?}");
        assert_plain(&e);
    }
}

/// The check is the daemon's: limits just above what the scenario's own
/// samples need are accepted by the scenario and by the daemon, sample
/// for sample; just below, the scenario is refused.
#[test]
fn a_scenario_at_the_daemons_limits_is_taken_whole_by_the_daemon() {
    let mut s = Scenario::paper();
    s.steps = 40;
    let truth = s.truth();
    let (mut pos, mut speed, mut modulus) = (0.0f64, 0.0f64, 0.0f64);
    for i in 0..s.receivers.len() {
        speed = speed.max(emloc::model::propagation::norm(s.receivers[i].velocity_mps));
        for k in 1..=s.steps {
            let (rx, r) = truth.received(i, truth.time_of_step(k));
            pos = rx.position_m.iter().fold(pos, |m, p| m.max(p.abs()));
            modulus = modulus.max(r.amplitude);
        }
    }
    let bound = modulus * (1.0 + 6.0 * s.noise.relative_sigma);
    let at = |p: f64, v: f64, m: f64| {
        let mut t = s.clone();
        t.daemon.max_position_m = pos * p;
        t.daemon.max_speed_mps = speed * v;
        t.daemon.max_abs_value = bound * m;
        t
    };
    for (t, field) in [
        (at(0.999, 1.001, 1.001), "].position_m: its track reaches"),
        (at(1.001, 0.999, 1.001), "].velocity_mps: a speed of"),
        (at(1.001, 1.001, 0.999), "t: daemon.max_abs_value: ("),
    ] {
        let e = t.validate("t").unwrap_err().to_string();
        assert!(e.contains(field), "{e}");
    }
    let edge = at(1.001, 1.001, 1.001);
    edge.validate("t").expect("just above every limit");
    let mut a = Assimilator::new(&edge, edge.seed);
    let now = Instant::now();
    for tick in twin::simulate(&edge, edge.seed) {
        for obs in tick {
            a.offer(obs, now);
        }
    }
    assert_eq!(a.counters().rejected_for(Reject::OutOfRange), 0);
    assert_eq!(a.counters().rejected_total(), 0);
}
