//! `emloc-filterd`: the filter daemon. Subscribes to every receiver of the
//! scenario, assimilates each sample as it arrives and publishes an
//! estimate per tick on `emloc/v1/<scenario>/estimate`, until SIGINT/SIGTERM.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;

use emloc::service::daemon::{self, DaemonConfig};
use emloc::service::transport::{self, Role};
use emloc::tools::cli::{self, EncodingArg, ZenohArgs};

#[derive(Parser)]
#[command(
    name = "emloc-filterd",
    version,
    about = "The particle-filter daemon: receiver samples in, position estimates out, over zenoh",
    long_about = "The particle-filter daemon: receiver samples in, position estimates out, over zenoh.\n\n\
        A tick (step k) closes, and its estimate is published, when every receiver of the scenario \
        has delivered it, when the missing ones have moved on to later steps, or daemon.tick_timeout_s \
        after its first sample. Runs until SIGINT or SIGTERM."
)]
struct Args {
    /// Scenario file (TOML); default: the built-in paper scenario.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Run seed of the filter (the twin's run r uses the scenario seed + r); default the scenario's.
    #[arg(long, value_name = "S")]
    seed: Option<u64>,
    /// Encoding of the published estimates (samples are decoded by their own).
    #[arg(long, value_enum, default_value_t = EncodingArg::Bincode)]
    encoding: EncodingArg,
    /// Checkpoint file: restored on start when valid (else refused, with the reason, and a
    /// fresh start), written every daemon.checkpoint_every_s and on shutdown.
    #[arg(long, value_name = "PATH")]
    checkpoint: Option<PathBuf>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

async fn run(a: Args) -> Result<()> {
    let scenario = cli::load_scenario(a.config.as_deref())?;
    let mut cfg = DaemonConfig::new(scenario);
    cfg.seed = a.seed.unwrap_or(cfg.seed);
    cfg.format = a.encoding.into();
    if let Some(path) = &a.checkpoint {
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
        anyhow::ensure!(
            dir.is_none_or(|d| d.is_dir()),
            "--checkpoint {}: its directory does not exist",
            path.display()
        );
    }
    cfg.checkpoint = a.checkpoint;
    let token = cli::shutdown_token().context("installing the signal handlers")?;
    let session = transport::open(&(&a.zenoh).into(), Role::Listener)
        .await
        .context("opening the zenoh session")?;
    daemon::run(session, cfg, token).await?;
    Ok(())
}

fn main() {
    let args = Args::parse();
    cli::init_tracing("info,zenoh=warn");
    let result = cli::runtime()
        .context("starting the runtime")
        .and_then(|rt| rt.block_on(run(args)));
    if let Err(e) = result {
        eprintln!("emloc-filterd: error: {e:#}");
        std::process::exit(cli::exit_code(&e));
    }
}
