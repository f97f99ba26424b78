//! `docs/WIRE.md` is enough to read the messages: a hand-written decoder
//! that follows its rules with nothing but byte slicing reads estimates as
//! the daemon published them over zenoh, and a sample, and agrees with the
//! library's decoder on every field.

mod common;

use common::run_pipeline;
use emloc::model::scenario::Scenario;
use emloc::service::wire::{
    self, EstimateMsg, EstimateStatus, Format, Iq, SampleMsg, BINCODE_ENCODING, SAMPLE_VERSION, WIRE_VERSION,
};

/// The rules of docs/WIRE.md: little-endian fixed-width integers, f64 LE,
/// strings and sequences = u64 length + items, Option = u8 tag, enum = u32.
struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn bytes(&mut self, n: usize) -> &'a [u8] {
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        s
    }
    fn u8(&mut self) -> u8 {
        self.bytes(1)[0]
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.bytes(2).try_into().unwrap())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.bytes(4).try_into().unwrap())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.bytes(8).try_into().unwrap())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.bytes(8).try_into().unwrap())
    }
    fn f64s<const N: usize>(&mut self) -> [f64; N] {
        std::array::from_fn(|_| self.f64())
    }
    fn string(&mut self) -> String {
        let n = self.u64() as usize;
        String::from_utf8(self.bytes(n).to_vec()).unwrap()
    }
    fn option<T>(&mut self, read: impl FnOnce(&mut Self) -> T) -> Option<T> {
        match self.u8() {
            0 => None,
            1 => Some(read(self)),
            t => panic!("bad option tag {t}"),
        }
    }
    fn done(&self) -> bool {
        self.at == self.b.len()
    }
}

fn rows(v: [f64; 9]) -> [[f64; 3]; 3] {
    [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]
}

/// EstimateMsg by the table of docs/WIRE.md.
fn decode_estimate_by_hand(b: &[u8]) -> EstimateMsg {
    let mut r = Reader { b, at: 0 };
    let version = r.u16();
    assert_eq!(version, 1);
    let scenario = r.string();
    let seq = r.u64();
    let t_s = r.f64();
    let mean_m = r.f64s::<3>();
    let cov_m2 = rows(r.f64s::<9>());
    let ess = r.f64();
    let particles = r.u64();
    let samples_tick = r.u32();
    let samples_total = r.u64();
    let receivers = (0..r.u64()).map(|_| r.string()).collect();
    let status = [
        EstimateStatus::Ok,
        EstimateStatus::Degraded,
        EstimateStatus::Lost,
        EstimateStatus::Collapsed,
        EstimateStatus::Degenerate,
        EstimateStatus::NoData,
        EstimateStatus::EmitterSilent,
        EstimateStatus::Inconsistent,
    ][r.u32() as usize];
    let resampled = match r.u8() {
        0 => false,
        1 => true,
        v => panic!("bad bool {v}"),
    };
    let log_evidence = r.option(|r| r.f64());
    let velocity_mps = r.option(|r| r.f64s::<3>());
    let velocity_cov_m2ps2 = r.option(|r| rows(r.f64s::<9>()));
    let amplitude = r.option(|r| {
        let [mean, std] = r.f64s::<2>();
        wire::AmplitudeEstimate { mean, std }
    });
    let stage = r.option(|r| {
        [
            emloc::filter::Stage::Amplitude,
            emloc::filter::Stage::SecondDifference,
            emloc::filter::Stage::FirstDifference,
        ][r.u32() as usize]
    });
    let stage_fell_back = match r.u8() {
        0 => false,
        1 => true,
        v => panic!("bad bool {v}"),
    };
    assert!(r.done(), "nothing follows the last field");
    EstimateMsg {
        version,
        scenario,
        seq,
        t_s,
        mean_m,
        cov_m2,
        ess,
        particles,
        samples_tick,
        samples_total,
        receivers,
        status,
        resampled,
        log_evidence,
        velocity_mps,
        velocity_cov_m2ps2,
        amplitude,
        stage,
        stage_fell_back,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn published_estimates_decode_by_the_wire_document() {
    let text = emloc::model::scenario::PAPER_TOML.replace("steps = 100", "steps = 6");
    let s = Scenario::from_toml_str(&text, "short paper").unwrap();
    let run = run_pipeline(&s, 1, Format::Bincode, 100.0).await;
    assert_eq!(run.estimates.len(), 6);
    for (lib, raw) in &run.estimates {
        assert_eq!(raw.key, "emloc/v1/paper/estimate");
        assert_eq!(raw.encoding, BINCODE_ENCODING);
        let hand = decode_estimate_by_hand(&raw.payload);
        assert_eq!(&hand, lib, "tick {}", lib.seq);
        // the fixed part: 2 + (8 + 5) + 8 + 8 + 24 + 72 + 8 + 8 + 4 + 8, then
        // the receivers (8 + 4 * (8 + 6)), status 4, bool 1, four options,
        // the stage option (absent: Algorithm 1) and a bool
        let options = 1 + hand.log_evidence.map_or(0, |_| 8) + 3;
        assert_eq!(hand.stage, None);
        assert_eq!(raw.payload.len(), 155 + 8 + 4 * 14 + 4 + 1 + options + 1 + 1);
    }
}

#[test]
fn a_sample_decodes_by_the_wire_document() {
    let m = SampleMsg {
        version: SAMPLE_VERSION,
        scenario: "paper".into(),
        receiver: "drone1".into(),
        seq: 42,
        t_s: 42.0,
        position_m: [-117443.0, 114014.8, 12000.0],
        velocity_mps: [69.0, 72.4, 0.0],
        center_frequency_hz: 315.425e6,
        lna_gain_db: 160.0,
        value: Iq {
            re: 123456.75,
            im: -65432.5,
        },
        noise_sigma: None,
        position_sigma_m: None,
    };
    let b = wire::encode(&m, Format::Bincode).unwrap();
    assert_eq!(
        b.len(),
        127,
        "docs/WIRE.md: 127 bytes for paper / drone1 without the optional fields"
    );
    let mut r = Reader { b: &b, at: 0 };
    assert_eq!(r.u16(), 2);
    assert_eq!(r.string(), "paper");
    assert_eq!(r.string(), "drone1");
    assert_eq!(r.u64(), 42);
    assert_eq!(r.f64(), 42.0);
    assert_eq!(r.f64s::<3>(), m.position_m);
    assert_eq!(r.f64s::<3>(), m.velocity_mps);
    assert_eq!(r.f64(), 315.425e6);
    assert_eq!(r.f64(), 160.0);
    assert_eq!(r.f64s::<2>(), [123456.75, -65432.5]);
    assert_eq!(r.u8(), 0, "noise_sigma absent");
    assert_eq!(r.u8(), 0, "position_sigma_m absent");
    assert!(r.done());
    // and the JSON form has the documented names
    let j: serde_json::Value = serde_json::from_slice(&wire::encode(&m, Format::Json).unwrap()).unwrap();
    assert_eq!(j["value"]["im"], -65432.5);
    assert_eq!(j["center_frequency_hz"], 315.425e6);
    assert!(j["noise_sigma"].is_null());

    // version 2's optional fields: 1 + 8 and 1 + 16 bytes
    let full = SampleMsg {
        noise_sigma: Some(61.25),
        position_sigma_m: Some([2.5, 4.75]),
        ..m.clone()
    };
    let b2 = wire::encode(&full, Format::Bincode).unwrap();
    assert_eq!(b2.len(), 125 + 9 + 17, "docs/WIRE.md: 151 bytes with both");
    let mut r = Reader { b: &b2[125..], at: 0 };
    assert_eq!(r.u8(), 1);
    assert_eq!(r.f64(), 61.25);
    assert_eq!(r.u8(), 1);
    assert_eq!(r.f64s::<2>(), [2.5, 4.75]);
    assert!(r.done());
    assert_eq!(wire::decode::<SampleMsg>(&b2, Format::Bincode).unwrap(), full);
    let j = wire::encode(&full, Format::Json).unwrap();
    assert_eq!(wire::decode::<SampleMsg>(&j, Format::Json).unwrap(), full);

    // version 1 still decodes: its bytes are version 2's first 125 with
    // the version 1, and its JSON has no optional fields; both decode as
    // version 2 with the fields absent
    let mut v1 = b[..125].to_vec();
    v1[..2].copy_from_slice(&1u16.to_le_bytes());
    let old = wire::decode::<SampleMsg>(&v1, Format::Bincode).unwrap();
    assert_eq!(old, m, "a version 1 sample decodes as version 2 without the new fields");
    let mut j1: serde_json::Value = serde_json::from_slice(&wire::encode(&m, Format::Json).unwrap()).unwrap();
    j1["version"] = 1.into();
    j1.as_object_mut().unwrap().remove("noise_sigma");
    j1.as_object_mut().unwrap().remove("position_sigma_m");
    assert_eq!(
        wire::decode::<SampleMsg>(&serde_json::to_vec(&j1).unwrap(), Format::Json).unwrap(),
        m
    );
    // a version 1 sample with trailing bytes, or a version 3, is refused
    let mut long = v1.clone();
    long.push(0);
    assert!(wire::decode::<SampleMsg>(&long, Format::Bincode).is_err());
    let mut v3 = b.clone();
    v3[..2].copy_from_slice(&3u16.to_le_bytes());
    assert!(matches!(
        wire::decode::<SampleMsg>(&v3, Format::Bincode),
        Err(wire::WireError::Version { got: 3, want: 2 })
    ));
    // estimates stay version 1
    assert_eq!(WIRE_VERSION, 1);
}
