//! The scenario's local frame on the Earth: x east, y north, z up (ENU),
//! in metres, about a geodetic origin on the WGS 84 ellipsoid
//! (`origin_lat_deg`, `origin_lon_deg`, `origin_alt_m` in the scenario).
//!
//! The conversion is the exact one, through Earth-centred Earth-fixed
//! (ECEF) coordinates, not a flat-Earth approximation:
//!
//! - geodetic (lat, lon, h) to ECEF: x = (N + h) cos lat cos lon,
//!   y = (N + h) cos lat sin lon, z = (N (1 - e^2) + h) sin lat, with the
//!   prime-vertical radius N = a / sqrt(1 - e^2 sin^2 lat);
//! - ECEF to ENU: the difference to the origin's ECEF point, rotated by
//!   the origin's latitude and longitude (east, north, up rows);
//! - back: ENU to ECEF by the transposed rotation, then ECEF to geodetic
//!   by Bowring's iteration for the latitude (converged to well under a
//!   millimetre within a few steps for any point near the surface).
//!
//! A point 10 km from the origin is 7.8 m below the origin's tangent plane
//! (d^2 / 2R): the frame is a plane tangent at the origin, so `z` is the
//! height above that plane, not above the ellipsoid.

use serde::{Deserialize, Serialize};

/// WGS 84 semi-major axis, m.
pub const WGS84_A_M: f64 = 6_378_137.0;
/// WGS 84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;

/// A geodetic position on WGS 84: latitude and longitude in degrees,
/// height above the ellipsoid in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
}

/// The east-north-up frame tangent at an origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFrame {
    origin: Geodetic,
    origin_ecef: [f64; 3],
    /// Rows: east, north and up unit vectors in ECEF.
    rot: [[f64; 3]; 3],
}

fn e2() -> f64 {
    WGS84_F * (2.0 - WGS84_F)
}

fn to_ecef(g: Geodetic) -> [f64; 3] {
    let (lat, lon) = (g.lat_deg.to_radians(), g.lon_deg.to_radians());
    let (sl, cl) = lat.sin_cos();
    let (so, co) = lon.sin_cos();
    let n = WGS84_A_M / (1.0 - e2() * sl * sl).sqrt();
    [
        (n + g.alt_m) * cl * co,
        (n + g.alt_m) * cl * so,
        (n * (1.0 - e2()) + g.alt_m) * sl,
    ]
}

fn from_ecef(p: [f64; 3]) -> Geodetic {
    let [x, y, z] = p;
    let lon = y.atan2(x);
    let r = x.hypot(y);
    let e2 = e2();
    // Bowring's iteration on the latitude; five steps reach the f64 floor
    // for points within a few hundred km of the surface
    let mut lat = z.atan2(r * (1.0 - e2));
    let mut h = 0.0;
    for _ in 0..5 {
        let sl = lat.sin();
        let n = WGS84_A_M / (1.0 - e2 * sl * sl).sqrt();
        h = if lat.cos().abs() > 1e-9 {
            r / lat.cos() - n
        } else {
            z.abs() - n * (1.0 - e2)
        };
        lat = z.atan2(r * (1.0 - e2 * n / (n + h)));
    }
    Geodetic {
        lat_deg: lat.to_degrees(),
        lon_deg: lon.to_degrees(),
        alt_m: h,
    }
}

impl LocalFrame {
    /// The frame tangent at `origin`. The caller checks the origin's range
    /// (the scenario does: latitude within [-90, 90], longitude within
    /// [-180, 180]).
    pub fn new(origin: Geodetic) -> Self {
        let (lat, lon) = (origin.lat_deg.to_radians(), origin.lon_deg.to_radians());
        let (sl, cl) = lat.sin_cos();
        let (so, co) = lon.sin_cos();
        Self {
            origin,
            origin_ecef: to_ecef(origin),
            rot: [[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]],
        }
    }

    /// The origin (the point x = y = z = 0).
    pub fn origin(&self) -> Geodetic {
        self.origin
    }

    /// A local position (x east, y north, z up; m) as latitude, longitude
    /// and height.
    pub fn to_geodetic(&self, enu_m: [f64; 3]) -> Geodetic {
        let r = &self.rot;
        let mut p = self.origin_ecef;
        for (i, pi) in p.iter_mut().enumerate() {
            *pi += r[0][i] * enu_m[0] + r[1][i] * enu_m[1] + r[2][i] * enu_m[2];
        }
        from_ecef(p)
    }

    /// A geodetic position in the local frame (m).
    pub fn to_enu(&self, g: Geodetic) -> [f64; 3] {
        let p = to_ecef(g);
        let d = [
            p[0] - self.origin_ecef[0],
            p[1] - self.origin_ecef[1],
            p[2] - self.origin_ecef[2],
        ];
        self.rot.map(|row| row[0] * d[0] + row[1] * d[1] + row[2] * d[2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(lat: f64, lon: f64) -> LocalFrame {
        LocalFrame::new(Geodetic {
            lat_deg: lat,
            lon_deg: lon,
            alt_m: 0.0,
        })
    }

    #[test]
    fn the_origin_maps_to_zero_and_back() {
        let f = frame(48.137, 11.575);
        let z = f.to_enu(f.origin());
        assert!(z.iter().all(|v| v.abs() < 1e-6), "{z:?}");
        let g = f.to_geodetic([0.0; 3]);
        assert!((g.lat_deg - 48.137).abs() < 1e-12 && (g.lon_deg - 11.575).abs() < 1e-12);
        assert!(g.alt_m.abs() < 1e-6, "{g:?}");
    }

    #[test]
    fn east_and_north_move_longitude_and_latitude_by_the_right_arc() {
        // on the equator one degree of longitude is a pi / 180 = 111 319.49 m,
        // and one degree of latitude is the meridian radius of curvature
        // a (1 - e^2) times pi / 180 = 110 574.28 m
        let f = frame(0.0, 0.0);
        let g = f.to_geodetic([1000.0, 0.0, 0.0]);
        assert!((g.lon_deg - 1000.0 / 111_319.490_8).abs() < 1e-8, "{g:?}");
        assert!(g.lat_deg.abs() < 1e-12);
        let g = f.to_geodetic([0.0, 1000.0, 0.0]);
        assert!((g.lat_deg - 1000.0 / 110_574.275_8).abs() < 1e-9, "{g:?}");
        assert!(g.lon_deg.abs() < 1e-12);
        // the tangent plane drops below the ellipsoid by d^2 / 2R
        assert!(
            (g.alt_m - 1000.0_f64.powi(2) / (2.0 * 6_335_439.3)).abs() < 1e-3,
            "{g:?}"
        );
    }

    #[test]
    fn round_trips_to_a_micrometre_anywhere() {
        for (lat, lon) in [(0.0, 0.0), (48.1, 11.6), (-33.9, 151.2), (89.9, -170.0), (-89.99, 45.0)] {
            let f = frame(lat, lon);
            for p in [[5000.0, -3000.0, 120.0], [-20_000.0, 40_000.0, 0.0], [0.0, 0.0, 1000.0]] {
                let q = f.to_enu(f.to_geodetic(p));
                for i in 0..3 {
                    assert!((q[i] - p[i]).abs() < 1e-6, "{lat} {lon}: {p:?} -> {q:?}");
                }
            }
        }
    }
}
