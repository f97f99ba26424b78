//! Publishers and subscribers of wire messages: congestion, encodings,
//! the received sample and its timestamp.

use super::*;

/// A publisher of one key, one wire format.
pub struct Publisher {
    inner: zenoh::pubsub::Publisher<'static>,
    format: Format,
    key: String,
}

/// What a publisher does when a link to a subscriber is congested.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Congestion {
    /// Wait for room (zenoh's `Block`): nothing is lost, and a slow
    /// subscriber slows the publisher. Samples use it.
    Block,
    /// Drop the message for the congested link only (zenoh's `Drop`):
    /// other subscribers get it, the publisher waits at most
    /// [`DROP_WAIT_US`]. Estimates and health use it: each one supersedes
    /// the last, and a stalled viewer must not hold back the filter or the
    /// other viewers.
    Drop,
    /// [`Congestion::Drop`] on zenoh's low-priority data queue: bulky
    /// messages (the cloud) never delay estimates and health on a slow link.
    DropBulk,
}

/// Declare a publisher on `key`: blocking congestion control, express,
/// `format`'s encoding.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn publisher(session: &Session, key: String, format: Format) -> Result<Publisher, TransportError> {
    publisher_with(session, key, format, Congestion::Block).await
}

/// [`publisher`] with the congestion policy `congestion`.
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key or a closed session.
pub async fn publisher_with(
    session: &Session,
    key: String,
    format: Format,
    congestion: Congestion,
) -> Result<Publisher, TransportError> {
    let (cc, priority) = match congestion {
        Congestion::Block => (CongestionControl::Block, Priority::Data),
        Congestion::Drop => (CongestionControl::Drop, Priority::Data),
        Congestion::DropBulk => (CongestionControl::Drop, Priority::DataLow),
    };
    let inner = session
        .declare_publisher(key.clone())
        .congestion_control(cc)
        .priority(priority)
        .express(true)
        .encoding(Encoding::from(format.encoding()))
        .await
        .map_err(zerr)?;
    Ok(Publisher { inner, format, key })
}

impl Publisher {
    pub fn key(&self) -> &str {
        &self.key
    }

    pub fn format(&self) -> Format {
        self.format
    }

    /// Encode `msg` and put it, with its encoding.
    ///
    /// # Errors
    /// [`TransportError::Wire`] when the message cannot be encoded (e.g. a
    /// NaN), [`TransportError::Zenoh`] when the session is closed.
    pub async fn put<M: Message>(&self, msg: &M) -> Result<(), TransportError> {
        self.put_now(msg)
    }

    /// [`Publisher::put`] from a thread outside the async runtime (the
    /// filter pool's): done when it returns. zenoh's put future is ready at
    /// once (the put runs on the caller's thread either way), so this is
    /// the same put without a runtime; with droppable congestion control it
    /// waits at most [`DROP_WAIT_US`] for room, so a slow subscriber never
    /// holds up the caller.
    ///
    /// # Errors
    /// As [`Publisher::put`].
    pub fn put_now<M: Message>(&self, msg: &M) -> Result<(), TransportError> {
        use zenoh::Wait;
        let bytes = wire::encode(msg, self.format)?;
        self.inner
            .put(bytes)
            .encoding(Encoding::from(self.format.encoding()))
            .wait()
            .map_err(zerr)
    }

    /// Put raw bytes with the encoding string `encoding`, unchecked: for
    /// tests and tools that must send what a faulty or hostile publisher
    /// would (the daemon's validation is what they exercise).
    ///
    /// # Errors
    /// [`TransportError::Zenoh`] when the session is closed.
    pub async fn put_raw(&self, bytes: Vec<u8>, encoding: &str) -> Result<(), TransportError> {
        self.inner
            .put(bytes)
            .encoding(Encoding::from(encoding.to_string()))
            .await
            .map_err(zerr)
    }

    /// Whether a subscriber anywhere matches this publisher's key.
    ///
    /// # Errors
    /// [`TransportError::Zenoh`] when the session is closed.
    pub async fn has_subscribers(&self) -> Result<bool, TransportError> {
        Ok(self.inner.matching_status().await.map_err(zerr)?.matching())
    }

    /// Wait until a subscriber matches (checked every 10 ms), at most
    /// `timeout`; `Ok(false)` on timeout or cancellation. Puts made before
    /// a subscriber is known are lost, so publishers call this first.
    ///
    /// # Errors
    /// [`TransportError::Zenoh`] when the session is closed.
    pub async fn wait_for_subscribers(
        &self,
        timeout: Duration,
        token: &CancellationToken,
    ) -> Result<bool, TransportError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            if self.has_subscribers().await? {
                return Ok(true);
            }
            if tokio::time::Instant::now() >= deadline {
                return Ok(false);
            }
            tokio::select! {
                _ = token.cancelled() => return Ok(false),
                _ = tokio::time::sleep(Duration::from_millis(10)) => {}
            }
        }
    }
}

/// One received payload: its key, its encoding string and its bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Received {
    pub key: String,
    pub encoding: String,
    pub payload: Vec<u8>,
}

impl Received {
    /// The payload's format, from its encoding.
    ///
    /// # Errors
    /// [`WireError::UnknownEncoding`].
    pub fn format(&self) -> Result<Format, WireError> {
        Format::from_encoding(&self.encoding)
    }

    /// Decode the payload by its encoding.
    ///
    /// # Errors
    /// Any [`WireError`].
    pub fn decode<M: Message>(&self) -> Result<M, WireError> {
        wire::decode(&self.payload, self.format()?)
    }
}

impl From<Sample> for Received {
    fn from(s: Sample) -> Self {
        Self {
            key: s.key_expr().as_str().to_string(),
            encoding: s.encoding().to_string(),
            payload: s.payload().to_bytes().into_owned(),
        }
    }
}

/// A subscriber; keep it alive as long as samples are wanted (dropping it
/// undeclares it).
pub struct Subscriber {
    inner: zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>,
}

/// Declare a subscriber on the key expression `key` (wildcards allowed).
///
/// # Errors
/// [`TransportError::Zenoh`] for an invalid key expression or a closed
/// session.
pub async fn subscribe(session: &Session, key: String) -> Result<Subscriber, TransportError> {
    subscribe_with_queue(session, key, SUBSCRIBER_QUEUE).await
}

/// [`subscribe`] with a queue of `capacity` samples. When the queue is
/// full zenoh waits on this session's link: a subscriber that stops
/// reading stalls its link (tests use a queue of 1 to play a stalled
/// viewer).
///
/// # Errors
/// As [`subscribe`].
pub async fn subscribe_with_queue(
    session: &Session,
    key: String,
    capacity: usize,
) -> Result<Subscriber, TransportError> {
    let inner = session
        .declare_subscriber(key)
        .with(zenoh::handlers::FifoChannel::new(capacity.max(1)))
        .await
        .map_err(zerr)?;
    Ok(Subscriber { inner })
}

impl Subscriber {
    /// The next payload; `None` once the session is closed.
    pub async fn recv(&self) -> Option<Received> {
        self.inner.recv_async().await.ok().map(Received::from)
    }

    /// A payload already queued, without waiting; `None` when there is none.
    pub fn try_recv(&self) -> Option<Received> {
        self.inner.try_recv().ok().flatten().map(Received::from)
    }

    /// The next payload with the publisher's zenoh timestamp, ns since the
    /// Unix epoch, when it carries one (sessions with timestamping on, and
    /// what routers forward); `None` once the session is closed.
    pub async fn recv_stamped(&self) -> Option<(Received, Option<u64>)> {
        self.inner.recv_async().await.ok().map(|s| {
            let stamp = s.timestamp().and_then(|t| {
                let since = t
                    .get_time()
                    .to_system_time()
                    .duration_since(std::time::UNIX_EPOCH)
                    .ok()?;
                u64::try_from(since.as_nanos()).ok()
            });
            (Received::from(s), stamp)
        })
    }
}
