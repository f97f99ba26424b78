//! Validation: every value within its limits, the method, motion and
//! nuisances compatible, the ground and the daemon's limits checked, each
//! failure one [`ScenarioError`] naming its key.

use super::*;

impl Scenario {
    /// Every value within its limits, method and motion compatible, and
    /// the scenario's receivers within the daemon's limits (`[daemon]`,
    /// [`MAX_CENTER_FREQUENCY_HZ`], [`MAX_LNA_GAIN_DB`]) over steps
    /// 1..=`steps`, so that a scenario the twin accepts is never rejected
    /// sample by sample by the daemon. Keys the filter ignores are not
    /// checked here ([`Self::unused_keys`]).
    ///
    /// # Errors
    /// [`ScenarioError::Invalid`] naming the first field that is wrong.
    pub fn validate_values(&self, origin: &str) -> Result<(), ScenarioError> {
        let bad = |(field, message): (String, String)| ScenarioError::Invalid {
            origin: origin.to_string(),
            field,
            message,
        };
        self.validate_frame().map_err(&bad)?;
        self.validate_noise().map_err(&bad)?;
        self.validate_filter().map_err(&bad)?;
        self.validate_daemon().map_err(&bad)?;
        self.check_daemon_limits().map_err(bad)
    }

    /// The name, time step, geodetic origin, step count and receivers (their
    /// ids, positions and radios), as (field, message).
    pub(in crate::model::scenario) fn validate_frame(&self) -> Result<(), (String, String)> {
        key_chunk(&self.name).map_err(|m| bad("name", m))?;
        positive(self.dt_s).map_err(|m| bad("dt_s", m))?;
        match (self.origin_lat_deg, self.origin_lon_deg) {
            (Some(lat), Some(lon)) => {
                if !(-90.0..=90.0).contains(&lat) {
                    return Err(bad(
                        "origin_lat_deg",
                        format!("must be a number from -90 to 90 (degrees), got {}", num(lat)),
                    ));
                }
                if !(-180.0..=180.0).contains(&lon) {
                    return Err(bad(
                        "origin_lon_deg",
                        format!("must be a number from -180 to 180 (degrees), got {}", num(lon)),
                    ));
                }
            }
            (Some(_), None) => return Err(bad("origin_lon_deg", "is needed with origin_lat_deg".into())),
            (None, Some(_)) => return Err(bad("origin_lat_deg", "is needed with origin_lon_deg".into())),
            (None, None) if self.origin_alt_m.is_some() => {
                return Err(bad(
                    "origin_alt_m",
                    "needs origin_lat_deg and origin_lon_deg (the origin it is the height of)".into(),
                ))
            }
            (None, None) => {}
        }
        if let Some(h) = self.origin_alt_m {
            if !h.is_finite() || h.abs() > 1e5 {
                return Err(bad(
                    "origin_alt_m",
                    format!("must be a finite number from -100000 to 100000 (m), got {}", num(h)),
                ));
            }
        }
        if self.steps == 0 {
            return Err(bad("steps", "must be at least 1, got 0".into()));
        }
        // the twin and the bounds keep a value per step
        if self.steps > MAX_STEPS {
            return Err(bad("steps", format!("must be at most 10000000, got {}", self.steps)));
        }
        vector(&self.emitter.position_m).map_err(|m| bad("emitter.position_m", m))?;
        vector(&self.emitter.velocity_mps).map_err(|m| bad("emitter.velocity_mps", m))?;
        positive(self.emitter.amplitude).map_err(|m| bad("emitter.amplitude", m))?;
        positive(self.emitter.frequency_hz).map_err(|m| bad("emitter.frequency_hz", m))?;
        if self.receivers.is_empty() {
            return Err(bad("receivers", "at least one [[receivers]] table is needed".into()));
        }
        let mut seen = HashMap::new();
        for (i, r) in self.receivers.iter().enumerate() {
            let f = |name: &str| format!("receivers[{i}].{name}");
            key_chunk(&r.id).map_err(|m| bad(&f("id"), m))?;
            if let Some(j) = seen.insert(r.id.as_str(), i) {
                return Err(bad(
                    &f("id"),
                    format!("{:?} is already the id of receivers[{j}]; ids must be unique", r.id),
                ));
            }
            vector(&r.position_m).map_err(|m| bad(&f("position_m"), m))?;
            vector(&r.velocity_mps).map_err(|m| bad(&f("velocity_mps"), m))?;
            range(r.lna_gain_db, -MAX_LNA_GAIN_DB, MAX_LNA_GAIN_DB).map_err(|m| bad(&f("lna_gain_db"), m))?;
            let fr = r.center_frequency_hz;
            if !(fr > 0.0 && fr <= MAX_CENTER_FREQUENCY_HZ) {
                return Err(bad(
                    &f("center_frequency_hz"),
                    format!(
                        "must be a number above 0 and at most {}, got {}",
                        num(MAX_CENTER_FREQUENCY_HZ),
                        num(fr)
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `[noise]`: the relative sigma, the realistic errors' levels, the ground
    /// and the bursts.
    pub(in crate::model::scenario) fn validate_noise(&self) -> Result<(), (String, String)> {
        let n = &self.noise;
        let rs = n.relative_sigma;
        if !(rs > 0.0 && rs < 1.0) {
            return Err(bad(
                "noise.relative_sigma",
                format!("must be a number between 0 and 1 (both excluded), got {}", num(rs)),
            ));
        }
        for (name, v, max) in [
            ("noise.frequency_offset_hz", n.frequency_offset_hz, 1e9),
            ("noise.receiver_position_sigma_m", n.receiver_position_sigma_m, 1e6),
            (
                "noise.receiver_position_correlation_s",
                n.receiver_position_correlation_s,
                1e9,
            ),
            ("noise.receiver_position_white_m", n.receiver_position_white_m, 1e6),
            ("noise.gain_error_db", n.gain_error_db, MAX_ERROR_DB),
            ("noise.shadowing_db", n.shadowing_db, MAX_ERROR_DB),
            ("noise.shadowing_correlation_s", n.shadowing_correlation_s, 1e9),
            ("noise.phase_noise_rad_per_sqrt_s", n.phase_noise_rad_per_sqrt_s, 1e3),
            (
                "noise.frequency_random_walk_hz_per_sqrt_s",
                n.frequency_random_walk_hz_per_sqrt_s,
                1e6,
            ),
            ("noise.frequency_drift_hz_per_s", n.frequency_drift_hz_per_s, 1e6),
            ("noise.interference_rate", n.interference_rate, 1.0),
            ("noise.interference_strength", n.interference_strength, 1e6),
        ] {
            range(v, 0.0, max).map_err(|m| bad(name, m))?;
        }
        if let Some(g) = &n.ground {
            self.validate_ground(g).map_err(|(field, m)| bad(&field, m))?;
        }
        if let Some(b) = &n.bursts {
            if !(b.duty_cycle > 0.0 && b.duty_cycle <= 1.0) {
                return Err(bad(
                    "noise.bursts.duty_cycle",
                    format!("must be a number above 0 and at most 1, got {}", num(b.duty_cycle)),
                ));
            }
            let [lo, hi] = b.burst_ticks;
            if !(1 <= lo && lo <= hi && hi <= MAX_BURST_TICKS) {
                return Err(bad(
                    "noise.bursts.burst_ticks",
                    format!("must be [min, max] with 1 <= min <= max <= {MAX_BURST_TICKS}, got [{lo}, {hi}]"),
                ));
            }
        }
        Ok(())
    }

    /// `[filter]` and `[model]`: particles, prior, thresholds, windows, and the
    /// method, motion and readings that go together.
    pub(in crate::model::scenario) fn validate_filter(&self) -> Result<(), (String, String)> {
        let fl = &self.filter;
        if !(2..=50_000_000).contains(&fl.particles) {
            return Err(bad(
                "filter.particles",
                format!("must be a whole number from 2 to 50000000, got {}", fl.particles),
            ));
        }
        non_negative(&fl.process_noise_m).map_err(|m| bad("filter.process_noise_m", m))?;
        vector(&fl.prior_min_m).map_err(|m| bad("filter.prior_min_m", m))?;
        vector(&fl.prior_max_m).map_err(|m| bad("filter.prior_max_m", m))?;
        for a in 0..3 {
            if fl.prior_min_m[a] > fl.prior_max_m[a] {
                return Err(bad(
                    "filter.prior_max_m",
                    format!(
                        "is below filter.prior_min_m in {}: {} < {}",
                        AXES[a],
                        num(fl.prior_max_m[a]),
                        num(fl.prior_min_m[a])
                    ),
                ));
            }
        }
        if fl.prior_min_m[0] == fl.prior_max_m[0] && fl.prior_min_m[1] == fl.prior_max_m[1] {
            return Err(bad(
                "filter.prior_max_m",
                "the prior box is a point in x and y: nothing to estimate".into(),
            ));
        }
        non_negative(&fl.process_noise_mps2).map_err(|m| bad("filter.process_noise_mps2", m))?;
        vector(&fl.prior_velocity_min_mps).map_err(|m| bad("filter.prior_velocity_min_mps", m))?;
        vector(&fl.prior_velocity_max_mps).map_err(|m| bad("filter.prior_velocity_max_mps", m))?;
        for a in 0..3 {
            if fl.prior_velocity_min_mps[a] > fl.prior_velocity_max_mps[a] {
                return Err(bad(
                    "filter.prior_velocity_max_mps",
                    format!(
                        "is below filter.prior_velocity_min_mps in {}: {} < {}",
                        AXES[a],
                        num(fl.prior_velocity_max_mps[a]),
                        num(fl.prior_velocity_min_mps[a])
                    ),
                ));
            }
        }
        if !(fl.ess_threshold > 0.0 && fl.ess_threshold <= 1.0) {
            return Err(bad(
                "filter.ess_threshold",
                format!("must be a number above 0 and at most 1, got {}", num(fl.ess_threshold)),
            ));
        }
        if !(0.0..=1.0).contains(&fl.mcmc_mixed_correlation) {
            return Err(bad(
                "filter.mcmc_mixed_correlation",
                format!("must be a number from 0 to 1, got {}", num(fl.mcmc_mixed_correlation)),
            ));
        }
        if fl.mcmc_moves > 1000 {
            return Err(bad(
                "filter.mcmc_moves",
                format!("must be a whole number from 0 to 1000, got {}", fl.mcmc_moves),
            ));
        }
        let [lo, hi] = fl.amplitude_prior;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi > lo) {
            return Err(bad(
                "filter.amplitude_prior",
                format!(
                    "must be [min, max], finite, with 0 < min < max, got {}",
                    nums(&fl.amplitude_prior)
                ),
            ));
        }
        if !(8..=1_000_000).contains(&fl.history_window) {
            return Err(bad(
                "filter.history_window",
                format!("must be a whole number from 8 to 1000000, got {}", fl.history_window),
            ));
        }
        if fl.consistency_window != 0 && !(16..=100_000).contains(&fl.consistency_window) {
            return Err(bad(
                "filter.consistency_window",
                format!(
                    "must be 0 (off) or a whole number from 16 to 100000, got {}",
                    fl.consistency_window
                ),
            ));
        }
        if fl.phase_window > 1_000_000 {
            return Err(bad(
                "filter.phase_window",
                format!("must be a whole number from 0 to 1000000, got {}", fl.phase_window),
            ));
        }
        range(fl.phase_max_gap_ticks, 1.0, 1e6).map_err(|m| bad("filter.phase_max_gap_ticks", m))?;
        range(fl.phase_noise_rad_per_sqrt_s, 0.0, 1e3).map_err(|m| bad("filter.phase_noise_rad_per_sqrt_s", m))?;
        range(fl.shadowing_db, 0.0, MAX_ERROR_DB).map_err(|m| bad("filter.shadowing_db", m))?;
        range(fl.frequency_random_walk_hz_per_sqrt_s, 0.0, 1e6)
            .map_err(|m| bad("filter.frequency_random_walk_hz_per_sqrt_s", m))?;
        let motion = self.motion();
        let method = self.method();
        if method == MethodKind::Paper && motion != MotionKind::RandomWalk {
            return Err(bad(
                "filter.motion",
                format!(
                    "method \"paper\" is Algorithm 1 with the random walk of Eq. 6: it needs motion \"random_walk\", got \"{}\"",
                    motion.as_str()
                ),
            ));
        }
        if method == MethodKind::LiuWest && motion != MotionKind::Static {
            return Err(bad(
                "filter.method",
                format!(
                    "\"liu_west\" assumes a static emitter, and the motion is \"{}\": use motion \"static\" or another method",
                    motion.as_str()
                ),
            ));
        }
        if method == MethodKind::ResampleMove && motion == MotionKind::RandomWalk {
            return Err(bad(
                "filter.method",
                "\"resample_move\" needs motion \"static\" or \"constant_velocity\"; the random walk has no fixed posterior"
                    .into(),
            ));
        }
        if fl.estimate_amplitude && method == MethodKind::Paper {
            return Err(bad(
                "filter.estimate_amplitude",
                "not available with method \"paper\"".into(),
            ));
        }
        positive(self.model.speed_of_light_mps).map_err(|m| bad("model.speed_of_light_mps", m))?;
        if self.model.phase == PhaseReading::Physical && self.model.doppler != DopplerReading::Eq5 {
            return Err(bad(
                "model.doppler",
                "is a reading of the paper's Doppler term; the \"physical\" phase has none (its Doppler is the \
                 rate of the range term): drop the key"
                    .into(),
            ));
        }
        Ok(())
    }

    /// `[daemon]`: wall-clock periods bounded so no `Duration` or `Instant`
    /// overflows, the positive limits, the counts.
    pub(in crate::model::scenario) fn validate_daemon(&self) -> Result<(), (String, String)> {
        let d = &self.daemon;
        // wall-clock durations become `Duration`s and `Instant` offsets:
        // bounded so that neither can overflow
        for (name, v, max) in [
            ("daemon.tick_timeout_s", d.tick_timeout_s, MAX_DAEMON_SECONDS),
            ("daemon.reorder_window_s", d.reorder_window_s, f64::INFINITY),
            ("daemon.stale_after_s", d.stale_after_s, MAX_DAEMON_SECONDS),
            ("daemon.checkpoint_every_s", d.checkpoint_every_s, MAX_DAEMON_SECONDS),
            ("daemon.max_future_s", d.max_future_s, f64::INFINITY),
            ("daemon.exclude_for_s", d.exclude_for_s, MAX_DAEMON_SECONDS),
            ("daemon.health_every_s", d.health_every_s, MAX_DAEMON_SECONDS),
            ("daemon.health_log_every_s", d.health_log_every_s, MAX_DAEMON_SECONDS),
            ("daemon.max_lag_s", d.max_lag_s, MAX_DAEMON_SECONDS),
            ("daemon.cloud_every_s", d.cloud_every_s, MAX_DAEMON_SECONDS),
        ] {
            range(v, 0.0, max).map_err(|m| bad(name, m))?;
        }
        for (name, v) in [
            ("daemon.max_abs_value", d.max_abs_value),
            ("daemon.max_position_m", d.max_position_m),
            ("daemon.max_speed_mps", d.max_speed_mps),
            ("daemon.bad_residual_nats", d.bad_residual_nats),
            ("daemon.divergence_nats", d.divergence_nats),
        ] {
            positive(v).map_err(|m| bad(name, m))?;
        }
        if d.max_receivers < self.receivers.len() || d.max_receivers > 1_000_000 {
            return Err(bad(
                "daemon.max_receivers",
                format!(
                    "must be a whole number from {} (the scenario's receivers) to 1000000, got {}",
                    self.receivers.len(),
                    d.max_receivers
                ),
            ));
        }
        if d.cloud_particles > 100_000 {
            return Err(bad(
                "daemon.cloud_particles",
                format!("must be a whole number from 0 to 100000, got {}", d.cloud_particles),
            ));
        }
        if !(1..=10_000_000).contains(&d.queue_samples) {
            return Err(bad(
                "daemon.queue_samples",
                format!("must be a whole number from 1 to 10000000, got {}", d.queue_samples),
            ));
        }
        if d.divergence_warmup_ticks > 100_000 {
            return Err(bad(
                "daemon.divergence_warmup_ticks",
                format!(
                    "must be a whole number from 0 to 100000, got {}",
                    d.divergence_warmup_ticks
                ),
            ));
        }
        Ok(())
    }

    /// `[noise.ground]`: the height, one reflection given one way, and every
    /// receiver above the ground plane over steps 1..=`steps` (the tracks
    /// are straight, so their ends bound them). Returns (field, message).
    pub(in crate::model::scenario) fn validate_ground(&self, g: &GroundSpec) -> Result<(), (String, String)> {
        let h = g.emitter_height_m;
        if !(h.is_finite() && h > 0.0 && h <= 1e6) {
            return Err((
                "noise.ground.emitter_height_m".to_string(),
                format!("must be a finite number above 0 and at most 1e6 (m), got {}", num(h)),
            ));
        }
        match (g.reflection_coefficient, g.permittivity) {
            (Some(_), Some(_)) => {
                return Err((
"noise.ground.permittivity".to_string(),
                    "give either reflection_coefficient (a fixed Gamma) or permittivity (the Fresnel coefficient), not both"
                        .into(),
                ))
            }
            (None, None) => {
                return Err((
"noise.ground".to_string(),
                    "needs reflection_coefficient (a fixed Gamma) or permittivity with polarisation (the Fresnel coefficient)"
                        .into(),
                ))
            }
            (Some(gamma), None) => {
                range(gamma, -1.0, 1.0).map_err(|m| (
"noise.ground.reflection_coefficient".to_string(), m))?;
                let unused = "not used: it is for the Fresnel coefficient of a permittivity, and reflection_coefficient is given";
                if g.conductivity_s_per_m.is_some() {
                    return Err((
"noise.ground.conductivity_s_per_m".to_string(), unused.into()));
                }
                if g.polarisation.is_some() {
                    return Err((
"noise.ground.polarisation".to_string(), unused.into()));
                }
            }
            (None, Some(eps)) => {
                range(eps, 1.0, 1e6).map_err(|m| (
"noise.ground.permittivity".to_string(), m))?;
                range(g.conductivity_s_per_m.unwrap_or(0.0), 0.0, 1e9)
                    .map_err(|m| (
"noise.ground.conductivity_s_per_m".to_string(), m))?;
                if g.polarisation.is_none() {
                    return Err((
"noise.ground.polarisation".to_string(),
                        "is needed with permittivity: \"horizontal\" or \"vertical\"".into(),
                    ));
                }
            }
        }
        for (i, r) in self.receivers.iter().enumerate() {
            for k in [1, self.steps] {
                let t = f64::from(k) * self.dt_s;
                let ground_z = self.emitter.position_m[2] + self.emitter.velocity_mps[2] * t - h;
                let z = r.position_m[2] + r.velocity_mps[2] * t;
                if z <= ground_z {
                    return Err((
                        format!("receivers[{i}].position_m"),
                        format!(
                            "its track is at z = {} m at step {k}, not above the ground plane of [noise.ground] \
                             (z = {} m, emitter_height_m below the emitter)",
                            num(z),
                            num(ground_z)
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The daemon's per-sample checks (`check_values` in the daemon) applied
    /// to the scenario's own receivers over steps 1..=`steps`: positions
    /// (with 6 sigma of simulated position error), speeds, and the largest
    /// noise-free modulus (gain x amplitude / distance at the sample nearest
    /// the closest approach, plus 6 sigma of noise); and `dt_s` against the
    /// future horizon. Returns (field, message).
    pub(in crate::model::scenario) fn check_daemon_limits(&self) -> Result<(), (String, String)> {
        let d = &self.daemon;
        let reject = |what: &str| format!("the daemon would reject {what} as out_of_range");
        if self.dt_s > d.max_future_s {
            return Err((
                "daemon.max_future_s".into(),
                format!(
                    "is below dt_s ({} s): the daemon would reject every sample as future (each is dt_s ahead of the filter)",
                    num(self.dt_s)
                ),
            ));
        }
        let margin = 6.0 * (self.noise.receiver_position_sigma_m + self.noise.receiver_position_white_m);
        let emitter = &self.emitter;
        for (i, r) in self.receivers.iter().enumerate() {
            for k in [1, self.steps] {
                let t = f64::from(k) * self.dt_s;
                let p: Vec<f64> = (0..3).map(|a| r.position_m[a] + r.velocity_mps[a] * t).collect();
                if let Some(a) = (0..3).find(|&a| !at_most(p[a].abs() + margin, d.max_position_m)) {
                    let error = if self.noise.receiver_position_white_m > 0.0 {
                        " (with 6 (noise.receiver_position_sigma_m + receiver_position_white_m) of position error)"
                    } else if margin > 0.0 {
                        " (with 6 noise.receiver_position_sigma_m of position error)"
                    } else {
                        ""
                    };
                    return Err((
                        format!("receivers[{i}].position_m"),
                        format!(
                            "its track reaches {} = {} m at step {k}{error}, beyond daemon.max_position_m ({} m): {}",
                            AXES[a],
                            num(p[a]),
                            num(d.max_position_m),
                            reject("those samples")
                        ),
                    ));
                }
            }
            let speed = norm(r.velocity_mps);
            if !at_most(speed, d.max_speed_mps) {
                return Err((
                    format!("receivers[{i}].velocity_mps"),
                    format!(
                        "a speed of {speed:.1} m/s is above daemon.max_speed_mps ({} m/s): {}",
                        num(d.max_speed_mps),
                        reject("its samples")
                    ),
                ));
            }
            let (k, distance) = closest_step(self, r);
            if distance == 0.0 {
                return Err((
                    format!("receivers[{i}].position_m"),
                    format!("its track meets the emitter's at step {k}: the sample there is infinite"),
                ));
            }
            let modulus = gain_linear(r.lna_gain_db) * emitter.amplitude / distance
                * (self.noise.largest_signal_factor() + 6.0 * self.noise.relative_sigma);
            if !at_most(modulus, d.max_abs_value) {
                return Err((
                    "daemon.max_abs_value".into(),
                    format!(
                        "({}) is below the modulus of receivers[{i}]'s samples: about {modulus:.2e} at step {k}, \
                         {distance:.0} m from the emitter (gain x emitter.amplitude / distance{}, plus 6 sigma of noise); {}",
                        num(d.max_abs_value),
                        if self.noise.largest_signal_factor() > 1.0 {
                            " x the largest factor of the [noise] errors"
                        } else {
                            ""
                        },
                        reject("them")
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// A section check's failure: the key and what is wrong with it (the
/// (field, message) pair [`Scenario::validate_values`] makes one
/// [`ScenarioError`] of).
fn bad(field: &str, message: String) -> (String, String) {
    (field.to_string(), message)
}

/// `v <= max` with `v` finite (NaN and infinities are over any limit).
pub(in crate::model::scenario) fn at_most(v: f64, max: f64) -> bool {
    v.is_finite() && v <= max
}

/// The axes' names in messages.
pub(in crate::model::scenario) const AXES: [&str; 3] = ["x", "y", "z"];

/// The step nearest receiver `r`'s closest approach to the emitter, within
/// 1..=steps, and the distance there, m.
pub(in crate::model::scenario) fn closest_step(s: &Scenario, r: &ReceiverSpec) -> (u32, f64) {
    let e = &s.emitter;
    let a: [f64; 3] = std::array::from_fn(|i| r.position_m[i] - e.position_m[i]);
    let b: [f64; 3] = std::array::from_fn(|i| r.velocity_mps[i] - e.velocity_mps[i]);
    let at = |k: u32| {
        let t = f64::from(k) * s.dt_s;
        norm(std::array::from_fn(|i| a[i] + b[i] * t))
    };
    let bb = norm(b).powi(2);
    let k_star = if bb > 0.0 {
        -(a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) / bb / s.dt_s
    } else {
        1.0
    };
    let clamp = |x: f64| x.clamp(1.0, f64::from(s.steps)) as u32;
    [clamp(k_star.floor()), clamp(k_star.ceil())]
        .into_iter()
        .map(|k| (k, at(k)))
        .min_by(|x, y| x.1.total_cmp(&y.1))
        .expect("two candidates")
}

/// A number as a reader writes it: `nan`, `inf`, `0.05`, `123686`, `1e12`.
pub fn num(v: f64) -> String {
    if v.is_nan() {
        "nan".into()
    } else if v.is_infinite() {
        if v > 0.0 { "inf" } else { "-inf" }.into()
    } else if v != 0.0 && (v.abs() >= 1e6 || v.abs() < 1e-4) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

pub(in crate::model::scenario) fn nums(v: &[f64]) -> String {
    format!("[{}]", v.iter().map(|x| num(*x)).collect::<Vec<_>>().join(", "))
}

pub(in crate::model::scenario) fn positive(v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(format!("must be a finite number above 0, got {}", num(v)))
    }
}

/// `lo <= v <= hi`, finite; an infinite `hi` is written "or more".
pub(in crate::model::scenario) fn range(v: f64, lo: f64, hi: f64) -> Result<(), String> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else if hi.is_infinite() {
        Err(format!("must be a finite number, {} or more, got {}", num(lo), num(v)))
    } else {
        Err(format!(
            "must be a finite number from {} to {}, got {}",
            num(lo),
            num(hi),
            num(v)
        ))
    }
}

pub(in crate::model::scenario) fn vector(v: &[f64; 3]) -> Result<(), String> {
    if v.iter().all(|x| x.is_finite() && x.abs() < MAX_COMPONENT) {
        Ok(())
    } else {
        Err(format!(
            "each of the 3 numbers must be finite and below {} in magnitude, got {}",
            num(MAX_COMPONENT),
            nums(v)
        ))
    }
}

pub(in crate::model::scenario) fn non_negative(v: &[f64; 3]) -> Result<(), String> {
    vector(v)?;
    if v.iter().all(|x| *x >= 0.0) {
        Ok(())
    } else {
        Err(format!("each of the 3 numbers must be 0 or more, got {}", nums(v)))
    }
}

/// [`check_key_chunk`] with the value in the message.
pub(in crate::model::scenario) fn key_chunk(s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > 64 {
        return Err(format!("must be 1 to 64 characters long, got {}", s.len()));
    }
    check_key_chunk(s).map_err(|m| format!("{m}, got {s:?}"))
}

/// A name usable as one chunk of a zenoh key expression; the error says
/// why not, without the name.
pub fn check_key_chunk(s: &str) -> Result<(), String> {
    if s.is_empty() || s.len() > 64 {
        return Err(format!("must be 1 to 64 characters long, not {}", s.len()));
    }
    if s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        Ok(())
    } else {
        Err("may hold only letters, digits, '_' and '-'".into())
    }
}
