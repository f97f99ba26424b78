//! The docs' commands, run: every ```sh block of README.md and docs/*.md
//! is either run as written, in a scratch directory with the binaries of
//! this build first on PATH and its own loopback ports, and its outcome
//! checked (README.md's and docs/RECORDING.md's blocks, docs/WEB.md's and
//! docs/WIRE.md's), or, for deployment templates that name other hosts,
//! certificates or system paths, each of its emloc commands is run with
//! `--help` appended (clap refuses an unknown flag or a bad value before it
//! prints help), so a flag renamed in a binary fails here. A block that is
//! in neither list fails the test: a new block gets classified.
//!
//! Ports: wrapper scripts named like the binaries add `--listen` /
//! `--connect` on this test's ports when the command gives none (the docs
//! use the defaults, 7448 for the daemon, 8080 for the page), and an
//! explicit `127.0.0.1:<port>` in a block is mapped to a free port. The
//! wrappers `exec` the binaries, so `$!` and `kill` in a block reach the
//! binary itself.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use emloc::service::recording;
use emloc::service::transport;

/// One block run at a time: each is a whole service on a 2-core machine.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bin_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_emloc"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// A ```sh block: its document, the line of its opening fence, its text.
#[derive(Debug, Clone)]
struct Block {
    doc: String,
    line: usize,
    text: String,
}

impl Block {
    /// The first command line (comments and blank lines skipped).
    fn first(&self) -> &str {
        self.text
            .lines()
            .map(str::trim)
            .find(|l| !l.is_empty() && !l.starts_with('#'))
            .unwrap_or("")
    }

    fn at(&self) -> String {
        format!("{}:{}", self.doc, self.line)
    }
}

fn blocks() -> Vec<Block> {
    let mut docs = vec![repo().join("README.md")];
    let mut more: Vec<PathBuf> = std::fs::read_dir(repo().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    more.sort();
    docs.extend(more);
    let mut out = Vec::new();
    for path in docs {
        let doc = path.strip_prefix(repo()).unwrap().display().to_string();
        let text = std::fs::read_to_string(&path).unwrap();
        let mut open: Option<(usize, String)> = None;
        for (i, line) in text.lines().enumerate() {
            match &mut open {
                None if line.trim_start() == "```sh" => open = Some((i + 1, String::new())),
                None => {}
                Some(_) if line.trim_start().starts_with("```") => {
                    let (at, body) = open.take().unwrap();
                    out.push(Block {
                        doc: doc.clone(),
                        line: at,
                        text: body,
                    });
                }
                Some((_, body)) => {
                    body.push_str(line);
                    body.push('\n');
                }
            }
        }
    }
    out
}

/// How a block is covered.
enum Cover {
    /// Run as written; done when `done` holds (or the script ends), within
    /// `secs`; then `check`.
    Run {
        secs: u64,
        done: fn(&Sandbox) -> bool,
        check: fn(&Sandbox),
    },
    /// Each emloc command with `--help` appended; the reason it is not run.
    Flags(&'static str),
}

/// Blocks by document and the start of their first command line.
fn covers() -> Vec<(&'static str, &'static str, Cover)> {
    use Cover::*;
    vec![
        (
            "README.md",
            "cargo build --release && target/release/emloc demo",
            Run {
                secs: 180,
                done: Sandbox::script_ended,
                check: |s| {
                    s.assert_clean();
                    let out = s.stdout();
                    assert!(
                        out.contains("max relative difference 0.0e0"),
                        "the demo's summary:\n{out}"
                    );
                },
            },
        ),
        (
            "README.md",
            "target/release/emloc twin --config config/scenarios/paper_phase.toml --runs 20",
            Run {
                secs: 900,
                done: Sandbox::script_ended,
                check: |s| {
                    s.assert_clean();
                    let out = s.stdout();
                    assert!(out.contains("final error"), "the twin's report:\n{out}");
                    assert!(
                        out.contains("max relative difference 0.0e0"),
                        "the demo's summary:\n{out}"
                    );
                },
            },
        ),
        (
            "README.md",
            "target/release/emloc-filterd &",
            Run {
                secs: 90,
                done: |s| s.exited("emloc-rx", 4) && s.stdout_lines_with(" k ") >= 100,
                check: |s| {
                    s.assert_clean();
                    let out = s.stdout();
                    assert!(out.lines().any(|l| l.starts_with("paper k  100 ")), "{out}");
                },
            },
        ),
        (
            "README.md",
            "target/release/emloc-filterd & daemon=$!",
            Run {
                secs: 150,
                done: Sandbox::script_ended,
                check: check_record_replay_export,
            },
        ),
        (
            "docs/RECORDING.md",
            "emloc-filterd --config config/paper.toml & daemon=$!",
            Run {
                secs: 150,
                done: Sandbox::script_ended,
                check: check_record_replay_export,
            },
        ),
        (
            "docs/RECORDING.md",
            "emloc export FILE --format",
            Flags("a synopsis: its first line is not a command, its second needs a run going (tests/export.rs)"),
        ),
        (
            "docs/SIGNALS.md",
            "target/release/emloc twin --config config/scenarios/iq.toml --sigmf rec/",
            Run {
                secs: 600,
                done: |s| s.script_ended() && s.exited("emloc-rx", 4),
                check: |s| {
                    s.assert_clean();
                    for i in 1..=4 {
                        assert!(
                            s.dir.join(format!("rec/drone{i}.sigmf-meta")).is_file(),
                            "the twin wrote no rec/drone{i}.sigmf-meta"
                        );
                    }
                    let out = s.stdout();
                    assert!(out.contains("final error"), "the demo's summary:\n{out}");
                },
            },
        ),
        (
            "docs/TAK.md",
            "emloc-filterd --config scenario.toml &",
            Flags("scenario.toml is the reader's (one with an origin), and TAK endpoints on other hosts; tests/tak.rs runs emloc tak against a daemon"),
        ),
        (
            "docs/TAK.md",
            "pip install takproto",
            Flags("a listener that runs until stopped, and the reader's scenario.toml; tests/tak.rs parses emloc tak's events with takproto"),
        ),
        (
            "docs/WEB.md",
            "target/release/emloc-filterd &",
            Run {
                secs: 120,
                done: |s| s.exited("emloc-rx", 4),
                check: |s| {
                    s.assert_clean();
                    // the last estimate reaches the page server just after the receivers end
                    let deadline = Instant::now() + Duration::from_secs(10);
                    let state = loop {
                        let state: serde_json::Value =
                            serde_json::from_str(&http_get(s.port("web"), "/state")).expect("/state is JSON");
                        let seq = state.pointer("/scenarios/paper/estimate/estimate/seq");
                        if seq.and_then(serde_json::Value::as_u64) == Some(100) || Instant::now() > deadline {
                            break state;
                        }
                        std::thread::sleep(Duration::from_millis(200));
                    };
                    let seq = state.pointer("/scenarios/paper/estimate/estimate/seq");
                    assert_eq!(seq.and_then(serde_json::Value::as_u64), Some(100), "{state}");
                    let name = state.pointer("/scenarios/paper/info/name");
                    assert_eq!(name.and_then(serde_json::Value::as_str), Some("paper"), "{state}");
                },
            },
        ),
        (
            "docs/WIRE.md",
            "target/release/emloc-filterd --listen tcp/127.0.0.1:",
            Run {
                secs: 60,
                done: Sandbox::script_ended,
                check: |s| {
                    s.assert_clean();
                    let out = s.stdout();
                    let last: serde_json::Value = serde_json::from_str(out.trim()).expect("one JSON line");
                    assert_eq!(last["seq"], 100, "{out}");
                },
            },
        ),
        (
            "docs/DEPLOY.md",
            "emloc router",
            Flags("other hosts (10.0.0.2), and a router that runs until stopped"),
        ),
        (
            "docs/DEPLOY.md",
            "docker compose up --build -d",
            Flags("docker: tests/compose.rs runs the stack"),
        ),
        (
            "docs/DEPLOY.md",
            "cargo build --release --bins",
            Flags("docker: tests/compose.rs runs the stack"),
        ),
        (
            "docs/OPERATIONS.md",
            "emloc-filterd --config config/paper.toml --checkpoint /var/lib",
            Flags("a system path"),
        ),
        (
            "docs/OPERATIONS.md",
            "emloc-filterd --config paper.toml",
            Flags("two hosts (10.0.0.x)"),
        ),
        (
            "docs/OPERATIONS.md",
            "emloc-filterd --config config/paper.toml --config",
            Flags("a daemon that runs until stopped, and system paths"),
        ),
        (
            "docs/OPERATIONS.md",
            "emloc declare my-scenario.toml",
            Flags("a file of the reader's (tests/multi_scenario.rs declares)"),
        ),
        (
            "docs/PARTICLES.md",
            "taskset -c 1 python3",
            Flags("the measurement's record: a copied binary, N particles (docs/PARTICLES.md)"),
        ),
        (
            "docs/SECURITY.md",
            "emloc-filterd --zenoh-config",
            Flags("another host and certificates (tests/tls_acl.rs runs the set-up)"),
        ),
        (
            "docs/SECURITY.md",
            "openssl req",
            Flags("openssl only: no emloc command"),
        ),
    ]
}

fn check_record_replay_export(s: &Sandbox) {
    s.assert_clean();
    let rec = recording::read(&s.dir.join("run.mcap")).expect("run.mcap reads");
    assert!(rec.truncated.is_none(), "{:?}", rec.truncated);
    assert_eq!(rec.samples().count(), 400, "every sample recorded");
    let truth = rec
        .messages
        .iter()
        .filter(|m| matches!(m.topic(), Some(emloc::service::keys::Topic::Truth { .. })))
        .count();
    assert_eq!(truth, 100, "every truth recorded");
    assert_eq!(rec.estimates().count(), 100);
    assert!(recording::SampleLedger::of(&rec).gaps().is_empty());
    let err = s.stderr();
    assert!(
        err.contains("estimates: all 100 recorded ones came again, identical (byte for byte)"),
        "{err}"
    );
    let gj: geojson::GeoJson = std::fs::read_to_string(s.dir.join("run.geojson"))
        .unwrap()
        .parse()
        .unwrap();
    let fc = geojson::FeatureCollection::try_from(gj).unwrap();
    assert_eq!(fc.features.len(), 100 * 2 + 4 + 1);
    assert!(err.contains("no geodetic origin"), "{err}");
    let twin = recording::read(&s.dir.join("twin.mcap")).expect("twin.mcap reads");
    assert_eq!(twin.estimates().count(), 100);
}

/// A scratch directory with `config/` and wrapper binaries, where a block
/// runs.
struct Sandbox {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    ports: BTreeMap<String, u16>,
    /// The script (bash) has ended; what it started may run on.
    ended: bool,
}

const WRAPPER: &str = r#"#!/usr/bin/env bash
# emloc doc-test wrapper: this test's ports unless the command gives its own
name=$(basename "$0")
echo $$ >> "$EMLOC_DOC_PIDS/$name"
real="$EMLOC_DOC_REAL/$name"
has() { local f=$1; shift; for a in "$@"; do case "$a" in "$f"|"$f"=*) return 0;; esac; done; return 1; }
zenoh_given() { has --connect "$@" || has --zenoh-config "$@"; }
case "$name" in
  emloc-filterd)
    if has --listen "$@" || has --zenoh-config "$@"; then exec "$real" "$@"; fi
    exec "$real" --listen "tcp/127.0.0.1:$EMLOC_DOC_DAEMON_PORT" "$@" ;;
  emloc-rx)
    if zenoh_given "$@"; then exec "$real" "$@"; fi
    exec "$real" --connect "tcp/127.0.0.1:$EMLOC_DOC_DAEMON_PORT" "$@" ;;
  emloc)
    sub=$1; shift
    case "$sub" in
      watch|record|replay|export|declare)
        if zenoh_given "$@"; then exec "$real" "$sub" "$@"; fi
        exec "$real" "$sub" --connect "tcp/127.0.0.1:$EMLOC_DOC_DAEMON_PORT" "$@" ;;
      web)
        extra=()
        zenoh_given "$@" || extra+=(--connect "tcp/127.0.0.1:$EMLOC_DOC_DAEMON_PORT")
        has --listen "$@" || extra+=(--listen "127.0.0.1:$EMLOC_DOC_WEB_PORT")
        exec "$real" web "${extra[@]}" "$@" ;;
      router)
        if has --listen "$@" || has --zenoh-config "$@"; then exec "$real" router "$@"; fi
        exec "$real" router --listen "tcp/127.0.0.1:$EMLOC_DOC_ROUTER_PORT" "$@" ;;
      *) exec "$real" "$sub" "$@" ;;
    esac ;;
esac
"#;

impl Sandbox {
    fn new() -> Self {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        std::os::unix::fs::symlink(repo().join("config"), dir.join("config")).unwrap();
        let wrappers = dir.join(".bin");
        std::fs::create_dir(&wrappers).unwrap();
        std::fs::create_dir(dir.join(".pids")).unwrap();
        for name in ["emloc", "emloc-rx", "emloc-filterd"] {
            let p = wrappers.join(name);
            std::fs::write(&p, WRAPPER).unwrap();
            std::fs::set_permissions(&p, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
        }
        let mut ports = BTreeMap::new();
        for what in ["daemon", "web", "router"] {
            ports.insert(what.to_string(), transport::free_loopback_port().unwrap());
        }
        Self {
            _tmp: tmp,
            dir,
            ports,
            ended: false,
        }
    }

    fn port(&self, what: &str) -> u16 {
        self.ports[what]
    }

    /// The block's text as run: `target/release/` dropped (the wrappers
    /// are on PATH), `cargo` commands left out (CI builds and tests
    /// itself), explicit loopback ports mapped to free ones.
    fn script(&mut self, block: &Block) -> String {
        let mut out = String::new();
        for line in block.text.lines() {
            let line = line.replace("target/release/", "");
            let kept: Vec<&str> = line
                .split("&&")
                .map(str::trim)
                .filter(|part| !part.starts_with("cargo "))
                .collect();
            let line = kept.join(" && ");
            let mut rest = line.as_str();
            while let Some(i) = rest.find("127.0.0.1:") {
                let (before, after) = rest.split_at(i + "127.0.0.1:".len());
                out.push_str(before);
                let digits: String = after.chars().take_while(char::is_ascii_digit).collect();
                if !digits.is_empty() {
                    let port = match self.ports.get(&format!("doc:{digits}")) {
                        Some(p) => *p,
                        None => {
                            let p = transport::free_loopback_port().expect("a free port");
                            self.ports.insert(format!("doc:{digits}"), p);
                            p
                        }
                    };
                    out.push_str(&port.to_string());
                }
                rest = &after[digits.len()..];
            }
            out.push_str(rest);
            out.push('\n');
        }
        out
    }

    /// Run `block`; once `done`, `check` (with what the block left
    /// running still up: the page server, say), then stop the rest.
    fn run(&mut self, block: &Block, secs: u64, done: fn(&Sandbox) -> bool, check: fn(&Sandbox)) {
        let script = format!("set -e\n{}", self.script(block));
        std::fs::write(self.dir.join(".script.sh"), &script).unwrap();
        let path = format!(
            "{}:{}",
            self.dir.join(".bin").display(),
            std::env::var("PATH").unwrap_or_default()
        );
        let mut child = Command::new("bash")
            .arg(".script.sh")
            .current_dir(&self.dir)
            .env("PATH", path)
            .env("EMLOC_DOC_REAL", bin_dir())
            .env("EMLOC_DOC_PIDS", self.dir.join(".pids"))
            .env("EMLOC_DOC_DAEMON_PORT", self.port("daemon").to_string())
            .env("EMLOC_DOC_WEB_PORT", self.port("web").to_string())
            .env("EMLOC_DOC_ROUTER_PORT", self.port("router").to_string())
            .env_remove("RUST_LOG")
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(self.dir.join(".stdout")).unwrap())
            .stderr(std::fs::File::create(self.dir.join(".stderr")).unwrap())
            .process_group(0)
            .spawn()
            .expect("bash runs");
        let pgid = child.id() as i32;
        let group = Group(pgid);
        let deadline = Instant::now() + Duration::from_secs(secs);
        let mut status = None;
        loop {
            if status.is_none() {
                status = child.try_wait().unwrap();
                self.ended = status.is_some();
            }
            if status.is_some_and(|s| !s.success()) {
                break;
            }
            if done(self) {
                break;
            }
            if Instant::now() > deadline {
                panic!(
                    "{}: not done after {secs} s\n--- script\n{script}\n--- stdout\n{}\n--- stderr\n{}",
                    block.at(),
                    tail(&self.stdout()),
                    tail(&self.stderr())
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        if status.is_none_or(|s| s.success()) {
            check(self);
        }
        // what the block left running (a daemon, a watcher) is stopped
        drop(group);
        let status = status.unwrap_or_else(|| child.wait().unwrap());
        // the script's own commands all succeeded (set -e), and it ended
        // by itself or was stopped once done
        assert!(
            status.success() || status.code().is_none(),
            "{}: the script failed ({status})\n--- script\n{script}\n--- stdout\n{}\n--- stderr\n{}",
            block.at(),
            tail(&self.stdout()),
            tail(&self.stderr())
        );
    }

    fn script_ended(&self) -> bool {
        self.ended
    }

    fn stdout(&self) -> String {
        std::fs::read_to_string(self.dir.join(".stdout")).unwrap_or_default()
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(self.dir.join(".stderr")).unwrap_or_default()
    }

    fn stdout_lines_with(&self, what: &str) -> usize {
        self.stdout().lines().filter(|l| l.contains(what)).count()
    }

    /// `n` processes of `name` were started and all have exited.
    fn exited(&self, name: &str, n: usize) -> bool {
        let pids = std::fs::read_to_string(self.dir.join(".pids").join(name)).unwrap_or_default();
        let pids: Vec<i32> = pids.lines().filter_map(|l| l.trim().parse().ok()).collect();
        // SAFETY: kill(pid, 0) only asks whether the process exists
        pids.len() >= n && pids.iter().all(|&p| unsafe { libc::kill(p, 0) } != 0 || zombie(p))
    }

    /// No command failed with an error on stderr, and no receiver warned
    /// that it published into the void.
    fn assert_clean(&self) {
        let err = self.stderr();
        for line in err.lines() {
            assert!(
                !line.contains("error: ") && !line.contains(" ERROR ") && !line.contains("publishing anyway"),
                "stderr: {line}\n--- stderr\n{}",
                tail(&err)
            );
        }
    }
}

/// A child of the stopped script that has exited but is not reaped yet.
fn zombie(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit_once(')')
                .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z'))
        })
        .unwrap_or(true)
}

/// A process group stopped when this goes, however the test ends.
struct Group(i32);

impl Drop for Group {
    fn drop(&mut self) {
        stop_group(self.0);
    }
}

fn stop_group(pgid: i32) {
    // SAFETY: signals to the process group this test made
    unsafe { libc::kill(-pgid, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(5);
    // SAFETY: as above; 0 only probes
    while Instant::now() < deadline && unsafe { libc::kill(-pgid, 0) } == 0 {
        std::thread::sleep(Duration::from_millis(50));
    }
    // SAFETY: as above
    unsafe { libc::kill(-pgid, libc::SIGKILL) };
}

fn tail(text: &str) -> String {
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(40)..].join("\n")
}

fn http_get(port: u16, path: &str) -> String {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).expect("the page server answers");
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out.split_once("\r\n\r\n")
        .map(|(_, body)| body.to_string())
        .unwrap_or(out)
}

/// The emloc commands of a block: each as its binary and arguments, `$i`
/// as 1, and `N` (a count in docs/PARTICLES.md) as 1000. Synopsis lines
/// (`[--flag]`) are left out.
fn emloc_commands(block: &Block) -> Vec<(String, Vec<String>)> {
    let mut joined = String::new();
    for line in block.text.lines() {
        let line = line.split(" #").next().unwrap_or("");
        if line.trim_start().starts_with('#') {
            continue;
        }
        match line.strip_suffix('\\') {
            Some(l) => joined.push_str(l),
            None => {
                joined.push_str(line);
                joined.push('\n');
            }
        }
    }
    let mut out = Vec::new();
    for line in joined.lines().filter(|l| !l.contains("[--")) {
        let words: Vec<String> = line
            .split_whitespace()
            .map(|w| w.replace("$i", "1").trim_matches('"').to_string())
            .collect();
        let mut i = 0;
        while i < words.len() {
            let w = words[i].trim_start_matches("target/release/");
            let bin = match w {
                "emloc" | "emloc-rx" | "emloc-filterd" => w.to_string(),
                "/tmp/emloc-bench2" => "emloc".to_string(),
                _ => {
                    i += 1;
                    continue;
                }
            };
            let mut args = Vec::new();
            i += 1;
            while i < words.len() && !["&", "&&", ";", "|", "done", "do"].contains(&words[i].as_str()) {
                let a = words[i].trim_end_matches(';').trim_end_matches('&');
                args.push(if a == "N" { "1000".to_string() } else { a.to_string() });
                if words[i].ends_with(';') || (words[i].ends_with('&') && words[i] != "&") {
                    break;
                }
                i += 1;
            }
            out.push((bin, args));
        }
    }
    out
}

fn help_check(block: &Block) -> usize {
    let commands = emloc_commands(block);
    for (bin, args) in &commands {
        let out = Command::new(bin_dir().join(bin))
            .args(args)
            .arg("--help")
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}: `{bin} {}` is refused: {}",
            block.at(),
            args.join(" "),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    commands.len()
}

/// The entry of `covers()` whose line start matches the block's first
/// command line longest.
fn cover_of(block: &Block) -> Option<Cover> {
    covers()
        .into_iter()
        .filter(|(doc, first, _)| *doc == block.doc && block.first().starts_with(first))
        .max_by_key(|(_, first, _)| first.len())
        .map(|(_, _, c)| c)
}

#[test]
fn every_block_is_covered_and_every_command_takes_its_flags() {
    let all = blocks();
    assert!(all.len() >= 15, "only {} blocks found", all.len());
    let mut unknown = Vec::new();
    let mut commands = 0;
    for b in &all {
        match cover_of(b) {
            None => unknown.push(format!("{} ({})", b.at(), b.first())),
            Some(Cover::Flags(why)) => {
                assert!(!why.is_empty(), "{}: say why it is not run", b.at());
                commands += help_check(b);
            }
            Some(Cover::Run { .. }) => commands += help_check(b),
        }
    }
    assert!(
        unknown.is_empty(),
        "blocks no test covers (add them to covers() in tests/doc_commands.rs): {unknown:?}"
    );
    assert!(commands >= 30, "only {commands} emloc commands found in the docs");
    // every entry of covers() still matches a block
    for (doc, first, _) in covers() {
        assert!(
            all.iter().any(|b| b.doc == doc && b.first().starts_with(first)),
            "covers() names a block that is gone: {doc}: {first}"
        );
    }
}

#[test]
fn the_help_check_can_fail() {
    let b = Block {
        doc: "t".into(),
        line: 1,
        text: "emloc-rx --receiver drone1 --no-such-flag &\n".into(),
    };
    let commands = emloc_commands(&b);
    assert_eq!(commands.len(), 1);
    let out = Command::new(bin_dir().join("emloc-rx"))
        .args(&commands[0].1)
        .arg("--help")
        .output()
        .unwrap();
    assert!(!out.status.success());
}

/// Run every block that `covers()` runs in `doc`.
fn run_blocks_of(doc: &str) {
    let mut ran = 0;
    for b in blocks().iter().filter(|b| b.doc == doc) {
        let Some(Cover::Run { secs, done, check }) = cover_of(b) else {
            continue;
        };
        let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
        let mut s = Sandbox::new();
        let started = Instant::now();
        s.run(b, secs, done, check);
        eprintln!(
            "{}: ran and checked in {:.1} s",
            b.at(),
            started.elapsed().as_secs_f64()
        );
        ran += 1;
    }
    assert!(ran >= 1, "no block of {doc} is run");
}

#[test]
fn the_readmes_blocks_run_as_written() {
    run_blocks_of("README.md");
}

#[test]
fn the_recording_docs_blocks_run_as_written() {
    run_blocks_of("docs/RECORDING.md");
}

#[test]
fn the_web_docs_block_runs_as_written() {
    run_blocks_of("docs/WEB.md");
}

#[test]
fn the_wire_docs_block_runs_as_written() {
    run_blocks_of("docs/WIRE.md");
}

#[test]
fn the_signals_docs_block_runs_as_written() {
    run_blocks_of("docs/SIGNALS.md");
}
