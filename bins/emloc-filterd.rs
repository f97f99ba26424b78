//! `emloc-filterd`: the filter daemon. Subscribes to every receiver of the
//! scenario, assimilates each sample as it arrives and publishes an
//! estimate per tick on `emloc/v1/<scenario>/estimate`, until SIGINT/SIGTERM.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Parser;

use emloc::service::daemon::failover::FailoverConfig;
use emloc::service::daemon::{self, DaemonConfig};
use emloc::service::transport::{self, Mode, Role};
use emloc::tools::cli::{self, EncodingArg, ZenohArgs};

#[derive(Parser)]
#[command(
    name = "emloc-filterd",
    version,
    about = "The particle-filter daemon: receiver samples in, position estimates out, over zenoh",
    long_about = "The particle-filter daemon: receiver samples in, position estimates out, over zenoh.\n\n\
        A tick (step k) closes, and its estimate is published, when every receiver of the scenario \
        has delivered it, when the missing ones have moved on to later steps, or daemon.tick_timeout_s \
        after its first sample. Runs until SIGINT or SIGTERM.\n\n\
        Failover (docs/OPERATIONS.md): while it serves the scenario the daemon holds the zenoh \
        liveliness token emloc/v1/<scenario>/daemon/primary/<id>. Started with somewhere to connect to \
        (--connect, --zenoh-config, --mode client), it first waits for a link (at most 1 s); if a peer then shows a live \
        primary token it stands by instead of serving. With --standby it always starts standing by."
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
    /// Stand by: neither subscribe nor publish while a primary daemon of the scenario is alive
    /// (its liveliness token emloc/v1/<scenario>/daemon/primary/<id>); take over, from the
    /// --checkpoint file as the primary left it if it is shared, when no primary has been alive
    /// for --takeover-after-s and no live standby has a smaller --daemon-id. Give it the
    /// primary's scenario flags.
    #[arg(long)]
    standby: bool,
    /// Seconds without a live primary before a standby takes over (from its start, or from the
    /// primary's disappearance).
    #[arg(long, value_name = "S", default_value_t = daemon::failover::DEFAULT_TAKEOVER_AFTER.as_secs_f64())]
    takeover_after_s: f64,
    /// This daemon's id in its liveliness tokens (letters, digits, '-', '_'; unique among the
    /// scenario's daemons; of several standbys the smallest takes over); default the zenoh
    /// session id.
    #[arg(long, value_name = "ID")]
    daemon_id: Option<String>,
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
    anyhow::ensure!(
        a.takeover_after_s.is_finite() && a.takeover_after_s >= 0.0,
        "--takeover-after-s {}: not a number of seconds >= 0",
        a.takeover_after_s
    );
    if let Some(id) = &a.daemon_id {
        emloc::model::scenario::check_key_chunk(id)
            .map_err(|reason| anyhow::anyhow!("--daemon-id {id:?}: {reason}"))?;
    }
    let failover = FailoverConfig {
        daemon_id: a.daemon_id,
        standby: a.standby,
        takeover_after: Duration::from_secs_f64(a.takeover_after_s),
        // somewhere to connect to: another daemon may be found there
        discover: if a.zenoh.connect.is_empty() && a.zenoh.zenoh_config.is_none() && a.zenoh.mode != Some(Mode::Client)
        {
            Duration::ZERO
        } else {
            daemon::failover::DISCOVERY
        },
    };
    let token = cli::shutdown_token().context("installing the signal handlers")?;
    let session = transport::open(&(&a.zenoh).into(), Role::Listener)
        .await
        .context("opening the zenoh session")?;
    let result = daemon::failover::serve_scenario(&session, cfg, &failover, &token).await;
    transport::close(session).await;
    result?;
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
