//! `emloc declare FILE`: start a scenario on a running daemon without a
//! restart. The file is validated here first, by the function the daemon
//! uses for `--config` files and for declarations, so a bad file fails
//! before anything is sent (exit status 2); then its text goes as the
//! payload of a zenoh `get` on `emloc/v1/<scenario>/declare`
//! (docs/WIRE.md). The daemon's reply is printed: its JSON on stdout when
//! it runs the scenario, its message on stderr (and exit status 1) when it
//! refuses, or when no daemon answers.

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use crate::model::scenario::ScenarioError;
use crate::service::keys::Topics;
use crate::service::transport::{self, Role};
use crate::service::wire::{self, DeclareErrorMsg, DeclaredMsg, Format};
use crate::tools::cli::{self, ZenohArgs};

/// Encoding sent with the document (the daemon reads it as UTF-8 TOML
/// whatever it says).
pub const DOCUMENT_ENCODING: &str = "application/toml";

/// `emloc declare`.
#[derive(Debug, Clone, clap::Args)]
pub struct DeclareArgs {
    /// The scenario file (TOML) to run; its `name` is the scenario's key.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// Seconds to wait for a peer and for the daemon's reply (the
    /// declaration is repeated while no daemon has answered: it is
    /// idempotent).
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub timeout_s: f64,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// `emloc declare` from its flags: [`send`] with the reply on stdout.
///
/// # Errors
/// As [`send`].
pub fn command(a: DeclareArgs) -> Result<()> {
    cli::init_tracing("warn");
    cli::runtime()
        .context("starting the runtime")
        .and_then(|rt| rt.block_on(send(&a, &mut std::io::stdout())))
}

/// Run `emloc declare`: the daemon's reply on `out` (one JSON line), a
/// summary on stderr.
///
/// # Errors
/// The file's [`ScenarioError`] (exit status 2); no peer; no reply within
/// `--timeout-s`; the daemon's refusal, with its message.
pub async fn send(a: &DeclareArgs, out: &mut impl Write) -> Result<()> {
    let timeout = Duration::try_from_secs_f64(a.timeout_s)
        .ok()
        .filter(|t| !t.is_zero())
        .with_context(|| format!("--timeout-s must be a number of seconds > 0, got {}", a.timeout_s))?;
    let scenario = cli::load_scenario(Some(&a.file))?;
    let text = std::fs::read(&a.file).map_err(|e| ScenarioError::Io {
        path: a.file.display().to_string(),
        reason: e.to_string(),
    })?;
    let key = Topics::new(&scenario.name)?.declare();
    let session = cli::open_session(&a.zenoh, Role::Connector).await?;
    let result = exchange(&session, &key, text, timeout, a).await;
    transport::close(session).await;
    let replies = result?;
    let mut refused = Vec::new();
    for r in replies {
        match r {
            Ok(ok) => match ok.decode::<DeclaredMsg>() {
                Ok(m) => {
                    let line = String::from_utf8_lossy(&wire::encode(&m, Format::Json)?).into_owned();
                    writeln!(out, "{line}")?;
                    eprintln!(
                        "{} scenario {} on daemon {}: seed {}, {} particles; estimates on {}, health on {}",
                        if m.created {
                            "started"
                        } else {
                            "already running (same document):"
                        },
                        m.scenario,
                        m.served_by,
                        m.seed,
                        m.particles,
                        m.keys.estimate,
                        m.keys.health
                    );
                }
                Err(e) => refused.push(format!(
                    "an unreadable reply ({e}): {}",
                    String::from_utf8_lossy(&ok.payload)
                )),
            },
            Err(err) => refused.push(match err.decode::<DeclareErrorMsg>() {
                Ok(m) => format!("the daemon refused {} ({}): {}", m.scenario, m.reason, m.message),
                Err(_) => format!("the daemon refused it: {}", String::from_utf8_lossy(&err.payload)),
            }),
        }
    }
    if !refused.is_empty() {
        bail!("{}", refused.join("; "));
    }
    Ok(())
}

/// Wait for a peer, then declare until a daemon answers or `timeout`.
async fn exchange(
    session: &transport::Session,
    key: &str,
    text: Vec<u8>,
    timeout: Duration,
    a: &DeclareArgs,
) -> Result<Vec<Result<transport::Received, transport::Received>>> {
    let started = Instant::now();
    let never = tokio_util::sync::CancellationToken::new();
    if !transport::wait_for_peer(session, timeout, &never).await {
        bail!(
            "no zenoh peer at {} after {} s (declaring on {key}): is emloc-filterd running there?",
            a.zenoh.connect_description(),
            a.timeout_s
        );
    }
    loop {
        let left = timeout.saturating_sub(started.elapsed());
        if left.is_zero() {
            bail!(
                "no daemon answered the declaration on {key} within {} s: is an emloc-filterd with \
                 --accept-declare reachable (and, with TLS, is this identity an admin)?",
                a.timeout_s
            );
        }
        let replies = transport::query(session, key.to_string(), text.clone(), DOCUMENT_ENCODING, left).await?;
        if !replies.is_empty() {
            return Ok(replies);
        }
        // no queryable known yet (declarations still travelling): again
        tokio::time::sleep(Duration::from_millis(200).min(left)).await;
    }
}
