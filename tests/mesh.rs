//! `emloc loadtest --mesh`, small: three `emloc router` processes in a mesh,
//! two `emloc-filterd` shards with a standby each, sharing a checkpoint
//! directory; router 0 and primary A are SIGKILLed mid-run. The full-size
//! run (32 scenarios x 6 receivers, 10 min) is the same command with its
//! defaults (docs/OPERATIONS.md); this one checks the behaviour, not the
//! speed: no sample lost outside the kill windows (every tick assimilated;
//! an estimate may be dropped on its way, as estimates are published
//! droppable), the standby took over from the checkpoint within 10 s.

mod common;

use std::time::Duration;

use common::{emloc_json, f, u};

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
        // every process ran (its peak RSS is a real one); routers and
        // primaries carry traffic, so they used CPU, while an idle standby
        // can stay below the kernel's 10 ms accounting tick for the whole run
        let name = p["name"].as_str().unwrap_or_default();
        let idle_standby = name == "standby-b";
        assert!(u(p, "/hwm_kb") > 1024, "{p}");
        if !idle_standby {
            assert!(f(p, "/cpu_s") > 0.0, "{name} did work: {p}");
        }
    }
}
