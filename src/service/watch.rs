//! Watching live estimates: subscribe to `emloc/v1/<scenario>/estimate`
//! (every scenario by default) and the matching truth topic, and print one
//! line per estimate: human-readable with the error against the truth when
//! the truth of that step has been seen, or (`--json`) the estimate message
//! as one JSON object per line, exactly the fields of
//! [`crate::service::wire::EstimateMsg`] (docs/WIRE.md).

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::service::keys::{self, Topics};
use crate::service::transport::{self, Session, TransportError};
use crate::service::wire::{EstimateMsg, TruthMsg};

/// What to watch and when to stop.
#[derive(Debug, Clone, Default)]
pub struct WatchConfig {
    /// One scenario, or every scenario.
    pub scenario: Option<String>,
    /// Print JSON lines instead of text.
    pub json: bool,
    /// Stop after this many estimates.
    pub count: Option<u64>,
    /// Stop after this long.
    pub timeout: Option<Duration>,
}

/// How watching failed.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("writing the output: {0}")]
    Io(#[from] std::io::Error),
    #[error("timed out after {seconds} s with {got} of {want} estimates")]
    Timeout { seconds: f64, got: u64, want: u64 },
}

/// What was watched.
#[derive(Debug, Clone, Default)]
pub struct WatchReport {
    pub estimates: u64,
    /// Payloads that did not decode.
    pub undecodable: u64,
    pub last: Option<EstimateMsg>,
}

/// One human-readable line for an estimate; with the truth position, the
/// error (estimate minus truth) in x and y.
pub fn format_estimate(e: &EstimateMsg, truth_m: Option<[f64; 3]>) -> String {
    let sd = |i: usize| e.cov_m2[i][i].max(0.0).sqrt();
    let err = match truth_m {
        Some(g) => format!("  err x {:>8.1} y {:>8.1} m", e.mean_m[0] - g[0], e.mean_m[1] - g[1]),
        None => String::new(),
    };
    format!(
        "{} k {:>4} t {:>7.1} s  x {:>10.1} y {:>10.1} m  sd {:>7.1} {:>7.1} m{}  ess {:>6.1}/{}  rx {}  {}",
        e.scenario,
        e.seq,
        e.t_s,
        e.mean_m[0],
        e.mean_m[1],
        sd(0),
        sd(1),
        err,
        e.ess,
        e.particles,
        e.receivers.len(),
        e.status
    )
}

/// Print estimates to `out` until `cfg.count` estimates, `cfg.timeout`, or
/// cancellation; then close `session`.
///
/// # Errors
/// [`WatchError::Timeout`] when a count was asked for and not reached in
/// time; transport and output errors.
pub async fn run(
    session: Session,
    cfg: WatchConfig,
    token: CancellationToken,
    out: &mut (dyn Write + Send),
) -> Result<WatchReport, WatchError> {
    let result = watch(&session, &cfg, &token, out).await;
    transport::close(session).await;
    result
}

async fn watch(
    session: &Session,
    cfg: &WatchConfig,
    token: &CancellationToken,
    out: &mut (dyn Write + Send),
) -> Result<WatchReport, WatchError> {
    let (estimate_key, truth_key) = match &cfg.scenario {
        Some(s) => {
            let t = Topics::new(s).map_err(TransportError::from)?;
            (t.estimate(), t.truth())
        }
        None => (keys::all_estimates(), keys::all_truths()),
    };
    let estimates = transport::subscribe(session, estimate_key.clone()).await?;
    let truths = transport::subscribe(session, truth_key).await?;
    let connected = transport::wait_for_peer(session, Duration::from_secs(10), token).await;
    info!(key = %estimate_key, connected, "watching");
    let deadline = cfg.timeout.map(|t| tokio::time::Instant::now() + t);
    let mut report = WatchReport::default();
    // truth by scenario and step, the most recent few hundred
    let mut truth: HashMap<String, BTreeMap<u64, [f64; 3]>> = HashMap::new();
    loop {
        if cfg.count.is_some_and(|n| report.estimates >= n) {
            break;
        }
        tokio::select! {
            biased;
            _ = token.cancelled() => break,
            _ = sleep_until(deadline) => {
                if let Some(want) = cfg.count {
                    return Err(WatchError::Timeout {
                        seconds: cfg.timeout.unwrap_or_default().as_secs_f64(),
                        got: report.estimates,
                        want,
                    });
                }
                break;
            }
            r = truths.recv() => {
                let Some(r) = r else { break };
                if let Ok(t) = r.decode::<TruthMsg>() {
                    let m = truth.entry(t.scenario).or_default();
                    m.insert(t.seq, t.position_m);
                    while m.len() > 512 {
                        m.pop_first();
                    }
                }
            }
            r = estimates.recv() => {
                let Some(r) = r else { break };
                match r.decode::<EstimateMsg>() {
                    Ok(e) => {
                        if cfg.json {
                            writeln!(out, "{}", serde_json::to_string(&e).expect("an estimate serialises"))?;
                        } else {
                            let g = truth.get(&e.scenario).and_then(|m| m.get(&e.seq)).copied();
                            writeln!(out, "{}", format_estimate(&e, g))?;
                        }
                        out.flush()?;
                        report.estimates += 1;
                        report.last = Some(e);
                    }
                    Err(err) => {
                        report.undecodable += 1;
                        warn!(key = %r.key, reason = %err, "undecodable estimate");
                    }
                }
            }
        }
    }
    Ok(report)
}

async fn sleep_until(deadline: Option<tokio::time::Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}
