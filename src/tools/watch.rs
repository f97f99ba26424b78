//! `emloc watch`: the flags of the estimate watcher
//! ([`crate::service::watch`]) and its start-up.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

#[derive(Args)]
pub struct WatchArgs {
    /// Scenario to watch; default: every scenario.
    #[arg(long)]
    pub scenario: Option<String>,
    /// Scenario file (TOML): watch the scenario it names (its name gives
    /// the topics). Not with --scenario; default: every scenario.
    #[arg(long, short, conflicts_with = "scenario")]
    pub config: Option<PathBuf>,
    /// Accepted, like every process's --seed, and checked; it changes
    /// nothing here: the watcher simulates and filters nothing (the seeds
    /// of the daemon and the receivers make the estimates).
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Seconds to wait for a zenoh peer (the daemon, or a router) before
    /// failing with an error that names the endpoints tried.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub wait_s: f64,
    /// Print each estimate as one JSON object per line (docs/WIRE.md).
    #[arg(long)]
    pub json: bool,
    /// Exit after N estimates.
    #[arg(long, value_name = "N")]
    pub count: Option<u64>,
    /// Exit after T seconds; an error if --count was given and not reached.
    #[arg(long, value_name = "T")]
    pub timeout_s: Option<f64>,
    #[command(flatten)]
    pub zenoh: crate::tools::cli::ZenohArgs,
}

/// `emloc watch`: print the live estimates until --count, --timeout-s or
/// Ctrl-C.
///
/// # Errors
/// A bad flag or scenario, no peer within --wait-s, --count not reached.
pub fn command(a: WatchArgs) -> Result<()> {
    crate::tools::cli::init_tracing("warn");
    let timeout = a
        .timeout_s
        .map(std::time::Duration::try_from_secs_f64)
        .transpose()
        .context("--timeout-s must be a number of seconds >= 0")?;
    let wait_for_peer =
        std::time::Duration::try_from_secs_f64(a.wait_s).context("--wait-s must be a number of seconds >= 0")?;
    let scenario = match &a.config {
        Some(_) => Some(crate::tools::cli::load_scenario_noted(a.config.as_ref())?.name),
        None => a.scenario,
    };
    let _ = a.seed; // accepted for uniformity (see its --help)
    let cfg = crate::service::watch::WatchConfig {
        scenario,
        json: a.json,
        count: a.count,
        timeout,
        wait_for_peer,
        endpoints: a.zenoh.connect_description(),
    };
    crate::tools::cli::networked(
        &a.zenoh,
        crate::service::transport::Role::Connector,
        |session, token| async move {
            crate::service::watch::run(session, cfg, token, &mut std::io::stdout(), &mut std::io::stderr()).await?;
            Ok(())
        },
    )
}
