//! `emloc web` in a real browser: a daemon, four receivers and the page
//! server in-process on loopback, and headless Chromium (the
//! distribution's package; `.ci/run` installs it) driven over the
//! DevTools protocol. The page must show live estimates (the step counter
//! advances, the estimate marker sits where the estimate says, as this
//! test's own zenoh subscriber received it), and survive the daemon's
//! restart. Screenshots go to `target/web-screenshot.png` (and
//! `target/web-screenshot-restart.png`).

mod common;

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use base64::Engine;
use common::{free_endpoint, spawn_receivers, within, Loopback};
use emloc::model::scenario::Scenario;
use emloc::service::daemon::{self, DaemonConfig};
use emloc::service::transport::{self, Role, ZenohOptions};
use emloc::service::wire::EstimateMsg;
use emloc::tools::web::{self, WebConfig};
use serde_json::{json, Value};
use tokio_util::sync::CancellationToken;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

/// Where Debian's `chromium` package puts the browser; `EMLOC_CHROMIUM`
/// overrides.
fn chromium() -> PathBuf {
    let p = std::env::var_os("EMLOC_CHROMIUM").map_or_else(|| PathBuf::from("/usr/bin/chromium"), PathBuf::from);
    assert!(
        p.is_file(),
        "Chromium not found at {}: this test needs a real headless browser. Install it with \
         `apt-get install -y chromium` (Debian; .ci/run does so), or set EMLOC_CHROMIUM to its path",
        p.display()
    );
    p
}

/// A headless Chromium and one page of it, over the DevTools protocol.
struct Browser {
    child: Child,
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    next_id: u64,
    session: String,
    _profile: tempfile::TempDir,
}

impl Browser {
    fn launch(url: &str) -> Self {
        let profile = tempfile::tempdir().expect("a temp profile dir");
        let mut child = Command::new(chromium())
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--hide-scrollbars",
                "--window-size=1400,880",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start chromium");
        // it prints "DevTools listening on ws://127.0.0.1:PORT/devtools/browser/ID"
        let (tx, rx) = std::sync::mpsc::channel();
        let stderr = child.stderr.take().expect("chromium stderr");
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(at) = line.find("ws://") {
                    let _ = tx.send(line[at..].trim().to_string());
                }
            }
        });
        let ws_url = match rx.recv_timeout(Duration::from_secs(30)) {
            Ok(u) => u,
            Err(_) => {
                let _ = child.kill();
                panic!("chromium printed no DevTools address within 30 s");
            }
        };
        let (ws, _) = tungstenite::connect(ws_url.as_str()).expect("connect to the DevTools socket");
        if let MaybeTlsStream::Plain(s) = ws.get_ref() {
            s.set_read_timeout(Some(Duration::from_secs(20))).expect("read timeout");
        }
        let mut b = Self {
            child,
            ws,
            next_id: 0,
            session: String::new(),
            _profile: profile,
        };
        let target = b.call("Target.createTarget", json!({ "url": url }));
        let target_id = target["targetId"].as_str().expect("a target id").to_string();
        let attached = b.call(
            "Target.attachToTarget",
            json!({ "targetId": target_id, "flatten": true }),
        );
        b.session = attached["sessionId"].as_str().expect("a session id").to_string();
        b
    }

    /// One DevTools command (on the page's session once attached); its result.
    fn call(&mut self, method: &str, params: Value) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({ "id": id, "method": method, "params": params });
        if !self.session.is_empty() {
            msg["sessionId"] = json!(self.session);
        }
        self.ws
            .send(Message::text(msg.to_string()))
            .unwrap_or_else(|e| panic!("{method}: {e}"));
        loop {
            let m = self
                .ws
                .read()
                .unwrap_or_else(|e| panic!("{method}: reading the reply: {e}"));
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(t.as_str()).expect("DevTools sends JSON");
            if v["id"] == json!(id) {
                assert!(v.get("error").is_none(), "{method}: {}", v["error"]);
                return v["result"].clone();
            }
        }
    }

    /// Evaluate `expr` in the page; its value (JSON-able).
    fn eval(&mut self, expr: &str) -> Value {
        let r = self.call("Runtime.evaluate", json!({ "expression": expr, "returnByValue": true }));
        assert!(r.get("exceptionDetails").is_none(), "{expr}: {}", r["exceptionDetails"]);
        r["result"]["value"].clone()
    }

    fn screenshot(&mut self, path: &Path) {
        let r = self.call("Page.captureScreenshot", json!({ "format": "png" }));
        let png = base64::engine::general_purpose::STANDARD
            .decode(r["data"].as_str().expect("screenshot data"))
            .expect("base64 screenshot");
        std::fs::write(path, png).unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// What the page shows, read from its DOM: the step counter, the
/// estimate marker's centre on screen, and the map's view.
const PROBE: &str = r#"(() => {
  const el = document.getElementById('est-marker');
  if (!el || !window.emlocView) return null; // not loaded yet
  const m = el.getBoundingClientRect();
  return {
    seq: document.getElementById('seq').textContent,
    marker_seq: document.getElementById('est-marker').dataset.seq || null,
    marker: [m.left + m.width / 2, m.top + m.height / 2],
    view: window.emlocView(),
    conn: document.getElementById('conn').textContent,
    fresh: document.getElementById('fresh').textContent,
    uptime: document.getElementById('uptime').textContent,
    est_ll: document.getElementById('est-ll').textContent,
    err: document.getElementById('err').textContent,
    bound: document.getElementById('bound').textContent,
    receivers: document.getElementById('rx-body').children.length,
  };
})()"#;

#[derive(Debug)]
struct Shown {
    seq: u64,
    marker_seq: u64,
    marker: [f64; 2],
    raw: Value,
}

fn probe(b: &mut Browser) -> Option<Shown> {
    let v = b.eval(PROBE);
    let seq = v["seq"].as_str()?.parse().ok()?;
    let marker_seq = v["marker_seq"].as_str()?.parse().ok()?;
    let m = v["marker"].as_array()?;
    Some(Shown {
        seq,
        marker_seq,
        marker: [m[0].as_f64()?, m[1].as_f64()?],
        raw: v,
    })
}

/// Poll the page (every 200 ms, at most `secs`) until `ok` holds.
fn wait_page(b: &mut Browser, secs: u64, what: &str, ok: impl Fn(&Shown) -> bool) -> Shown {
    let end = Instant::now() + Duration::from_secs(secs);
    let mut last = None;
    while Instant::now() < end {
        if let Some(s) = probe(b) {
            if ok(&s) {
                return s;
            }
            last = Some(s);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    panic!("the page did not show {what} within {secs} s; last seen: {last:?}");
}

/// The marker sits on the estimate of the step it says, as received here.
fn check_marker(s: &Shown, means: &Mutex<HashMap<u64, [f64; 3]>>) -> [f64; 2] {
    let mean = *means
        .lock()
        .unwrap()
        .get(&s.marker_seq)
        .unwrap_or_else(|| panic!("the page shows step {}, which this test never received", s.marker_seq));
    let v = &s.raw["view"];
    let f = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("view.{k} in {v}"));
    let px = f("left") + f("width") / 2.0 + (mean[0] - f("cx")) / f("mpp");
    let py = f("top") + f("height") / 2.0 - (mean[1] - f("cy")) / f("mpp");
    let d = (px - s.marker[0]).hypot(py - s.marker[1]);
    assert!(
        d < 1.5,
        "the marker of step {} is at {:?}, {d:.1} px from where its estimate {:?} belongs ({px:.1}, {py:.1})",
        s.marker_seq,
        s.marker,
        mean
    );
    assert!(
        s.marker[0] >= f("left") && s.marker[0] <= f("left") + f("width"),
        "the marker is off the map: {:?} in {v}",
        s.marker
    );
    [mean[0], mean[1]]
}

fn target_dir() -> PathBuf {
    // CARGO_TARGET_TMPDIR is <target>/tmp
    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    tmp.parent().map_or(tmp.clone(), Path::to_path_buf)
}

fn start_daemon(
    s: &Scenario,
    session: transport::Session,
    checkpoint: &Path,
    token: &CancellationToken,
) -> tokio::task::JoinHandle<Result<daemon::DaemonReport, transport::TransportError>> {
    let mut cfg = DaemonConfig::new(s.clone());
    cfg.checkpoint = Some(checkpoint.to_path_buf());
    tokio::spawn(daemon::run(session, cfg, token.clone()))
}

/// The page server, as `emloc web --config FILE` runs it, on a port of its
/// own: its URL and its task.
async fn serve_page(
    opts: &ZenohOptions,
    endpoint: &str,
    s: &Scenario,
    token: &CancellationToken,
) -> (String, tokio::task::JoinHandle<Result<(), web::WebError>>) {
    let web_session = within(10, "web session", transport::open(opts, Role::Connector))
        .await
        .expect("web session");
    let listener = web::bind("127.0.0.1:0").await.expect("bind the page");
    let url = format!("http://{}/", listener.local_addr().unwrap());
    let cfg = WebConfig {
        info: Some(s.clone()),
        endpoints: endpoint.to_string(),
        ..WebConfig::default()
    };
    (url, tokio::spawn(web::run(web_session, listener, cfg, token.clone())))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_page_shows_live_estimates_in_a_browser_and_survives_a_daemon_restart() {
    let chromium_path = chromium(); // fail early, with the install hint
    let mut s = Scenario::paper();
    s.steps = 400;
    s.origin_lat_deg = Some(48.137);
    s.origin_lon_deg = Some(11.575);
    let endpoint = free_endpoint();
    let opts = ZenohOptions::loopback(&endpoint);
    let token = CancellationToken::new();
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = dir.path().join("paper.ckpt");

    let session = within(10, "daemon session", transport::open(&opts, Role::Listener))
        .await
        .expect("daemon session");
    let daemon_token = token.child_token();
    let daemon1 = start_daemon(&s, session, &checkpoint, &daemon_token);

    // the page server: what `emloc web --config FILE` runs
    let (url, server) = serve_page(&opts, &endpoint, &s, &token).await;

    // this test's own view of the estimates, to check the page against
    let (watcher, sub) = common::estimate_watcher(&opts, &s.name, &token).await;
    let means: Arc<Mutex<HashMap<u64, [f64; 3]>>> = Arc::default();
    let collect = {
        let means = means.clone();
        tokio::spawn(async move {
            while let Some(r) = sub.recv().await {
                if let Ok(e) = r.decode::<EstimateMsg>() {
                    means.lock().unwrap().insert(e.seq, e.mean_m);
                }
            }
        })
    };

    let receivers = spawn_receivers(&opts, &s, 8.0, &token).await;

    let started = Instant::now();
    let shots = target_dir();
    let (before, after) = tokio::task::block_in_place(|| {
        let mut b = Browser::launch(&url);
        // live estimates: the counter advances and the marker follows
        let first = wait_page(&mut b, 20, "a first estimate", |p| p.seq >= 3);
        let at_first = check_marker(&first, &means);
        let later = wait_page(&mut b, 15, "the step counter advancing", |p| p.seq >= first.seq + 8);
        let at_later = check_marker(&later, &means);
        assert_ne!(
            at_first, at_later,
            "the estimate did not move from step {} to {}",
            first.seq, later.seq
        );
        let v = &later.raw;
        assert_eq!(v["conn"], "live", "{v}");
        assert!(
            v["est_ll"].as_str().unwrap().contains("°N"),
            "lat/lon with an origin: {v}"
        );
        let length = |k: &str| v[k].as_str().is_some_and(|t| t.ends_with(" m") || t.ends_with(" km"));
        assert!(length("err"), "an error against the truth: {v}");
        assert!(length("bound"), "a bound: {v}");
        assert_eq!(v["receivers"], 4, "one health row per receiver: {v}");
        b.screenshot(&shots.join("web-screenshot.png"));
        (b, later.seq)
    });
    eprintln!(
        "page live at step {after} after {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let mut b = before;

    // the daemon restarts (from its checkpoint) on the same endpoint
    daemon_token.cancel();
    within(15, "daemon stops", daemon1)
        .await
        .expect("daemon task")
        .expect("daemon run");
    let stopped_at = means.lock().unwrap().keys().max().copied().unwrap_or(0);
    tokio::task::block_in_place(|| {
        wait_page(&mut b, 10, "that estimates stopped", |p| {
            p.raw["fresh"].as_str().unwrap_or("").starts_with("no estimate for")
        })
    });
    let session = within(10, "new daemon session", transport::open(&opts, Role::Listener))
        .await
        .expect("new daemon session");
    let daemon2 = start_daemon(&s, session, &checkpoint, &token);
    tokio::task::block_in_place(|| {
        let back = wait_page(&mut b, 25, "estimates after the restart", |p| {
            p.marker_seq > stopped_at + 3 && p.raw["uptime"].as_str().unwrap_or("").ends_with("/ 1")
        });
        check_marker(&back, &means);
        assert_eq!(back.raw["conn"], "live", "{}", back.raw);
        assert_eq!(back.raw["fresh"], "estimates flowing", "{}", back.raw);
        b.screenshot(&shots.join("web-screenshot-restart.png"));
        eprintln!(
            "after the restart the page shows step {} (the old daemon stopped at {stopped_at}), {:.1} s in",
            back.seq,
            started.elapsed().as_secs_f64()
        );
    });
    // the page server's own account: one page open
    let state: Value = tokio::task::block_in_place(|| http_get_json(&url, "/state"));
    assert_eq!(state["pages"], 1, "{}", state["pages"]);
    assert_eq!(state["scenarios"]["paper"]["restarts"], 1);
    drop(b);

    token.cancel();
    for r in receivers {
        let _ = within(15, "receiver stops", r).await;
    }
    within(15, "daemon stops", daemon2)
        .await
        .expect("daemon task")
        .expect("daemon run");
    within(15, "page server stops", server)
        .await
        .expect("server task")
        .expect("server run");
    collect.abort();
    within(10, "watcher closes", transport::close(watcher)).await;
    eprintln!("screenshots in {}", shots.display());
    let _ = chromium_path;
}

/// GET `path` of the page server, as JSON (a plain HTTP/1.0 request).
fn http_get_json(url: &str, path: &str) -> Value {
    use std::io::{Read, Write};
    let host = url.trim_start_matches("http://").trim_end_matches('/');
    let mut c = TcpStream::connect(host).expect("connect to the page server");
    c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(c, "GET {path} HTTP/1.0\r\nHost: {host}\r\n\r\n").unwrap();
    let mut body = String::new();
    c.read_to_string(&mut body).expect("read the reply");
    let at = body.find("\r\n\r\n").expect("an HTTP reply");
    serde_json::from_str(&body[at + 4..]).unwrap_or_else(|e| panic!("{path}: {e}: {body}"))
}

/// An open `GET /events` of the page server: its status line, then the
/// `data:` lines of the events as they come.
struct EventStream {
    lines: std::io::Lines<BufReader<TcpStream>>,
    status: String,
}

impl EventStream {
    fn open(url: &str) -> Self {
        use std::io::Write;
        let host = url.trim_start_matches("http://").trim_end_matches('/');
        let mut c = TcpStream::connect(host).expect("connect to the page server");
        c.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        write!(
            c,
            "GET /events HTTP/1.1\r\nHost: {host}\r\nAccept: text/event-stream\r\n\r\n"
        )
        .unwrap();
        let mut lines = BufReader::new(c).lines();
        let status = lines.next().expect("a status line").expect("read the status line");
        Self { lines, status }
    }

    /// The JSON of the next event (keep-alive comments skipped).
    fn next_event(&mut self) -> Value {
        for line in self.lines.by_ref() {
            let line = line.expect("read an event line");
            if let Some(data) = line.strip_prefix("data:") {
                return serde_json::from_str(data.trim()).unwrap_or_else(|e| panic!("{e}: {data}"));
            }
        }
        panic!("the event stream ended");
    }
}

/// Wait (at most 10 s) until the server counts `n` live pages.
fn wait_pages(url: &str, n: u64) {
    let until = Instant::now() + Duration::from_secs(10);
    loop {
        let got = http_get_json(url, "/state")["pages"].as_u64();
        if got == Some(n) {
            return;
        }
        assert!(Instant::now() < until, "{got:?} live pages, want {n}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Several pages at once each get the stream; one that goes away frees
/// its place at once; past `MAX_PAGES` a page is refused with 503 instead
/// of growing the server, and the places come back when pages close.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn several_pages_at_once_a_page_that_leaves_and_the_page_limit() {
    let mut s = Scenario::paper();
    s.name = "pages".into();
    s.steps = 400;
    let endpoint = free_endpoint();
    let lb = Loopback::start_on(ZenohOptions::loopback(&endpoint), DaemonConfig::new(s.clone())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let (url, server) = serve_page(&opts, &endpoint, &s, &token).await;
    let receivers = spawn_receivers(&opts, &s, 20.0, &token).await;

    tokio::task::block_in_place(|| {
        // three pages: each gets the state first, then live events
        let mut pages: Vec<EventStream> = (0..3).map(|_| EventStream::open(&url)).collect();
        for p in &mut pages {
            assert!(p.status.contains(" 200 "), "{}", p.status);
            let first = p.next_event();
            assert!(first.is_object(), "{first}");
            for _ in 0..5 {
                p.next_event();
            }
        }
        wait_pages(&url, 3);
        // one leaves: its place is freed, the others go on
        drop(pages.pop());
        wait_pages(&url, 2);
        for p in &mut pages {
            for _ in 0..5 {
                p.next_event();
            }
        }
        // up to the limit, and one more is refused rather than served
        let more: Vec<EventStream> = (2..web::MAX_PAGES).map(|_| EventStream::open(&url)).collect();
        wait_pages(&url, web::MAX_PAGES as u64);
        let refused = EventStream::open(&url);
        assert!(refused.status.contains(" 503 "), "{}", refused.status);
        drop(more);
        wait_pages(&url, 2);
        let mut again = EventStream::open(&url);
        assert!(again.status.contains(" 200 "), "{}", again.status);
        again.next_event();
    });

    token.cancel();
    for r in receivers {
        let _ = within(30, "receiver stops", r).await;
    }
    lb.stop(30).await;
    within(30, "server stops", server).await.unwrap().expect("server run");
}

/// A solid `rgb` PNG tile of 256 x 256 pixels.
fn solid_png(rgb: [u8; 3]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, 256, 256);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().unwrap();
    w.write_image_data(&rgb.repeat(256 * 256)).unwrap();
    w.finish().unwrap();
    out
}

/// Web Mercator tile column and row (XYZ: from the north) of a point.
fn tile_of(lat: f64, lon: f64, z: u8) -> (u32, u32) {
    let n = f64::from(1u32 << z);
    let x = (lon + 180.0) / 360.0 * n;
    let r = lat.to_radians();
    let y = (1.0 - (r.tan() + 1.0 / r.cos()).ln() / std::f64::consts::PI) / 2.0 * n;
    (x.floor() as u32, y.floor() as u32)
}

/// The tiles' colour, and the colour of the rows a server that forgot
/// MBTiles' south-up rows would send.
const TILE_RGB: [u8; 3] = [40, 170, 90];
const FLIPPED_RGB: [u8; 3] = [220, 30, 30];

/// An MBTiles file covering `lat`, `lon` +- `span_deg` at `zooms`: the
/// right rows in [`TILE_RGB`], the same XYZ numbers taken as TMS rows in
/// [`FLIPPED_RGB`].
fn make_mbtiles(path: &Path, lat: f64, lon: f64, span_deg: f64, zooms: std::ops::RangeInclusive<u8>) -> usize {
    let c = rusqlite::Connection::open(path).unwrap();
    c.execute_batch(
        "CREATE TABLE metadata (name text, value text);
         CREATE TABLE tiles (zoom_level integer, tile_column integer, tile_row integer, tile_data blob);
         CREATE UNIQUE INDEX tile_index ON tiles (zoom_level, tile_column, tile_row);
         INSERT INTO metadata VALUES ('name', 'emloc test'), ('format', 'png'), ('attribution', 'test tiles');",
    )
    .unwrap();
    let (good, flipped) = (solid_png(TILE_RGB), solid_png(FLIPPED_RGB));
    let mut n = 0;
    for z in zooms {
        let (x0, y0) = tile_of(lat + span_deg, lon - span_deg, z);
        let (x1, y1) = tile_of(lat - span_deg, lon + span_deg, z);
        let last = (1u32 << z) - 1;
        for x in x0..=x1 {
            for y in y0..=y1 {
                let row = last - y;
                c.execute(
                    "INSERT INTO tiles VALUES (?1, ?2, ?3, ?4)",
                    rusqlite::params![z, x, row, good],
                )
                .unwrap();
                n += 1;
                if !(y0..=y1).contains(&row) {
                    c.execute(
                        "INSERT OR IGNORE INTO tiles VALUES (?1, ?2, ?3, ?4)",
                        rusqlite::params![z, x, y, flipped],
                    )
                    .unwrap();
                }
            }
        }
    }
    n
}

/// Pixels of exactly `rgb` in an RGBA or RGB PNG.
fn pixels_of(png_path: &Path, rgb: [u8; 3]) -> (usize, usize) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png_path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    let data = &buf[..info.buffer_size()];
    let total = data.len() / channels;
    let hits = data.chunks(channels).filter(|p| p[..3] == rgb).count();
    (hits, total)
}

/// `emloc web --tiles mbtiles:FILE`: the page draws the tiles of a file
/// made here, which the page server serves itself (its counters say so),
/// with MBTiles' rows flipped the right way (no tile of the wrong rows'
/// colour shows). The screenshot is `target/web-screenshot-mbtiles.png`.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_page_shows_the_tiles_of_an_mbtiles_file() {
    let chromium_path = chromium();
    let mut s = Scenario::paper();
    s.name = "tiles".into();
    s.steps = 400;
    s.origin_lat_deg = Some(48.137);
    s.origin_lon_deg = Some(11.575);
    let dir = tempfile::tempdir().unwrap();
    let mbtiles = dir.path().join("test.mbtiles");
    // the paper's receivers and emitter lie up to 150 km west and 200 km
    // north of the origin: 3 degrees around a point 1 degree north covers them
    let made = make_mbtiles(&mbtiles, 49.1, 11.0, 3.0, 5..=10);
    assert!(made > 100, "{made} tiles");

    let endpoint = free_endpoint();
    let lb = Loopback::start_on(ZenohOptions::loopback(&endpoint), DaemonConfig::new(s.clone())).await;
    let (opts, token) = (lb.opts.clone(), lb.token.clone());
    let web_session = within(10, "web session", transport::open(&opts, Role::Connector))
        .await
        .expect("web session");
    let listener = web::bind("127.0.0.1:0").await.expect("bind the page");
    let url = format!("http://{}/", listener.local_addr().unwrap());
    let cfg = WebConfig {
        info: Some(s.clone()),
        tiles: Some(format!("mbtiles:{}", mbtiles.display())),
        endpoints: endpoint.clone(),
        ..WebConfig::default()
    };
    let server = tokio::spawn(web::run(web_session, listener, cfg, token.clone()));
    let receivers = spawn_receivers(&opts, &s, 8.0, &token).await;

    let shot = target_dir().join("web-screenshot-mbtiles.png");
    tokio::task::block_in_place(|| {
        let mut b = Browser::launch(&url);
        wait_page(&mut b, 20, "a first estimate", |p| p.seq >= 3);
        // the tiles of the view are asked for and served
        let until = Instant::now() + Duration::from_secs(15);
        let served = loop {
            let t = http_get_json(&url, "/state")["tiles"].clone();
            let served = t["served"].as_u64().unwrap_or(0);
            if served >= 4 {
                break t;
            }
            assert!(Instant::now() < until, "tiles served: {t}");
            std::thread::sleep(Duration::from_millis(200));
        };
        // drawn: give the images a moment to decode and the map to repaint
        std::thread::sleep(Duration::from_millis(1500));
        b.screenshot(&shot);
        eprintln!("tiles: {served}");
        let attribution = b.eval("document.getElementById('attribution').textContent");
        assert_eq!(attribution, "test tiles", "the file's attribution");
    });
    let (green, total) = pixels_of(&shot, TILE_RGB);
    let (red, _) = pixels_of(&shot, FLIPPED_RGB);
    eprintln!("{green} of {total} pixels in the tiles' colour, {red} in the flipped rows'");
    assert!(green * 5 > total, "the tiles cover the map: {green} of {total} pixels");
    assert_eq!(red, 0, "tiles of the wrong rows show: {red} pixels");

    token.cancel();
    for r in receivers {
        let _ = within(15, "receiver stops", r).await;
    }
    lb.stop(15).await;
    within(15, "page server stops", server)
        .await
        .unwrap()
        .expect("server run");
    let _ = chromium_path;
}

/// A bad `--tiles` source stops `emloc web` before it serves: one line,
/// exit status 2.
#[test]
fn a_corrupt_mbtiles_or_a_missing_tile_folder_is_one_line_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = dir.path().join("s.toml");
    std::fs::write(
        &scenario,
        emloc::model::scenario::PAPER_TOML.replacen(
            "seed = 1 ",
            "seed = 1\norigin_lat_deg = 48.1\norigin_lon_deg = 11.5\n",
            1,
        ),
    )
    .unwrap();
    let junk = dir.path().join("junk.mbtiles");
    std::fs::write(&junk, b"this is not SQLite at all, just some bytes".repeat(100)).unwrap();
    let cases = [
        (format!("mbtiles:{}", junk.display()), "not an MBTiles file"),
        (
            format!("mbtiles:{}", dir.path().join("none.mbtiles").display()),
            "No such file",
        ),
        (
            format!("dir:{}", dir.path().join("nowhere").display()),
            "no such folder",
        ),
        (
            "https://example.invalid/tiles".to_string(),
            "must contain {z}, {x} and {y}",
        ),
    ];
    for (tiles, want) in cases {
        let out = Command::new(env!("CARGO_BIN_EXE_emloc"))
            .args(["web", "--listen", "127.0.0.1:0", "--tiles", &tiles, "--config"])
            .arg(&scenario)
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{tiles}: {err}");
        assert_eq!(err.lines().count(), 1, "{tiles}: {err}");
        assert!(err.contains(want) && !err.contains("panicked"), "{tiles}: {err}");
    }
}
