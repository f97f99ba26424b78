//! `emloc router`: a zenoh router in this binary, so that a deployment
//! over several hosts needs no separate zenoh install (docs/DEPLOY.md).
//!
//! Routers joined by `--connect` form a mesh: a client (receiver, daemon,
//! watcher) connected to any router reaches the subscribers of every other
//! one. Each router retries its `--connect` endpoints forever, so the mesh
//! forms whatever order the routers start in. The zenoh side is
//! [`Role::Router`] in [`crate::service::transport`]; here are the flags,
//! the start-up lines and the watch over who is linked.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use tokio_util::sync::CancellationToken;

use crate::service::transport::{self, Mode, Neighbours, Role, Session, ZenohOptions};

/// How often the router looks at who it is linked to (a local look-up).
pub const POLL_INTERVAL: Duration = Duration::from_millis(500);

/// `emloc router`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RouterArgs {
    /// Endpoint to listen on (repeatable). Default tcp/127.0.0.1:7447
    /// (loopback only); e.g. tcp/0.0.0.0:7447 to serve other hosts.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Another router to join into a mesh (repeatable), e.g.
    /// tcp/10.0.0.2:7447. Retried until it answers, so routers may start
    /// in any order.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// zenoh JSON5 configuration that replaces the loopback defaults (the
    /// mode is router whatever the file says); --listen and --connect
    /// still override it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

impl From<&RouterArgs> for ZenohOptions {
    fn from(a: &RouterArgs) -> Self {
        Self {
            mode: Some(Mode::Router),
            connect: a.connect.clone(),
            listen: a.listen.clone(),
            config_file: a.zenoh_config.clone(),
        }
    }
}

/// Run `emloc router` until SIGINT or SIGTERM.
///
/// # Errors
/// A bad endpoint or file, an endpoint that cannot be bound, or the
/// runtime's errors.
pub fn command(a: &RouterArgs) -> Result<()> {
    crate::tools::cli::init_tracing("info,zenoh=warn");
    crate::tools::cli::until_signal(|token| async move {
        let config = transport::build_config(&a.into(), Role::Router)?;
        let endpoints = transport::configured_endpoints(&config, Mode::Router);
        let session = transport::open_config(config).await.with_context(|| {
            format!(
                "starting the router (listening on {})",
                list_or(&endpoints.listen, "nothing")
            )
        })?;
        eprintln!(
            "emloc router {}: listening on {}; connecting to {}",
            transport::session_id(&session),
            list_or(&endpoints.listen, "nothing"),
            list_or(&endpoints.connect, "no other router"),
        );
        run(session, token).await;
        Ok(())
    })
}

fn list_or(v: &[String], empty: &str) -> String {
    if v.is_empty() {
        empty.to_string()
    } else {
        v.join(", ")
    }
}

/// Route until `token` is cancelled, logging each router and peer that
/// links up or goes away (clients are not seen: zenoh's stable API does
/// not list them), then close the session.
pub async fn run(session: Session, token: CancellationToken) {
    let mut known = Neighbours::default();
    loop {
        let now = transport::neighbours(&session).await;
        log_changes(&known, &now);
        known = now;
        tokio::select! {
            _ = token.cancelled() => break,
            _ = tokio::time::sleep(POLL_INTERVAL) => {}
        }
    }
    transport::close(session).await;
}

fn log_changes(before: &Neighbours, now: &Neighbours) {
    for (kind, old, new) in [
        ("router", &before.routers, &now.routers),
        ("peer", &before.peers, &now.peers),
    ] {
        for id in new.iter().filter(|id| !old.contains(id)) {
            tracing::info!(kind, zid = %id, "linked");
        }
        for id in old.iter().filter(|id| !new.contains(id)) {
            tracing::info!(kind, zid = %id, "gone");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct T {
        #[command(flatten)]
        r: RouterArgs,
    }

    #[test]
    fn flags_make_router_options() {
        let t = T::try_parse_from([
            "t",
            "--listen",
            "tcp/127.0.0.1:1",
            "--connect",
            "tcp/127.0.0.1:2",
            "--connect",
            "tcp/127.0.0.1:3",
        ])
        .unwrap();
        let o = ZenohOptions::from(&t.r);
        assert_eq!(o.mode, Some(Mode::Router));
        assert_eq!(o.listen, vec!["tcp/127.0.0.1:1"]);
        assert_eq!(o.connect, vec!["tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]);
        assert!(T::try_parse_from(["t", "--mode", "peer"]).is_err());
    }
}
