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
    /// Steps to publish; default the scenario's steps.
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
    /// Seconds to wait for a subscriber (the daemon) before publishing anyway.
    #[arg(long, value_name = "SECS", default_value_t = 30.0)]
    wait_s: f64,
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
    cfg.check()?;
    let token = cli::shutdown_token().context("installing the signal handlers")?;
    let session = transport::open(&(&a.zenoh).into(), Role::Connector)
        .await
        .context("opening the zenoh session")?;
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
        eprintln!("emloc-rx: error: {e:#}");
        std::process::exit(cli::exit_code(&e));
    }
}
