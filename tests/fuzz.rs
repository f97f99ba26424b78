//! Fuzzing on stable (issue 5, item 7): proptest feeds arbitrary and
//! mutated bytes to the wire decoder, the scenario parser, the checkpoint
//! reader and the daemon's [`Assimilator::offer_payload`], and checks that
//! nothing panics, that what decodes is valid, and that no estimate the
//! daemon would publish holds a NaN.
//!
//! Bounded for CI (a few seconds in all); `PROPTEST_CASES=N` runs N cases
//! per target instead, e.g. `PROPTEST_CASES=100000 cargo test --release
//! --test fuzz` for a longer campaign. The cases are drawn from a fixed
//! seed, so every run tries the same ones; `PROPTEST_RNG_SEED=N` draws
//! another set.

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

/// The system allocator, noting the largest single request of each thread
/// (for the limit tests: a value a file asks for is never allocated while
/// the file is read). A `const` thread-local of a `Cell` neither allocates
/// nor registers a destructor, so the allocator may touch it.
struct Tracking;

thread_local! {
    static LARGEST: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

fn note(size: usize) {
    let _ = LARGEST.try_with(|c| c.set(c.get().max(size)));
}

// SAFETY: every call is forwarded to the system allocator unchanged.
unsafe impl std::alloc::GlobalAlloc for Tracking {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        note(layout.size());
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        note(layout.size());
        unsafe { std::alloc::System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { std::alloc::System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: Tracking = Tracking;

/// `f()` and the largest single allocation this thread made during it.
fn largest_allocation<T>(f: impl FnOnce() -> T) -> (T, usize) {
    LARGEST.with(|c| c.set(0));
    let out = f();
    (out, LARGEST.with(|c| c.get()))
}

fn cases(default: u32) -> ProptestConfig {
    let n = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    let default = ProptestConfig::default();
    ProptestConfig {
        cases: n,
        failure_persistence: None,
        // the same cases on every run, as every emloc run is reproducible
        // from its seed; PROPTEST_RNG_SEED=N draws another set
        rng_seed: match std::env::var_os("PROPTEST_RNG_SEED") {
            Some(_) => default.rng_seed,
            None => proptest::test_runner::RngSeed::Fixed(0x0065_6d6c_6f63),
        },
        ..default
    }
}

/// Decode `bytes` as every message in both formats; whatever decodes is
/// versioned and finite.
fn decode_all(bytes: &[u8]) {
    for f in [Format::Bincode, Format::Json] {
        if let Ok(m) = wire::decode::<SampleMsg>(bytes, f) {
            assert!(m.check_finite().is_ok() && m.version == wire::SAMPLE_VERSION);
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
                version: wire::SAMPLE_VERSION,
                scenario: "paper".into(),
                receiver: receiver.into(),
                seq,
                t_s: if honest_time { seq as f64 } else { v[0] },
                position_m: [v[1], v[2], 12_000.0],
                velocity_mps: [v[3], v[4], 0.0],
                center_frequency_hz: if v[5].is_finite() { 315.425e6 } else { v[5] },
                lna_gain_db: if v[6].abs() < 400.0 { 160.0 } else { v[6] },
                value: wire::Iq { re: v[7], im: v[8] },
                noise_sigma: if v[9].is_finite() { Some(v[9].abs()) } else { None },
                position_sigma_m: None,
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

/// A valid message to mutate, with where its bincode length prefixes are.
struct BodySeed {
    name: &'static str,
    estimate: bool,
    format: Format,
    bytes: Vec<u8>,
    /// Offsets of the u64 length prefixes (strings, the receiver list) in
    /// the bincode form; empty for JSON.
    lengths: Vec<usize>,
}

/// Valid SampleMsg and EstimateMsg encodings, bincode and JSON: a real
/// sample, a real estimate, and an estimate with every optional field
/// present and several receivers (more length prefixes and option tags).
fn body_seeds() -> Vec<BodySeed> {
    let s = Scenario::paper();
    let sample = SampleMsg::from_observation("paper", &SimulatedReceiver::new(&s, 2, 1).sample(3));
    let est = twin::run_on_data(&s, 1, &twin::simulate(&s, 1)[..2]).estimates[1].clone();
    let real = EstimateMsg::from_estimate("paper", 2, &est, 8, vec!["drone1".into()], wire::EstimateStatus::Ok);
    let mut full = real.clone();
    full.receivers = vec!["drone1".into(), "drone2".into(), "x".into()];
    full.status = wire::EstimateStatus::Degraded;
    full.velocity_mps = Some([1.5, -2.0, 0.0]);
    full.velocity_cov_m2ps2 = Some([[4.0, 0.5, 0.0], [0.5, 9.0, 0.0], [0.0, 0.0, 1e-6]]);
    full.amplitude = Some(wire::AmplitudeEstimate { mean: 201.0, std: 3.5 });
    full.stage = Some(emloc::filter::Stage::FirstDifference);
    full.stage_fell_back = true;
    full.log_evidence = Some(-42.25);

    let sample_lengths = |m: &SampleMsg| vec![2, 10 + m.scenario.len()];
    let estimate_lengths = |m: &EstimateMsg| {
        // version, scenario, then seq t_s mean cov ess particles
        // samples_tick samples_total (140 bytes), the list, its strings
        let list = 10 + m.scenario.len() + 140;
        let mut v = vec![2, list];
        let mut at = list + 8;
        for r in &m.receivers {
            v.push(at);
            at += 8 + r.len();
        }
        v
    };
    let mut out = Vec::new();
    for format in [Format::Bincode, Format::Json] {
        let bin = format == Format::Bincode;
        out.push(BodySeed {
            name: "sample",
            estimate: false,
            format,
            bytes: wire::encode(&sample, format).unwrap(),
            lengths: if bin { sample_lengths(&sample) } else { vec![] },
        });
        for (name, m) in [("estimate", &real), ("full estimate", &full)] {
            out.push(BodySeed {
                name,
                estimate: true,
                format,
                bytes: wire::encode(m, format).unwrap(),
                lengths: if bin { estimate_lengths(m) } else { vec![] },
            });
        }
    }
    // the offsets are right: each holds the length that follows it
    for seed in out.iter().filter(|s| s.format == Format::Bincode) {
        let expect: Vec<u64> = if seed.estimate {
            let m: EstimateMsg = wire::decode(&seed.bytes, Format::Bincode).unwrap();
            let mut v = vec![m.scenario.len() as u64, m.receivers.len() as u64];
            v.extend(m.receivers.iter().map(|r| r.len() as u64));
            v
        } else {
            let m: SampleMsg = wire::decode(&seed.bytes, Format::Bincode).unwrap();
            vec![m.scenario.len() as u64, m.receiver.len() as u64]
        };
        let got: Vec<u64> = seed
            .lengths
            .iter()
            .map(|&at| u64::from_le_bytes(seed.bytes[at..at + 8].try_into().unwrap()))
            .collect();
        assert_eq!(got, expect, "{} length offsets", seed.name);
    }
    out
}

/// A mutation aimed past the version prefix.
#[derive(Debug, Clone)]
enum BodyMutation {
    /// XOR a byte.
    Flip(usize, u8),
    /// Cut the message.
    Truncate(usize),
    /// Append bytes.
    Extend(Vec<u8>),
    /// Insert bytes.
    Insert(usize, Vec<u8>),
    /// Overwrite 8 bytes with an f64's bits (NaN, infinities, anything).
    Float(usize, u64),
    /// Bincode: overwrite the k-th length prefix (huge, off by one, zero).
    /// JSON: replace the k-th number with the same value as text.
    Length(usize, u64),
    /// JSON: replace the k-th number with a token; bincode: a flip.
    Number(usize, &'static str),
    /// JSON: replace (or with None remove) the k-th top-level field's
    /// value; bincode: a flip.
    Field(usize, Option<serde_json::Value>),
}

/// Mutations for a seed of the format; for JSON mostly edits that keep
/// the text a JSON document (a byte flip or cut mostly breaks the syntax,
/// which the version check, reading the whole document, refuses first).
fn body_mutation(json: bool) -> impl Strategy<Value = BodyMutation> {
    let (bytes, edits) = if json { (1, 4) } else { (3, 2) };
    let huge = prop_oneof![
        Just(u64::MAX),
        Just(1u64 << 40),
        Just(1u64 << 32),
        Just(wire::MAX_MESSAGE_BYTES as u64 + 1),
        Just(wire::MAX_MESSAGE_BYTES as u64),
        0u64..300,
        any::<u64>(),
    ];
    let float = prop_oneof![
        Just(f64::NAN.to_bits()),
        Just(f64::INFINITY.to_bits()),
        Just(f64::NEG_INFINITY.to_bits()),
        Just(f64::MAX.to_bits()),
        Just((-0.0f64).to_bits()),
        any::<u64>(),
    ];
    let token = prop::sample::select(vec![
        "1e999",
        "-1e999",
        "1e-400",
        "18446744073709551616",
        "-1",
        "0.5",
        "65536",
        "4294967296",
        "2",
        "0",
        "\"1\"",
        "null",
        "true",
        "[]",
        "{}",
    ]);
    let value = prop_oneof![
        Just(serde_json::Value::Null),
        Just(serde_json::json!(-1)),
        Just(serde_json::json!(1.5)),
        Just(serde_json::json!(u64::MAX)),
        Just(serde_json::json!("")),
        Just(serde_json::json!("x/y")),
        Just(serde_json::json!([])),
        Just(serde_json::json!([1.0, 2.0])),
        Just(serde_json::json!({})),
        Just(serde_json::json!({"re": 1.0})),
        Just(serde_json::json!("lost")),
    ];
    prop_oneof![
        bytes => (any::<usize>(), 1u8..=255).prop_map(|(i, b)| BodyMutation::Flip(i, b)),
        1 => any::<usize>().prop_map(BodyMutation::Truncate),
        1 => prop::collection::vec(any::<u8>(), 1..12).prop_map(BodyMutation::Extend),
        1 => (any::<usize>(), prop::collection::vec(any::<u8>(), 1..12)).prop_map(|(i, v)| BodyMutation::Insert(i, v)),
        edits => (any::<usize>(), float).prop_map(|(i, w)| BodyMutation::Float(i, w)),
        edits => (any::<usize>(), huge).prop_map(|(i, w)| BodyMutation::Length(i, w)),
        edits => (any::<usize>(), token).prop_map(|(i, t)| BodyMutation::Number(i, t)),
        edits + 1 => (any::<usize>(), prop::option::of(value)).prop_map(|(i, v)| BodyMutation::Field(i, v)),
    ]
}

/// Byte spans of the numbers of a JSON text (outside strings).
fn json_numbers(b: &[u8]) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let (mut i, mut in_string, mut escaped) = (0, false, false);
    while i < b.len() {
        let c = b[i];
        if in_string {
            if escaped {
                escaped = false;
            } else if c == b'\\' {
                escaped = true;
            } else if c == b'"' {
                in_string = false;
            }
            i += 1;
        } else if c == b'"' {
            in_string = true;
            i += 1;
        } else if c == b'-' || c.is_ascii_digit() {
            let start = i;
            while i < b.len() && matches!(b[i], b'0'..=b'9' | b'-' | b'+' | b'.' | b'e' | b'E') {
                i += 1;
            }
            spans.push((start, i));
        } else {
            i += 1;
        }
    }
    spans
}

fn mutate_body(seed: &BodySeed, muts: &[BodyMutation]) -> Vec<u8> {
    let mut b = seed.bytes.clone();
    let json = seed.format == Format::Json;
    for m in muts {
        let n = b.len().max(1);
        let flip = |b: &mut Vec<u8>, i: usize| {
            if !b.is_empty() {
                let at = i % b.len();
                b[at] ^= 0x20;
            }
        };
        match m {
            BodyMutation::Flip(i, x) if !b.is_empty() => b[i % n] ^= x,
            BodyMutation::Truncate(i) => b.truncate(i % (b.len() + 1)),
            BodyMutation::Extend(v) => b.extend_from_slice(v),
            BodyMutation::Insert(i, v) => {
                let at = i % (b.len() + 1);
                b.splice(at..at, v.iter().copied());
            }
            BodyMutation::Float(i, w) if b.len() >= 8 => {
                let at = i % (b.len() - 7);
                if json {
                    // a float's text in place of a number
                    let spans = json_numbers(&b);
                    if !spans.is_empty() {
                        let (s, e) = spans[i % spans.len()];
                        // JSON has no infinities: out of range instead (NaN
                        // stays, as text that is no JSON)
                        let v = f64::from_bits(*w);
                        let text = match v {
                            f64::INFINITY => "1e999".to_string(),
                            f64::NEG_INFINITY => "-1e999".to_string(),
                            v => format!("{v:e}"),
                        };
                        b.splice(s..e, text.bytes());
                    }
                } else {
                    b[at..at + 8].copy_from_slice(&w.to_le_bytes());
                }
            }
            BodyMutation::Length(k, w) => {
                if json {
                    let spans = json_numbers(&b);
                    if !spans.is_empty() {
                        let (s, e) = spans[k % spans.len()];
                        b.splice(s..e, w.to_string().bytes());
                    }
                } else {
                    let at = seed.lengths[k % seed.lengths.len()];
                    if at + 8 <= b.len() {
                        b[at..at + 8].copy_from_slice(&w.to_le_bytes());
                    }
                }
            }
            BodyMutation::Number(k, t) => {
                if json {
                    let spans = json_numbers(&b);
                    if !spans.is_empty() {
                        let (s, e) = spans[k % spans.len()];
                        b.splice(s..e, t.bytes());
                    }
                } else {
                    flip(&mut b, *k);
                }
            }
            BodyMutation::Field(k, v) => {
                if json {
                    if let Ok(serde_json::Value::Object(mut map)) = serde_json::from_slice(&b) {
                        let keys: Vec<String> = map.keys().cloned().collect();
                        if keys.is_empty() {
                            continue;
                        }
                        let key = &keys[k % keys.len()];
                        match v {
                            Some(v) => map.insert(key.clone(), v.clone()),
                            None => map.remove(key),
                        };
                        b = serde_json::to_vec(&serde_json::Value::Object(map)).unwrap();
                    }
                } else {
                    flip(&mut b, *k);
                }
            }
            _ => {}
        }
    }
    b
}

/// The version these bytes claim: bincode starts with it as a u16; a JSON
/// document parses and has `"version"`.
fn claimed_version(bytes: &[u8], format: Format) -> Option<u16> {
    #[derive(serde::Deserialize)]
    struct Head {
        version: u16,
    }
    match format {
        Format::Bincode => (bytes.len() >= 2).then(|| u16::from_le_bytes([bytes[0], bytes[1]])),
        Format::Json => serde_json::from_slice::<Head>(bytes).ok().map(|h| h.version),
    }
}

/// Whether `decode` gets past the version check on these bytes: the
/// version claimed is `M`'s current one or one it still reads.
fn passes_version_check<M: Message>(bytes: &[u8], format: Format) -> bool {
    claimed_version(bytes, format).is_some_and(|v| v == M::CURRENT || M::OLDER.contains(&v))
}

/// Decode `bytes` as an `M` and check the outcome is consistent; returns
/// what happened, as a label.
fn decode_checked<M>(bytes: &[u8], format: Format) -> &'static str
where
    M: Message + PartialEq + std::fmt::Debug,
{
    let past_header = passes_version_check::<M>(bytes, format);
    let older = claimed_version(bytes, format) != Some(M::CURRENT);
    match wire::decode::<M>(bytes, format) {
        Ok(m) => {
            assert!(past_header, "decoded without a valid version: {m:?}");
            assert_eq!(m.version(), M::CURRENT, "an older version decodes as the current one");
            assert!(m.check_finite().is_ok(), "decoded a non-finite message: {m:?}");
            // what decodes encodes again: to the same bytes in bincode (a
            // canonical form), to the same message in JSON
            let again = wire::encode(&m, format).expect("a decoded message encodes");
            match format {
                Format::Bincode if !older => assert_eq!(again, bytes, "bincode re-encoding of {m:?}"),
                Format::Bincode => assert_eq!(wire::decode::<M>(&again, format).unwrap(), m),
                Format::Json => assert_eq!(wire::decode::<M>(&again, format).unwrap(), m),
            }
            "ok"
        }
        Err(e) => {
            let header_error = matches!(e, wire::WireError::Version { .. } | wire::WireError::Truncated(_));
            assert_eq!(
                header_error && format == Format::Bincode,
                !past_header && format == Format::Bincode,
                "bincode: a header error ({e}) exactly when the version prefix is wrong"
            );
            if format == Format::Json && !past_header {
                assert!(
                    matches!(e, wire::WireError::Json(_) | wire::WireError::Version { .. }),
                    "{e}"
                );
                return "header";
            }
            if !past_header {
                return "header";
            }
            match e {
                wire::WireError::NonFinite(field) => {
                    // the message is whole, only a number is not finite: the
                    // same bytes read without the check name the same field
                    let m: M = match format {
                        Format::Bincode => {
                            let config = bincode::config::standard()
                                .with_little_endian()
                                .with_fixed_int_encoding()
                                .with_limit::<{ wire::MAX_MESSAGE_BYTES }>();
                            let (m, used) = bincode::serde::decode_from_slice(bytes, config).unwrap();
                            assert_eq!(used, bytes.len());
                            m
                        }
                        Format::Json => serde_json::from_slice(bytes).unwrap(),
                    };
                    match m.check_finite() {
                        Err(wire::WireError::NonFinite(f)) => assert_eq!(f, field),
                        other => panic!("decode said {field} is not finite, check_finite says {other:?}"),
                    }
                    "non_finite"
                }
                wire::WireError::TrailingBytes(_) => "trailing",
                wire::WireError::Bincode(d) => {
                    if matches!(d, bincode::error::DecodeError::LimitExceeded) {
                        "limit"
                    } else {
                        "bincode"
                    }
                }
                wire::WireError::Json(_) => "json",
                other => panic!("unexpected error past the header: {other}"),
            }
        }
    }
}

/// The decoder's body, reached: valid sample and estimate messages in
/// both formats, mutated (bytes flipped, cut, extended, floats and length
/// prefixes overwritten with huge values, JSON numbers and fields
/// replaced). Decoding never panics and never allocates what a length
/// prefix claims; what decodes is finite, versioned and re-encodes; a
/// non-finite refusal names the field `check_finite` names. The counters
/// show that most cases get past the version prefix, into the body.
#[test]
fn mutated_messages_reach_the_decoders_body() {
    use proptest::test_runner::TestRunner;
    use std::cell::RefCell;
    use std::collections::BTreeMap;

    let seeds = body_seeds();
    let json: Vec<bool> = seeds.iter().map(|s| s.format == Format::Json).collect();
    let strategy =
        (0..seeds.len()).prop_flat_map(move |i| (Just(i), prop::collection::vec(body_mutation(json[i]), 1..4)));
    let counts: RefCell<BTreeMap<(&'static str, &'static str), u64>> = RefCell::default();
    let label = |f: Format| if f == Format::Bincode { "bincode" } else { "json" };
    // at least 2000 cases whatever PROPTEST_CASES says: the counts below
    // need them
    let mut config = cases(4000);
    config.cases = config.cases.max(2000);
    let mut runner = TestRunner::new(config);
    runner
        .run(&strategy, |(i, muts)| {
            let seed = &seeds[i];
            let bytes = mutate_body(seed, &muts);
            let mut c = counts.borrow_mut();
            *c.entry((label(seed.format), "cases")).or_default() += 1;
            if bytes == seed.bytes {
                *c.entry((label(seed.format), "unchanged")).or_default() += 1;
                return Ok(());
            }
            *c.entry((label(seed.format), "mutated")).or_default() += 1;
            let what = if seed.estimate {
                decode_checked::<EstimateMsg>(&bytes, seed.format)
            } else {
                decode_checked::<SampleMsg>(&bytes, seed.format)
            };
            *c.entry((label(seed.format), what)).or_default() += 1;
            if what != "header" {
                *c.entry((label(seed.format), "past_header")).or_default() += 1;
            }
            Ok(())
        })
        .unwrap();
    let c = counts.into_inner();
    let get = |f: Format, k: &'static str| c.get(&(label(f), k)).copied().unwrap_or(0);
    eprintln!("outcomes: {c:?}");
    for f in [Format::Bincode, Format::Json] {
        let mutated = get(f, "mutated");
        assert!(
            mutated * 10 >= get(f, "cases") * 8,
            "{f}: most cases are mutated: {c:?}"
        );
        // the point of this target: most mutated messages are judged on
        // their body, not refused on their version prefix
        let past = get(f, "past_header");
        assert!(
            past * 2 >= mutated,
            "{f}: only {past} of {mutated} got past the version check"
        );
        // some stay valid, some fail in the body
        assert!(get(f, "ok") * 20 >= mutated, "{f}: too few decode: {c:?}");
        assert!((past - get(f, "ok")) * 10 >= mutated, "{f}: too few body errors: {c:?}");
    }
    // and each way a body fails is reached
    for k in ["non_finite", "trailing", "limit", "bincode"] {
        assert!(get(Format::Bincode, k) > 0, "bincode: no {k} outcome: {c:?}");
    }
    assert!(get(Format::Json, "json") > 0, "json: no body error: {c:?}");
}

/// How a limit case must come out.
#[derive(Debug, Clone, Copy)]
enum Expect {
    Ok,
    /// An error naming this field.
    Err(&'static str),
}

/// The paper's geometry with the filter that reads every key the limits
/// bound (the default `resample_move` on complex data: the phase stages,
/// MCMC moves, a history), so that no limit case is refused as unused.
fn limits_base() -> String {
    PAPER_TOML
        .replace("method = \"paper\"", "")
        .replace("likelihood = \"amplitude\"", "likelihood = \"complex\"")
}

/// `base` with `key = value` in `table` (`""`: the top level): the key
/// replaced where the file has it, else added at the end of the table (the
/// table added when the file has none).
fn with_value_in(base: &str, table: &str, key: &str, value: &str) -> String {
    let line = format!("{key} = {value}");
    let mut out: Vec<&str> = Vec::new();
    let mut current = "";
    let mut placed = false;
    for l in base.lines() {
        let t = l.trim();
        if t.starts_with('[') {
            // leaving `current`: the key goes at the end of its table
            if !placed && current == table {
                out.push(&line);
                placed = true;
            }
            current = t.trim_start_matches('[').split(']').next().unwrap_or("");
        } else if !placed && current == table && t.split('=').next().map(str::trim) == Some(key) {
            out.push(&line);
            placed = true;
            continue;
        }
        out.push(l);
    }
    let header = format!("[{table}]");
    if !placed {
        if current != table {
            out.push(&header);
        }
        out.push(&line);
    }
    out.join("\n") + "\n"
}

fn with_value(table: &str, key: &str, value: &str) -> String {
    with_value_in(&limits_base(), table, key, value)
}

/// [`limits_base`] with `n` receivers (copies of the paper's first under
/// new ids), and `extra` appended.
fn with_receivers(n: usize, extra: &str) -> String {
    let base = limits_base();
    let first = base.find("[[receivers]]").unwrap();
    let noise = base.find("[noise]").unwrap();
    let mut text = base[..first].to_string();
    for i in 0..n {
        text.push_str(&format!(
            "[[receivers]]\nid = \"rx{i}\"\nposition_m = [-120341.0, 110974.0, 12000.0]\n\
             velocity_mps = [69.0, 72.4, 0.0]\nlna_gain_db = 160.0\ncenter_frequency_hz = 315.425e6\n\n"
        ));
    }
    text.push_str(&base[noise..]);
    text.push_str(extra);
    text
}

/// The next f64 above `v` (finite, positive), printed so that it reads back.
fn next_up(v: f64) -> String {
    format!("{:?}", f64::from_bits(v.to_bits() + 1))
}

/// Every resource limit of `Scenario::validate` at, just past and far past
/// its bound: at the bound the file is accepted; past it the error is one
/// line naming the field; nothing panics; and reading the file never
/// allocates what it asks for (the largest single allocation while parsing
/// stays below 4 MiB, or twice the text for the long files; past the
/// bounds the files ask for gigabytes to terabytes: 1e12 particles, 1e12
/// history samples, ...). Nothing is built from the values: parse and
/// validate only.
#[test]
fn the_scenario_parsers_limits_hold_at_their_bounds() {
    use Expect::{Err as E, Ok as O};
    // the edits land where they should
    let parse = |t: String| Scenario::from_toml_str(&t, "edit").unwrap();
    assert_eq!(
        parse(limits_base()).method(),
        emloc::model::scenario::MethodKind::ResampleMove
    );
    assert!(parse(limits_base()).phase_stages());
    assert_eq!(parse(with_value("filter", "particles", "7")).filter.particles, 7);
    assert_eq!(parse(with_value("filter", "mcmc_moves", "9")).filter.mcmc_moves, 9);
    assert_eq!(
        parse(with_value("daemon", "queue_samples", "5")).daemon.queue_samples,
        5
    );
    assert_eq!(
        parse(with_value("noise", "frequency_offset_hz", "3.0"))
            .noise
            .frequency_offset_hz,
        3.0
    );
    assert_eq!(parse(with_value("", "steps", "9")).steps, 9);
    assert_eq!(parse(with_receivers(6, "")).receivers.len(), 6);

    let huge_int = "1000000000000"; // 1e12
    let max_i64 = "9223372036854775807";
    let mut cases: Vec<(String, String, Expect)> = Vec::new();
    let mut add = |label: String, text: String, expect: Expect| cases.push((label, text, expect));

    // integer counts: (table, key, lowest allowed, highest allowed)
    let counts: [(&str, &str, Option<u64>, u64); 8] = [
        ("filter", "particles", Some(2), 50_000_000),
        ("daemon", "cloud_particles", None, 100_000),
        ("filter", "history_window", Some(8), 1_000_000),
        ("filter", "phase_window", None, 1_000_000),
        ("filter", "mcmc_moves", None, 1000),
        ("daemon", "max_receivers", Some(4), 1_000_000),
        ("daemon", "queue_samples", Some(1), 10_000_000),
        ("daemon", "divergence_warmup_ticks", None, 100_000),
    ];
    for (table, key, lo, hi) in counts {
        let field: &'static str = Box::leak(format!("{table}.{key}").into_boxed_str());
        let v = |x: &str| with_value(table, key, x);
        add(format!("{field} = {hi}"), v(&hi.to_string()), O);
        add(format!("{field} = {}", hi + 1), v(&(hi + 1).to_string()), E(field));
        add(format!("{field} = 1e12"), v(huge_int), E(field));
        add(format!("{field} = i64::MAX"), v(max_i64), E(field));
        add(format!("{field} = -1"), v("-1"), E(field));
        add(format!("{field} = 2.5"), v("2.5"), E(field));
        if let Some(lo) = lo {
            add(format!("{field} = {lo}"), v(&lo.to_string()), O);
            add(format!("{field} = {}", lo - 1), v(&(lo - 1).to_string()), E(field));
        }
    }
    // wall-clock periods: 0 ..= 1e6 s
    for key in [
        "cloud_every_s",
        "tick_timeout_s",
        "stale_after_s",
        "checkpoint_every_s",
        "exclude_for_s",
        "health_every_s",
        "health_log_every_s",
        "max_lag_s",
    ] {
        let field: &'static str = Box::leak(format!("daemon.{key}").into_boxed_str());
        let v = |x: &str| with_value("daemon", key, x);
        add(format!("{field} = 1e6"), v("1e6"), O);
        add(format!("{field} = 0"), v("0.0"), O);
        add(format!("{field} just above 1e6"), v(&next_up(1e6)), E(field));
        add(format!("{field} = 1e300"), v("1e300"), E(field));
        add(format!("{field} = inf"), v("inf"), E(field));
        add(format!("{field} = nan"), v("nan"), E(field));
        add(format!("{field} = -1e-300"), v("-1e-300"), E(field));
    }
    // the noise's nuisances and the phase gap: (table, key, highest
    // allowed); the correlation time with a position error to correlate
    let with_sigma = with_value_in(&limits_base(), "noise", "receiver_position_sigma_m", "1.0");
    let with_shadowing = with_value_in(&limits_base(), "noise", "shadowing_db", "1.0");
    let with_strength = with_value_in(&limits_base(), "noise", "interference_strength", "2.0");
    let with_rate = with_value_in(&limits_base(), "noise", "interference_rate", "0.1");
    for (base, table, key, hi) in [
        (limits_base(), "noise", "frequency_offset_hz", 1e9),
        (limits_base(), "noise", "receiver_position_sigma_m", 1e6),
        (with_sigma, "noise", "receiver_position_correlation_s", 1e9),
        (limits_base(), "noise", "receiver_position_white_m", 1e6),
        (limits_base(), "noise", "gain_error_db", 20.0),
        (limits_base(), "noise", "shadowing_db", 20.0),
        (with_shadowing, "noise", "shadowing_correlation_s", 1e9),
        (limits_base(), "noise", "phase_noise_rad_per_sqrt_s", 1e3),
        (limits_base(), "noise", "frequency_random_walk_hz_per_sqrt_s", 1e6),
        (limits_base(), "noise", "frequency_drift_hz_per_s", 1e6),
        (with_strength, "noise", "interference_rate", 1.0),
        (with_rate, "noise", "interference_strength", 1e6),
        (limits_base(), "filter", "phase_max_gap_ticks", 1e6),
        (limits_base(), "filter", "phase_noise_rad_per_sqrt_s", 1e3),
        (limits_base(), "filter", "shadowing_db", 20.0),
        (limits_base(), "filter", "frequency_random_walk_hz_per_sqrt_s", 1e6),
    ] {
        let field: &'static str = Box::leak(format!("{table}.{key}").into_boxed_str());
        let v = |x: &str| with_value_in(&base, table, key, x);
        add(format!("{field} = {hi:e}"), v(&format!("{hi:?}")), O);
        add(format!("{field} just above {hi:e}"), v(&next_up(hi)), E(field));
        add(format!("{field} = 1e300"), v("1e300"), E(field));
        add(format!("{field} = inf"), v("inf"), E(field));
        add(format!("{field} = -1"), v("-1.0"), E(field));
    }
    // the moves' mixing threshold, a correlation: 0 ..= 1
    let field = "filter.mcmc_mixed_correlation";
    let v = |x: &str| with_value("filter", "mcmc_mixed_correlation", x);
    add(format!("{field} = 0"), v("0.0"), O);
    add(format!("{field} = 1"), v("1.0"), O);
    add(format!("{field} just above 1"), v(&next_up(1.0)), E(field));
    add(format!("{field} = -1e-300"), v("-1e-300"), E(field));
    add(format!("{field} = inf"), v("inf"), E(field));
    add(format!("{field} = nan"), v("nan"), E(field));
    add(
        "filter.phase_max_gap_ticks = 1".into(),
        with_value("filter", "phase_max_gap_ticks", "1.0"),
        O,
    );
    add(
        "filter.phase_max_gap_ticks just below 1".into(),
        with_value("filter", "phase_max_gap_ticks", "0.9999999999999999"),
        E("filter.phase_max_gap_ticks"),
    );
    // receivers: as many as daemon.max_receivers (default 256), not one more
    add("256 receivers".into(), with_receivers(256, ""), O);
    add(
        "257 receivers".into(),
        with_receivers(257, ""),
        E("daemon.max_receivers"),
    );
    add(
        "4000 receivers".into(),
        with_receivers(4000, ""),
        E("daemon.max_receivers"),
    );
    add(
        "4000 receivers, max_receivers 4000".into(),
        with_receivers(4000, "\n[daemon]\nmax_receivers = 4000\n"),
        O,
    );
    add(
        "10 receivers, max_receivers 1e12".into(),
        with_receivers(10, "\n[daemon]\nmax_receivers = 1000000000000\n"),
        E("daemon.max_receivers"),
    );
    // steps: at least 1, a u32 (no bound of its own in `validate`)
    add("steps = 1".into(), with_value("", "steps", "1"), O);
    add("steps = 0".into(), with_value("", "steps", "0"), E("steps"));
    add("steps = 2^32".into(), with_value("", "steps", "4294967296"), E("steps"));
    add("steps = 1e12".into(), with_value("", "steps", huge_int), E("steps"));
    // the name: a key chunk of 1 to 64 characters
    let name = |n: usize| format!("\"{}\"", "n".repeat(n));
    add("name of 64".into(), with_value("", "name", &name(64)), O);
    add("name of 65".into(), with_value("", "name", &name(65)), E("name"));
    add(
        "name of 100000".into(),
        with_value("", "name", &name(100_000)),
        E("name"),
    );
    // an LNA gain within +-400 dB (the daemon's modulus bound raised so
    // that it accepts the samples of such a gain)
    let gain = |g: &str| {
        limits_base().replacen("lna_gain_db = 160.0", &format!("lna_gain_db = {g}"), 1)
            + "\n[daemon]\nmax_abs_value = 1e300\n"
    };
    add("lna_gain_db = 400".into(), gain("400.0"), O);
    add(
        "lna_gain_db just above 400".into(),
        gain(&next_up(400.0)),
        E("receivers[0].lna_gain_db"),
    );
    add(
        "lna_gain_db = 1e300".into(),
        gain("1e300"),
        E("receivers[0].lna_gain_db"),
    );
    // positions below 1e9 in magnitude (the emitter's)
    let pos = |x: &str| limits_base().replace("[-9960.3, 123686.0, 0.0]", &format!("[{x}, 123686.0, 0.0]"));
    add("emitter x just below 1e9".into(), pos("999999999.9999999"), O);
    add("emitter x = 1e9".into(), pos("1e9"), E("emitter.position_m"));
    add("emitter x = 1e300".into(), pos("1e300"), E("emitter.position_m"));

    let mut failures = Vec::new();
    for (label, text, expect) in &cases {
        // the text is built before the measurement; only reading it counts
        let (result, largest) = largest_allocation(|| {
            std::panic::catch_unwind(|| Scenario::from_toml_str(text, "limits.toml"))
                .map(|r| r.map_err(|e| e.to_string()))
        });
        let Ok(result) = result else {
            failures.push(format!("{label}: the parser panicked"));
            continue;
        };
        let budget = (4 << 20).max(2 * text.len());
        if largest > budget {
            failures.push(format!("{label}: an allocation of {largest} bytes while parsing"));
        }
        match (expect, result) {
            (Expect::Ok, Ok(_)) => {}
            (Expect::Ok, Err(e)) => failures.push(format!("{label}: refused: {e}")),
            (Expect::Err(field), Ok(_)) => {
                failures.push(format!("{label}: accepted, expected an error naming {field}"))
            }
            (Expect::Err(field), Err(e)) => {
                if e.contains('\n') {
                    failures.push(format!("{label}: an error of several lines: {e:?}"));
                }
                // the field named as the error's field: after the origin
                // (and line), before the message
                if !e.contains(&format!(": {field}: ")) {
                    failures.push(format!("{label}: the error does not name {field}: {e}"));
                }
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} cases:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
}

/// At their bounds the limits that size the daemon's buffers allocate
/// nothing up front: the assimilator (the daemon without its transport)
/// of a scenario with the largest history and phase windows, receivers,
/// queue and warm-up allowed runs a few ticks without an allocation above
/// 4 MiB (1e6 prepared samples alone would be over 100 MB).
#[test]
fn the_largest_windows_allowed_are_not_allocated_up_front() {
    let mut text = with_value("filter", "particles", "200");
    for (table, key, value) in [
        ("filter", "history_window", "1000000"),
        ("filter", "phase_window", "1000000"),
        ("filter", "mcmc_moves", "1000"),
        ("daemon", "max_receivers", "1000000"),
        ("daemon", "queue_samples", "10000000"),
        ("daemon", "divergence_warmup_ticks", "100000"),
    ] {
        text = with_value_in(&text, table, key, value);
    }
    let s = Scenario::from_toml_str(&text, "bounds").unwrap();
    assert_eq!(s.filter.history_window, 1_000_000);
    assert_eq!(s.filter.phase_window, 1_000_000);
    assert_eq!(s.daemon.queue_samples, 10_000_000);
    assert_eq!(s.daemon.max_receivers, 1_000_000);
    let data = twin::simulate(&s, 1);
    let ((), largest) = largest_allocation(|| {
        let now = Instant::now();
        let mut a = Assimilator::new(&s, 1);
        let mut estimates = Vec::new();
        for obs in data[..3].iter().flatten() {
            estimates.extend(a.offer(obs.clone(), now));
        }
        assert_eq!(estimates.len(), 3, "each tick closes as it completes");
        assert!(a.health(now).check_finite().is_ok());
    });
    assert!(largest < 4 << 20, "an allocation of {largest} bytes");
}

/// A valid SigMF meta (three captures with datetime, frequency and
/// geolocation, an annotation) and the size of its data file: the seed
/// the signal parsers' fuzzing mutates.
fn sigmf_seed() -> String {
    r#"{"global": {"core:datatype": "ci16_le", "core:version": "1.2.0", "core:sample_rate": 48000.0,
        "core:num_channels": 1, "core:description": "seed"},
       "captures": [
         {"core:sample_start": 0, "core:frequency": 99988000.0, "core:datetime": "2026-01-01T00:00:00Z",
          "core:geolocation": {"type": "Point", "coordinates": [7.0, 45.0, 12000.0]}},
         {"core:sample_start": 40, "core:datetime": "2026-01-01T00:00:00.99Z",
          "core:geolocation": {"type": "Point", "coordinates": [7.001, 45.001, 12000.0]}},
         {"core:sample_start": 80, "core:header_bytes": 0, "core:global_index": 3}],
       "annotations": [{"core:sample_start": 40, "core:sample_count": 40, "core:label": "emitter"}]}"#
        .to_string()
}

fn gpx_seed() -> String {
    r#"<?xml version="1.0"?><gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1"><trk><trkseg>
<trkpt lat="45.0" lon="7.0"><ele>12000</ele><time>2026-01-01T00:00:00Z</time></trkpt>
<trkpt lat="45.001" lon="7.001"><ele>12000.5</ele><time>2026-01-01T00:00:01.5Z</time></trkpt>
</trkseg></trk></gpx>"#
        .to_string()
}

proptest! {
    #![proptest_config(cases(400))]

    /// Mutated SigMF metadata with a data file of any size: the reader
    /// refuses it with an error, or opens it and reads every capture
    /// whole, never panics, never allocates what the meta claims.
    #[test]
    fn the_sigmf_reader_takes_mutated_recordings(
        muts in prop::collection::vec(mutation(), 0..6),
        data_len in prop_oneof![Just(480usize), 0usize..1000],
    ) {
        let dir = tempfile::tempdir().unwrap();
        let meta = dir.path().join("x.sigmf-meta");
        let bytes = mutate(sigmf_seed().into_bytes(), &muts);
        std::fs::write(&meta, &bytes).unwrap();
        std::fs::write(dir.path().join("x.sigmf-data"), vec![7u8; data_len]).unwrap();
        let (r, largest) = largest_allocation(|| emloc::service::sigmf::Reader::open(&meta));
        prop_assert!(largest < 1 << 24, "allocated {largest} bytes");
        match r {
            Ok(mut r) => {
                for seg in 0..r.segments.len() {
                    let n = r.segments[seg].samples;
                    let mut out = Vec::new();
                    prop_assert!(r.read(seg, 0, n, 0, &mut out).is_ok());
                    prop_assert_eq!(out.len() as u64, n);
                }
            }
            Err(e) => prop_assert!(!e.to_string().contains('\n'), "one line: {}", e),
        }
    }

    /// Mutated GPX and CSV tracks parse or are refused with one line.
    #[test]
    fn the_track_parsers_take_mutated_files(muts in prop::collection::vec(mutation(), 0..6), csv in any::<bool>()) {
        let frame = emloc::model::geodetic::LocalFrame::new(emloc::model::geodetic::Geodetic {
            lat_deg: 45.0, lon_deg: 7.0, alt_m: 0.0,
        });
        let epoch = emloc::service::track::Epoch::parse("2026-01-01T00:00:00Z");
        let seed = if csv { "t_s,x_m,y_m,z_m,sigma_h_m,sigma_v_m\n0,1,2,3,4,5\n1.5,2,3,4,5,6\n".to_string() } else { gpx_seed() };
        let text = String::from_utf8_lossy(&mutate(seed.into_bytes(), &muts)).into_owned();
        let r = if csv {
            emloc::service::track::parse_csv(&text, &frame, epoch)
        } else {
            emloc::service::track::parse_gpx(&text, &frame, epoch)
        };
        match r {
            Ok(points) => {
                let track = emloc::service::track::Track::new(points);
                for t in [-1.0, 0.0, 0.7, 1.5, 99.0] {
                    if let Some(s) = track.state_at(t) {
                        prop_assert!(s.position_m.iter().all(|v| v.is_finite()));
                    }
                }
            }
            Err(e) => prop_assert!(!e.contains('\n'), "one line: {}", e),
        }
    }
}

/// A pymavlink-shaped GPS_RAW_INT v2 frame (CRC and all) and a GPS_RAW_INT
/// v1 frame, for the position parsers' fuzzing.
fn mavlink_seed() -> Vec<u8> {
    // captured from pymavlink: gps_raw_int_send(7, 3, 450000000, 70000000, 11000000, 120, 200, 0, 0, 12,
    // alt_ellipsoid=12345678, h_acc=1500, v_acc=2500) over MAVLink 2, and the same over MAVLink 1
    let mut f = Vec::new();
    let payload: Vec<u8> = [
        &7u64.to_le_bytes()[..],
        &450_000_000i32.to_le_bytes(),
        &70_000_000i32.to_le_bytes(),
        &11_000_000i32.to_le_bytes(),
        &120u16.to_le_bytes(),
        &200u16.to_le_bytes(),
        &[0, 0, 0, 0, 3, 12],
        &12_345_678i32.to_le_bytes(),
        &1500u32.to_le_bytes(),
        &2500u32.to_le_bytes(),
    ]
    .concat();
    for v2 in [true, false] {
        let body = if v2 { payload.clone() } else { payload[..30].to_vec() };
        let mut frame = if v2 {
            vec![0xFD, body.len() as u8, 0, 0, 1, 1, 1, 24, 0, 0]
        } else {
            vec![0xFE, body.len() as u8, 1, 1, 1, 24]
        };
        frame.extend_from_slice(&body);
        let mut crc: u16 = 0xffff;
        for &b in frame[1..].iter().chain(std::iter::once(&24u8)) {
            let mut t = b ^ (crc & 0xff) as u8;
            t ^= t << 4;
            crc = (crc >> 8) ^ (u16::from(t) << 8) ^ (u16::from(t) << 3) ^ (u16::from(t) >> 4);
        }
        frame.extend_from_slice(&crc.to_le_bytes());
        f.extend_from_slice(&frame);
    }
    f
}

proptest! {
    #![proptest_config(cases(2000))]

    /// Garbage and mutated MAVLink: no panic; every fix decoded is a
    /// position in range with finite accuracy. The seed itself decodes.
    #[test]
    fn the_mavlink_decoder_takes_mutated_frames(muts in prop::collection::vec(mutation(), 0..6), raw in prop::collection::vec(any::<u8>(), 0..300)) {
        prop_assert_eq!(emloc::service::position::parse_mavlink(&mavlink_seed()).len(), 2);
        for bytes in [mutate(mavlink_seed(), &muts), raw] {
            for f in emloc::service::position::parse_mavlink(&bytes) {
                prop_assert!((-90.0..=90.0).contains(&f.lat_deg) && (-180.0..=180.0).contains(&f.lon_deg));
                prop_assert!(f.alt_m.is_finite());
                prop_assert!(f.sigma_m.is_none_or(|s| s.iter().all(|v| v.is_finite() && *v >= 0.0)));
            }
        }
    }

    /// gpsd junk (mutated TPV reports, NMEA, any text): no panic, and a fix
    /// only with a position in range.
    #[test]
    fn the_gpsd_parser_takes_junk(muts in prop::collection::vec(mutation(), 0..6), text in ".{0,120}") {
        let seed = r#"{"class":"TPV","device":"/dev/ttyUSB0","mode":3,"time":"2026-03-01T12:00:00.000Z","lat":45.012345,"lon":7.065432,"altHAE":11998.0,"epx":3.1,"epy":4.2,"epv":7.0}"#;
        for line in [String::from_utf8_lossy(&mutate(seed.as_bytes().to_vec(), &muts)).into_owned(), text] {
            if let Some(f) = emloc::service::position::parse_gpsd_line(&line) {
                prop_assert!((-90.0..=90.0).contains(&f.lat_deg) && (-180.0..=180.0).contains(&f.lon_deg));
                prop_assert!(f.alt_m.is_finite());
            }
        }
    }
}
