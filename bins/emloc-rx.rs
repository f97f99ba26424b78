//! `emloc-rx`: one simulated drone receiver. Publishes its noisy sample of
//! Eq. 5 and its own track each step on `emloc/v1/<scenario>/rx/<id>/sample`
//! (the same samples `emloc twin` uses for the same seed).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;

use emloc::service::receiver::{self, ReceiverConfig, TruthPolicy};
use emloc::service::transport::{self, Role};
use emloc::tools::cli::{self, EncodingArg, ZenohArgs};

#[derive(Parser)]
#[command(
    name = "emloc-rx",
    version,
    about = "One simulated drone receiver publishing its samples over zenoh"
)]
struct Args {
    /// Scenario file (TOML); default: the built-in paper scenario.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Receiver id in the scenario (e.g. drone1).
    #[arg(long, short)]
    receiver: String,
    /// Samples per second of wall clock; default real time (1 / dt_s).
    #[arg(long, value_name = "HZ")]
    rate: Option<f64>,
    /// How many steps to publish, from --first-step on (a count: --first-step 101
    /// --steps 100 publishes steps 101 to 200); default the scenario's steps.
    #[arg(long, value_name = "N")]
    steps: Option<u32>,
    /// First step to publish (a receiver joining or restarting mid-run); the steps
    /// before it are skipped, the later ones are the same samples as from step 1.
    #[arg(long, value_name = "K")]
    first_step: Option<u32>,
    /// Run seed (the twin's run r uses the scenario seed + r); default the scenario's.
    #[arg(long, value_name = "S")]
    seed: Option<u64>,
    /// Payload encoding.
    #[arg(long, value_enum, default_value_t = EncodingArg::Bincode)]
    encoding: EncodingArg,
    /// Publish the truth topic: auto (only the scenario's first receiver), always, never.
    #[arg(long, default_value = "auto")]
    truth: TruthPolicy,
    /// Seconds to wait for a subscriber (the daemon) before failing with an
    /// error naming the endpoint (exit 1); see --publish-anyway.
    #[arg(long, value_name = "SECS", default_value_t = 30.0)]
    wait_s: f64,
    /// Publish even when no subscriber came within --wait-s (a warning, not
    /// an error).
    #[arg(long)]
    publish_anyway: bool,
    /// Wait (within --wait-s) for an emloc record of this scenario too
    /// before publishing, so that it records every sample: in peer mode a
    /// receiver reaches each subscriber over its own link, which it makes
    /// only after it found the daemon (docs/RECORDING.md).
    #[arg(long)]
    wait_recorder: bool,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

async fn run(a: Args) -> Result<()> {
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
    cfg.check()?;
    let token = cli::shutdown_token().context("installing the signal handlers")?;
    let session = transport::open(&(&a.zenoh).into(), Role::Connector)
        .await
        .with_context(|| format!("opening the zenoh session (connecting to {})", cfg.endpoints))?;
    receiver::run(session, cfg, token).await?;
    Ok(())
}

fn main() {
    let args = Args::parse();
    cli::init_tracing("info,zenoh=warn");
    let result = cli::runtime()
        .context("starting the runtime")
        .and_then(|rt| rt.block_on(run(args)));
    if let Err(e) = result {
        eprintln!("emloc-rx: error: {}", cli::error_line(&e));
        std::process::exit(cli::exit_code(&e));
    }
}
