//! `emloc loadtest --mesh`, small: three `emloc router` processes in a mesh,
//! two `emloc-filterd` shards with a standby each, sharing a checkpoint
//! directory; router 0 and primary A are SIGKILLed mid-run. The full-size
//! run (32 scenarios x 6 receivers, 10 min) is the same command with its
//! defaults (docs/OPERATIONS.md); this one checks the behaviour, not the
//! speed: no sample lost outside the kill windows (every tick assimilated;
//! an estimate may be dropped on its way, as estimates are published
//! droppable), the standby took over from the checkpoint within 10 s.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn emloc_json(args: &[&str], limit: Duration) -> serde_json::Value {
    let mut child = Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start emloc");
    let deadline = Instant::now() + limit;
    loop {
        if child.try_wait().expect("wait for emloc").is_some() {
            break;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("emloc {args:?} still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = child.wait_with_output().expect("emloc output");
    assert!(out.status.success(), "emloc {args:?}: {}", out.status);
    let text = String::from_utf8(out.stdout).expect("utf-8 output");
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("not one JSON object ({e}): {text}"))
}

fn u(v: &serde_json::Value, pointer: &str) -> u64 {
    v.pointer(pointer)
        .and_then(serde_json::Value::as_u64)
        .unwrap_or_else(|| panic!("{pointer} missing in {v}"))
}

fn f(v: &serde_json::Value, pointer: &str) -> f64 {
    v.pointer(pointer)
        .and_then(serde_json::Value::as_f64)
        .unwrap_or_else(|| panic!("{pointer} missing in {v}"))
}

#[test]
fn a_mesh_loses_nothing_outside_its_kill_windows_and_the_standby_takes_over_from_the_checkpoint() {
    let r = emloc_json(
        &[
            "loadtest",
            "--mesh",
            "--scenarios",
            "4",
            "--receivers",
            "3",
            "--rate",
            "10",
            "--duration-s",
            "50",
            "--particles",
            "500",
            "--kill-router-at-s",
            "12",
            "--kill-primary-at-s",
            "30",
            "--json",
        ],
        Duration::from_secs(240),
    );
    eprintln!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
    let ticks = u(&r, "/ticks_published");
    assert_eq!(ticks, 500, "50 s at 10 Hz");
    let out = &r["outside"];
    // 500 ticks, two windows of 11 s (about 110 ticks) each: about 280
    // per scenario outside them
    let outside = u(out, "/ticks");
    assert!(
        (4 * 270..=4 * 290).contains(&outside),
        "the ticks outside the windows: {out}"
    );
    assert_eq!(
        u(out, "/samples_published"),
        3 * u(out, "/ticks"),
        "three receivers per scenario-tick"
    );
    assert_eq!(
        u(out, "/samples_lost"),
        0,
        "nothing lost outside the kill windows: {out}"
    );
    // an estimate may be dropped on its way (they are published droppable),
    // but every tick outside the windows was assimilated
    assert_eq!(
        u(out, "/estimates_missing"),
        u(out, "/estimates_missing_samples_used"),
        "every tick outside the windows assimilated: {out}"
    );
    assert!(
        u(out, "/estimates_missing") * 100 <= u(out, "/ticks"),
        "at most 1 % of the estimates dropped on the way: {out}"
    );
    let kills = r["kills"].as_array().expect("kills");
    assert_eq!(kills.len(), 2, "router and primary killed");
    let primary = kills
        .iter()
        .find(|k| k["what"] == "primary-a")
        .expect("the primary's kill");
    let silence = f(primary, "/silence_s_max");
    assert!(
        silence < 10.0,
        "the standby replaces the primary within 10 s: {silence} s"
    );
    let restored = primary["restored_ticks"].as_object().expect("restored ticks");
    assert_eq!(restored.len(), 2, "shard A holds half of the 4 scenarios");
    for (name, tick) in restored {
        assert!(
            tick.as_u64().is_some_and(|t| t > 0),
            "{name} resumed from the shared checkpoint, not the prior: {tick}"
        );
    }
    assert_eq!(u(primary, "/taken_over"), 2, "health says both were taken over");
    let procs = r["processes"].as_array().expect("processes");
    assert_eq!(procs.len(), 7, "3 routers, 2 primaries, 2 standbys");
    for p in procs {
        assert!(f(p, "/cpu_s") > 0.0 && u(p, "/hwm_kb") > 1024, "{p}");
    }
}
