//! `emloc router` as processes on loopback: two routers in a mesh, started
//! in the order that makes one connect before the other listens; a client
//! session publishing through router A reaches a client subscribed through
//! router B; both stop cleanly on SIGTERM. A bad `--listen` is one clear
//! error line and exit 1.

mod common;

use std::process::{Child, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use common::{free_endpoint, lines, spawn, within, Children};
use emloc::service::transport::{self, Mode, Role, ZenohOptions};
use tokio_util::sync::CancellationToken;

const EMLOC: &str = env!("CARGO_BIN_EXE_emloc");

/// Wait for a child to exit, at most `secs`.
fn wait(child: &mut Child, secs: u64, what: &str) -> std::process::ExitStatus {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while Instant::now() < deadline {
        if let Some(status) = child.try_wait().expect("try_wait") {
            return status;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("{what} did not exit within {secs} s");
}

/// The first line of `lines` that `want` accepts, within `secs`; every
/// line read is kept in `seen` for the failure messages.
fn wait_for_line(lines: &Receiver<String>, seen: &mut Vec<String>, secs: u64, want: impl Fn(&str) -> bool) -> String {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match lines.recv_timeout(left) {
            Ok(line) => {
                seen.push(line.clone());
                if want(&line) {
                    return line;
                }
            }
            Err(e) => panic!("no such line within {secs} s ({e}); stderr so far: {seen:#?}"),
        }
    }
}

/// The zenoh id a router prints in its first line,
/// `emloc router <zid>: listening on ...`.
fn zid_of(start_line: &str) -> String {
    start_line
        .strip_prefix("emloc router ")
        .and_then(|rest| rest.split(':').next())
        .unwrap_or_else(|| panic!("not a start line: {start_line}"))
        .to_string()
}

fn router(listen: &str, connect: &str) -> (Child, Receiver<String>) {
    let mut child = spawn(
        EMLOC,
        &["router", "--listen", listen, "--connect", connect],
        "info",
        Stdio::null(),
        Stdio::piped(),
    );
    let stderr = lines(child.stderr.take().expect("piped stderr"));
    (child, stderr)
}

fn client(endpoint: &str) -> ZenohOptions {
    ZenohOptions {
        mode: Some(Mode::Client),
        connect: vec![endpoint.to_string()],
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_message_crosses_a_mesh_of_two_router_processes() {
    let (a, b) = (free_endpoint(), free_endpoint());
    let mut children = Children::default();
    // B first: it connects to A before A listens, and must keep trying
    let (child_b, lines_b) = router(&b, &a);
    children.0.push(("router B".into(), child_b));
    let mut seen_b = Vec::new();
    let start_b = wait_for_line(&lines_b, &mut seen_b, 20, |l| l.starts_with("emloc router "));
    assert!(
        start_b.contains(&format!("listening on {b}; connecting to {a}")),
        "{start_b}"
    );
    // longer than the first retries, so that B has failed at least once
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (child_a, lines_a) = router(&a, &b);
    children.0.push(("router A".into(), child_a));
    let mut seen_a = Vec::new();
    let start_a = wait_for_line(&lines_a, &mut seen_a, 20, |l| l.starts_with("emloc router "));
    // each logs the other as a linked router
    let (zid_a, zid_b) = (zid_of(&start_a), zid_of(&start_b));
    wait_for_line(&lines_a, &mut seen_a, 20, |l| {
        l.contains("linked") && l.contains("kind=\"router\"") && l.contains(&zid_b)
    });
    wait_for_line(&lines_b, &mut seen_b, 20, |l| {
        l.contains("linked") && l.contains("kind=\"router\"") && l.contains(&zid_a)
    });

    // a subscriber through B, a publisher through A: clients, so nothing
    // but the routers' link carries the message between them
    let key = "emloc/test/router-mesh".to_string();
    let sub_session = within(10, "subscriber session", transport::open(&client(&b), Role::Connector))
        .await
        .expect("a client of router B");
    let sub = within(10, "subscribe", transport::subscribe(&sub_session, key.clone()))
        .await
        .expect("subscribe");
    let pub_session = within(10, "publisher session", transport::open(&client(&a), Role::Connector))
        .await
        .expect("a client of router A");
    let publisher = within(
        10,
        "publisher",
        transport::publisher(&pub_session, key.clone(), emloc::service::wire::Format::Json),
    )
    .await
    .expect("publisher");
    let token = CancellationToken::new();
    assert!(
        within(
            20,
            "the subscriber is known at A",
            publisher.wait_for_subscribers(Duration::from_secs(15), &token)
        )
        .await
        .expect("matching status"),
        "the publisher at router A never saw the subscriber at router B"
    );
    let payload = format!("across the mesh from {a} to {b}").into_bytes();
    within(10, "put", publisher.put_raw(payload.clone(), "text/plain"))
        .await
        .expect("put");
    let got = within(10, "the message arrives at B", sub.recv())
        .await
        .expect("the subscriber's session is open");
    assert_eq!(got.key, key);
    assert_eq!(got.payload, payload);
    within(10, "close publisher", transport::close(pub_session)).await;
    within(10, "close subscriber", transport::close(sub_session)).await;

    // SIGTERM: a clean stop, exit 0
    for name in ["router A", "router B"] {
        let child = children.get(name);
        let pid = i32::try_from(child.id()).expect("a pid fits i32");
        // SAFETY: signalling a child this test started and has not reaped
        assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
        let status = wait(child, 10, name);
        assert!(status.success(), "{name} exited with {status} on SIGTERM");
    }
}

#[test]
fn a_bad_listen_endpoint_is_one_clear_error() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("a loopback port");
    let in_use = transport::loopback_endpoint(taken.local_addr().expect("its address").port());
    for (listen, expect) in [
        ("nonsense", "bad --listen endpoint \"nonsense\""),
        ("tcp/127.0.0.1:notaport", "invalid port"),
        (in_use.as_str(), in_use.as_str()),
    ] {
        // the default log filter: what a user sees
        let mut child = std::process::Command::new(EMLOC)
            .args(["router", "--listen", listen])
            .env_remove("RUST_LOG")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start emloc router");
        let status = wait(&mut child, 20, listen);
        let mut stderr = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().expect("piped"), &mut stderr).expect("stderr");
        assert_eq!(status.code(), Some(1), "{listen}: {stderr}");
        let text = stderr.trim_end();
        assert_eq!(text.lines().count(), 1, "{listen}: not one line: {stderr}");
        assert!(text.starts_with("error: "), "{listen}: {stderr}");
        assert!(text.contains(expect), "{listen}: no {expect:?} in {stderr}");
        assert!(!text.contains(".rs:"), "{listen}: a source path in {stderr}");
    }
}
