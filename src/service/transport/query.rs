//! Queries: queryables that answer `get`s (health, the cloud, declares),
//! and the `get`s themselves.

use super::*;

/// A queryable: answers `get`s on one key expression; keep it alive as
/// long as queries should be answered (dropping it undeclares it).
pub struct Queryable {
    inner: zenoh::query::Queryable<FifoChannelHandler<zenoh::query::Query>>,
    key: String,
}

/// Declare a queryable on `key`.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn queryable(session: &Session, key: String) -> Result<Queryable, TransportError> {
    let inner = session
        .declare_queryable(key.clone())
        .with(zenoh::handlers::FifoChannel::new(QUERY_QUEUE))
        .await
        .map_err(zerr)?;
    Ok(Queryable { inner, key })
}

/// Declare a *complete* queryable on `key`: it answers every key `key`
/// matches, so a `get` with zenoh's default target (`BestMatching`)
/// reaches the nearest one only. The daemon's declare queryable is one:
/// of several daemons that accept declarations, only the nearest runs a
/// declared scenario.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn complete_queryable(session: &Session, key: String) -> Result<Queryable, TransportError> {
    let inner = session
        .declare_queryable(key.clone())
        .complete(true)
        .with(zenoh::handlers::FifoChannel::new(QUERY_QUEUE))
        .await
        .map_err(zerr)?;
    Ok(Queryable { inner, key })
}

impl Queryable {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// The next query; `None` once the session is closed.
    pub async fn recv(&self) -> Option<Request> {
        self.inner.recv_async().await.ok().map(|inner| Request { inner })
    }
}

/// One query to answer.
pub struct Request {
    inner: zenoh::query::Query,
}

impl Request {
    /// The key expression asked for.
    pub fn key(&self) -> &str {
        self.inner.key_expr().as_str()
    }

    /// The query's payload (empty when it has none).
    pub fn payload(&self) -> Vec<u8> {
        self.inner
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default()
    }

    /// The payload's length, bytes, without copying it.
    pub fn payload_len(&self) -> usize {
        self.inner.payload().map_or(0, |p| p.len())
    }

    /// Reply with an error (zenoh's `reply_err`): `msg` encoded in
    /// `format`, with its encoding. The querier sees it as an error reply,
    /// never as a sample of the key.
    ///
    /// # Errors
    /// As [`Request::reply`].
    pub async fn reply_err<M: Message>(&self, msg: &M, format: Format) -> Result<(), TransportError> {
        let bytes = wire::encode(msg, format)?;
        self.inner
            .reply_err(bytes)
            .encoding(Encoding::from(format.encoding()))
            .await
            .map_err(zerr)
    }

    /// Reply with `msg` on `key`, encoded in `format`, with its encoding.
    ///
    /// # Errors
    /// [`TransportError::Wire`] when the message cannot be encoded,
    /// [`TransportError::Zenoh`] when the reply cannot be sent.
    pub async fn reply<M: Message>(&self, key: &str, msg: &M, format: Format) -> Result<(), TransportError> {
        let bytes = wire::encode(msg, format)?;
        self.inner
            .reply(key.to_string(), bytes)
            .encoding(Encoding::from(format.encoding()))
            .await
            .map_err(zerr)
    }
}

/// Query `key` and collect the replies that arrive within `timeout`
/// (error replies are skipped).
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn get(session: &Session, key: String, timeout: Duration) -> Result<Vec<Received>, TransportError> {
    let replies = session.get(key).timeout(timeout).await.map_err(zerr)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.into_result() {
            out.push(Received::from(sample));
        }
    }
    Ok(out)
}

/// Query `key` with `payload` (zenoh's default target, `BestMatching`:
/// the nearest complete queryable if there is one, else every matching
/// one; no consolidation) and collect the replies that arrive within
/// `timeout`: `Ok` a reply, `Err` an error reply (its `key` is the one
/// queried).
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn query(
    session: &Session,
    key: String,
    payload: Vec<u8>,
    encoding: &str,
    timeout: Duration,
) -> Result<Vec<Result<Received, Received>>, TransportError> {
    let replies = session
        .get(key.clone())
        .payload(payload)
        .encoding(Encoding::from(encoding.to_string()))
        .target(zenoh::query::QueryTarget::BestMatching)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        out.push(match reply.into_result() {
            Ok(sample) => Ok(Received::from(sample)),
            Err(e) => Err(Received {
                key: key.clone(),
                encoding: e.encoding().to_string(),
                payload: e.payload().to_bytes().into_owned(),
            }),
        });
    }
    Ok(out)
}
