//! `emloc-rx`'s flags and what they mean for the receiver: the simulated
//! source by default, a SigMF recording (`--sigmf`, one scenario or one
//! per `--channel`), or live rtl_tcp IQ (`--rtl-tcp`); the position
//! source (`--position`). [`run`] checks them all before it opens a
//! session.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use tokio_util::sync::CancellationToken;

use crate::service::iq::IqConfig;
use crate::service::receiver::{self, ReceiverConfig, SampleSource, TruthPolicy};
use crate::service::rtl_tcp::{self, RtlConfig};
use crate::service::track::Epoch;
use crate::service::transport::Role;
use crate::tools::cli::{self, EncodingArg, ZenohArgs};

/// The flags of `emloc-rx`.
#[derive(Debug, Clone, clap::Args)]
pub struct RxArgs {
    /// Scenario file (TOML); default: the built-in paper scenario.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    /// Receiver id in the scenario (e.g. drone1).
    #[arg(long, short)]
    pub receiver: String,
    /// Samples per second of wall clock; default real time (1 / dt_s).
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// How many steps to publish, from --first-step on (a count: --first-step 101
    /// --steps 100 publishes steps 101 to 200); default the scenario's steps.
    #[arg(long, value_name = "N")]
    pub steps: Option<u32>,
    /// First step to publish (a receiver joining or restarting mid-run); the steps
    /// before it are skipped, the later ones are the same samples as from step 1.
    #[arg(long, value_name = "K")]
    pub first_step: Option<u32>,
    /// Run seed (the twin's run r uses the scenario seed + r); default the scenario's.
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Payload encoding.
    #[arg(long, value_enum, default_value_t = EncodingArg::Bincode)]
    pub encoding: EncodingArg,
    /// Publish the truth topic: auto (only the scenario's first receiver), always, never.
    #[arg(long, default_value = "auto")]
    pub truth: TruthPolicy,
    /// Seconds to wait for a subscriber (the daemon) before failing with an
    /// error naming the endpoint (exit 1); see --publish-anyway.
    #[arg(long, value_name = "SECS", default_value_t = 30.0)]
    pub wait_s: f64,
    /// Publish even when no subscriber came within --wait-s (a warning, not
    /// an error).
    #[arg(long)]
    pub publish_anyway: bool,
    /// Wait (within --wait-s) for an emloc record of this scenario too
    /// before publishing, so that it records every sample: in peer mode a
    /// receiver reaches each subscriber over its own link, which it makes
    /// only after it found the daemon (docs/RECORDING.md).
    #[arg(long)]
    pub wait_recorder: bool,
    /// A SigMF recording (NAME.sigmf-meta, its data in NAME.sigmf-data) to
    /// make into samples instead of simulating; the scenario needs
    /// [model] phase = "physical" and a geodetic origin.
    #[arg(long, value_name = "FILE.sigmf-meta")]
    pub sigmf: Option<PathBuf>,
    /// The receiver's track (GPX, or CSV with t_s|unix_s|time and
    /// x_m,y_m,z_m or lat_deg,lon_deg,alt_m); default: the recording's
    /// capture geolocations.
    #[arg(long, value_name = "FILE", requires = "iq")]
    pub track: Option<PathBuf>,
    /// Integration time: the IQ window about each tick, s.
    #[arg(long, value_name = "SECS", default_value_t = 0.02, requires = "iq")]
    pub integration_s: f64,
    /// Half-width of the tone search about f_e - f_r, Hz; default: the
    /// Doppler of the track's top speed, 4 sd of the scenario's frequency
    /// offset and two grid cells.
    #[arg(long, value_name = "HZ", requires = "iq")]
    pub search_hz: Option<f64>,
    /// Data units per model unit (what the recording's integers or floats
    /// are, times the scenario's k |s| / d).
    #[arg(long, value_name = "X", default_value_t = 1.0, requires = "iq")]
    pub iq_scale: f64,
    /// UTC of the scenario's t = 0 (RFC 3339); default: the recording's
    /// first sample.
    #[arg(long, value_name = "TIME", requires = "iq")]
    pub epoch: Option<String>,
    /// One channel of a wideband recording: the emitter at FREQ Hz is
    /// published to the scenario of FILE (whose emitter it must be, and
    /// whose receiver --receiver names). Repeat for each emitter; the
    /// multi-scenario daemon (emloc-filterd --config a.toml --config b.toml)
    /// localises them side by side. Replaces --config for the samples.
    #[arg(long, value_name = "FREQ=FILE", requires = "sigmf")]
    pub channel: Vec<String>,
    /// Channel of a multi-channel recording.
    #[arg(long, value_name = "N", default_value_t = 0, requires = "sigmf")]
    pub sigmf_channel: u64,
    /// Live IQ from an rtl_tcp server at HOST:PORT (needs --track): the
    /// receiver tunes it to its centre frequency and --rtl-rate, and
    /// publishes each tick's sample as its window completes; a lost or
    /// stalled server is reconnected.
    #[arg(long, value_name = "HOST:PORT")]
    pub rtl_tcp: Option<String>,
    /// The rtl_tcp sample rate, S/s (rtl-sdr: 225001-300000 or 900001-3200000).
    #[arg(long, value_name = "HZ", default_value_t = 240_000.0, requires = "rtl_tcp")]
    pub rtl_rate: f64,
    /// Manual tuner gain, dB (sent in tenths); default: automatic gain.
    #[arg(long, value_name = "DB", requires = "rtl_tcp")]
    pub rtl_gain_db: Option<f64>,
    /// Frequency correction, ppm.
    #[arg(
        long,
        value_name = "PPM",
        default_value_t = 0,
        allow_negative_numbers = true,
        requires = "rtl_tcp"
    )]
    pub rtl_ppm: i32,
    /// No IQ for this long is a stalled server: reconnect.
    #[arg(long, value_name = "SECS", default_value_t = 5.0, requires = "rtl_tcp")]
    pub rtl_stall_s: f64,
    /// Reconnect at most this many times (default: until stopped).
    #[arg(long, value_name = "N", requires = "rtl_tcp")]
    pub rtl_reconnects: Option<u32>,
    /// Where the reported positions come from instead of the source's own
    /// track: mavlink:udpin:ADDR (GLOBAL_POSITION_INT, GPS_RAW_INT with its
    /// accuracy) or gpsd:HOST:PORT (TPV with epx, epy, epv); each sample
    /// carries the position at its tick and the accuracy (position_sigma_m).
    /// Needs the scenario's geodetic origin.
    #[arg(long, value_name = "SOURCE")]
    pub position: Option<crate::service::position::PositionSource>,
    /// Seconds of IQ the buffer between the socket and the tone fits holds;
    /// beyond it chunks are dropped and counted as overruns.
    #[arg(long, value_name = "SECS", default_value_t = 2.0, requires = "rtl_tcp")]
    pub rtl_buffer_s: f64,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Run the receiver the flags describe until its steps are published or
/// `token` is cancelled.
///
/// # Errors
/// A bad flag or scenario (a usage error: exit 2), a source that does not
/// open, no subscriber within --wait-s, a failed session.
pub async fn run(a: RxArgs, token: CancellationToken) -> Result<()> {
    let mut cfg = base_config(&a)?;
    let iq = iq_config(&a)?;
    if let Some(meta) = &a.sigmf {
        cfg.source = SampleSource::Sigmf {
            meta: meta.clone(),
            track: a.track.clone(),
            iq: iq.clone(),
        };
        if !a.channel.is_empty() {
            let cfgs = channel_configs(&a, &cfg, meta, &iq)?;
            let session = cli::open_session(&a.zenoh, Role::Connector).await?;
            receiver::run_channels(session, cfgs, token).await?;
            return Ok(());
        }
    } else if let Some(address) = &a.rtl_tcp {
        cfg.source = rtl_source(&a, address, &cfg, iq)?;
    }
    cfg.check()?;
    if let Some(p) = &a.position {
        if cfg.scenario.geodetic_frame().is_none() {
            return Err(cli::usage_error(format!(
                "--position {p:?} reports latitude and longitude: the scenario needs a geodetic origin \
                 (origin_lat_deg, origin_lon_deg)"
            )));
        }
        cfg.position = Some(p.clone());
    }
    receiver::check_source(&cfg)?;
    let session = cli::open_session(&a.zenoh, Role::Connector).await?;
    receiver::run(session, cfg, token).await?;
    Ok(())
}

/// The scenario's receiver with the flags that every source shares.
fn base_config(a: &RxArgs) -> Result<ReceiverConfig> {
    let scenario = cli::load_scenario(a.config.as_deref())?;
    anyhow::ensure!(
        a.wait_s.is_finite() && a.wait_s >= 0.0,
        "--wait-s must be >= 0, got {}",
        a.wait_s
    );
    let mut cfg = ReceiverConfig::new(scenario, &a.receiver);
    cfg.seed = a.seed.unwrap_or(cfg.seed);
    cfg.rate_hz = a.rate;
    cfg.steps = a.steps;
    cfg.first_step = a.first_step;
    cfg.format = a.encoding.into();
    cfg.truth = a.truth;
    cfg.wait_for_subscriber = Duration::from_secs_f64(a.wait_s);
    cfg.publish_anyway = a.publish_anyway;
    cfg.wait_for_recorder = a.wait_recorder;
    cfg.endpoints = a.zenoh.connect_description();
    Ok(cfg)
}

/// How IQ becomes samples (SigMF and rtl_tcp alike).
fn iq_config(a: &RxArgs) -> Result<IqConfig> {
    let epoch = match &a.epoch {
        Some(e) => Some(Epoch::parse(e).ok_or_else(|| {
            cli::usage_error(format!(
                "--epoch {e:?} is not an RFC 3339 time (e.g. 2026-01-01T00:00:00Z)"
            ))
        })?),
        None => None,
    };
    Ok(IqConfig {
        integration_s: a.integration_s,
        search_hz: a.search_hz,
        iq_scale: a.iq_scale,
        epoch,
        channel: a.sigmf_channel,
        ..IqConfig::default()
    })
}

/// One receiver configuration per `--channel FREQ=FILE` of a wideband
/// recording, each checked.
fn channel_configs(
    a: &RxArgs,
    cfg: &ReceiverConfig,
    meta: &std::path::Path,
    iq: &IqConfig,
) -> Result<Vec<ReceiverConfig>> {
    let mut cfgs = Vec::new();
    for ch in &a.channel {
        let (freq, file) = ch
            .split_once('=')
            .and_then(|(f, p)| {
                f.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|f| f.is_finite() && *f > 0.0)
                    .map(|f| (f, p))
            })
            .ok_or_else(|| cli::usage_error(format!("--channel {ch:?}: expected FREQ=FILE, e.g. 100e6=a.toml")))?;
        let scenario = cli::load_scenario(Some(std::path::Path::new(file)))?;
        let width = 1.0 / a.integration_s;
        if (scenario.emitter.frequency_hz - freq).abs() > width {
            return Err(cli::usage_error(format!(
                "--channel {ch:?}: the scenario's emitter is at {} Hz, not {freq} Hz",
                scenario.emitter.frequency_hz
            )));
        }
        let mut c = cfg.clone();
        c.scenario = scenario;
        c.source = SampleSource::Sigmf {
            meta: meta.to_path_buf(),
            track: a.track.clone(),
            iq: IqConfig {
                emitter_frequency_hz: Some(freq),
                ..iq.clone()
            },
        };
        c.check()?;
        receiver::check_source(&c)?;
        cfgs.push(c);
    }
    Ok(cfgs)
}

/// The live rtl_tcp source: tuned to the receiver's centre frequency.
fn rtl_source(a: &RxArgs, address: &str, cfg: &ReceiverConfig, iq: IqConfig) -> Result<SampleSource> {
    let track = a
        .track
        .clone()
        .ok_or_else(|| cli::usage_error("--rtl-tcp needs the receiver's track: --track FILE".into()))?;
    let spec = cfg.scenario.receivers.iter().find(|r| r.id == a.receiver);
    let center = spec.map_or(0.0, |r| r.center_frequency_hz);
    let gain = match a.rtl_gain_db {
        Some(g) if g.is_finite() && (0.0..=100.0).contains(&g) => Some((g * 10.0).round() as u32),
        Some(g) => return Err(cli::usage_error(format!("--rtl-gain-db must be 0 to 100 dB, got {g}"))),
        None => None,
    };
    let stall = Duration::try_from_secs_f64(a.rtl_stall_s)
        .ok()
        .filter(|d| !d.is_zero())
        .ok_or_else(|| cli::usage_error(format!("--rtl-stall-s must be > 0, got {}", a.rtl_stall_s)))?;
    if !(a.rtl_rate.is_finite() && a.rtl_rate > 0.0 && a.rtl_rate < 1e8) {
        return Err(cli::usage_error(format!(
            "--rtl-rate must be > 0 S/s, got {}",
            a.rtl_rate
        )));
    }
    Ok(SampleSource::RtlTcp {
        rtl: RtlConfig {
            address: address.to_string(),
            commands: rtl_tcp::commands_for(center, a.rtl_rate, gain, a.rtl_ppm),
            sample_rate_hz: a.rtl_rate,
            stall_timeout: stall,
            reconnect_delay: Duration::from_secs(1),
            max_reconnects: a.rtl_reconnects,
            buffer_chunks: rtl_tcp::buffer_chunks(a.rtl_buffer_s, a.rtl_rate),
        },
        track,
        iq,
    })
}
