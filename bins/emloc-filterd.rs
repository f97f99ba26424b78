//! `emloc-filterd`: the filter daemon. Runs one isolated filter per
//! scenario (one, several files, a directory of them, or declared at run
//! time), on a bounded pool of filter threads; each subscribes to its
//! receivers, assimilates each sample as it arrives and publishes an
//! estimate per tick on `emloc/v1/<scenario>/estimate`, until SIGINT/SIGTERM.

use anyhow::Result;
use clap::Parser;
use tokio_util::sync::CancellationToken;

use emloc::tools::cli;
use emloc::tools::filterd::{self, FilterdArgs};

#[derive(Parser)]
#[command(
    name = "emloc-filterd",
    version,
    about = "The particle-filter daemon: receiver samples in, position estimates out, over zenoh",
    long_about = "The particle-filter daemon: receiver samples in, position estimates out, over zenoh.\n\n\
        A tick (step k) closes, and its estimate is published, when every receiver of the scenario \
        has delivered it, when the missing ones have moved on to later steps, or daemon.tick_timeout_s \
        after its first sample. Runs until SIGINT or SIGTERM.\n\n\
        One daemon runs many scenarios: --config more than once, or a directory of *.toml files. \
        Each has its own topics, health, queue, checkpoint (--checkpoint-dir) and overload policy; \
        their filters share --filter-threads threads, taking turns round-robin (a scenario with \
        samples queued takes them for a few ms, then the next one's turn comes), so a heavy \
        scenario delays a light one by at most one turn, and the estimates are the same whatever \
        the number of threads. With --accept-declare, more scenarios can be started at run time: \
        `emloc declare FILE` (docs/OPERATIONS.md).\n\n\
        Failover (docs/OPERATIONS.md): while it serves a scenario the daemon holds the zenoh \
        liveliness token emloc/v1/<scenario>/daemon/primary/<id>. Started with somewhere to connect \
        to (--connect, --zenoh-config, --mode client), it first waits for a link (at most 1 s); if a \
        peer then shows a live primary token of a scenario, it stands by for that scenario instead of \
        serving it. With --standby it always starts standing by."
)]
struct Args {
    #[command(flatten)]
    daemon: FilterdArgs,
}

async fn run(a: Args, token: CancellationToken) -> Result<()> {
    let plan = filterd::plan(&a.daemon)?;
    filterd::run(plan, &a.daemon.zenoh, token).await
}

fn main() {
    let args = Args::parse();
    cli::init_tracing("info,zenoh=warn");
    emloc::tools::exit::finish("emloc-filterd: ", cli::until_signal(|token| run(args, token)));
}
