//! Smoke test of `emloc loadtest`: the real binaries (emloc and the
//! emloc-filterd it starts) on loopback for about two seconds; checks the
//! report's fields, not its timings.

mod common;

use std::time::Duration;

use common::{emloc_json, f, u};

#[test]
fn a_short_load_run_reports_every_sample_used_and_its_latency() {
    let r = emloc_json(
        &[
            "loadtest",
            "--receivers",
            "8",
            "--layout",
            "grid",
            "--rate",
            "50",
            "--duration-s",
            "2",
            "--json",
        ],
        Duration::from_secs(60),
    );
    assert_eq!(u(&r, "/receivers"), 8);
    let ticks = u(&r, "/ticks_published");
    assert!(ticks >= 50, "{ticks} ticks in 2 s at 50 Hz");
    let published = u(&r, "/samples_published");
    assert_eq!(published, 8 * ticks);
    assert_eq!(u(&r, "/samples_used"), published, "loopback, blocking: nothing lost");
    assert_eq!(u(&r, "/samples_not_used"), 0);
    assert_eq!(u(&r, "/estimates"), ticks, "one estimate per tick");
    assert_eq!(u(&r, "/latency/ticks"), ticks);
    let (p50, p99, max) = (
        f(&r, "/latency/p50_ms"),
        f(&r, "/latency/p99_ms"),
        f(&r, "/latency/max_ms"),
    );
    assert!(p50 > 0.0 && p50 <= p99 && p99 <= max, "{p50} {p99} {max}");
    let hwm = u(&r, "/memory/hwm_kb");
    assert!(hwm > 1024 && hwm >= u(&r, "/memory/rss_end_kb"), "{hwm}");
    assert!(!r["memory"]["rss_series_kb"].as_array().expect("series").is_empty());
    assert!(f(&r, "/assimilated_per_s") > 0.0);
}

#[test]
fn max_rate_mode_reports_the_rate_assimilated() {
    let r = emloc_json(
        &["loadtest", "--mode", "max-rate", "--duration-s", "1", "--json"],
        Duration::from_secs(60),
    );
    assert!(r["rate_hz"].is_null());
    let published = u(&r, "/samples_published");
    assert!(published > 0);
    assert_eq!(u(&r, "/samples_used"), published);
    assert!(f(&r, "/assimilated_per_s") > 0.0);
}
