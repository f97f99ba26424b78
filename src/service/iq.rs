//! IQ to tick samples: a receiver's SigMF recording (or live IQ) made into
//! the samples the filter assimilates (docs/SIGNALS.md).
//!
//! Per tick t_k = k dt the window [t_k - T/2, t_k + T/2) of the recording
//! (T the integration time) is read, and [`crate::model::tone::fit`]
//! estimates the emitter's complex envelope at exactly t_k: the tone near
//! the tuning offset f_e - f_r, searched over the Doppler the receiver's
//! speed allows (plus the scenario's oscillator spread), its complex
//! amplitude referenced to t_k, and the noise of that value measured from
//! the residual. The receiver's position at t_k comes from its track
//! (the captures' `core:geolocation`, or a GPX / CSV file), converted
//! through the scenario's geodetic origin. The sample is what the physical
//! phase model predicts (`[model] phase = "physical"`).
//!
//! Times: a capture's first sample is at its `core:datetime`; the
//! scenario's t = 0 is the epoch (`--epoch`, by default the first
//! capture's time less its sample offset), and a recording with no
//! datetime starts at t = 0.

use std::path::Path;

use num_complex::Complex64;

use crate::model::measurement::Observation;
use crate::model::propagation::{ReceiverState, SPEED_OF_LIGHT_MPS};
use crate::model::scenario::{PhaseReading, Scenario};
use crate::model::tone::{self, ToneFit};
use crate::service::sigmf::{Reader, SigmfError};
use crate::service::track::{self, Epoch, Track, TrackError, TrackPoint, TrackState};

/// How IQ becomes samples.
#[derive(Debug, Clone, PartialEq)]
pub struct IqConfig {
    /// Integration time T, s: the window around each tick.
    pub integration_s: f64,
    /// Half-width of the tone search about f_e - f_r, Hz; `None`: the
    /// Doppler of the track's top speed plus 4 sd of the scenario's
    /// frequency offset plus two grid cells.
    pub search_hz: Option<f64>,
    /// Data units per model unit (the recording's gain beyond the LNA's).
    pub iq_scale: f64,
    /// The UTC instant of t = 0; `None`: the recording's own start.
    pub epoch: Option<Epoch>,
    /// Which channel of a multi-channel recording.
    pub channel: u64,
    /// The emitter frequency of this channel (a wideband recording with
    /// several emitters); `None`: the scenario's.
    pub emitter_frequency_hz: Option<f64>,
    /// A window with fewer than this fraction of its samples gives no
    /// sample.
    pub min_fill: f64,
}

impl Default for IqConfig {
    fn default() -> Self {
        Self {
            integration_s: 0.02,
            search_hz: None,
            iq_scale: 1.0,
            epoch: None,
            channel: 0,
            emitter_frequency_hz: None,
            min_fill: 0.9,
        }
    }
}

/// Why a recording cannot be made into samples.
#[derive(Debug, thiserror::Error)]
pub enum IqError {
    #[error(transparent)]
    Sigmf(#[from] SigmfError),
    #[error(transparent)]
    Track(#[from] TrackError),
    #[error("{0}")]
    Setup(String),
}

/// One tick's sample from IQ, with what the fit measured.
#[derive(Debug, Clone, PartialEq)]
pub struct IqSample {
    pub obs: Observation,
    /// The sample's noise, per part, model units.
    pub noise_sigma: f64,
    /// The receiver track's claimed accuracy at t_k (horizontal, vertical), m.
    pub position_sigma_m: Option<[f64; 2]>,
    pub fit: ToneFit,
}

/// A recording opened for one receiver of a scenario.
#[derive(Debug)]
pub struct IqSource {
    reader: Reader,
    track: Track,
    /// Each segment's first-sample time on the scenario clock, s.
    segment_t_s: Vec<f64>,
    id: String,
    lna_gain_db: f64,
    center_frequency_hz: f64,
    emitter_frequency_hz: f64,
    search_hz: f64,
    cfg: IqConfig,
    dt_s: f64,
    buf: Vec<Complex64>,
}

impl IqSource {
    /// Open `meta` for receiver `receiver` of `s`; the track from
    /// `track_file` if given, else from the captures' geolocation.
    ///
    /// # Errors
    /// [`IqError`] naming the file and the problem: an unreadable or
    /// inconsistent recording, no track, no geodetic origin, a receiver not
    /// in the scenario, a tone the sample rate cannot hold.
    pub fn open(
        s: &Scenario,
        receiver: &str,
        meta: &Path,
        track_file: Option<&Path>,
        cfg: IqConfig,
    ) -> Result<Self, IqError> {
        let reader = Reader::open(meta)?;
        Self::from_reader(s, receiver, reader, track_file, cfg)
    }

    /// As [`IqSource::open`] with the recording already open.
    ///
    /// # Errors
    /// As [`IqSource::open`].
    pub fn from_reader(
        s: &Scenario,
        receiver: &str,
        reader: Reader,
        track_file: Option<&Path>,
        cfg: IqConfig,
    ) -> Result<Self, IqError> {
        let setup = |m: String| IqError::Setup(m);
        let spec = s.receivers.iter().find(|r| r.id == receiver).ok_or_else(|| {
            let ids: Vec<&str> = s.receivers.iter().map(|r| r.id.as_str()).collect();
            setup(format!(
                "receiver {receiver:?} is not in the scenario (its receivers: {})",
                ids.join(", ")
            ))
        })?;
        require_physical(s).map_err(setup)?;
        if !(cfg.integration_s.is_finite() && cfg.integration_s > 0.0 && cfg.integration_s < s.dt_s) {
            return Err(setup(format!(
                "the integration time must be > 0 and below the tick ({} s), got {}",
                s.dt_s, cfg.integration_s
            )));
        }
        if !(cfg.iq_scale.is_finite() && cfg.iq_scale > 0.0) {
            return Err(setup(format!("--iq-scale must be > 0, got {}", cfg.iq_scale)));
        }
        if cfg.channel >= reader.channels {
            return Err(setup(format!(
                "channel {} asked, the recording has {}",
                cfg.channel, reader.channels
            )));
        }
        let fs = reader.sample_rate_hz;
        // the clock: each segment's start, and the epoch
        let first = &reader.segments[0];
        let epoch = match (cfg.epoch, first.datetime) {
            (Some(e), _) => Some(e),
            (None, Some((secs, nanos))) => {
                let e = Epoch { secs, nanos };
                let back = first.sample_start as f64 / fs;
                let (secs, nanos) = e.at(-back);
                Some(Epoch { secs, nanos })
            }
            (None, None) => None,
        };
        let mut segment_t_s = Vec::with_capacity(reader.segments.len());
        for (i, seg) in reader.segments.iter().enumerate() {
            let t = match (seg.datetime, epoch) {
                (Some((secs, nanos)), Some(e)) => e.seconds_to(secs, nanos),
                _ if i == 0 => seg.sample_start as f64 / fs,
                _ => segment_t_s[i - 1] + reader.segments[i - 1].samples as f64 / fs,
            };
            segment_t_s.push(t);
        }
        let frame = s.geodetic_frame();
        let track = match track_file {
            Some(p) => {
                let frame = frame.ok_or_else(|| {
                    setup(format!(
                        "scenario {:?} has no geodetic origin (origin_lat_deg, origin_lon_deg): needed to place {}",
                        s.name,
                        p.display()
                    ))
                })?;
                track::read_file(p, &frame, epoch)?
            }
            None => {
                let mut pts = Vec::new();
                for (seg, t) in reader.segments.iter().zip(&segment_t_s) {
                    let geo = reader
                        .meta
                        .captures
                        .get(seg.capture)
                        .and_then(|c| c.geolocation.as_ref());
                    if let Some((lat_deg, lon_deg, alt_m)) = geo.and_then(|g| g.lat_lon_alt()) {
                        let frame = frame.ok_or_else(|| {
                            setup(format!(
                                "scenario {:?} has no geodetic origin (origin_lat_deg, origin_lon_deg): needed to place \
                                 the recording's core:geolocation",
                                s.name
                            ))
                        })?;
                        pts.push(TrackPoint {
                            t_s: *t,
                            position_m: frame.to_enu(crate::model::geodetic::Geodetic {
                                lat_deg,
                                lon_deg,
                                alt_m,
                            }),
                            sigma_m: None,
                        });
                    }
                }
                if pts.is_empty() {
                    return Err(setup(
                        "the recording's captures have no core:geolocation: give the receiver's track with --track \
                         FILE (GPX or CSV)"
                            .into(),
                    ));
                }
                Track::new(pts)
            }
        };
        let emitter_frequency_hz = cfg.emitter_frequency_hz.unwrap_or(s.emitter.frequency_hz);
        let center_frequency_hz = first.frequency_hz.unwrap_or(spec.center_frequency_hz);
        let search_hz = match cfg.search_hz {
            Some(w) if w.is_finite() && w >= 0.0 => w,
            Some(w) => return Err(setup(format!("--search-hz must be >= 0, got {w}"))),
            None => default_search_hz(s, emitter_frequency_hz, track.max_speed_mps(), cfg.integration_s),
        };
        let offset = emitter_frequency_hz - center_frequency_hz;
        if offset.abs() + search_hz >= fs / 2.0 {
            return Err(setup(format!(
                "the tone at f_e - f_r = {offset:.1} Hz (+- {search_hz:.1} Hz) is outside the {fs} S/s recording's \
                 band (+- {:.1} Hz): a wrong centre frequency or emitter?",
                fs / 2.0
            )));
        }
        Ok(Self {
            reader,
            track,
            segment_t_s,
            id: receiver.to_string(),
            lna_gain_db: spec.lna_gain_db,
            center_frequency_hz,
            emitter_frequency_hz,
            search_hz,
            cfg,
            dt_s: s.dt_s,
            buf: Vec::new(),
        })
    }

    /// The tone search's half-width in force, Hz.
    pub fn search_hz(&self) -> f64 {
        self.search_hz
    }

    /// The receiver's track.
    pub fn track(&self) -> &Track {
        &self.track
    }

    /// The centre frequency the recording was tuned to, Hz.
    pub fn center_frequency_hz(&self) -> f64 {
        self.center_frequency_hz
    }

    /// The last tick whose window ends inside the recording.
    pub fn last_step(&self) -> u32 {
        let fs = self.reader.sample_rate_hz;
        let end = self
            .reader
            .segments
            .iter()
            .zip(&self.segment_t_s)
            .map(|(s, t)| t + s.samples as f64 / fs)
            .fold(f64::NEG_INFINITY, f64::max);
        // a window that ends exactly at the recording's end is in it (to
        // the rounding of the times' sums)
        let k = ((end - self.cfg.integration_s / 2.0) / self.dt_s + 1e-9).floor();
        if k.is_finite() && k >= 0.0 {
            k.min(f64::from(u32::MAX)) as u32
        } else {
            0
        }
    }

    /// The sample of tick k, or `None` when the recording does not cover
    /// its window or the track its time.
    ///
    /// # Errors
    /// [`IqError::Sigmf`] when the data file cannot be read.
    pub fn sample(&mut self, k: u32) -> Result<Option<IqSample>, IqError> {
        let t_k = f64::from(k) * self.dt_s;
        let half = self.cfg.integration_s / 2.0;
        let fs = self.reader.sample_rate_hz;
        let mut times = Vec::new();
        self.buf.clear();
        for seg in 0..self.reader.segments.len() {
            let (t0, n) = (self.segment_t_s[seg], self.reader.segments[seg].samples);
            let (lo, hi) = window_range(t_k, half, t0, fs, n);
            if hi <= lo {
                continue;
            }
            self.reader.read(seg, lo, hi - lo, self.cfg.channel, &mut self.buf)?;
            let rel = t0 - t_k;
            times.extend((lo..hi).map(|m| rel + m as f64 / fs));
        }
        let expected = self.cfg.integration_s * fs;
        if (times.len() as f64) < self.cfg.min_fill * expected {
            return Ok(None);
        }
        let Some(state) = self.track.state_at(t_k) else {
            return Ok(None);
        };
        let offset = self.emitter_frequency_hz - self.center_frequency_hz;
        let fit = match tone::fit(&times, &self.buf, offset, self.search_hz) {
            Ok(f) => f,
            Err(_) => return Ok(None),
        };
        Ok(Some(tick_sample(
            &self.id,
            k,
            t_k,
            &state,
            self.lna_gain_db,
            self.center_frequency_hz,
            fit,
            self.cfg.iq_scale,
        )))
    }
}

/// IQ is the complex envelope: a scenario that reads the phase as the
/// paper does cannot filter it.
///
/// # Errors
/// The one line that says so.
pub fn require_physical(s: &Scenario) -> Result<(), String> {
    if s.model.phase == PhaseReading::Physical {
        Ok(())
    } else {
        Err(format!(
            "scenario {:?} reads the phase as the paper does; IQ is the complex envelope: set [model] phase = \"physical\"",
            s.name
        ))
    }
}

/// The samples m (of `n`) of a segment whose first sample is at `t0_s`
/// that fall in the window [t_k - T/2, t_k + T/2): t0 + m / fs inside it.
pub fn window_range(t_k: f64, half_s: f64, t0_s: f64, fs: f64, n: u64) -> (u64, u64) {
    let lo = ((t_k - half_s - t0_s) * fs).ceil().max(0.0);
    let hi = ((t_k + half_s - t0_s) * fs).ceil().max(0.0).min(n as f64);
    (lo as u64, (hi as u64).max(lo as u64))
}

/// The sample of tick k at t_k from a tone fit (data units, divided by
/// `iq_scale`) and the receiver's state from its track.
#[allow(clippy::too_many_arguments)]
pub fn tick_sample(
    id: &str,
    k: u32,
    t_k: f64,
    state: &TrackState,
    lna_gain_db: f64,
    center_frequency_hz: f64,
    fit: ToneFit,
    iq_scale: f64,
) -> IqSample {
    IqSample {
        obs: Observation {
            receiver: id.to_string(),
            seq: u64::from(k),
            t_s: t_k,
            rx: ReceiverState {
                position_m: state.position_m,
                velocity_mps: state.velocity_mps,
                lna_gain_db,
                center_frequency_hz,
            },
            value: fit.value / iq_scale,
            noise_sigma: Some(fit.value_sigma / iq_scale),
        },
        noise_sigma: fit.value_sigma / iq_scale,
        position_sigma_m: state.sigma_m,
        fit,
    }
}

/// The default half-width of the tone search, Hz: the Doppler of the
/// track's top speed (plus the emitter's), 4 sd of the scenario's
/// oscillator offset, and two grid cells of the window.
pub fn default_search_hz(s: &Scenario, emitter_frequency_hz: f64, track_speed_mps: f64, integration_s: f64) -> f64 {
    let speed = track_speed_mps + crate::model::propagation::norm(s.emitter.velocity_mps);
    emitter_frequency_hz * speed / SPEED_OF_LIGHT_MPS + 4.0 * s.noise.frequency_offset_hz + 2.0 / integration_s
}
