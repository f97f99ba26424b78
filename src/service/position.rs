//! Receiver positions from the drone (docs/SIGNALS.md): MAVLink over UDP
//! (`mavlink:udpin:ADDR`: GLOBAL_POSITION_INT and GPS_RAW_INT with its
//! accuracies) and gpsd (`gpsd:HOST:PORT`: JSON TPV reports with epx, epy,
//! epv), collected by a task and interpolated to the tick times, the
//! reported accuracy with each.
//!
//! MAVLink is decoded here, for the two messages only, CRC-checked: the
//! `mavlink` crate's current release needs Rust 1.88 (above this crate's
//! rust-version) and an older one compiles the whole dialect for two
//! messages. Frames: v1 (0xFE, len, seq, sys, comp, msgid, payload, crc)
//! and v2 (0xFD, len, incompat, compat, seq, sys, comp, msgid 24-bit,
//! payload with trailing zeros trimmed, crc, 13-byte signature when
//! incompat & 1); the CRC is X.25 (MCRF4XX) over the bytes after the magic
//! and the message's CRC_EXTRA (GPS_RAW_INT 24, GLOBAL_POSITION_INT 104).
//!
//! Heights: GPS_RAW_INT's `alt_ellipsoid` (WGS 84, what the frame wants)
//! when the v2 extension carries it, else `alt` (MSL: the geoid's
//! separation, tens of metres, is not corrected); GLOBAL_POSITION_INT's
//! `alt` (MSL); gpsd's `altHAE`, else `alt`. Accuracy: GPS_RAW_INT's
//! `h_acc` / `v_acc` (mm) when set, else `eph` / `epv` read as centimetres
//! (their older definition; unknown at 65535); gpsd's sqrt((epx^2 +
//! epy^2) / 2) and `epv`, else, when a TPV report leaves them out (gpsd
//! 3.22 from a receiver with GST sentences but no GSA), the last GST
//! report's latitude, longitude and altitude sigmas the same way.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::io::{AsyncBufReadExt, AsyncWriteExt};
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::model::geodetic::{Geodetic, LocalFrame};
use crate::service::track::{Track, TrackPoint, TrackState};

/// One reported position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
    /// 1-sigma accuracy, horizontal and vertical, m.
    pub sigma_m: Option<[f64; 2]>,
}

impl Fix {
    fn valid(&self) -> bool {
        self.lat_deg.is_finite()
            && self.lon_deg.is_finite()
            && self.alt_m.is_finite()
            && (-90.0..=90.0).contains(&self.lat_deg)
            && (-180.0..=180.0).contains(&self.lon_deg)
            && self
                .sigma_m
                .is_none_or(|s| s.iter().all(|v| v.is_finite() && *v >= 0.0))
    }
}

/// Where positions come from (`--position`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PositionSource {
    /// `mavlink:udpin:ADDR`: listen for MAVLink datagrams on ADDR.
    MavlinkUdp(String),
    /// `gpsd:HOST:PORT`.
    Gpsd(String),
}

impl std::str::FromStr for PositionSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if let Some(a) = s.strip_prefix("mavlink:udpin:") {
            if a.is_empty() {
                return Err("mavlink:udpin: needs an address, e.g. mavlink:udpin:0.0.0.0:14550".into());
            }
            Ok(Self::MavlinkUdp(a.to_string()))
        } else if let Some(a) = s.strip_prefix("gpsd:") {
            if a.is_empty() {
                return Err("gpsd: needs HOST:PORT, e.g. gpsd:127.0.0.1:2947".into());
            }
            Ok(Self::Gpsd(a.to_string()))
        } else {
            Err(format!(
                "unknown position source {s:?}: mavlink:udpin:ADDR or gpsd:HOST:PORT"
            ))
        }
    }
}

/// X.25 / MCRF4XX CRC accumulation of MAVLink.
fn crc_accumulate(crc: u16, b: u8) -> u16 {
    let mut tmp = b ^ (crc & 0xff) as u8;
    tmp ^= tmp << 4;
    (crc >> 8) ^ (u16::from(tmp) << 8) ^ (u16::from(tmp) << 3) ^ (u16::from(tmp) >> 4)
}

fn crc(bytes: &[u8], extra: u8) -> u16 {
    let mut c = 0xffff;
    for &b in bytes {
        c = crc_accumulate(c, b);
    }
    crc_accumulate(c, extra)
}

const GPS_RAW_INT: u32 = 24;
const GLOBAL_POSITION_INT: u32 = 33;

fn crc_extra(msgid: u32) -> Option<u8> {
    match msgid {
        GPS_RAW_INT => Some(24),
        GLOBAL_POSITION_INT => Some(104),
        _ => None,
    }
}

fn le_i32(p: &[u8], at: usize) -> i32 {
    i32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}
fn le_u32(p: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]])
}
fn le_u16(p: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([p[at], p[at + 1]])
}

/// The fix a GPS_RAW_INT or GLOBAL_POSITION_INT payload (zero-extended to
/// its full length) holds; `None` for other messages or no fix.
fn fix_of(msgid: u32, p: &[u8], extended: bool) -> Option<Fix> {
    match msgid {
        GPS_RAW_INT => {
            // <Q time_usec, i lat, i lon, i alt, H eph, H epv, H vel, H cog,
            //  B fix_type, B sats | i alt_ellipsoid, I h_acc, I v_acc, ...
            let fix_type = p[28];
            if fix_type < 2 {
                return None;
            }
            let (lat, lon) = (f64::from(le_i32(p, 8)) * 1e-7, f64::from(le_i32(p, 12)) * 1e-7);
            let alt_ellipsoid = le_i32(p, 30);
            let alt_m = if extended && alt_ellipsoid != 0 {
                f64::from(alt_ellipsoid) * 1e-3
            } else {
                f64::from(le_i32(p, 16)) * 1e-3
            };
            let (h_acc, v_acc) = (le_u32(p, 34), le_u32(p, 38));
            let (eph, epv) = (le_u16(p, 20), le_u16(p, 22));
            let sigma_m = if extended && h_acc != 0 && v_acc != 0 {
                Some([f64::from(h_acc) * 1e-3, f64::from(v_acc) * 1e-3])
            } else if eph != u16::MAX && epv != u16::MAX && eph != 0 {
                Some([f64::from(eph) * 1e-2, f64::from(epv) * 1e-2])
            } else {
                None
            };
            Some(Fix {
                lat_deg: lat,
                lon_deg: lon,
                alt_m,
                sigma_m,
            })
        }
        GLOBAL_POSITION_INT => {
            // <I time_boot_ms, i lat, i lon, i alt, i relative_alt, h vx, h vy, h vz, H hdg
            let (lat, lon) = (le_i32(p, 4), le_i32(p, 8));
            if lat == 0 && lon == 0 {
                return None;
            }
            Some(Fix {
                lat_deg: f64::from(lat) * 1e-7,
                lon_deg: f64::from(lon) * 1e-7,
                alt_m: f64::from(le_i32(p, 12)) * 1e-3,
                sigma_m: None,
            })
        }
        _ => None,
    }
}

/// Every position fix in a MAVLink byte stream (a datagram): frames of
/// other messages, with a bad CRC, or cut short are skipped; junk between
/// frames is skipped byte by byte. Never panics.
pub fn parse_mavlink(bytes: &[u8]) -> Vec<Fix> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let (header, msgid, len, sig) = match bytes[i] {
            0xFE if i + 6 <= bytes.len() => {
                let len = usize::from(bytes[i + 1]);
                (6usize, u32::from(bytes[i + 5]), len, 0usize)
            }
            0xFD if i + 10 <= bytes.len() => {
                let len = usize::from(bytes[i + 1]);
                let incompat = bytes[i + 2];
                let id = u32::from(bytes[i + 7]) | u32::from(bytes[i + 8]) << 8 | u32::from(bytes[i + 9]) << 16;
                (10, id, len, if incompat & 1 == 1 { 13 } else { 0 })
            }
            _ => {
                i += 1;
                continue;
            }
        };
        let end = i + header + len + 2;
        let Some(extra) = crc_extra(msgid) else {
            // an unknown message: its CRC cannot be checked; skip the byte
            // and look for the next frame
            i += 1;
            continue;
        };
        if end > bytes.len() {
            i += 1;
            continue;
        }
        let want = u16::from_le_bytes([bytes[end - 2], bytes[end - 1]]);
        if crc(&bytes[i + 1..end - 2], extra) != want {
            i += 1;
            continue;
        }
        let full = match msgid {
            GPS_RAW_INT => 52,
            _ => 28,
        };
        let mut p = vec![0u8; full.max(len)];
        p[..len].copy_from_slice(&bytes[i + header..i + header + len]);
        let v2 = bytes[i] == 0xFD;
        if let Some(f) = fix_of(msgid, &p, v2 && len > 30).filter(Fix::valid) {
            out.push(f);
        }
        i = end + sig;
    }
    out
}

/// What one gpsd JSON line reports, of what a receiver needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GpsdReport {
    /// A TPV report with a position.
    Fix(Fix),
    /// A GST report: the 1-sigma errors of latitude, longitude and
    /// altitude, m (gpsd 3.22 sends them here and leaves TPV's epx, epy
    /// and epv out when the receiver gives GST but no GSA).
    Sigmas([f64; 3]),
}

/// The report of one gpsd JSON line: a TPV fix or a GST's sigmas.
pub fn parse_gpsd_report(line: &str) -> Option<GpsdReport> {
    let v: serde_json::Value = serde_json::from_str(line).ok()?;
    let num = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
    match v.get("class")?.as_str()? {
        "TPV" => parse_gpsd_line(line).map(GpsdReport::Fix),
        "GST" => {
            let s = [num("lat")?, num("lon")?, num("alt")?];
            s.iter()
                .all(|x| x.is_finite() && *x > 0.0)
                .then_some(GpsdReport::Sigmas(s))
        }
        _ => None,
    }
}

/// The fix of one gpsd JSON line, if it is a TPV report with a position.
pub fn parse_gpsd_line(line: &str) -> Option<Fix> {
    let v: serde_json::Value = serde_json::from_str(line).ok()?;
    if v.get("class")?.as_str()? != "TPV" {
        return None;
    }
    let num = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
    let alt = num("altHAE")
        .or_else(|| num("alt"))
        .or_else(|| num("altMSL"))
        .unwrap_or(0.0);
    let sigma_m = match (num("epx"), num("epy"), num("epv")) {
        (Some(x), Some(y), Some(z)) => Some([((x * x + y * y) / 2.0).sqrt(), z]),
        _ => None,
    };
    let f = Fix {
        lat_deg: num("lat")?,
        lon_deg: num("lon")?,
        alt_m: alt,
        sigma_m,
    };
    f.valid().then_some(f)
}

/// Fixes as they arrive, stamped with the seconds since `start`.
#[derive(Debug, Clone)]
pub struct Feed {
    start: Instant,
    points: Arc<Mutex<Vec<(f64, Fix)>>>,
}

impl Feed {
    pub fn new(start: Instant) -> Self {
        Self {
            start,
            points: Arc::new(Mutex::new(Vec::new())),
        }
    }

    fn push(&self, f: Fix) {
        let t = self.start.elapsed().as_secs_f64();
        if let Ok(mut p) = self.points.lock() {
            p.push((t, f));
            // a bounded memory: the last hour at 10 Hz
            let excess = p.len().saturating_sub(36_000);
            p.drain(..excess);
        }
    }

    /// The feed's time of an instant, s.
    pub fn seconds_at(&self, at: Instant) -> f64 {
        at.saturating_duration_since(self.start).as_secs_f64()
    }

    /// Fixes received so far.
    pub fn len(&self) -> usize {
        self.points.lock().map_or(0, |p| p.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The position at `t` seconds since `start`, through `frame`:
    /// interpolated between the fixes about it, else the last fix's
    /// (a receiver publishing at t has no later fix yet).
    pub fn state_at(&self, t: f64, frame: &LocalFrame) -> Option<TrackState> {
        let p = self.points.lock().ok()?;
        let pts: Vec<TrackPoint> = p
            .iter()
            .map(|(ts, f)| TrackPoint {
                t_s: *ts,
                position_m: frame.to_enu(Geodetic {
                    lat_deg: f.lat_deg,
                    lon_deg: f.lon_deg,
                    alt_m: f.alt_m,
                }),
                sigma_m: f.sigma_m,
            })
            .collect();
        drop(p);
        let last = *pts.last()?;
        let mut track = Track::new(pts);
        track.max_extrapolate_s = 0.0;
        track.state_at(t).or(Some(TrackState {
            position_m: last.position_m,
            velocity_mps: [0.0; 3],
            sigma_m: last.sigma_m,
        }))
    }
}

/// Collect `source`'s fixes into `feed` until `token` is cancelled, one
/// warning line a failure (a gpsd that goes is reconnected each second).
pub async fn collect(source: PositionSource, feed: Feed, token: CancellationToken) {
    match source {
        PositionSource::MavlinkUdp(addr) => {
            let sock = match tokio::net::UdpSocket::bind(&addr).await {
                Ok(s) => s,
                Err(e) => {
                    warn!("mavlink:udpin:{addr}: cannot listen: {e}");
                    return;
                }
            };
            info!(address = %addr, "listening for MAVLink positions");
            let mut buf = vec![0u8; 65_536];
            let mut junk = 0u64;
            loop {
                let got = tokio::select! {
                    _ = token.cancelled() => return,
                    r = sock.recv_from(&mut buf) => r,
                };
                let Ok((n, _)) = got else { continue };
                let fixes = parse_mavlink(&buf[..n]);
                if fixes.is_empty() {
                    junk += 1;
                    if junk.is_power_of_two() {
                        warn!(address = %addr, datagrams = junk, "MAVLink datagrams without a position fix (other messages, or not MAVLink)");
                    }
                }
                for f in fixes {
                    feed.push(f);
                }
            }
        }
        PositionSource::Gpsd(addr) => loop {
            let why = gpsd_session(&addr, &feed, &token).await;
            if token.is_cancelled() {
                return;
            }
            warn!("gpsd {addr}: {why}; reconnecting in 1 s");
            tokio::select! {
                _ = token.cancelled() => return,
                _ = tokio::time::sleep(std::time::Duration::from_secs(1)) => {}
            }
        },
    }
}

async fn gpsd_session(addr: &str, feed: &Feed, token: &CancellationToken) -> String {
    let mut stream = match tokio::net::TcpStream::connect(addr).await {
        Ok(s) => s,
        Err(e) => return format!("cannot connect: {e}"),
    };
    if let Err(e) = stream.write_all(b"?WATCH={\"enable\":true,\"json\":true}\n").await {
        return format!("cannot send ?WATCH: {e}");
    }
    info!(address = %addr, "watching gpsd");
    let mut lines = tokio::io::BufReader::new(stream).lines();
    let mut junk = 0u64;
    let mut gst: Option<[f64; 3]> = None;
    loop {
        let line = tokio::select! {
            _ = token.cancelled() => return "cancelled".into(),
            l = lines.next_line() => l,
        };
        match line {
            Ok(Some(l)) => match parse_gpsd_report(&l) {
                Some(GpsdReport::Sigmas(s)) => gst = Some(s),
                Some(GpsdReport::Fix(mut f)) => {
                    // a TPV without epx / epy / epv takes the last GST's
                    if f.sigma_m.is_none() {
                        f.sigma_m = gst.map(|[la, lo, al]| [((la * la + lo * lo) / 2.0).sqrt(), al]);
                    }
                    feed.push(f);
                }
                None if serde_json::from_str::<serde_json::Value>(&l).is_err() => {
                    junk += 1;
                    if junk.is_power_of_two() {
                        warn!(address = %addr, lines = junk, "gpsd sent lines that are not JSON");
                    }
                }
                None => {}
            },
            Ok(None) => return "closed the connection".into(),
            Err(e) => return format!("read failed: {e}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame as pymavlink writes it (v2, GPS_RAW_INT with extensions).
    fn gps_raw_v2(lat: i32, lon: i32, alt_ell_mm: i32, h_acc: u32, v_acc: u32) -> Vec<u8> {
        let mut p = Vec::new();
        p.extend_from_slice(&123u64.to_le_bytes());
        p.extend_from_slice(&lat.to_le_bytes());
        p.extend_from_slice(&lon.to_le_bytes());
        p.extend_from_slice(&11_000_000i32.to_le_bytes());
        p.extend_from_slice(&120u16.to_le_bytes());
        p.extend_from_slice(&200u16.to_le_bytes());
        p.extend_from_slice(&0u16.to_le_bytes());
        p.extend_from_slice(&0u16.to_le_bytes());
        p.extend_from_slice(&[3, 12]);
        p.extend_from_slice(&alt_ell_mm.to_le_bytes());
        p.extend_from_slice(&h_acc.to_le_bytes());
        p.extend_from_slice(&v_acc.to_le_bytes());
        p.extend_from_slice(&[0; 10]);
        while p.last() == Some(&0) {
            p.pop();
        }
        let mut f = vec![0xFD, p.len() as u8, 0, 0, 7, 1, 1, 24, 0, 0];
        f.extend_from_slice(&p);
        let c = crc(&f[1..], 24);
        f.extend_from_slice(&c.to_le_bytes());
        f
    }

    #[test]
    fn mavlink_frames_decode_and_junk_is_skipped() {
        let frame = gps_raw_v2(450_000_000, 70_000_000, 12_345_678, 1500, 2500);
        let mut stream = b"junk\xfd\x01".to_vec();
        stream.extend_from_slice(&frame);
        stream.extend_from_slice(&frame);
        let fixes = parse_mavlink(&stream);
        assert_eq!(fixes.len(), 2);
        let f = fixes[0];
        assert_eq!((f.lat_deg, f.lon_deg), (45.0, 7.0));
        assert!((f.alt_m - 12_345.678).abs() < 1e-9);
        assert_eq!(f.sigma_m, Some([1.5, 2.5]));
        // a flipped byte fails the CRC
        let mut bad = frame.clone();
        bad[14] ^= 1;
        assert!(parse_mavlink(&bad).is_empty());
        assert!(parse_mavlink(&frame[..frame.len() - 1]).is_empty());
    }

    #[test]
    fn gpsd_tpv_lines_decode() {
        let f = parse_gpsd_line(
            r#"{"class":"TPV","mode":3,"lat":45.5,"lon":7.25,"altHAE":310.5,"epx":3.0,"epy":4.0,"epv":6.5}"#,
        )
        .unwrap();
        assert_eq!((f.lat_deg, f.lon_deg, f.alt_m), (45.5, 7.25, 310.5));
        assert_eq!(f.sigma_m, Some([(12.5f64).sqrt(), 6.5]));
        assert!(parse_gpsd_line(r#"{"class":"SKY"}"#).is_none());
        // gpsd 3.22's GST report, as gpsfake gives it from $GPGST
        let gst = r#"{"class":"GST","device":"/dev/pts/1","time":"2026-03-01T12:00:02.000Z","rms":1.200,"major":2.000,"minor":1.500,"orient":0.000,"lat":1.500,"lon":2.000,"alt":3.500}"#;
        assert_eq!(parse_gpsd_report(gst), Some(GpsdReport::Sigmas([1.5, 2.0, 3.5])));
        assert!(parse_gpsd_report(r#"{"class":"GST","lat":1.5,"lon":-2.0,"alt":3.5}"#).is_none());
        assert!(parse_gpsd_report(r#"{"class":"GST","lat":1.5}"#).is_none());
        assert!(parse_gpsd_line("$GPGGA,junk").is_none());
        assert!(parse_gpsd_line(r#"{"class":"TPV","lat":95,"lon":0}"#).is_none());
        assert!("mavlink:udpin:127.0.0.1:14550".parse::<PositionSource>().is_ok());
        assert!("gpsd:".parse::<PositionSource>().is_err());
        assert!("serial:/dev/tty".parse::<PositionSource>().is_err());
    }
}
