//! `emloc web`: a live map page of the streaming service. One zenoh
//! subscriber on the emloc key space feeds a [`state::Hub`] (the latest
//! state per scenario, every part capped); an axum server serves the page
//! (built into the binary: `page/index.html`, `app.js`, `style.css`, no
//! CDN) and pushes the hub's events to each open page over Server-Sent
//! Events (`GET /events`); `GET /state` is the same state as one JSON
//! object, for scripts. docs/WEB.md describes the page and the events.
//! With `--tiles mbtiles:FILE` or `--tiles dir:PATH` it also serves the
//! map tiles, at `GET /tiles/{z}/{x}/{y}` ([`tiles`]), so that a map shows
//! with no network at all.
//!
//! Memory stays bounded whatever the peers and browsers do: the hub's
//! parts are capped ([`state`]), the events go through one bounded
//! broadcast channel ([`EVENT_QUEUE`]) where a page that falls behind
//! skips ahead to a fresh snapshot rather than queueing, and at most
//! [`MAX_PAGES`] pages are served at once. A page that closes frees its
//! slot; a page that reconnects (EventSource does so by itself) starts
//! from the current snapshot. A daemon that restarts is a peer that comes
//! back: zenoh reconnects, and the hub notices the restart (health uptime
//! or estimate seq going back).

pub mod state;
pub mod tiles;

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use futures_util::StreamExt;
use serde_json::{json, Value};
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::model::scenario::Scenario;
use crate::service::keys;
use crate::service::transport::{self, Session, TransportError};
use crate::service::watch;
use state::{Hub, ScenarioInfo};
use tiles::{LocalTiles, TileError, TileSource};

/// Where `emloc web` listens by default.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:8080";
/// Events buffered for the pages; a page further behind gets a snapshot.
pub const EVENT_QUEUE: usize = 256;
/// Pages served at once; one more gets 503.
pub const MAX_PAGES: usize = 64;
/// Interval of the SSE keep-alive comments.
const KEEP_ALIVE: Duration = Duration::from_secs(5);
/// What a page's EventSource waits before reconnecting, ms.
const RETRY_MS: u64 = 1000;

const INDEX_HTML: &str = include_str!("page/index.html");
const APP_JS: &str = include_str!("page/app.js");
const STYLE_CSS: &str = include_str!("page/style.css");

/// What the page serves and shows.
#[derive(Debug, Clone, Default)]
pub struct WebConfig {
    /// Only this scenario (none: every scenario).
    pub scenario: Option<String>,
    /// The scenario file: origin (lat/lon), receivers, bound per step.
    pub info: Option<Scenario>,
    /// Map tiles (needs a geodetic origin): a URL template with `{z}`,
    /// `{x}` and `{y}` (the page's browser fetches the tiles), or
    /// `mbtiles:FILE` / `dir:PATH`, served here ([`TileSource::parse`]).
    pub tiles: Option<String>,
    /// Attribution text drawn with the tiles.
    pub tiles_attribution: Option<String>,
    /// Where the zenoh session connects, for messages.
    pub endpoints: String,
}

/// How the page server failed.
#[derive(Debug, thiserror::Error)]
pub enum WebError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("cannot serve the page on {addr} (--listen HOST:PORT, e.g. 127.0.0.1:8080): {source}")]
    Listen { addr: String, source: std::io::Error },
    #[error("serving HTTP: {0}")]
    Serve(std::io::Error),
    #[error("--tiles {0:?} must contain {{z}}, {{x}} and {{y}}")]
    TileTemplate(String),
    #[error("--tiles needs a geodetic origin: a scenario file (--config FILE) with origin_lat_deg and origin_lon_deg")]
    TilesWithoutOrigin,
    #[error("{0}")]
    Tiles(#[source] TileError),
}

impl WebError {
    /// A flag or a file that cannot work (exit status 2), as opposed to a
    /// failure while serving.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            WebError::TileTemplate(_) | WebError::TilesWithoutOrigin | WebError::Tiles(_)
        )
    }
}

impl WebConfig {
    /// Check the options that do not need the network (opening a local
    /// tile source to see that it serves).
    ///
    /// # Errors
    /// [`WebError::TileTemplate`], [`WebError::TilesWithoutOrigin`],
    /// [`WebError::Tiles`].
    pub fn check(&self) -> Result<(), WebError> {
        self.local_tiles().map(|_| ())
    }

    /// The local tile source of `--tiles mbtiles:` / `dir:`, opened (none
    /// for a template or no tiles), after the checks of [`Self::check`].
    fn local_tiles(&self) -> Result<Option<LocalTiles>, WebError> {
        let Some(t) = &self.tiles else { return Ok(None) };
        let source = TileSource::parse(t);
        if let TileSource::Template(t) = &source {
            if !["{z}", "{x}", "{y}"].iter().all(|p| t.contains(p)) {
                return Err(WebError::TileTemplate(t.clone()));
            }
        }
        if self.info.as_ref().and_then(Scenario::geodetic_frame).is_none() {
            return Err(WebError::TilesWithoutOrigin);
        }
        LocalTiles::open(&source).map_err(WebError::Tiles)
    }
}

/// Bind the page's TCP listener.
///
/// # Errors
/// [`WebError::Listen`] naming the address.
pub async fn bind(addr: &str) -> Result<tokio::net::TcpListener, WebError> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| WebError::Listen {
            addr: addr.to_string(),
            source,
        })
}

struct App {
    hub: Mutex<Hub>,
    events: broadcast::Sender<Arc<str>>,
    pages: AtomicUsize,
    token: CancellationToken,
    tiles: Option<Arc<LocalTiles>>,
}

impl App {
    fn snapshot(&self) -> String {
        self.hub.lock().unwrap_or_else(|p| p.into_inner()).snapshot()
    }
}

/// Counts a page while its event stream lives.
struct PageSlot(Arc<App>);

impl PageSlot {
    fn take(app: &Arc<App>) -> Option<Self> {
        let taken = app
            .pages
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < MAX_PAGES).then_some(n + 1));
        taken.ok().map(|_| Self(app.clone()))
    }
}

impl Drop for PageSlot {
    fn drop(&mut self) {
        self.0.pages.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Serve the page on `listener` with the messages `session` receives,
/// until `token` is cancelled; then close `session`.
///
/// # Errors
/// [`WebError`]: a bad option, a subscriber that cannot be declared, or
/// the HTTP server failing.
pub async fn run(
    session: Session,
    listener: tokio::net::TcpListener,
    cfg: WebConfig,
    token: CancellationToken,
) -> Result<(), WebError> {
    let result = serve(&session, listener, &cfg, &token).await;
    transport::close(session).await;
    result
}

async fn serve(
    session: &Session,
    listener: tokio::net::TcpListener,
    cfg: &WebConfig,
    token: &CancellationToken,
) -> Result<(), WebError> {
    let local = cfg.local_tiles()?.map(Arc::new);
    let only = cfg
        .scenario
        .clone()
        .or_else(|| cfg.info.as_ref().map(|s| s.name.clone()));
    let info = cfg.info.as_ref().map(ScenarioInfo::new);
    let page = match &local {
        Some(t) => json!({
            "tiles": tiles::LOCAL_TEMPLATE,
            "tiles_min_zoom": t.min_zoom,
            "tiles_max_zoom": t.max_zoom,
            "tiles_attribution": cfg.tiles_attribution.clone().or_else(|| t.attribution.clone()),
            "endpoints": cfg.endpoints,
        }),
        None => json!({
            "tiles": cfg.tiles,
            "tiles_attribution": cfg.tiles_attribution,
            "endpoints": cfg.endpoints,
        }),
    };
    if let Some(t) = &local {
        info!(tiles = %t.name, min_zoom = t.min_zoom, max_zoom = t.max_zoom, "serving map tiles");
    }
    let (events, _) = broadcast::channel(EVENT_QUEUE);
    let app = Arc::new(App {
        hub: Mutex::new(Hub::new(only.clone(), info, page)),
        events,
        pages: AtomicUsize::new(0),
        token: token.child_token(),
        tiles: local,
    });
    let sub = transport::subscribe(session, keys::everything()).await?;
    let feeder = {
        let app = app.clone();
        let token = token.clone();
        tokio::spawn(async move {
            loop {
                let r = tokio::select! {
                    _ = token.cancelled() => break,
                    r = sub.recv() => r,
                };
                let Some(r) = r else { break };
                let event = app.hub.lock().unwrap_or_else(|p| p.into_inner()).ingest(&r);
                if let Some(e) = event {
                    // no page open is not an error
                    let _ = app.events.send(Arc::from(e));
                }
            }
        })
    };
    let router = Router::new()
        .route(
            "/",
            get(|| async { static_file("index.html", INDEX_HTML, "text/html; charset=utf-8") }),
        )
        .route(
            "/app.js",
            get(|| async { static_file("app.js", APP_JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/style.css",
            get(|| async { static_file("style.css", STYLE_CSS, "text/css; charset=utf-8") }),
        )
        .route("/events", get(event_stream))
        .route("/state", get(state_json))
        .route("/tiles/{z}/{x}/{y}", get(tile))
        .with_state(app.clone());
    let addr: Option<SocketAddr> = listener.local_addr().ok();
    info!(
        url = %addr.map_or("?".into(), |a| format!("http://{a}/")),
        scenario = only.as_deref().unwrap_or("every scenario"),
        connect = %cfg.endpoints,
        "serving the live page"
    );
    let shutdown = app.token.clone();
    let served = axum::serve(listener, router)
        .with_graceful_shutdown(async move { shutdown.cancelled().await })
        .await;
    app.token.cancel();
    feeder.abort();
    let _ = feeder.await;
    served.map_err(WebError::Serve)
}

/// Variable naming a folder to serve the page's files from instead of the
/// copies built in: for working on the page without rebuilding.
pub const PAGE_DIR_VAR: &str = "EMLOC_WEB_PAGE_DIR";

fn static_file(name: &str, built_in: &'static str, content_type: &'static str) -> Response {
    let body = match std::env::var_os(PAGE_DIR_VAR) {
        Some(dir) => match std::fs::read_to_string(std::path::Path::new(&dir).join(name)) {
            Ok(text) => text,
            Err(e) => return (StatusCode::NOT_FOUND, format!("{PAGE_DIR_VAR}: {name}: {e}")).into_response(),
        },
        None => built_in.to_string(),
    };
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

async fn state_json(State(app): State<Arc<App>>) -> Response {
    let snap = app.snapshot();
    let mut v: Value = serde_json::from_str(&snap).unwrap_or(Value::Null);
    v["pages"] = json!(app.pages.load(Ordering::SeqCst));
    if let Some(t) = &app.tiles {
        let (served, missing) = t.counts();
        v["tiles"] = json!({ "source": t.name, "served": served, "missing": missing });
    }
    ([(header::CONTENT_TYPE, "application/json")], v.to_string()).into_response()
}

/// `GET /tiles/{z}/{x}/{y}`: a tile of the local source (XYZ scheme), 404
/// when it holds none there (or there is no local source).
async fn tile(State(app): State<Arc<App>>, Path((z, x, y)): Path<(u8, u32, u32)>) -> Response {
    let Some(tiles) = app.tiles.clone() else {
        return (
            StatusCode::NOT_FOUND,
            "no local tiles (--tiles mbtiles:FILE or dir:PATH)",
        )
            .into_response();
    };
    match tokio::task::spawn_blocking(move || tiles.get(z, x, y)).await {
        Ok(Ok(Some(t))) => (
            [
                (header::CONTENT_TYPE, t.content_type),
                (header::CACHE_CONTROL, "max-age=3600"),
            ],
            t.data,
        )
            .into_response(),
        Ok(Ok(None)) => (StatusCode::NOT_FOUND, format!("no tile {z}/{x}/{y}")).into_response(),
        Ok(Err(e)) => {
            warn!(reason = %e, "cannot read a tile");
            (StatusCode::INTERNAL_SERVER_ERROR, e).into_response()
        }
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}

async fn event_stream(State(app): State<Arc<App>>) -> Response {
    let Some(slot) = PageSlot::take(&app) else {
        warn!(pages = MAX_PAGES, "too many live pages; refusing one more");
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            format!("emloc web serves at most {MAX_PAGES} live pages at once"),
        )
            .into_response();
    };
    // subscribe before taking the snapshot: nothing falls between them
    let rx = app.events.subscribe();
    let first = app.snapshot();
    let stop = app.token.clone();
    let stream = futures_util::stream::unfold((Some(first), rx, slot), |(first, mut rx, slot)| async move {
        if let Some(s) = first {
            let e = Event::default().retry(Duration::from_millis(RETRY_MS)).data(s);
            return Some((Ok::<_, Infallible>(e), (None, rx, slot)));
        }
        match rx.recv().await {
            Ok(e) => Some((Ok(Event::default().data(&*e)), (None, rx, slot))),
            Err(broadcast::error::RecvError::Lagged(skipped)) => {
                // skip ahead: drop what is queued, start from the state now
                tracing::debug!(skipped, "a page fell behind; sending it a snapshot");
                let rx = rx.resubscribe();
                let s = slot.0.snapshot();
                Some((Ok(Event::default().data(s)), (None, rx, slot)))
            }
            Err(broadcast::error::RecvError::Closed) => None,
        }
    })
    .take_until(async move { stop.cancelled().await });
    Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(KEEP_ALIVE))
        .into_response()
}

/// The flags of `emloc web`.
#[derive(Debug, Clone, clap::Args)]
pub struct WebArgs {
    /// Address the page is served on (HTTP), e.g. 127.0.0.1:8080, or
    /// 0.0.0.0:8080 to let other machines see it (no authentication).
    #[arg(long, value_name = "ADDR", default_value = DEFAULT_LISTEN)]
    pub listen: String,
    /// Scenario file (TOML): follow the scenario it names, and take from
    /// it the geodetic origin (origin_lat_deg / origin_lon_deg: positions
    /// then read as latitude and longitude), the receivers expected and
    /// the Cramér-Rao bound plotted next to the error. Without it the
    /// page follows every scenario in the local frame, with no bound.
    #[arg(long, short, value_name = "FILE")]
    pub config: Option<std::path::PathBuf>,
    /// Follow only this scenario (default: every scenario, or the one
    /// --config names).
    #[arg(long, value_name = "NAME", conflicts_with = "config")]
    pub scenario: Option<String>,
    /// Map tiles under the plot (needs --config with a geodetic origin):
    /// mbtiles:FILE, an MBTiles file of image tiles, or dir:PATH, a folder
    /// of Z/X/Y.png tiles, both served by this server (no network); or a
    /// URL template with {z}, {x} and {y}, e.g.
    /// https://tile.openstreetmap.org/{z}/{x}/{y}.png, which the browser
    /// fetches (mind the provider's usage policy). Without it no tile is
    /// drawn and nothing is fetched.
    #[arg(long, value_name = "SOURCE")]
    pub tiles: Option<String>,
    /// Attribution drawn over the tiles, e.g. "(c) OpenStreetMap contributors".
    #[arg(long, value_name = "TEXT", requires = "tiles")]
    pub tiles_attribution: Option<String>,
    /// zenoh mode: peer (default) or client (through a router: emloc router, or zenohd).
    #[arg(long, value_name = "MODE")]
    pub mode: Option<transport::Mode>,
    /// zenoh endpoint to connect to (repeatable); default tcp/127.0.0.1:7448,
    /// where emloc-filterd listens.
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// zenoh endpoint to listen on (repeatable); default an ephemeral
    /// loopback port. (--listen is the page's HTTP address.)
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh_listen: Vec<String>,
    /// zenoh JSON5 configuration that replaces the loopback defaults
    /// (see config/zenoh/); --mode/--connect/--zenoh-listen still override it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<std::path::PathBuf>,
    /// Seconds to wait for a zenoh peer (the daemon, or a router) before
    /// failing with an error that names the endpoints tried (exit 1), as
    /// emloc watch does; see --serve-anyway.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub wait_s: f64,
    /// Serve the page even when no peer came within --wait-s (a warning,
    /// not an error; the page picks the daemon up when it comes).
    #[arg(long)]
    pub serve_anyway: bool,
}

impl WebArgs {
    /// The zenoh options these flags give.
    pub fn zenoh(&self) -> transport::ZenohOptions {
        transport::ZenohOptions {
            mode: self.mode,
            connect: self.connect.clone(),
            listen: self.zenoh_listen.clone(),
            config_file: self.zenoh_config.clone(),
        }
    }

    /// Where the session connects, in words.
    pub fn endpoints(&self) -> String {
        crate::tools::cli::ZenohArgs {
            mode: self.mode,
            connect: self.connect.clone(),
            listen: self.zenoh_listen.clone(),
            zenoh_config: self.zenoh_config.clone(),
        }
        .connect_description()
    }
}

/// `emloc web` from its flags: [`serve_command`] on stdout until Ctrl-C.
///
/// # Errors
/// As [`serve_command`].
pub fn command(a: WebArgs) -> anyhow::Result<()> {
    crate::tools::cli::init_tracing("warn");
    crate::tools::cli::until_signal(|token| async move { serve_command(&a, token, &mut std::io::stdout()).await })
}

/// `emloc web`: load the scenario file, bind, open the session, print the
/// URL on `out`, serve until `token` is cancelled.
///
/// # Errors
/// A bad scenario file (as [`crate::model::scenario::ScenarioError`]), a
/// bad flag, an address that cannot be bound, a session that cannot be
/// opened.
pub async fn serve_command(
    a: &WebArgs,
    token: CancellationToken,
    out: &mut (dyn std::io::Write + Send),
) -> anyhow::Result<()> {
    use anyhow::Context;
    let info = match &a.config {
        Some(p) => Some(crate::tools::cli::load_scenario(Some(p))?),
        None => None,
    };
    if let Some(name) = &a.scenario {
        keys::Topics::new(name).with_context(|| format!("--scenario {name:?}"))?;
    }
    let cfg = WebConfig {
        scenario: a.scenario.clone(),
        info,
        tiles: a.tiles.clone(),
        tiles_attribution: a.tiles_attribution.clone(),
        endpoints: a.endpoints(),
    };
    cfg.check()?;
    let listener = bind(&a.listen).await?;
    let session = transport::open(&a.zenoh(), transport::Role::Connector)
        .await
        .with_context(|| format!("opening the zenoh session (connecting to {})", cfg.endpoints))?;
    let url = listener
        .local_addr()
        .map_or_else(|_| a.listen.clone(), |addr| format!("http://{addr}/"));
    let followed = cfg
        .scenario
        .clone()
        .or_else(|| cfg.info.as_ref().map(|s| s.name.clone()));
    let health_key = match &followed {
        Some(name) => keys::Topics::new(name)?.health(),
        None => keys::all_health(),
    };
    let wait = Duration::try_from_secs_f64(a.wait_s).context("--wait-s must be a number of seconds >= 0")?;
    let what = format!("serving {url}");
    match watch::reach(&session, wait, &health_key, &cfg.endpoints, &what, &token).await {
        Ok(Some(r)) => eprintln!("connected to {}; {}", cfg.endpoints, r.describe(&health_key)),
        Ok(None) => {
            transport::close(session).await;
            return Ok(());
        }
        Err(e) if a.serve_anyway => eprintln!("warning: {e}; serving anyway (--serve-anyway)"),
        Err(e) => {
            transport::close(session).await;
            return Err(e.into());
        }
    }
    writeln!(
        out,
        "emloc web: {url} (following {}; zenoh: {}); Ctrl-C stops",
        followed.unwrap_or_else(|| "every scenario".into()),
        cfg.endpoints
    )?;
    out.flush()?;
    run(session, listener, cfg, token).await?;
    Ok(())
}
