//! `emloc record` and `emloc replay`: the flags and the runtime around
//! [`crate::service::record`] (docs/RECORDING.md).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};

use crate::model::scenario::Scenario;
use crate::service::record::{self, RecordConfig, ReplayConfig};
use crate::service::recording::{self, SampleLedger};
use crate::service::transport::{self, Role};
use crate::tools::cli::networked;

/// `emloc record`.
#[derive(Debug, Clone, clap::Args)]
pub struct RecordArgs {
    /// The MCAP file to write. It is written as FILE.partial and renamed to
    /// FILE when the recording ends (Ctrl-C, SIGTERM, --estimates,
    /// --duration-s), replacing FILE if it exists; a recorder that fails, or
    /// stops before anything came, leaves an existing FILE as it was.
    #[arg(long, short, value_name = "FILE")]
    pub out: PathBuf,
    /// Scenario file (TOML): record the scenario it names, and store the
    /// file in the recording (exports and replays then know the receivers
    /// and the geodetic origin). Not with --scenario.
    #[arg(long, short, value_name = "FILE", conflicts_with = "scenario")]
    pub config: Option<PathBuf>,
    /// Scenario to record, by name; default: every scenario.
    #[arg(long, value_name = "NAME")]
    pub scenario: Option<String>,
    /// The daemon's seed, noted in the recording's metadata (it changes
    /// nothing here; a replay needs a daemon with the same seed).
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Record the particle clouds too (large; left out by default).
    #[arg(long)]
    pub clouds: bool,
    /// Stop after N estimates.
    #[arg(long, value_name = "N")]
    pub estimates: Option<u64>,
    /// Stop after T seconds; default: until Ctrl-C.
    #[arg(long, value_name = "T")]
    pub duration_s: Option<f64>,
    /// Seconds to wait for a zenoh peer before failing.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub wait_s: f64,
    #[command(flatten)]
    pub zenoh: crate::tools::cli::ZenohArgs,
}

/// `emloc replay`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// The recording (MCAP) whose samples to publish.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// 0 (default): as fast as the daemon takes them (samples block on
    /// congestion: none is lost); 1: the recorded pace; 2: twice as fast.
    #[arg(long, value_name = "X", default_value_t = 0.0)]
    pub speed: f64,
    /// Publish under this scenario name instead of the recorded one (the
    /// payloads are re-encoded with the new name).
    #[arg(long, value_name = "NAME")]
    pub scenario: Option<String>,
    /// Do not publish the recorded truth (by default it goes out too, so a
    /// watcher shows the errors).
    #[arg(long)]
    pub no_truth: bool,
    /// Seconds to wait for a subscriber (the daemon) before failing.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub wait_s: f64,
    /// Do not collect the daemon's estimates and compare them with the
    /// recorded ones (by default a replay that does not reproduce them, or
    /// whose recording lacks samples they used, exits 1 saying so).
    #[arg(long)]
    pub no_compare: bool,
    #[command(flatten)]
    pub zenoh: crate::tools::cli::ZenohArgs,
}

fn secs(what: &str, v: f64) -> Result<Duration> {
    Duration::try_from_secs_f64(v).with_context(|| format!("{what} must be a number of seconds >= 0, got {v}"))
}

/// Run `emloc record`: prints what was recorded on stderr.
///
/// # Errors
/// A bad flag or scenario file, no peer, or the file's errors.
pub fn record_command(a: &RecordArgs) -> Result<()> {
    crate::tools::cli::init_tracing("warn");
    let (scenario, toml) = match &a.config {
        Some(p) => {
            let s = Scenario::from_file(p)?;
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            (Some(s.name), Some(text))
        }
        None => (a.scenario.clone(), None),
    };
    let cfg = RecordConfig {
        out: a.out.clone(),
        scenario,
        scenario_toml: toml,
        seed: a.seed,
        clouds: a.clouds,
        estimates: a.estimates,
        duration: a.duration_s.map(|v| secs("--duration-s", v)).transpose()?,
        wait_for_peer: secs("--wait-s", a.wait_s)?,
        endpoints: a.zenoh.connect_description(),
    };
    let report = networked(&a.zenoh, Role::Connector, |session, token| async move {
        eprintln!(
            "recording to {} (Ctrl-C stops and finishes the file)",
            cfg.out.display()
        );
        Ok(record::record(session, cfg, token).await?)
    })?;
    if report.kept_existing {
        eprintln!(
            "nothing recorded: {} left as it was (no message came before the recorder stopped)",
            a.out.display()
        );
        return Ok(());
    }
    eprintln!(
        "recorded {} messages to {}: {} samples, {} estimates, {} truth, {} health, {} clouds; {}",
        report.messages,
        a.out.display(),
        report.samples,
        report.estimates,
        report.truth,
        report.health,
        report.clouds,
        location_fix_note(report.location_fixes)
    );
    Ok(())
}

/// What a recording holds for Foxglove's map, in words.
pub fn location_fix_note(fixes: Option<u64>) -> String {
    match fixes {
        Some(n) => format!("{n} estimates as foxglove.LocationFix"),
        None => "no foxglove.LocationFix channel (it needs the scenario's geodetic origin: \
                 origin_lat_deg / origin_lon_deg; emloc record takes the scenario from --config FILE)"
            .to_string(),
    }
}

/// Run `emloc replay`: prints what was published, and the daemon's
/// counters, on stderr.
///
/// # Errors
/// A bad flag, an unreadable recording, no subscriber, transport errors.
pub fn replay_command(a: &ReplayArgs) -> Result<()> {
    crate::tools::cli::init_tracing("warn");
    let rec = recording::read(&a.file)?;
    if let Some(t) = &rec.truncated {
        eprintln!("warning: {}: {t}; replaying what it holds", a.file.display());
    }
    // samples the recorded estimates used and the file lacks: a replay
    // cannot reproduce those estimates (a recorder started after the
    // receivers, or without their --wait-recorder)
    let gaps = SampleLedger::of(&rec).gaps();
    for g in &gaps {
        eprintln!(
            "warning: {}: {g}: the replayed estimates will differ from the recorded ones from there on \
             (start the recorder before the receivers, and the receivers with --wait-recorder: docs/RECORDING.md)",
            a.file.display()
        );
    }
    let cfg = ReplayConfig {
        speed: a.speed,
        scenario: a.scenario.clone(),
        truth: !a.no_truth,
        wait_for_subscriber: secs("--wait-s", a.wait_s)?,
        compare: !a.no_compare,
        ..ReplayConfig::default()
    };
    let samples = rec.samples().count();
    let (rec_ref, cfg_ref) = (&rec, &cfg);
    let report = networked(&a.zenoh, Role::Connector, |session, token| async move {
        let r = record::replay(&session, rec_ref, cfg_ref, &token).await;
        transport::close(session).await;
        Ok(r?)
    })?;
    eprintln!(
        "replayed {} of {samples} samples and {} truth messages in {:.2} s{}",
        report.samples,
        report.truth,
        report.seconds,
        if report.cancelled { " (interrupted)" } else { "" }
    );
    for h in &report.daemon_health {
        eprintln!(
            "daemon of {}: {} samples received, {} used, {} rejected, {} overflowed, {} ticks merged, {} estimates",
            h.scenario,
            h.counters.received,
            h.counters.used,
            h.counters.rejected_total,
            h.overload.overflowed,
            h.overload.merged_ticks,
            h.estimates
        );
    }
    if report.daemon_health.is_empty() {
        eprintln!("no daemon answered a health query after the replay");
    }
    if report.cancelled || a.no_compare {
        return Ok(());
    }
    let lacking = match gaps.len() {
        0 => String::new(),
        n => format!("; the recording lacks samples its estimates used ({n} scenario(s), above)"),
    };
    match &report.comparison {
        Some(c) if c.reproduced() && gaps.is_empty() => {
            eprintln!(
                "estimates: all {} recorded ones came again, identical (byte for byte)",
                c.recorded
            );
            Ok(())
        }
        Some(c) => {
            let (scenario, seq) = c.first_difference.clone().unwrap_or_default();
            let first = if c.first_difference.is_some() {
                format!(", the first at {scenario} seq {seq}")
            } else {
                String::new()
            };
            bail!(
                "the replay did not reproduce the recording: {} of {} recorded estimates came again identical, \
                 {} differ and {} did not come{first}{lacking} (a daemon with another seed than the recorded \
                 run's, one that already had these steps, or a recorded run whose ticks closed on the clock: \
                 docs/RECORDING.md, Replay)",
                c.identical,
                c.recorded,
                c.came - c.identical,
                c.recorded - c.came
            )
        }
        None if !gaps.is_empty() => bail!("the replay cannot reproduce the recording{lacking}"),
        None => {
            eprintln!("estimates: the recording holds none to compare with");
            Ok(())
        }
    }
}
