//! docker-compose.yml, checked and run.
//!
//! Checked without Docker: it parses; two `emloc router`s form a mesh
//! (each connects to the other's port); every other service is a zenoh
//! client of one of them; every service has host networking and a loopback
//! endpoint by default; every scenario file it names exists under config/;
//! each daemon shard's scenario has all its receivers; every command names
//! a binary both Dockerfiles install, and the binary itself accepts the
//! command's flags and values (the command is run with `--help` appended:
//! clap refuses an unknown flag or a bad value before it prints help).
//!
//! Run with Docker: the stack comes up on free loopback ports from an image
//! of this build's binaries (scripts/docker-host-image.sh, no registry), a
//! zenoh client of router A sees estimates of both shards made from the
//! samples of all their receivers (half of which sit on the other router),
//! the watcher prints them, and the stack is taken down, also on failure.
//! Without Docker the test fails in CI (`CI` set, as for the Python client's
//! test, or `EMLOC_REQUIRE_DOCKER`, which .ci/run sets) and is skipped,
//! loudly, elsewhere.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use emloc::model::scenario::Scenario;
use emloc::service::keys;
use emloc::service::transport::{self, Mode, Role, ZenohOptions};
use emloc::service::wire::EstimateMsg;
use serde_yaml::Value;

const COMPOSE: &str = include_str!("../docker-compose.yml");
const DOCKERFILES: [(&str, &str); 2] = [
    ("Dockerfile", include_str!("../Dockerfile")),
    ("Dockerfile.host", include_str!("../Dockerfile.host")),
];
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn binary(name: &str) -> &'static str {
    match name {
        "emloc" => env!("CARGO_BIN_EXE_emloc"),
        "emloc-rx" => env!("CARGO_BIN_EXE_emloc-rx"),
        "emloc-filterd" => env!("CARGO_BIN_EXE_emloc-filterd"),
        other => panic!("docker-compose.yml runs {other:?}, which is not an emloc binary"),
    }
}

/// Compose's `${NAME:-default}` with `env`, else the default; any other
/// use of `$` is refused, so the checks below see what compose would run.
fn interpolate(s: &str, env: &BTreeMap<&str, String>) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find('$') {
        out.push_str(&rest[..i]);
        let tail = &rest[i..];
        let end = tail
            .find('}')
            .unwrap_or_else(|| panic!("unterminated variable in {s:?}"));
        let (name, default) = tail[..end]
            .strip_prefix("${")
            .and_then(|v| v.split_once(":-"))
            .unwrap_or_else(|| panic!("only ${{NAME:-default}} is used here, not {s:?}"));
        out.push_str(env.get(name).map_or(default, String::as_str));
        rest = &tail[end + 1..];
    }
    out.push_str(rest);
    out
}

/// A service: its name, interpolated command and network mode.
struct Service {
    name: String,
    command: Vec<String>,
    network_mode: Option<String>,
}

impl Service {
    fn bin(&self) -> &str {
        &self.command[0]
    }

    fn args(&self) -> &[String] {
        &self.command[1..]
    }

    /// The value after `flag`.
    fn arg(&self, flag: &str) -> Option<&str> {
        let a = self.args();
        a.iter().position(|x| x == flag).map(|i| a[i + 1].as_str())
    }

    fn is_router(&self) -> bool {
        self.bin() == "emloc" && self.args().first().map(String::as_str) == Some("router")
    }

    /// The scenario it runs: the file of `--config` (under config/, where
    /// the images' /etc/emloc comes from), else the paper scenario.
    fn scenario(&self) -> Scenario {
        match self.arg("--config") {
            Some(p) => {
                let rel = p
                    .strip_prefix("/etc/emloc/")
                    .unwrap_or_else(|| panic!("{}: {p} is not under /etc/emloc (config/)", self.name));
                Scenario::from_file(Path::new(ROOT).join("config").join(rel))
                    .unwrap_or_else(|e| panic!("{}: {e}", self.name))
            }
            None => Scenario::paper(),
        }
    }
}

fn services(env: &BTreeMap<&str, String>) -> Vec<Service> {
    let doc: Value = serde_yaml::from_str(COMPOSE).expect("docker-compose.yml parses");
    let services = doc
        .get("services")
        .and_then(Value::as_mapping)
        .expect("a services mapping");
    services
        .iter()
        .map(|(k, v)| {
            let name = k.as_str().expect("service names are strings").to_string();
            let command = v
                .get("command")
                .and_then(Value::as_sequence)
                .unwrap_or_else(|| panic!("{name}: command is a list"))
                .iter()
                .map(|c| interpolate(c.as_str().expect("command items are strings"), env))
                .collect();
            let network_mode = v.get("network_mode").and_then(Value::as_str).map(String::from);
            Service {
                name,
                command,
                network_mode,
            }
        })
        .collect()
}

/// Whether a Dockerfile's `COPY` lines put `bin` in the image: from the
/// build stage's `.../release/<bin>` (Dockerfile) or the build context's
/// `<bin>` (Dockerfile.host).
fn installs(dockerfile: &str, bin: &str) -> bool {
    dockerfile
        .lines()
        .filter(|l| l.starts_with("COPY ") && l.trim_end().ends_with("/usr/local/bin/"))
        .flat_map(str::split_whitespace)
        .any(|w| w == bin || w.ends_with(&format!("/release/{bin}")))
}

/// The port of a `tcp/<host>:<port>` endpoint, and whether the host is
/// loopback.
fn port_of(endpoint: &str) -> (u16, bool) {
    let addr = endpoint.strip_prefix("tcp/").expect("a tcp endpoint");
    let (host, port) = addr.rsplit_once(':').expect("host:port");
    (port.parse().expect("a port number"), host == "127.0.0.1")
}

#[test]
fn compose_services_run_real_binaries_with_real_flags() {
    let services = services(&BTreeMap::new());
    let routers: Vec<&Service> = services.iter().filter(|s| s.is_router()).collect();
    assert_eq!(routers.len(), 2, "two routers in a mesh");
    let router_ports: BTreeSet<u16> = routers
        .iter()
        .map(|r| {
            let (port, loopback) = port_of(r.arg("--listen").expect("a router listens"));
            assert!(loopback, "{}: not loopback by default", r.name);
            port
        })
        .collect();
    assert_eq!(router_ports.len(), 2, "the routers listen on two ports");
    for r in &routers {
        let (own, _) = port_of(r.arg("--listen").expect("listens"));
        let (other, _) = port_of(r.arg("--connect").expect("joins the mesh"));
        assert!(
            other != own && router_ports.contains(&other),
            "{}: connects to {other}",
            r.name
        );
    }

    let mut kinds = BTreeMap::new();
    let mut shards = BTreeMap::new();
    let mut receivers: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut clients_of = BTreeMap::new();
    for s in &services {
        assert_eq!(s.network_mode.as_deref(), Some("host"), "{}: host networking", s.name);
        for (file, text) in DOCKERFILES {
            assert!(
                installs(text, s.bin()),
                "{}: {file} does not install {}",
                s.name,
                s.bin()
            );
        }
        let kind = if s.bin() == "emloc" {
            format!("emloc {}", s.args()[0])
        } else {
            s.bin().to_string()
        };
        *kinds.entry(kind).or_insert(0) += 1;
        if !s.is_router() {
            assert_eq!(s.arg("--mode"), Some("client"), "{}", s.name);
            let (port, loopback) = port_of(s.arg("--connect").expect("connects"));
            assert!(
                loopback && router_ports.contains(&port),
                "{}: not a client of a router",
                s.name
            );
            *clients_of.entry(port).or_insert(0) += 1;
        }
        let scenario = s.scenario();
        if s.bin() == "emloc-filterd" {
            assert!(
                shards.insert(scenario.name.clone(), s.name.clone()).is_none(),
                "two daemons of {}",
                scenario.name
            );
        }
        if let Some(id) = s.arg("--receiver") {
            assert!(
                scenario.receivers.iter().any(|r| r.id == id),
                "{}: no receiver {id} in scenario {}",
                s.name,
                scenario.name
            );
            receivers
                .entry(scenario.name.clone())
                .or_default()
                .insert(id.to_string());
        }
        // the binary accepts exactly these flags and values
        let out = Command::new(binary(s.bin()))
            .args(s.args())
            .arg("--help")
            .output()
            .expect("run the binary");
        assert!(
            out.status.success(),
            "{}: `{} --help` is refused: {}",
            s.name,
            s.command.join(" "),
            String::from_utf8_lossy(&out.stderr)
        );
        let help = String::from_utf8_lossy(&out.stdout);
        for flag in s.args().iter().filter(|a| a.starts_with("--")) {
            assert!(
                help.contains(flag.as_str()),
                "{}: {flag} not in the help of {}",
                s.name,
                s.bin()
            );
        }
    }
    // every shard has all its scenario's receivers, and nothing else runs one
    assert_eq!(shards.keys().collect::<Vec<_>>(), receivers.keys().collect::<Vec<_>>());
    assert!(shards.len() >= 2, "daemon shards: {shards:?}");
    for s in services.iter().filter(|s| s.bin() == "emloc-filterd") {
        let scenario = s.scenario();
        let all: BTreeSet<String> = scenario.receivers.iter().map(|r| r.id.clone()).collect();
        assert_eq!(receivers[&scenario.name], all, "the receivers of {}", scenario.name);
    }
    assert_eq!(clients_of.len(), 2, "both routers have clients: {clients_of:?}");
    assert_eq!(kinds.get("emloc watch"), Some(&1));
}

#[test]
fn a_wrong_flag_would_be_caught() {
    // the check above relies on clap refusing unknown flags before --help
    for args in [
        &["--receiver", "drone1", "--no-such-flag", "--help"][..],
        &["--receiver", "drone1", "--mode", "bogus", "--help"][..],
    ] {
        let out = Command::new(binary("emloc-rx")).args(args).output().unwrap();
        assert!(!out.status.success(), "{args:?}");
    }
    let out = Command::new(binary("emloc"))
        .args(["router", "--mode", "client", "--help"])
        .output()
        .unwrap();
    assert!(!out.status.success(), "emloc router takes no --mode");
}

#[test]
fn interpolation_takes_the_environment_then_the_default() {
    let env = BTreeMap::from([("A", "1".to_string())]);
    assert_eq!(interpolate("tcp/${H:-127.0.0.1}:${A:-7447}", &env), "tcp/127.0.0.1:1");
}

// ---- the stack, run -------------------------------------------------

/// How to call compose here: the `docker compose` plugin or Debian's
/// `docker-compose`; `None` when neither runs.
fn compose_program() -> Option<Vec<&'static str>> {
    let runs = |p: &[&str]| {
        Command::new(p[0])
            .args(&p[1..])
            .arg("version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    };
    [&["docker", "compose"][..], &["docker-compose"][..]]
        .into_iter()
        .find(|p| runs(p))
        .map(<[&str]>::to_vec)
}

fn found(program: &str, arg: &str) -> bool {
    Command::new(program)
        .arg(arg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok()
}

/// What this machine lacks to run the stack, if anything: the docker CLI,
/// compose, and an engine or dockerd to start one (scripts/dockerd.sh).
fn missing_docker() -> Option<String> {
    let mut missing = Vec::new();
    if !found("docker", "--version") {
        missing.push("the docker CLI");
    }
    if compose_program().is_none() {
        missing.push("docker compose / docker-compose");
    }
    let engine = Command::new("docker")
        .arg("info")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !engine && !found("dockerd", "--version") {
        missing.push("a Docker engine (dockerd)");
    }
    (!missing.is_empty()).then(|| missing.join(", "))
}

fn run(cmd: &mut Command, what: &str) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: cannot run: {e}"));
    assert!(
        out.status.success(),
        "{what}: {}\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A compose project that is taken down (and its image removed) however
/// the test ends; on a failure, the end of every service's log first.
struct Stack {
    compose: Vec<&'static str>,
    project: String,
    env: BTreeMap<&'static str, String>,
    image: String,
    up: bool,
}

impl Stack {
    fn command(&self) -> Command {
        let mut c = Command::new(self.compose[0]);
        c.args(&self.compose[1..])
            .args(["-p", &self.project, "-f", &format!("{ROOT}/docker-compose.yml")])
            .envs(&self.env)
            .stdin(Stdio::null());
        c
    }

    fn logs(&self, service: Option<&str>, tail: Option<u32>) -> String {
        let mut c = self.command();
        c.args(["logs", "--no-color"]);
        if let Some(n) = tail {
            c.arg(format!("--tail={n}"));
        }
        c.args(service);
        let out = c.output().expect("compose logs");
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    fn down(&mut self) -> Output {
        self.up = false;
        self.command()
            .args(["down", "--timeout", "5"])
            .output()
            .expect("compose down")
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        if self.up {
            if std::thread::panicking() {
                eprintln!("--- the stack's logs ---\n{}", self.logs(None, Some(40)));
            }
            let out = self.down();
            if !out.status.success() {
                eprintln!("compose down failed: {}", String::from_utf8_lossy(&out.stderr));
            }
        }
        let _ = Command::new("docker")
            .args(["rmi", "--force", &self.image])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }
}

/// The containers and images of earlier runs of this test whose process is
/// gone (killed before its guard ran), removed so that they do not pile up
/// on a machine CI reuses; a live run's (another worktree's) are left.
fn remove_stale_runs() {
    let gone = |name: &str| {
        name.strip_prefix("emloc-test-")
            .or_else(|| name.strip_prefix("emloc:test-"))
            .and_then(|pid| pid.parse::<u32>().ok())
            .is_some_and(|pid| !Path::new(&format!("/proc/{pid}")).exists())
    };
    let listed = |args: &[&str]| -> Vec<(String, String)> {
        let out = Command::new("docker").args(args).output().expect("docker runs");
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| l.split_once(' '))
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    };
    let containers = listed(&[
        "ps",
        "-a",
        "--filter",
        "label=com.docker.compose.project",
        "--format",
        "{{.ID}} {{.Label \"com.docker.compose.project\"}}",
    ]);
    let images = listed(&["images", "emloc", "--format", "{{.ID}} {{.Repository}}:{{.Tag}}"]);
    for (kind, list) in [("container", containers), ("image", images)] {
        for (id, name) in list.into_iter().filter(|(_, n)| gone(n)) {
            eprintln!("removing the {kind} {name} of a dead run");
            // an image by its tag: its id may carry a live run's tag too
            let (rm, what) = if kind == "container" {
                ("rm", &id)
            } else {
                ("rmi", &name)
            };
            let _ = Command::new("docker").args([rm, "--force", what]).output();
        }
    }
}

/// Estimates per scenario, received by a client of `endpoint` until each
/// of `want` has `count` of them, within `secs`.
async fn estimates(
    endpoint: &str,
    want: &BTreeSet<String>,
    count: usize,
    secs: u64,
) -> BTreeMap<String, Vec<EstimateMsg>> {
    let opts = ZenohOptions {
        mode: Some(Mode::Client),
        connect: vec![endpoint.to_string()],
        ..Default::default()
    };
    let deadline = tokio::time::Instant::now() + Duration::from_secs(secs);
    // a client fails at once while its router is not up yet: retry
    let session = loop {
        match transport::open(&opts, Role::Connector).await {
            Ok(s) => break s,
            Err(e) if tokio::time::Instant::now() > deadline => panic!("no router at {endpoint}: {e}"),
            Err(_) => tokio::time::sleep(Duration::from_millis(250)).await,
        }
    };
    let sub = transport::subscribe(&session, keys::all_estimates())
        .await
        .expect("subscribe");
    let mut got: BTreeMap<String, Vec<EstimateMsg>> = BTreeMap::new();
    while want.iter().any(|s| got.get(s).map_or(0, Vec::len) < count) {
        let r = tokio::time::timeout_at(deadline, sub.recv())
            .await
            .unwrap_or_else(|_| {
                let counts: BTreeMap<_, _> = got.iter().map(|(k, v)| (k, v.len())).collect();
                panic!("within {secs} s, only these estimates came: {counts:?}")
            })
            .expect("the session is open");
        let e: EstimateMsg = r.decode().expect("an estimate decodes");
        got.entry(e.scenario.clone()).or_default().push(e);
    }
    transport::close(session).await;
    got
}

#[test]
fn the_compose_stack_runs_and_its_shards_publish_estimates() {
    if let Some(what) = missing_docker() {
        let msg = format!("the compose stack needs {what} (apt-get install docker.io docker-compose debootstrap)");
        // CI (any CI, and .ci/run's EMLOC_REQUIRE_DOCKER) must run it
        assert!(
            std::env::var_os("CI").is_none() && std::env::var_os("EMLOC_REQUIRE_DOCKER").is_none(),
            "{msg}"
        );
        eprintln!("\n*** SKIPPED the_compose_stack_runs_and_its_shards_publish_estimates: {msg} ***\n");
        return;
    }
    let compose = compose_program().expect("checked above");
    let t0 = Instant::now();
    let bin_dir = PathBuf::from(env!("CARGO_BIN_EXE_emloc"))
        .parent()
        .expect("a binary directory")
        .to_path_buf();
    let pid = std::process::id();
    let image = format!("emloc:test-{pid}");
    let (port_a, port_b) = (
        transport::free_loopback_port().expect("a port"),
        transport::free_loopback_port().expect("a port"),
    );
    let env = BTreeMap::from([
        ("EMLOC_IMAGE", image.clone()),
        ("EMLOC_ROUTER_A_PORT", port_a.to_string()),
        ("EMLOC_ROUTER_B_PORT", port_b.to_string()),
    ]);
    let mut stack = Stack {
        compose,
        project: format!("emloc-test-{pid}"),
        env,
        image: image.clone(),
        up: false,
    };
    // its messages (dockerd started, base image built) go to the test's stderr
    run(
        Command::new(format!("{ROOT}/scripts/docker-host-image.sh"))
            .env("EMLOC_BIN_DIR", &bin_dir)
            .env("EMLOC_IMAGE", &image)
            .stderr(Stdio::inherit()),
        "scripts/docker-host-image.sh",
    );
    remove_stale_runs();
    eprintln!("image {image} built in {:.1} s", t0.elapsed().as_secs_f64());

    let t1 = Instant::now();
    stack.up = true;
    run(stack.command().args(["up", "-d", "--no-build"]), "compose up");

    // what the file runs, with these ports
    let services = services(&stack.env);
    let scenarios: BTreeMap<String, Scenario> = services
        .iter()
        .filter(|s| s.bin() == "emloc-filterd")
        .map(|s| {
            let sc = s.scenario();
            (sc.name.clone(), sc)
        })
        .collect();
    let names: BTreeSet<String> = scenarios.keys().cloned().collect();
    let count = 3;
    let rt = emloc::tools::cli::runtime().expect("a runtime");
    let got = rt.block_on(estimates(&transport::loopback_endpoint(port_a), &names, count, 120));
    eprintln!(
        "{count}+ estimates of each of {names:?} through router A within {:.1} s of compose up",
        t1.elapsed().as_secs_f64()
    );
    for (name, list) in &got {
        let scenario = &scenarios[name];
        let all: BTreeSet<&str> = scenario.receivers.iter().map(|r| r.id.as_str()).collect();
        for e in list {
            assert!(e.mean_m.iter().all(|v| v.is_finite()), "{name}: {e:?}");
        }
        // the samples of every receiver, half of them from the other
        // router, reached the shard
        let best = list.iter().map(|e| e.receivers.len()).max().unwrap_or(0);
        let full = list
            .iter()
            .find(|e| e.receivers.iter().map(String::as_str).collect::<BTreeSet<_>>() == all);
        assert!(
            full.is_some(),
            "{name}: no estimate from all of {all:?} (at most {best})"
        );
        let last = list.last().expect("estimates");
        eprintln!("{}", emloc::service::watch::format_estimate(last, None));
    }

    // the watcher (a client of router B) prints both shards' estimates
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let log = stack.logs(Some("watch"), None);
        let seen: BTreeSet<&String> = names
            .iter()
            .filter(|n| log.lines().any(|l| l.contains(&format!("| {n} k "))))
            .collect();
        if seen.len() == names.len() {
            break;
        }
        assert!(Instant::now() < deadline, "the watcher printed only {seen:?}:\n{log}");
        std::thread::sleep(Duration::from_millis(500));
    }

    let t2 = Instant::now();
    let out = stack.down();
    assert!(
        out.status.success(),
        "compose down: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!(
        "compose down in {:.1} s; {:.1} s in all",
        t2.elapsed().as_secs_f64(),
        t0.elapsed().as_secs_f64()
    );
}
