//! Fuzzing on stable (issue 5, item 7): proptest feeds arbitrary and
//! mutated bytes to the wire decoder, the scenario parser, the checkpoint
//! reader and the daemon's [`Assimilator::offer_payload`], and checks that
//! nothing panics, that what decodes is valid, and that no estimate the
//! daemon would publish holds a NaN.
//!
//! Bounded for CI (a few seconds in all); `PROPTEST_CASES=N` runs N cases
//! per target instead, e.g. `PROPTEST_CASES=100000 cargo test --release
//! --test fuzz` for a longer campaign.

use std::time::{Duration, Instant};

use emloc::eval::twin;
use emloc::model::scenario::{Scenario, PAPER_TOML};
use emloc::model::simulate::SimulatedReceiver;
use emloc::service::daemon::checkpoint;
use emloc::service::daemon::{Assimilator, Snapshot};
use emloc::service::keys::Topics;
use emloc::service::wire::{
    self, EstimateMsg, Format, HealthMsg, Message, SampleMsg, TruthMsg, BINCODE_ENCODING, JSON_ENCODING,
};
use proptest::prelude::*;

fn cases(default: u32) -> ProptestConfig {
    let n = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    ProptestConfig {
        cases: n,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Decode `bytes` as every message in both formats; whatever decodes is
/// versioned and finite.
fn decode_all(bytes: &[u8]) {
    for f in [Format::Bincode, Format::Json] {
        if let Ok(m) = wire::decode::<SampleMsg>(bytes, f) {
            assert!(m.check_finite().is_ok() && m.version == wire::WIRE_VERSION);
        }
        if let Ok(m) = wire::decode::<EstimateMsg>(bytes, f) {
            assert!(m.check_finite().is_ok());
        }
        if let Ok(m) = wire::decode::<TruthMsg>(bytes, f) {
            assert!(m.check_finite().is_ok());
        }
        if let Ok(m) = wire::decode::<HealthMsg>(bytes, f) {
            assert!(m.check_finite().is_ok());
        }
    }
}

/// Valid encodings to mutate.
fn seeds() -> Vec<Vec<u8>> {
    let s = Scenario::paper();
    let obs = SimulatedReceiver::new(&s, 0, 1).sample(1);
    let sample = SampleMsg::from_observation("paper", &obs);
    let est = twin::run_on_data(&s, 1, &twin::simulate(&s, 1)[..2]).estimates[1].clone();
    let est = EstimateMsg::from_estimate("paper", 2, &est, 8, vec!["drone1".into()], wire::EstimateStatus::Ok);
    let health = Assimilator::new(&s, 1).health(Instant::now());
    let mut out = Vec::new();
    for f in [Format::Bincode, Format::Json] {
        out.push(wire::encode(&sample, f).unwrap());
        out.push(wire::encode(&est, f).unwrap());
        out.push(wire::encode(&health, f).unwrap());
    }
    out
}

/// One mutation of a byte string: flip, overwrite, insert, delete, splice
/// a length-like u64, or cut.
#[derive(Debug, Clone)]
enum Mutation {
    Flip(usize, u8),
    Set(usize, u8),
    Insert(usize, Vec<u8>),
    Delete(usize, usize),
    Word(usize, u64),
    Cut(usize),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 1u8..=255).prop_map(|(i, b)| Mutation::Flip(i, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Mutation::Set(i, b)),
        (any::<usize>(), prop::collection::vec(any::<u8>(), 1..16)).prop_map(|(i, v)| Mutation::Insert(i, v)),
        (any::<usize>(), 1usize..16).prop_map(|(i, n)| Mutation::Delete(i, n)),
        (
            any::<usize>(),
            prop_oneof![
                Just(0u64),
                Just(u64::MAX),
                Just(1 << 40),
                any::<u64>(),
                Just(f64::NAN.to_bits())
            ]
        )
            .prop_map(|(i, w)| Mutation::Word(i, w)),
        any::<usize>().prop_map(Mutation::Cut),
    ]
}

fn mutate(mut b: Vec<u8>, muts: &[Mutation]) -> Vec<u8> {
    for m in muts {
        let n = b.len().max(1);
        match m {
            Mutation::Flip(i, x) if !b.is_empty() => b[i % n] ^= x,
            Mutation::Set(i, x) if !b.is_empty() => b[i % n] = *x,
            Mutation::Insert(i, v) => {
                let at = i % (b.len() + 1);
                b.splice(at..at, v.iter().copied());
            }
            Mutation::Delete(i, k) if !b.is_empty() => {
                let at = i % n;
                let end = (at + k).min(b.len());
                b.drain(at..end);
            }
            Mutation::Word(i, w) if b.len() >= 8 => {
                let at = i % (b.len() - 7);
                b[at..at + 8].copy_from_slice(&w.to_le_bytes());
            }
            Mutation::Cut(i) => b.truncate(i % (b.len() + 1)),
            _ => {}
        }
    }
    b
}

proptest! {
    #![proptest_config(cases(3000))]

    #[test]
    fn the_wire_decoder_takes_arbitrary_bytes(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        decode_all(&bytes);
    }

    #[test]
    fn the_wire_decoder_takes_mutated_messages(seed in 0usize..6, muts in prop::collection::vec(mutation(), 1..6)) {
        let s = seeds();
        decode_all(&mutate(s[seed % s.len()].clone(), &muts));
    }
}

/// Text that looks like TOML: keys, numbers (NaN, inf and huge among
/// them), strings, brackets.
fn toml_token() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("1e308".to_string()),
        Just("1e309".to_string()),
        Just("-0.0".to_string()),
        Just("99999999999999999999".to_string()),
        Just("0".to_string()),
        Just("[daemon]\n".to_string()),
        Just("[[receivers]]\n".to_string()),
        Just("\"\"".to_string()),
        Just("\n".to_string()),
        Just("=".to_string()),
        Just("[".to_string()),
        Just("]".to_string()),
        Just("é\u{0}\u{feff}".to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        any::<i64>().prop_map(|v| v.to_string()),
        "[a-z_]{1,12}",
        "[ -~]{0,8}",
    ]
}

/// A `[daemon]` table with arbitrary values for its numeric fields.
fn daemon_table() -> impl Strategy<Value = String> {
    let fields = [
        "tick_timeout_s",
        "reorder_window_s",
        "stale_after_s",
        "checkpoint_every_s",
        "max_future_s",
        "max_abs_value",
        "max_position_m",
        "max_speed_mps",
        "bad_residual_nats",
        "exclude_for_s",
        "divergence_nats",
        "health_every_s",
        "health_log_every_s",
    ];
    let value = prop_oneof![
        Just("0.0".to_string()),
        Just("1e300".to_string()),
        Just("1e6".to_string()),
        Just("nan".to_string()),
        Just("-1.0".to_string()),
        (0.0f64..1e7).prop_map(|v| format!("{v:?}")),
    ];
    prop::collection::vec((prop::sample::select(fields.to_vec()), value), 0..6).prop_map(|kv| {
        let mut t = String::from("\n[daemon]\n");
        let mut seen = std::collections::HashSet::new();
        for (k, v) in kv {
            if seen.insert(k) {
                t.push_str(&format!("{k} = {v}\n"));
            }
        }
        t
    })
}

/// Whatever parses can be run: its daemon starts and answers for health.
fn run_parsed(s: &Scenario) {
    if s.filter.particles > 4096 {
        return;
    }
    let now = Instant::now();
    let mut a = Assimilator::new(s, s.seed);
    let est = a.poll(now + Duration::from_secs(1));
    assert!(est.is_empty());
    let h = a.health(now);
    assert!(h.check_finite().is_ok());
    assert!(a.deadline(now).is_none());
}

proptest! {
    #![proptest_config(cases(400))]

    #[test]
    fn the_scenario_parser_takes_arbitrary_text(text in "[ -~\n]{0,300}") {
        if let Ok(s) = Scenario::from_toml_str(&text, "fuzz") {
            run_parsed(&s);
        }
    }

    #[test]
    fn the_scenario_parser_takes_mutated_scenarios(
        edits in prop::collection::vec((any::<usize>(), 0usize..24, toml_token()), 1..5),
    ) {
        let mut text = PAPER_TOML.to_string();
        for (at, len, token) in edits {
            let mut start = at % (text.len() + 1);
            while !text.is_char_boundary(start) {
                start -= 1;
            }
            let mut end = (start + len).min(text.len());
            while !text.is_char_boundary(end) {
                end += 1;
            }
            text.replace_range(start..end, &token);
        }
        match Scenario::from_toml_str(&text, "fuzz.toml") {
            Ok(s) => run_parsed(&s),
            Err(e) => prop_assert!(!e.to_string().contains('\n'), "one line: {}", e),
        }
    }

    #[test]
    fn the_scenario_parser_takes_any_daemon_table(table in daemon_table()) {
        let text = format!("{PAPER_TOML}{table}");
        match Scenario::from_toml_str(&text, "fuzz.toml") {
            Ok(s) => run_parsed(&s),
            Err(e) => prop_assert!(e.to_string().contains("daemon"), "{}", e),
        }
    }
}

/// A sample message with arbitrary numbers (NaN, infinities, huge and
/// tiny values among them), encoded without the encoder's checks.
fn raw_sample() -> impl Strategy<Value = (Vec<u8>, bool)> {
    let num = prop_oneof![
        4 => -2e5..2e5f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(f64::MAX),
        1 => Just(-f64::MIN_POSITIVE),
        1 => any::<f64>(),
    ];
    (
        prop::sample::select(vec!["drone1", "drone2", "drone3", "drone4", "x"]),
        prop_oneof![0u64..30, any::<u64>()],
        prop::array::uniform10(num),
        any::<bool>(),
        any::<bool>(),
    )
        .prop_map(|(receiver, seq, v, honest_time, json)| {
            let m = SampleMsg {
                version: wire::WIRE_VERSION,
                scenario: "paper".into(),
                receiver: receiver.into(),
                seq,
                t_s: if honest_time { seq as f64 } else { v[0] },
                position_m: [v[1], v[2], 12_000.0],
                velocity_mps: [v[3], v[4], 0.0],
                center_frequency_hz: if v[5].is_finite() { 315.425e6 } else { v[5] },
                lna_gain_db: if v[6].abs() < 400.0 { 160.0 } else { v[6] },
                value: wire::Iq { re: v[7], im: v[8] },
            };
            let bytes = if json {
                serde_json::to_vec(&m).unwrap_or_else(|_| b"{}".to_vec())
            } else {
                let config = bincode::config::standard()
                    .with_little_endian()
                    .with_fixed_int_encoding();
                bincode::serde::encode_to_vec(&m, config).unwrap()
            };
            (bytes, json)
        })
}

#[derive(Debug, Clone)]
enum Input {
    /// A real sample of the twin's data: (tick, receiver).
    Real(usize, usize),
    /// A sample with arbitrary numbers.
    Raw(Vec<u8>, bool),
    /// Arbitrary bytes under an arbitrary key and encoding.
    Bytes(u8, u8, Vec<u8>),
    /// Time passes (ms).
    Wait(u16),
}

fn input() -> impl Strategy<Value = Input> {
    prop_oneof![
        4 => (0usize..12, 0usize..4).prop_map(|(k, r)| Input::Real(k, r)),
        3 => raw_sample().prop_map(|(b, j)| Input::Raw(b, j)),
        2 => (any::<u8>(), any::<u8>(), prop::collection::vec(any::<u8>(), 0..200)).prop_map(|(k, e, b)| Input::Bytes(k, e, b)),
        1 => (0u16..3000).prop_map(Input::Wait),
    ]
}

proptest! {
    #![proptest_config(cases(250))]

    #[test]
    fn the_daemon_takes_arbitrary_input_and_never_publishes_nan(
        inputs in prop::collection::vec(input(), 1..60),
        method in prop::sample::select(vec!["paper", "sir", "liu_west", "resample_move"]),
    ) {
        let text = PAPER_TOML
            .replace("method = \"paper\"", &format!("method = \"{method}\""))
            .replace("particles = 1000", "particles = 200");
        let mut s = Scenario::from_toml_str(&text, "fuzz").unwrap();
        s.filter.motion = None;
        let data = twin::simulate(&s, 1);
        let topics = Topics::new("paper").unwrap();
        let keys = [
            topics.sample("drone1").unwrap(),
            topics.sample("drone4").unwrap(),
            topics.sample("x").unwrap(),
            "emloc/v1/other/rx/drone1/sample".to_string(),
            "emloc/v1/paper/estimate".to_string(),
            "not/a/key/**".to_string(),
        ];
        let encodings = [BINCODE_ENCODING, JSON_ENCODING, "zenoh/bytes", "text/plain", ""];
        let mut a = Assimilator::new(&s, 1);
        let mut now = Instant::now();
        let mut out = Vec::new();
        for i in &inputs {
            match i {
                Input::Real(k, r) => {
                    let obs = &data[*k][*r];
                    let key = topics.sample(&obs.receiver).unwrap();
                    let bytes = wire::encode(&SampleMsg::from_observation("paper", obs), Format::Bincode).unwrap();
                    out.extend(a.offer_payload(&key, BINCODE_ENCODING, &bytes, now));
                }
                Input::Raw(bytes, json) => {
                    let enc = if *json { JSON_ENCODING } else { BINCODE_ENCODING };
                    // the key of the receiver the message names, when it has one
                    let name = ["drone1", "drone2", "drone3", "drone4", "x"]
                        .into_iter()
                        .find(|n| bytes.windows(n.len()).any(|w| w == n.as_bytes()))
                        .unwrap_or("x");
                    out.extend(a.offer_payload(&topics.sample(name).unwrap(), enc, bytes, now));
                }
                Input::Bytes(k, e, bytes) => {
                    let key = &keys[*k as usize % keys.len()];
                    let enc = encodings[*e as usize % encodings.len()];
                    out.extend(a.offer_payload(key, enc, bytes, now));
                }
                Input::Wait(ms) => {
                    now += Duration::from_millis(u64::from(*ms));
                    out.extend(a.poll(now));
                }
            }
        }
        out.extend(a.flush(now));
        for e in &out {
            prop_assert!(e.check_finite().is_ok(), "{:?}", e);
            prop_assert!(e.mean_m.iter().chain(e.cov_m2.as_flattened()).all(|v| v.is_finite()));
        }
        let c = a.counters();
        prop_assert_eq!(c.received, inputs.iter().filter(|i| !matches!(i, Input::Wait(_))).count() as u64);
        prop_assert!(a.health(now).check_finite().is_ok());
        // and what the daemon holds checkpoints and restores
        let bytes = checkpoint::encode(&s, &a.snapshot()).unwrap();
        let snap: Snapshot = checkpoint::decode(&s, &bytes).unwrap();
        prop_assert!(Assimilator::restore(&s, snap, now).is_ok());
    }
}

fn checkpoint_seed() -> (Scenario, Vec<u8>) {
    let text = PAPER_TOML.replace("particles = 1000", "particles = 50");
    let s = Scenario::from_toml_str(&text, "fuzz").unwrap();
    let mut a = Assimilator::new(&s, 1);
    let now = Instant::now();
    for obs in twin::simulate(&s, 1)[..3].iter().flatten() {
        a.offer(obs.clone(), now);
    }
    let bytes = checkpoint::encode(&s, &a.snapshot()).unwrap();
    (s, bytes)
}

proptest! {
    #![proptest_config(cases(1500))]

    #[test]
    fn the_checkpoint_reader_takes_arbitrary_and_mutated_files(
        muts in prop::collection::vec(mutation(), 1..5),
        raw in prop::collection::vec(any::<u8>(), 0..300),
        fix_crc in any::<bool>(),
    ) {
        let (s, good) = checkpoint_seed();
        let _ = checkpoint::decode::<Snapshot>(&s, &raw);
        let mut bad = mutate(good.clone(), &muts);
        if fix_crc && bad.len() > 37 && bad[..37] == good[..37] {
            // a valid checksum over a mutated body: the decoder and the
            // consistency checks must hold on their own
            let crc = crc32fast::hash(&bad[37..]);
            let len = (bad.len() - 37) as u64;
            bad[25..33].copy_from_slice(&len.to_le_bytes());
            bad[33..37].copy_from_slice(&crc.to_le_bytes());
        }
        if let Ok(snap) = checkpoint::decode::<Snapshot>(&s, &bad) {
            if let Ok(mut a) = Assimilator::restore(&s, snap, Instant::now()) {
                // a restored daemon runs on, and publishes nothing unsound
                let now = Instant::now();
                let mut out = Vec::new();
                for obs in twin::simulate(&s, 1)[3..5].iter().flatten() {
                    out.extend(a.offer(obs.clone(), now));
                }
                out.extend(a.flush(now));
                for e in &out {
                    prop_assert!(e.check_finite().is_ok());
                }
            }
        }
    }
}
