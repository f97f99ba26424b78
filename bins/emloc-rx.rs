//! `emloc-rx`: one drone receiver. Publishes its sample and its own track
//! each step on `emloc/v1/<scenario>/rx/<id>/sample`: simulated (the same
//! samples `emloc twin` uses for the same seed), or estimated from a SigMF
//! IQ recording (`--sigmf`, docs/SIGNALS.md).

use clap::Parser;

use emloc::tools::cli;
use emloc::tools::rx::{self, RxArgs};

#[derive(Parser)]
#[command(group(clap::ArgGroup::new("iq").args(["sigmf", "rtl_tcp"]).multiple(false)))]
#[command(
    name = "emloc-rx",
    version,
    about = "One drone receiver publishing its samples over zenoh: simulated, or from a SigMF IQ recording",
    long_about = "One drone receiver publishing its samples over zenoh. By default it simulates the scenario's \
receiver (the twin's samples for the seed). With --sigmf it reads a SigMF recording instead: per tick t_k it fits \
the emitter's tone in the IQ around t_k (--integration-s), publishes the complex envelope at t_k with its measured \
noise, and takes its position from the captures' core:geolocation or --track (docs/SIGNALS.md)."
)]
struct Args {
    #[command(flatten)]
    rx: RxArgs,
}

fn main() {
    let args = Args::parse();
    cli::init_tracing("info,zenoh=warn");
    emloc::tools::exit::finish("emloc-rx: ", cli::until_signal(|token| rx::run(args.rx, token)));
}
