//! What the binaries share: the zenoh and encoding flags, scenario loading,
//! tracing from `RUST_LOG`, a multi-thread runtime, and SIGINT/SIGTERM as a
//! cancellation token. Kept here so `emloc-rx`, `emloc-filterd` and `emloc`
//! stay a few lines around one library call.

use std::path::{Path, PathBuf};

use tokio_util::sync::CancellationToken;

use crate::model::scenario::{Scenario, ScenarioError};
use crate::service::transport::{self, Mode, Role, Session, ZenohOptions, DEFAULT_ENDPOINT};
use crate::service::wire::Format;

/// The zenoh flags of every networked command.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// zenoh mode: peer (default) or client (through a router: emloc router, or zenohd).
    #[arg(long, value_name = "MODE")]
    pub mode: Option<Mode>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7448 (repeatable).
    /// Default for receivers and watchers: tcp/127.0.0.1:7448.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint to listen on (repeatable). Default for the daemon:
    /// tcp/127.0.0.1:7448; for the others an ephemeral loopback port.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// zenoh JSON5 configuration that replaces the loopback defaults
    /// (see config/zenoh/); --mode/--connect/--listen still override it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

impl ZenohArgs {
    /// Where a connecting process dials, in words for messages: the
    /// `--connect` endpoints, else those of `--zenoh-config FILE`, else
    /// [`DEFAULT_ENDPOINT`].
    pub fn connect_description(&self) -> String {
        if !self.connect.is_empty() {
            self.connect.join(", ")
        } else if let Some(f) = &self.zenoh_config {
            format!("the connect endpoints of {}", f.display())
        } else {
            DEFAULT_ENDPOINT.to_string()
        }
    }
}

impl From<&ZenohArgs> for ZenohOptions {
    fn from(a: &ZenohArgs) -> Self {
        Self {
            mode: a.mode,
            connect: a.connect.clone(),
            listen: a.listen.clone(),
            config_file: a.zenoh_config.clone(),
        }
    }
}

/// `--encoding bincode|json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum EncodingArg {
    /// bincode 2, fixed-width little-endian (docs/WIRE.md).
    #[default]
    Bincode,
    /// One JSON object per message.
    Json,
}

impl From<EncodingArg> for Format {
    fn from(e: EncodingArg) -> Self {
        match e {
            EncodingArg::Bincode => Format::Bincode,
            EncodingArg::Json => Format::Json,
        }
    }
}

/// The scenario file, or the built-in paper scenario.
///
/// # Errors
/// [`ScenarioError`] naming the file and field.
pub fn load_scenario(path: Option<&Path>) -> Result<Scenario, ScenarioError> {
    match path {
        Some(p) => Scenario::from_file(p),
        None => Ok(Scenario::paper()),
    }
}

/// One `note: <origin>: <key>: <why>` line per key of `s` that the filter
/// in force does not use and that is not an error
/// ([`Scenario::unused_keys`]); `path` names the file (none: the built-in
/// paper scenario).
pub fn scenario_notes(s: &Scenario, path: Option<&Path>) -> Vec<String> {
    let origin = path.map_or("the built-in paper scenario".to_string(), |p| p.display().to_string());
    s.unused_keys()
        .iter()
        .filter(|u| !u.error)
        .map(|u| format!("note: {origin}: {u}"))
        .collect()
}

/// Directives added to the default log filter: zenoh's connection
/// orchestrator warns on every retry of a peer that starts before its
/// daemon, which is expected here (emloc says so itself, once).
pub const QUIET_ZENOH: &str = "zenoh::net::runtime::orchestrator=error";

/// A flag's value or an input file that cannot be used, as one line:
/// exit status 2, like a bad scenario ([`crate::tools::exit::code`]).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

/// An error that exits 2, like a bad scenario.
pub fn usage_error(message: String) -> anyhow::Error {
    BadInput(message).into()
}

/// An error and its causes on one line, each said once: what the binaries
/// print after `error: `. The library's error types put their cause in
/// their own message (so that a log line with `%e` says why), and also
/// expose it as their source; anyhow's `{:#}` prints both, so the cause
/// came twice ("...: No such file or directory (os error 2): No such file
/// or directory (os error 2)"). Here a cause whose text the line already
/// holds is left out.
pub fn error_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if text.is_empty() || line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

/// Restore the default SIGPIPE action, so `emloc twin | head -1` ends
/// quietly instead of panicking in `println!` on the closed pipe.
pub fn default_sigpipe() {
    // SAFETY: setting a signal's disposition to SIG_DFL at start-up, before
    // any thread is spawned, has no memory-safety preconditions.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Log to stderr, filtered by `RUST_LOG` (default: `default_filter` plus
/// [`QUIET_ZENOH`]).
pub fn init_tracing(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(format!("{default_filter},{QUIET_ZENOH}")));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

/// The multi-thread tokio runtime zenoh needs.
///
/// # Errors
/// The runtime's I/O error.
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().enable_all().build()
}

/// A token cancelled on the first SIGINT or SIGTERM (call inside the
/// runtime). Library loops select on it, close their session and return,
/// so nothing of zenoh runs while the process exits.
///
/// # Errors
/// The I/O error of installing a signal handler.
pub fn shutdown_token() -> std::io::Result<CancellationToken> {
    use tokio::signal::unix::{signal, SignalKind};
    let token = CancellationToken::new();
    let mut int = signal(SignalKind::interrupt())?;
    let mut term = signal(SignalKind::terminate())?;
    let t = token.clone();
    tokio::spawn(async move {
        let name = tokio::select! {
            _ = int.recv() => "SIGINT",
            _ = term.recv() => "SIGTERM",
        };
        tracing::info!(signal = name, "shutting down");
        t.cancel();
    });
    Ok(token)
}

/// [`load_scenario`], with a note on stderr for each key the file sets
/// that the filter does not use ([`scenario_notes`]).
///
/// # Errors
/// The file's [`ScenarioError`].
pub fn load_scenario_noted(path: Option<&PathBuf>) -> anyhow::Result<Scenario> {
    let s = load_scenario(path.map(|p| p.as_path()))?;
    for note in scenario_notes(&s, path.map(|p| p.as_path())) {
        eprintln!("{note}");
    }
    Ok(s)
}

/// The start-up every long-running command shares: the multi-thread
/// runtime, a token cancelled on SIGINT or SIGTERM, and `body` run to its
/// end on them. The one place the recipe is written.
///
/// # Errors
/// Starting the runtime, installing the signal handlers, or `body`'s.
pub fn until_signal<T, F, Fut>(body: F) -> anyhow::Result<T>
where
    F: FnOnce(CancellationToken) -> Fut,
    Fut: std::future::Future<Output = anyhow::Result<T>>,
{
    use anyhow::Context;
    runtime().context("starting the runtime")?.block_on(async {
        let token = shutdown_token().context("installing the signal handlers")?;
        body(token).await
    })
}

/// Open the zenoh session of `zenoh`'s flags as `role`; a connecting
/// process's error says where it dialled.
///
/// # Errors
/// The transport's, with that context.
pub async fn open_session(zenoh: &ZenohArgs, role: Role) -> anyhow::Result<Session> {
    use anyhow::Context;
    let opened = transport::open(&zenoh.into(), role).await;
    match role {
        Role::Connector => opened.with_context(|| {
            format!(
                "opening the zenoh session (connecting to {})",
                zenoh.connect_description()
            )
        }),
        _ => opened.context("opening the zenoh session"),
    }
}

/// [`until_signal`] with the zenoh session opened first: what a networked
/// command's arm is, in one call.
///
/// # Errors
/// As [`until_signal`] and [`open_session`], or `body`'s.
pub fn networked<T, F, Fut>(zenoh: &ZenohArgs, role: Role, body: F) -> anyhow::Result<T>
where
    F: FnOnce(Session, CancellationToken) -> Fut,
    Fut: std::future::Future<Output = anyhow::Result<T>>,
{
    until_signal(|token| async move {
        let session = open_session(zenoh, role).await?;
        body(session, token).await
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct T {
        #[command(flatten)]
        z: ZenohArgs,
    }

    #[test]
    fn zenoh_flags_parse_into_options() {
        let t = T::try_parse_from(["t", "--mode", "client", "--connect", "tcp/a:1", "--connect", "tcp/b:2"]).unwrap();
        let o = ZenohOptions::from(&t.z);
        assert_eq!(o.mode, Some(Mode::Client));
        assert_eq!(o.connect, vec!["tcp/a:1", "tcp/b:2"]);
        assert!(T::try_parse_from(["t", "--mode", "bogus"]).is_err());
    }

    #[test]
    fn an_error_line_says_each_cause_once() {
        #[derive(Debug, thiserror::Error)]
        #[error("{path}: {source}")]
        struct Shown {
            path: String,
            source: std::io::Error,
        }
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = anyhow::Error::new(Shown {
            path: "x.mcap".into(),
            source: io,
        })
        .context("reading the recording");
        assert_eq!(
            format!("{e:#}"),
            "reading the recording: x.mcap: no such file: no such file"
        );
        assert_eq!(error_line(&e), "reading the recording: x.mcap: no such file");
        // a cause that its context does not print is kept
        let e = anyhow::anyhow!("port 7448 is taken").context("starting the daemon");
        assert_eq!(error_line(&e), "starting the daemon: port 7448 is taken");
    }

    #[test]
    fn default_scenario_is_the_paper() {
        assert_eq!(load_scenario(None).unwrap().name, "paper");
        let e = load_scenario(Some(Path::new("/nonexistent.toml")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent.toml"), "{e}");
    }
}
