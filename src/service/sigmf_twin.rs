//! The twin's receivers as SigMF recordings (`emloc twin --sigmf DIR`):
//! each receiver's complex envelope under the physical phase model, with
//! the scenario's nuisances (phase and frequency offsets, reported position
//! errors), written as one capture per tick (docs/SIGNALS.md).
//!
//! Capture k (k = 0..=steps) holds the window [t_k - T/2, t_k + T/2) of T
//! seconds (k = 0: [0, T), so the recording starts at the scenario's
//! t = 0), with its `core:datetime` (the epoch plus its first sample's
//! time), `core:frequency` (the receiver's f_r) and `core:geolocation` (the
//! position the receiver reports at that time, through the scenario's
//! geodetic origin). Between the windows nothing is recorded: 100 ticks of
//! 20 ms at 48 kS/s are 96 000 samples per receiver.
//!
//! The noise is relative, like the twin's: per part sigma = r A(t_k)
//! sqrt(N) for a window of N samples, so that a receiver that integrates
//! the same T recovers the tick sample with the twin's relative noise r.

use std::path::{Path, PathBuf};

use crate::model::geodetic::LocalFrame;
use crate::model::measurement::Observation;
use crate::model::scenario::Scenario;
use crate::model::simulate::EnvelopeSimulator;
use crate::service::iq::{IqConfig, IqError, IqSource};
use crate::service::sigmf::{self, Annotation, Capture, DataType, GeoPoint, SigmfError, Writer};
use crate::service::track::Epoch;

/// How the recordings are written.
#[derive(Debug, Clone, PartialEq)]
pub struct SigmfTwinConfig {
    pub sample_rate_hz: f64,
    pub datatype: DataType,
    /// T, s.
    pub integration_s: f64,
    /// Data units per model unit.
    pub iq_scale: f64,
    /// UTC of the scenario's t = 0.
    pub epoch: Epoch,
}

impl Default for SigmfTwinConfig {
    fn default() -> Self {
        Self {
            sample_rate_hz: 48_000.0,
            datatype: DataType::parse("cf32_le").expect("a datatype"),
            integration_s: 0.02,
            iq_scale: 1.0,
            epoch: Epoch::parse(DEFAULT_EPOCH).expect("an RFC 3339 time"),
        }
    }
}

/// The epoch the writer uses unless told otherwise.
pub const DEFAULT_EPOCH: &str = "2026-01-01T00:00:00Z";

/// Why the recordings cannot be written.
#[derive(Debug, thiserror::Error)]
pub enum SigmfTwinError {
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Sigmf(#[from] SigmfError),
}

/// What was written.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    /// Each receiver's meta file.
    pub meta_files: Vec<PathBuf>,
    pub samples_per_receiver: u64,
    /// Integer parts saturated (all receivers).
    pub clipped: u64,
}

/// The meta file of receiver `id` in `dir`.
pub fn meta_path(dir: &Path, id: &str) -> PathBuf {
    dir.join(format!("{id}.sigmf-meta"))
}

/// Write every receiver of `s` (run seed `seed`) into `dir`.
///
/// # Errors
/// [`SigmfTwinError::Setup`] when the scenario is not the physical model,
/// has no geodetic origin, or its tones do not fit the sample rate;
/// [`SigmfTwinError::Sigmf`] when a file cannot be written.
pub fn write(s: &Scenario, seed: u64, dir: &Path, cfg: &SigmfTwinConfig) -> Result<Written, SigmfTwinError> {
    let setup = |m: String| SigmfTwinError::Setup(m);
    crate::service::iq::require_physical(s).map_err(setup)?;
    let frame: LocalFrame = s.geodetic_frame().ok_or_else(|| {
        setup(format!(
            "scenario {:?} has no geodetic origin (origin_lat_deg, origin_lon_deg): the captures' geolocation needs one",
            s.name
        ))
    })?;
    let fs = cfg.sample_rate_hz;
    let t = cfg.integration_s;
    if !(fs.is_finite() && fs > 0.0 && t.is_finite() && t > 0.0 && t < s.dt_s) {
        return Err(setup(format!(
            "the sample rate must be > 0 and the integration time within (0, dt_s = {}), got {fs} S/s and {t} s",
            s.dt_s
        )));
    }
    let n = (t * fs).round() as usize;
    if n < 8 {
        return Err(setup(format!("{t} s at {fs} S/s is {n} samples a window: at least 8")));
    }
    for r in &s.receivers {
        let offset = s.emitter.frequency_hz - r.center_frequency_hz;
        if offset.abs() + 4.0 * s.noise.frequency_offset_hz + 200.0 >= fs / 2.0 {
            return Err(setup(format!(
                "receiver {}: the tone at f_e - f_r = {offset:.1} Hz is outside a {fs} S/s recording's band: tune \
                 center_frequency_hz within {:.0} Hz of the emitter's {} Hz",
                r.id,
                fs / 2.0 - 200.0,
                s.emitter.frequency_hz
            )));
        }
    }
    std::fs::create_dir_all(dir).map_err(|source| SigmfError::Io {
        path: dir.display().to_string(),
        source,
    })?;
    let r = s.noise.relative_sigma;
    let mut out = Written {
        meta_files: Vec::new(),
        samples_per_receiver: 0,
        clipped: 0,
    };
    let mut buf = Vec::with_capacity(n);
    for (i, spec) in s.receivers.iter().enumerate() {
        let mut sim = EnvelopeSimulator::new(s, i, seed);
        let path = meta_path(dir, &spec.id);
        let mut w = Writer::create(&path, cfg.datatype, fs)?;
        let g = w.global_mut();
        g.description = Some(format!(
            "emloc twin: scenario {}, receiver {}, seed {seed}; physical phase model; one capture per tick of {} s \
             ({t} s windows about t = k dt), relative noise {r} after integrating a window; scale {} data units per \
             model unit",
            s.name, spec.id, s.dt_s, cfg.iq_scale
        ));
        g.author = Some("emloc".into());
        g.hw = Some("simulated receiver (emloc twin)".into());
        for k in 0..=s.steps {
            let t_k = f64::from(k) * s.dt_s;
            let t0 = if k == 0 { 0.0 } else { t_k - t / 2.0 };
            let (secs, nanos) = cfg.epoch.at(t0);
            let p = frame.to_geodetic(sim.reported_position_m(t0));
            w.capture(Capture {
                frequency: Some(spec.center_frequency_hz),
                datetime: Some(sigmf::format_datetime(secs, nanos)),
                geolocation: Some(GeoPoint::new(p.lat_deg, p.lon_deg, p.alt_m)),
                ..Capture::default()
            });
            if k == 1 {
                w.annotate(Annotation {
                    sample_start: w.samples(),
                    sample_count: Some(n as u64),
                    freq_lower_edge: Some(s.emitter.frequency_hz - 100.0),
                    freq_upper_edge: Some(s.emitter.frequency_hz + 100.0),
                    label: Some("emitter".into()),
                    comment: Some(format!(
                        "CW emitter of scenario {} at {} Hz",
                        s.name, s.emitter.frequency_hz
                    )),
                    generator: Some("emloc twin --sigmf".into()),
                    ..Annotation::default()
                });
            }
            let sigma = r * sim.amplitude_at(t_k) * (n as f64).sqrt();
            buf.clear();
            sim.window(t0, fs, n, sigma, &mut buf);
            for v in buf.iter_mut() {
                *v *= cfg.iq_scale;
            }
            w.write(&buf)?;
        }
        out.samples_per_receiver = w.samples();
        out.clipped += w.clipped;
        w.finish()?;
        out.meta_files.push(path);
    }
    Ok(out)
}

/// Every receiver's tick samples (steps 1..=`steps`) from the recordings
/// `write` put in `dir`, read through [`IqSource`] as `emloc-rx --sigmf`
/// reads them: the data the daemon assimilates, for comparing a streamed
/// run with the same filter offline.
///
/// # Errors
/// [`IqError`] when a recording cannot be opened or read; a tick a
/// recording does not cover is left out of that step.
pub fn read_back(s: &Scenario, dir: &Path, steps: u32, cfg: &IqConfig) -> Result<Vec<Vec<Observation>>, IqError> {
    let mut sources = s
        .receivers
        .iter()
        .map(|r| IqSource::open(s, &r.id, &meta_path(dir, &r.id), None, cfg.clone()))
        .collect::<Result<Vec<_>, _>>()?;
    let mut out = Vec::with_capacity(steps as usize);
    for k in 1..=steps {
        let mut tick = Vec::with_capacity(sources.len());
        for src in &mut sources {
            if let Some(x) = src.sample(k)? {
                tick.push(x.obs);
            }
        }
        out.push(tick);
    }
    Ok(out)
}
