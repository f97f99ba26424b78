//! The zenoh configuration of each role: the loopback defaults, the
//! endpoints and their checks, the ports tests take (module docs of
//! [`super`]).

use super::*;

/// `tcp/127.0.0.1:<port>`.
pub fn loopback_endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Ports [`free_loopback_port`] hands out: below the kernel's ephemeral
/// range, so that no outgoing connection of any process takes one between
/// the pick and the listener's bind.
fn reservable_ports() -> std::ops::Range<u16> {
    // the ephemeral range starts at 32768 by default (Linux); read it when
    // the kernel says
    let ephemeral_start = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|t| t.split_whitespace().next()?.parse::<u16>().ok())
        .unwrap_or(32768);
    if ephemeral_start > 12_000 {
        10_000..ephemeral_start
    } else {
        // an unusual kernel setting: above the range instead
        61_000..65_000
    }
}

/// A loopback TCP port that is free now and that no other process using
/// this function gets while this one runs: picked at random below the
/// ephemeral range (port 0 would hand out an ephemeral port, which any
/// outgoing connection, of this machine's other tests say, can take before
/// the listener binds it), checked by binding it, and reserved with an
/// exclusive lock on a file under the temporary directory
/// (`emloc-ports/<port>`) held until the process exits.
///
/// # Errors
/// When no port of the range can be bound and locked.
pub fn free_loopback_port() -> std::io::Result<u16> {
    use std::os::fd::AsRawFd;
    use std::sync::Mutex;
    static HELD: Mutex<Vec<std::fs::File>> = Mutex::new(Vec::new());
    let range = reservable_ports();
    let len = u32::from(range.end - range.start);
    let dir = std::env::temp_dir().join("emloc-ports");
    std::fs::create_dir_all(&dir)?;
    let seed = std::process::id()
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
    // an odd stride visits every port of the range once
    let start = seed.wrapping_mul(2_654_435_761) % len;
    for i in 0..len {
        let port = range.start + ((start + i * 7919) % len) as u16;
        let Ok(file) = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(dir.join(port.to_string()))
        else {
            continue;
        };
        // SAFETY: flock on a descriptor this function owns
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            continue; // another process holds it
        }
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_err() {
            continue;
        }
        HELD.lock().unwrap_or_else(|e| e.into_inner()).push(file);
        return Ok(port);
    }
    Err(std::io::Error::new(
        std::io::ErrorKind::AddrInUse,
        format!("no free loopback port in {}..{}", range.start, range.end),
    ))
}

fn json_list(v: &[String]) -> String {
    serde_json::to_string(v).expect("a list of strings serialises")
}

pub(super) fn insert(config: &mut zenoh::Config, key: &str, value: &str) -> Result<(), TransportError> {
    config
        .insert_json5(key, value)
        .map_err(|e| TransportError::Config(format!("{key} = {value}: {e}")))
}

/// A zenoh error on one line, without the " at <source path>:<line>."
/// that zenoh appends to each error of a chain (a path on the build
/// machine, no use to the reader).
pub(super) fn zenoh_message(m: &str) -> String {
    let mut out = m.replace('\n', " ");
    while let Some(i) = out.find(" at /") {
        // the path runs to ".rs:<line>", then an optional "."
        let rest = &out[i + 4..];
        let Some(rs) = rest.find(".rs:") else { break };
        let digits = rest[rs + 4..].chars().take_while(char::is_ascii_digit).count();
        if digits == 0 || rest[..rs].contains(' ') {
            break;
        }
        let mut end = i + 4 + rs + 4 + digits;
        if out[end..].starts_with('.') {
            end += 1;
        }
        out.replace_range(i..end, "");
    }
    out
}

/// Each endpoint parses as zenoh's `<protocol>/<address>[?<metadata>][#<config>]`:
/// checked before the configuration takes the list, whose own error is a
/// JSON5 dump.
fn check_endpoints(what: &str, list: &[String]) -> Result<(), TransportError> {
    for e in list {
        e.parse::<zenoh::config::EndPoint>().map_err(|err| {
            TransportError::Config(format!(
                "bad {what} endpoint {e:?}: {}",
                zenoh_message(&err.to_string())
            ))
        })?;
    }
    Ok(())
}

/// Build the zenoh configuration of a process in `role`.
///
/// Without a file: mode (default peer), multicast scouting off, gossip on
/// (it only travels over existing links), fast connect retries, and
/// loopback endpoints by role: a listener listens on `opts.listen` (default
/// [`DEFAULT_ENDPOINT`]) and connects to `opts.connect` only if given; a
/// connector connects to `opts.connect` (default [`DEFAULT_ENDPOINT`]) and
/// listens on `opts.listen` (default `tcp/127.0.0.1:0` in peer mode,
/// nothing in client mode); a router ([`Role::Router`]) is in router mode,
/// listens on `opts.listen` (default [`DEFAULT_ROUTER_ENDPOINT`]) and
/// connects to `opts.connect`. With a file: the file, then the flags that
/// are given (and router mode for a router).
///
/// `role` picks which of `opts.connect` / `opts.listen` apply: a listener
/// ignores `connect` unless it is not also its `listen` (so one
/// [`ZenohOptions::loopback`] serves both sides).
///
/// # Errors
/// [`TransportError::ConfigFile`] for an unreadable or invalid file,
/// [`TransportError::Config`] for an endpoint zenoh refuses.
pub fn build_config(opts: &ZenohOptions, role: Role) -> Result<zenoh::Config, TransportError> {
    check_endpoints("--listen", &opts.listen)?;
    check_endpoints("--connect", &opts.connect)?;
    let (listen, connect) = endpoints(opts, role);
    let forced_mode = match role {
        Role::Router => Some(Mode::Router),
        Role::Listener | Role::Connector => opts.mode,
    };
    let mut c = match &opts.config_file {
        Some(path) => {
            let mut c = zenoh::Config::from_file(path).map_err(|e| TransportError::ConfigFile {
                path: path.display().to_string(),
                message: zenoh_message(&e.to_string()),
            })?;
            if let Some(m) = forced_mode {
                insert(&mut c, "mode", &format!("{:?}", m.as_str()))?;
            }
            if !opts.listen.is_empty() {
                insert(&mut c, "listen/endpoints", &json_list(&listen))?;
            }
            if !opts.connect.is_empty() {
                insert(&mut c, "connect/endpoints", &json_list(&connect))?;
            }
            return Ok(c);
        }
        None => zenoh::Config::default(),
    };
    let mode = forced_mode.unwrap_or_default();
    insert(&mut c, "mode", &format!("{:?}", mode.as_str()))?;
    insert(&mut c, "scouting/multicast/enabled", "false")?;
    insert(&mut c, "scouting/delay", "50")?;
    insert(
        &mut c,
        "connect/retry",
        "{ period_init_ms: 50, period_max_ms: 500, period_increase_factor: 1.5 }",
    )?;
    insert(&mut c, "transport/link/tx/batch_size", &BATCH_SIZE.to_string())?;
    // room for bursts (a backlog of ticks closing at once publishes many
    // estimates back to back): 16 batches per data queue instead of 2, so a
    // healthy but momentarily unscheduled link drops nothing; then a
    // droppable message waits at most DROP_WAIT_US for room before it is
    // dropped for that link only (zenoh: 1 ms, and 50 ms for a fragmented
    // one such as a cloud, which would let a stalled viewer slow the rest)
    insert(&mut c, "transport/link/tx/queue/size/data", "16")?;
    insert(&mut c, "transport/link/tx/queue/size/data_low", "16")?;
    insert(
        &mut c,
        "transport/link/tx/queue/congestion_control/drop",
        &format!("{{ wait_before_drop: {DROP_WAIT_US}, max_wait_before_drop_fragments: {DROP_WAIT_FRAGMENTS_US} }}"),
    )?;
    insert(&mut c, "listen/endpoints", &json_list(&listen))?;
    insert(&mut c, "connect/endpoints", &json_list(&connect))?;
    Ok(c)
}

/// The (listen, connect) endpoints of `role` under `opts`, without a file.
fn endpoints(opts: &ZenohOptions, role: Role) -> (Vec<String>, Vec<String>) {
    let mode = opts.mode.unwrap_or_default();
    match role {
        Role::Listener => {
            let listen = if mode == Mode::Client {
                Vec::new()
            } else if opts.listen.is_empty() {
                vec![DEFAULT_ENDPOINT.to_string()]
            } else {
                opts.listen.clone()
            };
            let connect: Vec<String> = opts.connect.iter().filter(|e| !listen.contains(e)).cloned().collect();
            let connect = if mode == Mode::Client && connect.is_empty() {
                vec![DEFAULT_ENDPOINT.to_string()]
            } else {
                connect
            };
            (listen, connect)
        }
        Role::Connector => {
            let connect = if opts.connect.is_empty() {
                vec![DEFAULT_ENDPOINT.to_string()]
            } else {
                opts.connect.clone()
            };
            let listen: Vec<String> = match mode {
                Mode::Client => Vec::new(),
                _ if opts.listen.is_empty() || opts.listen == connect => vec!["tcp/127.0.0.1:0".to_string()],
                _ => opts.listen.clone(),
            };
            (listen, connect)
        }
        Role::Router => {
            let listen = if opts.listen.is_empty() {
                vec![DEFAULT_ROUTER_ENDPOINT.to_string()]
            } else {
                opts.listen.clone()
            };
            let connect = opts.connect.iter().filter(|e| !listen.contains(e)).cloned().collect();
            (listen, connect)
        }
    }
}

/// The endpoints a configuration listens on and connects to, in `mode`
/// (a file may give one list per mode): what a router prints at start.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Endpoints {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

/// The `listen/endpoints` and `connect/endpoints` of `config` for `mode`.
pub fn configured_endpoints(config: &zenoh::Config, mode: Mode) -> Endpoints {
    let list = |key: &str| -> Vec<String> {
        let value: serde_json::Value = config
            .get_json(key)
            .ok()
            .and_then(|j| serde_json::from_str(&j).ok())
            .unwrap_or_default();
        // either one list, or one per mode ({ router: [...], peer: [...] })
        let value = match value {
            serde_json::Value::Object(mut per_mode) => per_mode.remove(mode.as_str()).unwrap_or_default(),
            v => v,
        };
        serde_json::from_value(value).unwrap_or_default()
    };
    Endpoints {
        listen: list("listen/endpoints"),
        connect: list("connect/endpoints"),
    }
}
