//! An estimate as Foxglove's `foxglove.LocationFix`, the message its Map
//! panel draws (a point with its covariance), for the recordings'
//! `.../estimate/location_fix` channels (docs/RECORDING.md).
//!
//! The schema is the published JSON Schema of `foxglove.LocationFix`
//! (foxglove-sdk's `schemas/jsonschema/LocationFix.json`, as the npm
//! package `@foxglove/schemas` 2.1.0 ships it; MIT licence), embedded
//! as it is ([`LOCATION_FIX_SCHEMA`]), so that Foxglove and any JSON
//! Schema validator check the messages against Foxglove's own text.
//!
//! - `latitude`, `longitude`, `altitude`: the estimate's mean on WGS 84,
//!   altitude above the ellipsoid (m);
//! - `position_covariance`: the full 3x3 covariance, row-major, m^2, in the
//!   east-north-up frame tangent at that point ([`crate::service::geo`]),
//!   `position_covariance_type` 3 (`KNOWN`);
//! - `timestamp`: the log time of the estimate in the recording (arrival
//!   time since the Unix epoch for `emloc record`, simulated time for
//!   `emloc twin --record`); `frame_id`: the scenario's name;
//! - `velocity` (east, north, up m/s at the point) when the filter
//!   estimates one; `metadata`: seq, t_s, status, ess, receivers.

use serde::{Deserialize, Serialize};

use crate::model::geodetic::LocalFrame;
use crate::service::geo::OnEarth;
use crate::service::wire::EstimateMsg;

/// The schema's name, as Foxglove knows it.
pub const LOCATION_FIX_SCHEMA_NAME: &str = "foxglove.LocationFix";
/// The published JSON Schema of `foxglove.LocationFix` (see the module docs).
pub const LOCATION_FIX_SCHEMA: &str = include_str!("../../tests/data/foxglove.LocationFix.json");
/// `position_covariance_type` `KNOWN`: the full covariance is given.
pub const COVARIANCE_KNOWN: u8 = 3;

/// `foxglove.Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: u64,
    pub nsec: u32,
}

impl Time {
    /// Nanoseconds as seconds and nanoseconds.
    pub fn from_ns(ns: u64) -> Self {
        Self {
            sec: ns / 1_000_000_000,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

/// `foxglove.Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `foxglove.KeyValuePair`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyValuePair {
    pub key: String,
    pub value: String,
}

/// `foxglove.LocationFix` (the fields emloc fills; `heading` and `color`
/// are left out).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocationFix {
    pub timestamp: Time,
    pub frame_id: String,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    /// East, north, up; row-major; m^2.
    pub position_covariance: [f64; 9],
    pub position_covariance_type: u8,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub velocity: Option<Vector3>,
    pub metadata: Vec<KeyValuePair>,
}

impl LocationFix {
    /// The fix of estimate `e` of a scenario whose frame is `frame`, at
    /// log time `time_ns`; `None` when a number is not finite (JSON has no
    /// NaN, and a degenerate estimate is not a fix).
    pub fn from_estimate(e: &EstimateMsg, frame: &LocalFrame, time_ns: u64) -> Option<Self> {
        let finite = e.mean_m.iter().chain(e.cov_m2.as_flattened()).all(|v| v.is_finite());
        if !finite {
            return None;
        }
        let at = OnEarth::new(frame, e.mean_m, &e.cov_m2);
        let velocity = e.velocity_mps.filter(|v| v.iter().all(|c| c.is_finite())).map(|v| {
            let [x, y, z] = at.rotate(v);
            Vector3 { x, y, z }
        });
        let kv = |key: &str, value: String| KeyValuePair {
            key: key.to_string(),
            value,
        };
        Some(Self {
            timestamp: Time::from_ns(time_ns),
            frame_id: e.scenario.clone(),
            latitude: at.position.lat_deg,
            longitude: at.position.lon_deg,
            altitude: at.position.alt_m,
            position_covariance: std::array::from_fn(|i| at.cov_enu_m2[i / 3][i % 3]),
            position_covariance_type: COVARIANCE_KNOWN,
            velocity,
            metadata: vec![
                kv("seq", e.seq.to_string()),
                kv("t_s", e.t_s.to_string()),
                kv("status", e.status.as_str().to_string()),
                kv("ess", e.ess.to_string()),
                kv("receivers", e.receivers.join(",")),
            ],
        })
    }
}
