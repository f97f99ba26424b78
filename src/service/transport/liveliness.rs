//! Liveliness tokens and their watch: who is alive (a daemon in failover,
//! a receiver), and which tokens are live now.

use super::*;

/// A liveliness token: alive while it is held and its session is open
/// (zenoh removes it for every peer when the link to this session closes,
/// e.g. when the process is killed). Dropping it undeclares it.
pub struct LivelinessToken {
    inner: zenoh::liveliness::LivelinessToken,
    key: String,
}

/// Declare a liveliness token on the concrete key `key`.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn declare_token(session: &Session, key: String) -> Result<LivelinessToken, TransportError> {
    let inner = session.liveliness().declare_token(key.clone()).await.map_err(zerr)?;
    Ok(LivelinessToken { inner, key })
}

impl LivelinessToken {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Undeclare the token now (and wait until zenoh has).
    ///
    /// # Errors
    /// [`TransportError::Zenoh`] when the session is closed (the token is
    /// gone then anyway).
    pub async fn undeclare(self) -> Result<(), TransportError> {
        self.inner.undeclare().await.map_err(zerr)
    }
}

/// A change of a liveliness token: it appeared or it disappeared.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Liveliness {
    /// The token's key.
    pub key: String,
    /// `true` when the token appeared (or was alive when the watch
    /// started), `false` when it disappeared.
    pub alive: bool,
}

/// A liveliness subscriber; dropping it undeclares it.
pub struct LivelinessWatch {
    inner: zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>,
}

/// Watch the liveliness tokens matching `key` (wildcards allowed): first
/// the tokens alive now (zenoh's history, as they are learnt from the
/// peers this session is connected to), then every change.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key expression or a closed
/// session.
pub async fn watch_liveliness(session: &Session, key: String) -> Result<LivelinessWatch, TransportError> {
    let inner = session
        .liveliness()
        .declare_subscriber(key)
        .history(true)
        .with(zenoh::handlers::FifoChannel::new(QUERY_QUEUE))
        .await
        .map_err(zerr)?;
    Ok(LivelinessWatch { inner })
}

impl LivelinessWatch {
    /// The next change; `None` once the session is closed.
    pub async fn recv(&self) -> Option<Liveliness> {
        self.inner.recv_async().await.ok().map(liveliness)
    }

    /// The next change if one has arrived, without waiting.
    pub fn try_recv(&self) -> Option<Liveliness> {
        self.inner.try_recv().ok().flatten().map(liveliness)
    }
}

fn liveliness(s: Sample) -> Liveliness {
    Liveliness {
        key: s.key_expr().as_str().to_string(),
        alive: s.kind() == zenoh::sample::SampleKind::Put,
    }
}

/// The keys of the liveliness tokens matching `key` that are alive now,
/// as the peers answer within `timeout`.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key expression or a closed
/// session.
pub async fn live_tokens(session: &Session, key: String, timeout: Duration) -> Result<Vec<String>, TransportError> {
    let replies = session.liveliness().get(key).timeout(timeout).await.map_err(zerr)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.into_result() {
            out.push(sample.key_expr().as_str().to_string());
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}
