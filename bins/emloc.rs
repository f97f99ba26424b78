//! `emloc`: the identical-twin experiment, the live demo, the estimate
//! watcher, the accuracy report, the benchmarks and a zenoh router. Each
//! command's flags and start-up live in its module of `emloc::tools`
//! (`tools::twin`, `tools::demo`, `tools::watch`, ...); its arm here calls it.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "emloc",
    version,
    about = "Locate a radio emitter from the samples of moving receivers (particle filter, offline or over zenoh)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the paper's identical-twin experiment (Sect. 5) and score it (Eq. 9).
    ///
    /// Simulates the truth of the scenario, adds the noise of Sect. 5.1, runs
    /// the filter and prints RMSE over all steps, over the second half, and
    /// the final error (mean / RMS over runs). Run r uses seed + r.
    Twin(emloc::tools::twin::TwinArgs),
    /// Benchmark the filter's inner loop against a scalar reference.
    ///
    /// Prints, for 1e3..1e6 particles, 4 receivers, the complex and the
    /// amplitude likelihood and 1 and 2 threads, the median time of the
    /// likelihood pass, of a whole step of Algorithm 1, and of a plain scalar
    /// loop (libm sin_cos) measured in the same run.
    Bench(emloc::tools::bench::BenchArgs),
    /// Regenerate docs/ACCURACY.md: every method on five geometries against
    /// the Cramér-Rao bound and the classical baselines, with plots.
    ///
    /// Run from the repository root (it reads config/ and writes docs/).
    Report(emloc::tools::report::ReportArgs),
    /// Print live estimates published by emloc-filterd.
    ///
    /// Subscribes to emloc/v1/<scenario>/estimate (every scenario by default;
    /// --scenario NAME, or the name in --config FILE) and prints one line per
    /// estimate, with the error against the truth topic when a receiver
    /// publishes it; --json prints each estimate message as one JSON object
    /// per line (fields: docs/WIRE.md). On stderr it says whether it reached
    /// a peer and whether a daemon answers; no peer within --wait-s is an
    /// error naming the endpoints tried (exit 1).
    Watch(emloc::tools::watch::WatchArgs),
    /// Run the streaming service on loopback and score it.
    ///
    /// Launches one emloc-filterd and one emloc-rx per receiver (the paper
    /// scenario: four) as child processes, shows the live estimates and ends
    /// with the error against the truth next to the offline twin's for the
    /// same seed. About 30 s with the defaults; Ctrl-C stops the children.
    Demo(emloc::tools::demo::DemoArgs),
    /// Load-test emloc-filterd as a child process on loopback.
    ///
    /// Generates N receivers around the paper's emitter, publishes their
    /// samples from one process tick by tick (at --rate, or as fast as the
    /// daemon takes them) for a fixed time, and reports samples published /
    /// used / not used, the rate assimilated, estimate latency (last sample of
    /// a tick to its estimate, p50/p99/max) and the daemon's RSS at start,
    /// end and peak. The soak: --receivers 32 --rate 50 --duration-s 30.
    /// --mode suite runs what emloc bench reports.
    Loadtest(emloc::tools::loadtest::LoadtestArgs),
    /// Record a scenario's samples, estimates, truth and health to an MCAP file.
    ///
    /// Subscribes to emloc/v1/<scenario>/** (every scenario by default) and
    /// stores each payload exactly as it arrived, one channel per topic, log
    /// time = arrival time (ns since the Unix epoch). With --config the
    /// scenario file is stored too. It writes FILE.partial; Ctrl-C, SIGTERM,
    /// --estimates N or --duration-s T finish it and rename it to FILE, so a
    /// recorder that fails never truncates an existing FILE, and one that is
    /// killed leaves a FILE.partial that reads up to its last whole record.
    /// The mcap CLI and Foxglove open it (docs/RECORDING.md).
    Record(emloc::tools::record::RecordArgs),
    /// Publish the samples of a recording to a daemon again.
    ///
    /// On the keys they were recorded on (or --scenario NAME), in recorded
    /// order and encoding, as fast as possible (default) or at the recorded
    /// pace times --speed. A daemon with the recording's seed then publishes
    /// the recorded estimates byte for byte. Ends with the daemon's counters.
    Replay(emloc::tools::record::ReplayArgs),
    /// Export estimates (points, 2-sigma ellipses) and receiver tracks as
    /// GeoJSON, KML, CSV or GPX.
    ///
    /// From a recording, or --live from a running daemon (written after
    /// --count N estimates, --timeout-s, or Ctrl-C). GeoJSON, KML and GPX
    /// need the scenario's geodetic origin (from the recording's scenario or
    /// --config); GeoJSON and KML take --local for planar metres instead.
    /// CSV: one row per estimate with the full covariance (header in
    /// docs/RECORDING.md). GPX (for handheld GNSS units): each receiver's
    /// track, the estimates as a track, and waypoints (--waypoints).
    Export(emloc::tools::export::ExportArgs),
    /// Serve a live map page of the streaming service (docs/WEB.md).
    ///
    /// Subscribes to the emloc topics (every scenario, or the one of
    /// --scenario / --config) and serves one page, built into the binary,
    /// that updates live over Server-Sent Events: the receivers and their
    /// tracks, the particle cloud, the estimate with its 1- and 2-sigma
    /// ellipses, the truth when a receiver publishes it, stage, ESS,
    /// status, per-receiver health, the error against the truth and the
    /// Cramér-Rao bound, and a scale bar. Open the printed URL; pan with
    /// the mouse, zoom with the wheel, F fits. Several browsers may watch
    /// at once; pages reconnect by themselves, and a restarted daemon is
    /// picked up again. Ctrl-C stops.
    Web(emloc::tools::web::WebArgs),
    /// Send live estimates to TAK as Cursor-on-Target events (docs/TAK.md).
    ///
    /// Subscribes to the estimates of the scenarios of --config (each needs
    /// a geodetic origin) and sends one CoT XML event per estimate to --cot
    /// udp://HOST:PORT (a datagram each; multicast works) or tcp://HOST:PORT
    /// (a TAK Server's CoT input; reconnects with backoff, a bounded queue
    /// in between). One marker per scenario (uid PREFIX-<scenario>), at the
    /// estimate's latitude and longitude, with ce / le from its covariance
    /// and the 2-sigma error ellipse. A bad --cot, a scenario without an
    /// origin or a TCP server that cannot be reached at start: one line,
    /// exit 2. Ctrl-C stops.
    Tak(emloc::tools::tak::TakArgs),
    /// Run a zenoh router, for a deployment over several hosts (docs/DEPLOY.md).
    ///
    /// The zenoh router of the zenoh crate, in this binary: no separate
    /// zenoh install. Receivers, daemons and watchers connect to it as
    /// clients (--mode client --connect tcp/<host>:7447). Routers joined by
    /// --connect form a mesh: a client of any router reaches every other
    /// router's clients; each router retries its --connect endpoints until
    /// they answer, so routers may start in any order. Loopback only by
    /// default (tcp/127.0.0.1:7447); multicast scouting is off. Prints where
    /// it listens and whom it connects to, then logs each router and peer
    /// that links up or goes away (RUST_LOG=warn silences that). Ctrl-C or
    /// SIGTERM stops it.
    Router(emloc::tools::router::RouterArgs),
    /// Start a scenario on a running emloc-filterd, without a restart.
    ///
    /// Validates FILE here first (exit 2 when it is not a valid scenario),
    /// then sends its text with a zenoh get on
    /// emloc/v1/<scenario>/declare to the nearest daemon started with
    /// --accept-declare. Prints the daemon's reply: one JSON line (scenario,
    /// seed, particles, keys) on stdout when the scenario runs (again
    /// declaring the same document is not an error); the daemon's message
    /// and exit 1 when it refuses (an invalid document, another document
    /// under that name, its --max-scenarios reached), or when no daemon
    /// answers within --timeout-s (docs/WIRE.md, docs/OPERATIONS.md).
    Declare(emloc::tools::declare::DeclareArgs),
}

fn main() {
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Demo(_) | Command::Loadtest(_)) {
        // the commands with children keep EPIPE as an error, so they still
        // clean up; the others end quietly when their reader goes away
        emloc::tools::cli::default_sigpipe();
    }
    let result = match cli.command {
        Command::Twin(a) => emloc::tools::twin::command(a),
        Command::Bench(a) => emloc::tools::bench::command(a),
        Command::Report(a) => emloc::tools::report::command(a),
        Command::Watch(a) => emloc::tools::watch::command(a),
        Command::Demo(a) => emloc::tools::demo::command(a),
        Command::Loadtest(a) => emloc::tools::mesh::command(a),
        Command::Record(a) => emloc::tools::record::record_command(&a),
        Command::Replay(a) => emloc::tools::record::replay_command(&a),
        Command::Export(a) => emloc::tools::export::command(&a),
        Command::Web(a) => emloc::tools::web::command(a),
        Command::Tak(a) => emloc::tools::tak::command(&a),
        Command::Router(a) => emloc::tools::router::command(&a),
        Command::Declare(a) => emloc::tools::declare::command(a),
    };
    // 2 for a bad scenario (or flag overriding it), 1 for the rest
    emloc::tools::exit::finish("", result);
}
