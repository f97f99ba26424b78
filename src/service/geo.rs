//! An estimate put on the Earth: the latitude, longitude and height of its
//! mean, and its covariance in the east-north-up frame tangent at that
//! point, which is what Cursor-on-Target (`ce`, `le`) and Foxglove's
//! `LocationFix` (`position_covariance`) mean by the position's error.
//!
//! The filter's covariance is in the scenario's frame, tangent at the
//! geodetic origin ([`crate::model::geodetic`]). At the estimate the local
//! vertical is tilted from the origin's by the arc between them (0.09° at
//! 10 km, 0.9° at 100 km), so its "up" variance takes a little of the
//! horizontal one. Both frames are rigid rotations of Earth-centred
//! coordinates, so the map between them is exactly a rotation `J` (plus a
//! shift), and the covariance at the estimate is `J C J^T`. `J` is read off
//! the frame's own conversions: the images of three orthogonal steps of
//! [`STEP_M`] from the mean.

use crate::model::geodetic::{Geodetic, LocalFrame};

/// Length of the steps that read the rotation off the conversions, m: long
/// enough that the conversions' round-off (a nanometre) is 1e-12 of it,
/// short enough to stay near the surface.
pub const STEP_M: f64 = 1000.0;

/// A position with its covariance, on the Earth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OnEarth {
    /// Latitude, longitude (degrees, WGS 84) and height above the
    /// ellipsoid (m) of the mean.
    pub position: Geodetic,
    /// The covariance in the east-north-up frame tangent at `position`,
    /// m^2, row-major.
    pub cov_enu_m2: [[f64; 3]; 3],
    /// The rotation from the scenario's frame to the one at `position`
    /// (rows: east, north, up at `position`), for velocities.
    pub rotation: [[f64; 3]; 3],
}

impl OnEarth {
    /// `mean_m` and `cov_m2` of the scenario's frame `frame`, on the Earth.
    pub fn new(frame: &LocalFrame, mean_m: [f64; 3], cov_m2: &[[f64; 3]; 3]) -> Self {
        let position = frame.to_geodetic(mean_m);
        let here = LocalFrame::new(position);
        let mut rotation = [[0.0; 3]; 3];
        for j in 0..3 {
            let mut p = mean_m;
            p[j] += STEP_M;
            let image = here.to_enu(frame.to_geodetic(p));
            for (i, row) in rotation.iter_mut().enumerate() {
                row[j] = image[i] / STEP_M;
            }
        }
        let cov_enu_m2 = congruence(&rotation, cov_m2);
        Self {
            position,
            cov_enu_m2,
            rotation,
        }
    }

    /// A vector of the scenario's frame (a velocity) in the frame at the
    /// position.
    pub fn rotate(&self, v: [f64; 3]) -> [f64; 3] {
        self.rotation.map(|row| row[0] * v[0] + row[1] * v[1] + row[2] * v[2])
    }
}

/// `J C J^T`.
fn congruence(j: &[[f64; 3]; 3], c: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let jm = nalgebra::Matrix3::from_fn(|r, k| j[r][k]);
    let cm = nalgebra::Matrix3::from_fn(|r, k| c[r][k]);
    let out = jm * cm * jm.transpose();
    std::array::from_fn(|r| std::array::from_fn(|k| out[(r, k)]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> LocalFrame {
        LocalFrame::new(Geodetic {
            lat_deg: 48.137,
            lon_deg: 11.575,
            alt_m: 500.0,
        })
    }

    #[test]
    fn at_the_origin_nothing_turns() {
        let cov = [[400.0, 30.0, 1.0], [30.0, 900.0, -2.0], [1.0, -2.0, 25.0]];
        let p = OnEarth::new(&frame(), [0.0; 3], &cov);
        for i in 0..3 {
            for k in 0..3 {
                assert!((p.cov_enu_m2[i][k] - cov[i][k]).abs() < 1e-9, "{:?}", p.cov_enu_m2);
                let id = if i == k { 1.0 } else { 0.0 };
                assert!((p.rotation[i][k] - id).abs() < 1e-11, "{:?}", p.rotation);
            }
        }
        assert!((p.position.lat_deg - 48.137).abs() < 1e-12);
        assert!((p.position.alt_m - 500.0).abs() < 1e-6);
    }

    #[test]
    fn far_east_the_vertical_tilts_by_the_arc() {
        // 100 km east: the local up leans east by the arc d / R_N (R_N the
        // prime-vertical radius of curvature, 6 389 km here) = 0.897 deg,
        // so a purely east variance shows in "up" by sin^2 of it
        let d = 100_000.0;
        let cov = [[1.0e6, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let p = OnEarth::new(&frame(), [d, 0.0, 0.0], &cov);
        let lat = 48.137f64.to_radians();
        let e2 = crate::model::geodetic::WGS84_F * (2.0 - crate::model::geodetic::WGS84_F);
        let rn = crate::model::geodetic::WGS84_A_M / (1.0 - e2 * lat.sin().powi(2)).sqrt();
        // the arc about the Earth's axis, seen in the tangent plane
        let tilt = d / rn;
        let up = p.cov_enu_m2[2][2];
        let want = 1.0e6 * tilt.sin().powi(2) + 1.0;
        assert!((up - want).abs() / want < 2e-3, "up variance {up}, want {want}");
        // a rotation: the trace is kept, and J is orthonormal
        let tr: f64 = (0..3).map(|i| p.cov_enu_m2[i][i]).sum();
        assert!((tr - (1.0e6 + 2.0)).abs() < 1e-3, "{tr}");
        for a in 0..3 {
            for b in 0..3 {
                let dot: f64 = (0..3).map(|k| p.rotation[a][k] * p.rotation[b][k]).sum();
                let id = if a == b { 1.0 } else { 0.0 };
                assert!((dot - id).abs() < 1e-9, "J J^T [{a}][{b}] = {dot}");
            }
        }
    }
}
