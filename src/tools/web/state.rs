//! The live state behind `emloc web`, one entry per scenario: the latest
//! estimate (with its covariance ellipse), particle cloud, truth and
//! health, each receiver's track, and the error history against the truth
//! and the Cramér-Rao bound. Every part is capped (the constants below),
//! so the server's memory does not grow with the length of a run or with
//! what a peer publishes.
//!
//! [`Hub::ingest`] turns one received message into one JSON event (the
//! `type` field says which, docs/WEB.md) and updates the state;
//! [`Hub::snapshot`] is the whole state as one event, what a new or
//! lagging page starts from. Both are pure functions of the messages
//! received: no clock, no I/O.

use std::collections::{BTreeMap, VecDeque};

use serde::Serialize;
use serde_json::{json, Value};

use crate::model::geodetic::LocalFrame;
use crate::model::scenario::Scenario;
use crate::service::keys::{self, Topic};
use crate::service::transport::Received;
use crate::service::wire::{CloudMsg, EstimateMsg, SampleMsg, TruthMsg};

/// Scenarios kept; past this, messages of further scenarios are ignored.
pub const MAX_SCENARIOS: usize = 16;
/// Receivers kept per scenario; past this, further receivers are ignored.
pub const MAX_RECEIVERS: usize = 64;
/// Points kept per receiver track (the oldest go first).
pub const TRACK_POINTS: usize = 1000;
/// Points kept in the error history.
pub const ERROR_POINTS: usize = 4000;
/// Truth positions kept by step, for scoring estimates.
pub const TRUTH_KEPT: usize = 1024;
/// Particles of a cloud passed on to the page (every m-th beyond it).
pub const CLOUD_POINTS: usize = 2000;
/// Steps of a scenario file for which the bound is computed.
pub const MAX_BOUND_STEPS: u32 = 100_000;

/// The 1-sigma ellipse of a position covariance's horizontal part: the
/// contour at Mahalanobis distance 1 (39.3 % of a Gaussian's mass; at
/// distance 2, twice the axes, 86.5 %).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Ellipse {
    /// Semi-major axis, m.
    pub a_m: f64,
    /// Semi-minor axis, m.
    pub b_m: f64,
    /// Angle of the major axis from east, counter-clockwise, rad.
    pub angle_rad: f64,
}

/// The ellipse of the x-y block of `cov_m2` (eigen-decomposition of the
/// symmetric 2x2 block; negative round-off clamps to zero).
pub fn ellipse(cov_m2: &[[f64; 3]; 3]) -> Ellipse {
    let m = nalgebra::Matrix2::new(cov_m2[0][0], cov_m2[0][1], cov_m2[1][0], cov_m2[1][1]);
    let m = (m + m.transpose()) * 0.5;
    let eig = m.symmetric_eigen();
    let (i, j) = if eig.eigenvalues[0] >= eig.eigenvalues[1] {
        (0, 1)
    } else {
        (1, 0)
    };
    let v = eig.eigenvectors.column(i);
    Ellipse {
        a_m: eig.eigenvalues[i].max(0.0).sqrt(),
        b_m: eig.eigenvalues[j].max(0.0).sqrt(),
        angle_rad: v[1].atan2(v[0]),
    }
}

/// One point of the error plot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorPoint {
    pub seq: u64,
    /// Horizontal distance from the truth of the same step, m (no truth
    /// of that step seen: none).
    pub err_m: Option<f64>,
    /// The estimate's own RMS horizontal sd, sqrt(var x + var y), m.
    pub sd_m: f64,
    /// The RMSE bound sqrt(bx^2 + by^2) of that step (for the stage in
    /// force, when the filter runs stages), m; none without a scenario
    /// file or past its steps.
    pub bound_m: Option<f64>,
}

/// What the scenario file (`--config`) adds for its own scenario: the
/// geodetic origin, the receivers expected, and the bound per step.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioInfo {
    pub name: String,
    pub dt_s: f64,
    pub steps: u32,
    pub particles: usize,
    pub receivers: Vec<String>,
    /// The frame's origin, when the file has one.
    pub origin: Option<crate::model::geodetic::Geodetic>,
    /// RMSE bound after each step k = 1.., m (the filter's likelihood).
    #[serde(skip)]
    pub bound_m: Vec<f64>,
    /// The same per stage of the phase ladder, by stage name.
    #[serde(skip)]
    pub stage_bound_m: BTreeMap<String, Vec<f64>>,
    #[serde(skip)]
    pub frame: Option<LocalFrame>,
}

impl ScenarioInfo {
    /// The scenario's origin, receivers and bounds (the bounds for up to
    /// [`MAX_BOUND_STEPS`] steps).
    pub fn new(s: &Scenario) -> Self {
        let rmse = |b: crate::eval::crlb::Bound| b.per_step.iter().map(|[x, y]| x.hypot(*y)).collect::<Vec<_>>();
        let (mut bound_m, mut stage_bound_m) = (Vec::new(), BTreeMap::new());
        if s.steps <= MAX_BOUND_STEPS {
            bound_m = rmse(crate::eval::crlb::bound(s));
            if s.phase_stages() {
                for st in [
                    crate::filter::Stage::Amplitude,
                    crate::filter::Stage::SecondDifference,
                    crate::filter::Stage::FirstDifference,
                ] {
                    stage_bound_m.insert(st.name().to_string(), rmse(crate::eval::crlb::stage_bound(s, st)));
                }
            }
        }
        let frame = s.geodetic_frame();
        Self {
            name: s.name.clone(),
            dt_s: s.dt_s,
            steps: s.steps,
            particles: s.filter.particles,
            receivers: s.receivers.iter().map(|r| r.id.clone()).collect(),
            origin: frame.map(|f| f.origin()),
            bound_m,
            stage_bound_m,
            frame,
        }
    }

    fn bound_at(&self, seq: u64, stage: Option<&str>) -> Option<f64> {
        let i = usize::try_from(seq).ok()?.checked_sub(1)?;
        let per_step = stage.and_then(|s| self.stage_bound_m.get(s)).unwrap_or(&self.bound_m);
        per_step.get(i).copied()
    }
}

/// One scenario's live state.
#[derive(Debug, Default)]
struct ScenarioState {
    estimate: Option<Value>,
    last_seq: Option<u64>,
    cloud: Option<Value>,
    truth: Option<Value>,
    truth_by_seq: BTreeMap<u64, [f64; 3]>,
    health: Option<Value>,
    /// The daemon's uptime and estimate count of the last health seen: a
    /// value going back is a restart.
    last_uptime_s: Option<f64>,
    restarts: u64,
    tracks: BTreeMap<String, Track>,
    errors: VecDeque<ErrorPoint>,
}

#[derive(Debug, Default)]
struct Track {
    last_seq: u64,
    points: VecDeque<[f64; 2]>,
}

/// What came in, for the counters of `/state`.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Counters {
    pub messages: u64,
    pub undecodable: u64,
    pub ignored: u64,
}

/// The state of every scenario seen (or only the one asked for).
#[derive(Debug)]
pub struct Hub {
    /// Only this scenario's messages, when set.
    only: Option<String>,
    info: Option<ScenarioInfo>,
    scenarios: BTreeMap<String, ScenarioState>,
    counters: Counters,
    /// Static settings passed to the page (tiles).
    page: Value,
}

fn xy(p: [f64; 3]) -> [f64; 2] {
    [p[0], p[1]]
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl Hub {
    /// `only`: the one scenario to follow (none: every scenario); `info`:
    /// what the scenario file says; `page`: settings the page reads
    /// (tiles, attribution).
    pub fn new(only: Option<String>, info: Option<ScenarioInfo>, page: Value) -> Self {
        Self {
            only,
            info,
            scenarios: BTreeMap::new(),
            counters: Counters::default(),
            page,
        }
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    fn info_for(&self, scenario: &str) -> Option<&ScenarioInfo> {
        self.info.as_ref().filter(|i| i.name == scenario)
    }

    fn geo(&self, scenario: &str, p: [f64; 3]) -> Option<crate::model::geodetic::Geodetic> {
        self.info_for(scenario).and_then(|i| i.frame).map(|f| f.to_geodetic(p))
    }

    /// The state of `scenario`, created if there is room.
    fn scenario(&mut self, scenario: &str) -> Option<&mut ScenarioState> {
        if self.only.as_deref().is_some_and(|o| o != scenario) {
            return None;
        }
        if !self.scenarios.contains_key(scenario) && self.scenarios.len() >= MAX_SCENARIOS {
            return None;
        }
        Some(self.scenarios.entry(scenario.to_string()).or_default())
    }

    /// Take one received message: update the state and return the event
    /// to send to the pages (none for a message ignored or undecodable).
    pub fn ingest(&mut self, r: &Received) -> Option<String> {
        self.counters.messages += 1;
        let event = match keys::parse(&r.key) {
            Some(Topic::Estimate { scenario }) => r.decode::<EstimateMsg>().ok().map(|m| self.estimate(&scenario, m)),
            Some(Topic::Truth { scenario }) => r.decode::<TruthMsg>().ok().map(|m| self.truth(&scenario, m)),
            Some(Topic::Cloud { scenario }) => r.decode::<CloudMsg>().ok().map(|m| self.cloud(&scenario, m)),
            Some(Topic::Sample { scenario, receiver }) => r
                .decode::<SampleMsg>()
                .ok()
                .map(|m| self.sample(&scenario, &receiver, m)),
            Some(Topic::Health { scenario }) => serde_json::from_slice::<Value>(&r.payload)
                .ok()
                .filter(Value::is_object)
                .map(|v| self.health(&scenario, v)),
            None => Some(None),
        };
        match event {
            None => {
                self.counters.undecodable += 1;
                None
            }
            Some(None) => {
                self.counters.ignored += 1;
                None
            }
            Some(Some(e)) => Some(e),
        }
    }

    fn estimate(&mut self, scenario: &str, m: EstimateMsg) -> Option<String> {
        if m.scenario != scenario {
            return None;
        }
        let ell = ellipse(&m.cov_m2);
        let geo = self.geo(scenario, m.mean_m);
        let stage = m.stage.map(|s| s.name());
        let bound_m = self.info_for(scenario).and_then(|i| i.bound_at(m.seq, stage));
        let st = self.scenario(scenario)?;
        let mut reset = false;
        if st.last_seq.is_some_and(|l| m.seq < l) {
            // a new run (a daemon restarted without its checkpoint, and
            // receivers from their first step): its errors start afresh
            st.errors.clear();
            st.restarts += 1;
            reset = true;
        }
        st.last_seq = Some(m.seq);
        let err_m = st
            .truth_by_seq
            .get(&m.seq)
            .map(|g| (m.mean_m[0] - g[0]).hypot(m.mean_m[1] - g[1]));
        let point = ErrorPoint {
            seq: m.seq,
            err_m,
            sd_m: (m.cov_m2[0][0] + m.cov_m2[1][1]).max(0.0).sqrt(),
            bound_m,
        };
        st.errors.push_back(point);
        while st.errors.len() > ERROR_POINTS {
            st.errors.pop_front();
        }
        let v = json!({
            "type": "estimate",
            "scenario": scenario,
            "estimate": m,
            "ellipse": ell,
            "geo": geo,
            "error": point,
            "restarts": st.restarts,
        });
        st.estimate = Some(v.clone());
        if reset {
            return self.scenario_event(scenario);
        }
        Some(v.to_string())
    }

    fn truth(&mut self, scenario: &str, m: TruthMsg) -> Option<String> {
        if m.scenario != scenario || !finite(&m.position_m) {
            return None;
        }
        let geo = self.geo(scenario, m.position_m);
        let st = self.scenario(scenario)?;
        st.truth_by_seq.insert(m.seq, m.position_m);
        while st.truth_by_seq.len() > TRUTH_KEPT {
            st.truth_by_seq.pop_first();
        }
        let v = json!({
            "type": "truth",
            "scenario": scenario,
            "seq": m.seq,
            "t_s": m.t_s,
            "position_m": m.position_m,
            "velocity_mps": m.velocity_mps,
            "geo": geo,
        });
        st.truth = Some(v.clone());
        Some(v.to_string())
    }

    fn cloud(&mut self, scenario: &str, m: CloudMsg) -> Option<String> {
        if m.scenario != scenario || m.positions_m.len() != m.weights.len() {
            return None;
        }
        let every = m.positions_m.len().div_ceil(CLOUD_POINTS).max(1);
        // f32 is plenty for drawing: 1 cm at 100 km
        let xy: Vec<[f32; 2]> = m
            .positions_m
            .iter()
            .step_by(every)
            .map(|p| [p[0] as f32, p[1] as f32])
            .collect();
        let w: Vec<f32> = m.weights.iter().step_by(every).map(|&w| w as f32).collect();
        let st = self.scenario(scenario)?;
        let v = json!({
            "type": "cloud",
            "scenario": scenario,
            "seq": m.seq,
            "particles_total": m.particles_total,
            "xy": xy,
            "w": w,
        });
        st.cloud = Some(v.clone());
        Some(v.to_string())
    }

    fn sample(&mut self, scenario: &str, receiver: &str, m: SampleMsg) -> Option<String> {
        if m.scenario != scenario || m.receiver != receiver || !finite(&m.position_m) {
            return None;
        }
        let st = self.scenario(scenario)?;
        if !st.tracks.contains_key(receiver) && st.tracks.len() >= MAX_RECEIVERS {
            return None;
        }
        let t = st.tracks.entry(receiver.to_string()).or_default();
        if m.seq < t.last_seq {
            t.points.clear(); // the receiver started over
        }
        t.last_seq = m.seq;
        t.points.push_back(xy(m.position_m));
        while t.points.len() > TRACK_POINTS {
            t.points.pop_front();
        }
        Some(
            json!({
                "type": "sample",
                "scenario": scenario,
                "receiver": receiver,
                "seq": m.seq,
                "position_m": xy(m.position_m),
            })
            .to_string(),
        )
    }

    fn health(&mut self, scenario: &str, h: Value) -> Option<String> {
        if h.get("scenario").and_then(Value::as_str) != Some(scenario) {
            return None;
        }
        let st = self.scenario(scenario)?;
        let uptime = h.get("uptime_s").and_then(Value::as_f64);
        if let (Some(now), Some(before)) = (uptime, st.last_uptime_s) {
            if now + 0.5 < before {
                st.restarts += 1; // a new daemon process
            }
        }
        if uptime.is_some() {
            st.last_uptime_s = uptime;
        }
        let v = json!({
            "type": "health",
            "scenario": scenario,
            "health": h,
            "restarts": st.restarts,
        });
        st.health = Some(v.clone());
        Some(v.to_string())
    }

    fn scenario_json(&self, name: &str, st: &ScenarioState) -> Value {
        json!({
            "estimate": st.estimate,
            "cloud": st.cloud,
            "truth": st.truth,
            "health": st.health,
            "restarts": st.restarts,
            "tracks": st.tracks.iter().map(|(k, t)| (k.clone(), t.points.iter().collect::<Vec<_>>())).collect::<BTreeMap<_, _>>(),
            "errors": st.errors,
            "info": self.info_for(name),
        })
    }

    /// One scenario's whole state as an event (after a reset).
    fn scenario_event(&self, name: &str) -> Option<String> {
        let st = self.scenarios.get(name)?;
        Some(json!({"type": "scenario", "scenario": name, "state": self.scenario_json(name, st)}).to_string())
    }

    /// The whole state as one event: what a page starts from.
    pub fn snapshot(&self) -> String {
        let mut scenarios: BTreeMap<&str, Value> = self
            .scenarios
            .iter()
            .map(|(k, st)| (k.as_str(), self.scenario_json(k, st)))
            .collect();
        if let Some(i) = &self.info {
            // the file's scenario shows (origin, receivers) before any data
            scenarios
                .entry(i.name.as_str())
                .or_insert_with(|| self.scenario_json(&i.name, &ScenarioState::default()));
        }
        json!({
            "type": "snapshot",
            "only": self.only,
            "page": self.page,
            "scenarios": scenarios,
            "counters": self.counters,
        })
        .to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::wire::{self, EstimateStatus, Format};
    use approx::assert_relative_eq;

    fn received<M: wire::Message>(key: String, m: &M) -> Received {
        Received {
            key,
            encoding: Format::Bincode.encoding().to_string(),
            payload: wire::encode(m, Format::Bincode).unwrap(),
        }
    }

    fn estimate(seq: u64, mean: [f64; 3]) -> EstimateMsg {
        EstimateMsg {
            version: wire::WIRE_VERSION,
            scenario: "paper".into(),
            seq,
            t_s: seq as f64,
            mean_m: mean,
            cov_m2: [[4.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]],
            ess: 10.0,
            particles: 100,
            samples_tick: 4,
            samples_total: 4 * seq,
            receivers: vec!["drone1".into()],
            status: EstimateStatus::Ok,
            resampled: false,
            log_evidence: None,
            velocity_mps: None,
            velocity_cov_m2ps2: None,
            amplitude: None,
            stage: None,
            stage_fell_back: false,
        }
    }

    fn topics() -> crate::service::keys::Topics {
        crate::service::keys::Topics::new("paper").unwrap()
    }

    #[test]
    fn the_ellipse_has_the_covariance_axes() {
        let e = ellipse(&[[4.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 9.0]]);
        assert_relative_eq!(e.a_m, 2.0, epsilon = 1e-12);
        assert_relative_eq!(e.b_m, 1.0, epsilon = 1e-12);
        assert_relative_eq!(e.angle_rad.sin().abs(), 0.0, epsilon = 1e-12);
        // 45 degrees: var along (1, 1) is 3, across is 1
        let e = ellipse(&[[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 0.0]]);
        assert_relative_eq!(e.a_m, 3f64.sqrt(), epsilon = 1e-12);
        assert_relative_eq!(e.b_m, 1.0, epsilon = 1e-12);
        assert_relative_eq!(e.angle_rad.tan(), 1.0, epsilon = 1e-9);
    }

    #[test]
    fn estimates_are_scored_against_the_truth_and_the_bound() {
        let s = Scenario::paper();
        let mut hub = Hub::new(None, Some(ScenarioInfo::new(&s)), Value::Null);
        let truth = TruthMsg {
            version: wire::WIRE_VERSION,
            scenario: "paper".into(),
            seq: 3,
            t_s: 3.0,
            position_m: [100.0, 200.0, 0.0],
            velocity_mps: [0.0; 3],
        };
        assert!(hub.ingest(&received(topics().truth(), &truth)).is_some());
        let ev = hub
            .ingest(&received(topics().estimate(), &estimate(3, [103.0, 204.0, 0.0])))
            .unwrap();
        let v: Value = serde_json::from_str(&ev).unwrap();
        assert_eq!(v["type"], "estimate");
        assert_relative_eq!(v["error"]["err_m"].as_f64().unwrap(), 5.0, epsilon = 1e-12);
        assert_relative_eq!(v["error"]["sd_m"].as_f64().unwrap(), 5f64.sqrt(), epsilon = 1e-12);
        let b = crate::eval::crlb::bound(&s).per_step[2];
        assert_relative_eq!(
            v["error"]["bound_m"].as_f64().unwrap(),
            b[0].hypot(b[1]),
            epsilon = 1e-9
        );
        assert_relative_eq!(v["ellipse"]["a_m"].as_f64().unwrap(), 2.0, epsilon = 1e-12);
        // no truth of step 4: no error, and no geodetic origin in the paper
        let v: Value = serde_json::from_str(
            &hub.ingest(&received(topics().estimate(), &estimate(4, [0.0; 3])))
                .unwrap(),
        )
        .unwrap();
        assert!(v["error"]["err_m"].is_null() && v["geo"].is_null());
    }

    #[test]
    fn state_stays_bounded_and_a_run_that_starts_over_resets_it() {
        let mut hub = Hub::new(Some("paper".into()), None, Value::Null);
        for k in 1..=(TRACK_POINTS as u64 + 50) {
            let m = SampleMsg {
                version: wire::SAMPLE_VERSION,
                scenario: "paper".into(),
                receiver: "drone1".into(),
                seq: k,
                t_s: k as f64,
                position_m: [k as f64, 0.0, 0.0],
                velocity_mps: [0.0; 3],
                center_frequency_hz: 1e8,
                lna_gain_db: 0.0,
                value: wire::Iq { re: 1.0, im: 0.0 },
                noise_sigma: None,
                position_sigma_m: None,
            };
            hub.ingest(&received(topics().sample("drone1").unwrap(), &m)).unwrap();
        }
        for k in 1..=(ERROR_POINTS as u64 + 10) {
            hub.ingest(&received(topics().estimate(), &estimate(k, [0.0; 3])))
                .unwrap();
        }
        let snap: Value = serde_json::from_str(&hub.snapshot()).unwrap();
        let p = &snap["scenarios"]["paper"];
        assert_eq!(p["tracks"]["drone1"].as_array().unwrap().len(), TRACK_POINTS);
        assert_eq!(p["tracks"]["drone1"][0][0], 51.0, "the oldest points went first");
        assert_eq!(p["errors"].as_array().unwrap().len(), ERROR_POINTS);
        // seq going back: a new run; the page gets the scenario afresh
        let ev: Value = serde_json::from_str(
            &hub.ingest(&received(topics().estimate(), &estimate(1, [0.0; 3])))
                .unwrap(),
        )
        .unwrap();
        assert_eq!(ev["type"], "scenario");
        assert_eq!(ev["state"]["errors"].as_array().unwrap().len(), 1);
        assert_eq!(ev["state"]["restarts"], 1);
        // another scenario is not followed
        let other = crate::service::keys::Topics::new("other").unwrap();
        let mut e = estimate(1, [0.0; 3]);
        e.scenario = "other".into();
        assert!(hub.ingest(&received(other.estimate(), &e)).is_none());
        assert_eq!(hub.counters().ignored, 1);
    }

    #[test]
    fn scenarios_are_capped_and_bad_payloads_counted() {
        let mut hub = Hub::new(None, None, Value::Null);
        for i in 0..(MAX_SCENARIOS + 3) {
            let name = format!("s{i}");
            let t = crate::service::keys::Topics::new(&name).unwrap();
            let mut e = estimate(1, [0.0; 3]);
            e.scenario = name;
            let got = hub.ingest(&received(t.estimate(), &e));
            assert_eq!(got.is_some(), i < MAX_SCENARIOS, "scenario {i}");
        }
        let bad = Received {
            key: topics().estimate(),
            encoding: Format::Bincode.encoding().to_string(),
            payload: vec![1, 2, 3],
        };
        assert!(hub.ingest(&bad).is_none());
        assert_eq!(hub.counters().undecodable, 1);
        // a health whose uptime goes back is a restarted daemon (a fresh
        // hub: this one is full)
        let mut hub = Hub::new(None, None, Value::Null);
        let h = |up: f64| Received {
            key: topics().health(),
            encoding: "application/json".into(),
            payload: format!(r#"{{"scenario":"paper","uptime_s":{up},"status":"ok"}}"#).into_bytes(),
        };
        hub.ingest(&h(10.0)).unwrap();
        let v: Value = serde_json::from_str(&hub.ingest(&h(1.0)).unwrap()).unwrap();
        assert_eq!(v["restarts"], 1);
    }
}
