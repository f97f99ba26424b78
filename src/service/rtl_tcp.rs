//! Live IQ from an `rtl_tcp` server (docs/SIGNALS.md): the protocol, a
//! bounded reader that reconnects, and the tick estimator that turns the
//! stream into the physical model's tick samples as the windows complete.
//!
//! The protocol (rtl-sdr's `rtl_tcp`): on connect the server sends a
//! 12-byte header, the magic `RTL0`, the tuner type and the number of gain
//! steps (u32 big-endian each); then an endless stream of cu8 I/Q pairs
//! (u - 127.5 here, as SigMF's cu8). The client sends 5-byte commands, a
//! command byte and a u32 big-endian parameter: 0x01 centre frequency (Hz),
//! 0x02 sample rate (S/s), 0x03 gain mode (0 automatic, 1 manual), 0x04
//! gain (tenths of a dB), 0x05 frequency correction (ppm, two's
//! complement).
//!
//! Time: sample n of a connection is at t_c + n / fs on the scenario's
//! clock, t_c the connection's first sample: the first connection's is 0
//! (the epoch is the stream's start), a later one's is the wall-clock time
//! since the first connection's start. Samples the bounded buffer had to
//! drop (an overrun: the reader is ahead of the estimator) still count, so
//! time stays right; the windows they fell in are short and may give no
//! sample.

use std::time::{Duration, Instant};

use num_complex::Complex64;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::model::tone::{self, ToneFit};

/// The header's magic.
pub const MAGIC: [u8; 4] = *b"RTL0";

/// rtl_tcp's commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// 0x01: centre frequency, Hz.
    Frequency(u32),
    /// 0x02: sample rate, S/s.
    SampleRate(u32),
    /// 0x03: 0 automatic gain, 1 manual.
    GainMode(u32),
    /// 0x04: gain, tenths of a dB.
    Gain(u32),
    /// 0x05: frequency correction, ppm.
    FrequencyCorrection(i32),
}

impl Command {
    /// The 5 bytes on the wire.
    pub fn bytes(self) -> [u8; 5] {
        let (c, p) = match self {
            Command::Frequency(f) => (0x01, f),
            Command::SampleRate(r) => (0x02, r),
            Command::GainMode(m) => (0x03, m),
            Command::Gain(g) => (0x04, g),
            Command::FrequencyCorrection(ppm) => (0x05, ppm as u32),
        };
        let b = p.to_be_bytes();
        [c, b[0], b[1], b[2], b[3]]
    }

    /// Parse 5 bytes (the emulator side, and tests).
    pub fn parse(b: [u8; 5]) -> Option<Self> {
        let p = u32::from_be_bytes([b[1], b[2], b[3], b[4]]);
        Some(match b[0] {
            0x01 => Command::Frequency(p),
            0x02 => Command::SampleRate(p),
            0x03 => Command::GainMode(p),
            0x04 => Command::Gain(p),
            0x05 => Command::FrequencyCorrection(p as i32),
            _ => return None,
        })
    }
}

/// The server's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub tuner_type: u32,
    pub gain_count: u32,
}

impl Header {
    /// Parse the 12 header bytes.
    ///
    /// # Errors
    /// One phrase when they are not an rtl_tcp header.
    pub fn parse(b: &[u8; 12]) -> Result<Self, String> {
        if b[..4] != MAGIC {
            let shown: String = b
                .iter()
                .map(|c| match c {
                    0x20..=0x7e => char::from(*c).to_string(),
                    _ => format!("\\x{c:02x}"),
                })
                .collect();
            return Err(format!(
                "sent \"{shown}\" instead of the RTL0 header: not an rtl_tcp server"
            ));
        }
        Ok(Self {
            tuner_type: u32::from_be_bytes([b[4], b[5], b[6], b[7]]),
            gain_count: u32::from_be_bytes([b[8], b[9], b[10], b[11]]),
        })
    }

    pub fn bytes(self) -> [u8; 12] {
        let mut b = [0u8; 12];
        b[..4].copy_from_slice(&MAGIC);
        b[4..8].copy_from_slice(&self.tuner_type.to_be_bytes());
        b[8..].copy_from_slice(&self.gain_count.to_be_bytes());
        b
    }
}

/// How to reach and set up the server.
#[derive(Debug, Clone, PartialEq)]
pub struct RtlConfig {
    /// `HOST:PORT`.
    pub address: String,
    /// The commands sent after the header, in order.
    pub commands: Vec<Command>,
    pub sample_rate_hz: f64,
    /// No IQ for this long is a stalled server.
    pub stall_timeout: Duration,
    /// Wait before reconnecting.
    pub reconnect_delay: Duration,
    /// Reconnect at most this many times; `None`: until cancelled.
    pub max_reconnects: Option<u32>,
    /// Chunks of IQ the buffer holds before it drops (an overrun).
    pub buffer_chunks: usize,
}

/// The commands a receiver tuned to `center_hz` at `rate_hz` sends: rate,
/// frequency, correction, gain mode, and the gain when it is manual.
pub fn commands_for(center_hz: f64, rate_hz: f64, gain_tenth_db: Option<u32>, ppm: i32) -> Vec<Command> {
    let mut c = vec![
        Command::SampleRate(rate_hz.round().clamp(0.0, f64::from(u32::MAX)) as u32),
        Command::Frequency(center_hz.round().clamp(0.0, f64::from(u32::MAX)) as u32),
        Command::FrequencyCorrection(ppm),
    ];
    match gain_tenth_db {
        Some(g) => c.extend([Command::GainMode(1), Command::Gain(g)]),
        None => c.push(Command::GainMode(0)),
    }
    c
}

/// Samples a chunk holds at most (one socket read of 16 KiB).
pub const CHUNK_SAMPLES: usize = 8192;

/// The buffer's chunks for `seconds` of IQ at `rate_hz` (at least 4).
pub fn buffer_chunks(seconds: f64, rate_hz: f64) -> usize {
    let n = (seconds * rate_hz / CHUNK_SAMPLES as f64).ceil();
    if n.is_finite() {
        (n as usize).clamp(4, 1 << 20)
    } else {
        4
    }
}

/// A piece of the stream: the connection's start on the scenario clock,
/// the index of its first sample in the connection, and the samples
/// (u - 127.5). Sample n of the connection is at `t_base_s + n / fs`.
#[derive(Debug, Clone, PartialEq)]
pub struct Chunk {
    pub t_base_s: f64,
    pub n0: u64,
    pub samples: Vec<Complex64>,
}

/// What the reader tells the estimator.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Iq(Chunk),
    /// The reader gave up (the reconnects are used up) or was cancelled.
    End(String),
}

/// Why one connection ended: the one line a log gets.
async fn session(
    cfg: &RtlConfig,
    t_base: f64,
    tx: &mpsc::Sender<Event>,
    overruns: &mut u64,
    token: &CancellationToken,
) -> String {
    let connect = tokio::time::timeout(cfg.stall_timeout, TcpStream::connect(&cfg.address));
    let mut stream = match connect.await {
        Ok(Ok(s)) => s,
        Ok(Err(e)) => return format!("rtl_tcp {}: cannot connect: {e}", cfg.address),
        Err(_) => return format!("rtl_tcp {}: no connection within {:?}", cfg.address, cfg.stall_timeout),
    };
    let mut head = [0u8; 12];
    match tokio::time::timeout(cfg.stall_timeout, stream.read_exact(&mut head)).await {
        Ok(Ok(_)) => {}
        Ok(Err(e)) => return format!("rtl_tcp {}: closed before its 12-byte header ({e})", cfg.address),
        Err(_) => return format!("rtl_tcp {}: no header within {:?}", cfg.address, cfg.stall_timeout),
    }
    let header = match Header::parse(&head) {
        Ok(h) => h,
        Err(e) => return format!("rtl_tcp {}: {e}", cfg.address),
    };
    info!(address = %cfg.address, tuner = header.tuner_type, gains = header.gain_count, "rtl_tcp connected");
    for c in &cfg.commands {
        if let Err(e) = stream.write_all(&c.bytes()).await {
            return format!("rtl_tcp {}: cannot send {c:?}: {e}", cfg.address);
        }
    }
    let mut n: u64 = 0;
    let mut buf = vec![0u8; 2 * CHUNK_SAMPLES];
    let mut odd: Option<u8> = None;
    loop {
        let read = tokio::select! {
            biased;
            _ = token.cancelled() => return "cancelled".into(),
            r = tokio::time::timeout(cfg.stall_timeout, stream.read(&mut buf)) => r,
        };
        let got = match read {
            Ok(Ok(0)) => return format!("rtl_tcp {}: the server closed the connection", cfg.address),
            Ok(Ok(k)) => k,
            Ok(Err(e)) => return format!("rtl_tcp {}: read failed: {e}", cfg.address),
            Err(_) => return format!("rtl_tcp {}: stalled, no IQ for {:?}", cfg.address, cfg.stall_timeout),
        };
        let mut bytes: Vec<u8> = Vec::with_capacity(got + 1);
        bytes.extend(odd.take());
        bytes.extend_from_slice(&buf[..got]);
        if bytes.len() % 2 == 1 {
            odd = bytes.pop();
        }
        let samples: Vec<Complex64> = bytes
            .chunks_exact(2)
            .map(|p| Complex64::new(f64::from(p[0]) - 127.5, f64::from(p[1]) - 127.5))
            .collect();
        let count = samples.len() as u64;
        let chunk = Chunk {
            t_base_s: t_base,
            n0: n,
            samples,
        };
        n += count;
        match tx.try_send(Event::Iq(chunk)) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => {
                *overruns += 1;
                if overruns.is_power_of_two() {
                    warn!(address = %cfg.address, overruns = *overruns, "IQ buffer overrun: samples dropped (the estimator is behind)");
                }
            }
            Err(mpsc::error::TrySendError::Closed(_)) => return "the estimator stopped".into(),
        }
    }
}

/// Read the server into `tx` until cancelled or the reconnects run out,
/// one warning line per lost connection. Returns the overruns counted.
pub async fn read_stream(cfg: RtlConfig, tx: mpsc::Sender<Event>, token: CancellationToken) -> u64 {
    let start = Instant::now();
    let mut overruns = 0;
    let mut attempts = 0u32;
    loop {
        let t_base = if attempts == 0 {
            0.0
        } else {
            start.elapsed().as_secs_f64()
        };
        let why = session(&cfg, t_base, &tx, &mut overruns, &token).await;
        if token.is_cancelled() || why == "the estimator stopped" {
            let _ = tx.send(Event::End(why)).await;
            return overruns;
        }
        attempts += 1;
        if cfg.max_reconnects.is_some_and(|m| attempts > m) {
            warn!("{why}; giving up after {} reconnects", attempts - 1);
            let _ = tx.send(Event::End(why)).await;
            return overruns;
        }
        warn!("{why}; reconnecting in {:?}", cfg.reconnect_delay);
        tokio::select! {
            _ = token.cancelled() => {
                let _ = tx.send(Event::End("cancelled".into())).await;
                return overruns;
            }
            _ = tokio::time::sleep(cfg.reconnect_delay) => {}
        }
    }
}

/// Cuts a stream into the windows about t_k = k dt and fits each: the
/// same samples and times as [`crate::service::iq::IqSource`] takes from a
/// recording of the same stream (one capture from t = 0), so the two give
/// the same tick samples bit for bit.
#[derive(Debug, Clone)]
pub struct TickWindows {
    dt_s: f64,
    half_s: f64,
    fs: f64,
    offset_hz: f64,
    search_hz: f64,
    min_fill: f64,
    next_k: u32,
    last_k: u32,
    /// The connection the window is being filled from, and its range.
    base: Option<(f64, u64, u64)>,
    times: Vec<f64>,
    values: Vec<Complex64>,
}

impl TickWindows {
    /// Windows of `integration_s` about the ticks `first..=last` of a
    /// scenario with tick `dt_s`, for a tone near `offset_hz` within
    /// `+-search_hz`.
    pub fn new(dt_s: f64, integration_s: f64, fs: f64, offset_hz: f64, search_hz: f64, first: u32, last: u32) -> Self {
        Self {
            dt_s,
            half_s: integration_s / 2.0,
            fs,
            offset_hz,
            search_hz,
            min_fill: 0.9,
            next_k: first.max(1),
            last_k: last,
            base: None,
            times: Vec::new(),
            values: Vec::new(),
        }
    }

    /// Whether every tick has been cut.
    pub fn done(&self) -> bool {
        self.next_k > self.last_k
    }

    /// Feed a chunk; returns the ticks it completed with their fits (`None`:
    /// the window was short or the fit failed).
    pub fn push(&mut self, chunk: &Chunk) -> Vec<(u32, Option<ToneFit>)> {
        let mut out = Vec::new();
        let end = chunk.n0 + chunk.samples.len() as u64;
        while !self.done() {
            let t_k = f64::from(self.next_k) * self.dt_s;
            let (lo, hi) = match self.base {
                Some((b, lo, hi)) if b == chunk.t_base_s => (lo, hi),
                _ => {
                    // a new connection: the window's range in its indices
                    // (what was gathered from an older one stays)
                    let (lo, hi) =
                        crate::service::iq::window_range(t_k, self.half_s, chunk.t_base_s, self.fs, u64::MAX);
                    self.base = Some((chunk.t_base_s, lo, hi));
                    (lo, hi)
                }
            };
            let rel = chunk.t_base_s - t_k;
            let from = lo.max(chunk.n0);
            let to = hi.min(end);
            for m in from..to {
                self.times.push(rel + m as f64 / self.fs);
                self.values.push(chunk.samples[(m - chunk.n0) as usize]);
            }
            if end >= hi {
                out.push((self.next_k, self.close()));
            } else {
                break;
            }
        }
        out
    }

    fn close(&mut self) -> Option<ToneFit> {
        let expected = 2.0 * self.half_s * self.fs;
        let fit = if (self.times.len() as f64) >= self.min_fill * expected {
            tone::fit(&self.times, &self.values, self.offset_hz, self.search_hz).ok()
        } else {
            None
        };
        self.times.clear();
        self.values.clear();
        self.next_k += 1;
        self.base = None;
        fit
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_and_header_have_the_protocols_bytes() {
        assert_eq!(Command::Frequency(99_988_000).bytes(), [0x01, 0x05, 0xf5, 0xb2, 0x20]);
        assert_eq!(Command::SampleRate(240_000).bytes(), [0x02, 0x00, 0x03, 0xa9, 0x80]);
        assert_eq!(Command::FrequencyCorrection(-1).bytes(), [0x05, 0xff, 0xff, 0xff, 0xff]);
        for c in commands_for(99.988e6, 240e3, Some(496), -3) {
            assert_eq!(Command::parse(c.bytes()), Some(c));
        }
        assert_eq!(Command::parse([0x42, 0, 0, 0, 0]), None);
        let h = Header {
            tuner_type: 5,
            gain_count: 29,
        };
        assert_eq!(&h.bytes()[..4], b"RTL0");
        assert_eq!(Header::parse(&h.bytes()), Ok(h));
        let e = Header::parse(b"HTTP/1.1 200").unwrap_err();
        assert!(e.contains("HTTP/1.1 200") && e.contains("not an rtl_tcp server"), "{e}");
    }

    /// A tone cut into chunks of any size gives each tick's envelope at
    /// t_k, whatever the chunking.
    #[test]
    fn tick_windows_fit_each_tick_at_its_instant() {
        let fs = 48_000.0;
        let f = 12_000.0 + 17.0;
        let c = Complex64::from_polar(10.0, 0.3);
        let x: Vec<Complex64> = (0..(3.5 * fs) as usize)
            .map(|n| c * Complex64::from_polar(1.0, std::f64::consts::TAU * f * (n as f64 / fs)))
            .collect();
        for size in [1usize, 777, 48_000, x.len()] {
            let mut w = TickWindows::new(1.0, 0.02, fs, 12_000.0, 60.0, 1, 3);
            let mut got = Vec::new();
            for (i, part) in x.chunks(size).enumerate() {
                got.extend(w.push(&Chunk {
                    t_base_s: 0.0,
                    n0: (i * size) as u64,
                    samples: part.to_vec(),
                }));
            }
            assert!(w.done());
            assert_eq!(got.iter().map(|g| g.0).collect::<Vec<_>>(), vec![1, 2, 3]);
            for (k, fit) in got {
                let want = c * Complex64::from_polar(1.0, std::f64::consts::TAU * f * f64::from(k));
                let fit = fit.expect("a full window");
                assert!(
                    (fit.value - want).norm() < 1e-6,
                    "chunks of {size}, tick {k}: {} vs {want}",
                    fit.value
                );
            }
        }
    }
}
