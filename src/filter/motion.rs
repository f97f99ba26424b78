//! The prediction step: a motion model moves the particle columns from t
//! to t + dt (Eq. 6). The filter is generic over [`MotionModel`];
//! [`Motion`] is the scenario's.

use rand::{Rng, RngCore};
use rand_distr::{Distribution, StandardNormal};

use crate::filter::particles::StateChunk;
use crate::model::motion::Motion;

/// A motion model moves every particle from t to t + dt. The filter is
/// generic over it.
pub trait MotionModel: Sync {
    /// Whether particles carry a velocity.
    fn has_velocity(&self) -> bool;
    /// Whether the state does not change with time (old data stays exact).
    fn is_static(&self) -> bool;
    /// Propagate every particle of a chunk by `dt_s` (> 0).
    fn predict<R: Rng + RngCore + ?Sized>(&self, p: StateChunk<'_>, dt_s: f64, rng: &mut R);
    /// Whether [`MotionModel::predict`] adds random noise on position axis
    /// `axis` (0..3), or on its velocity: the only way it makes particles
    /// that agreed on that axis differ.
    fn adds_noise(&self, axis: usize) -> bool;
    /// The same motion without its process noise (deterministic).
    fn quiet(&self) -> Self
    where
        Self: Sized;
}

impl MotionModel for Motion {
    fn has_velocity(&self) -> bool {
        matches!(self, Motion::ConstantVelocity { .. })
    }

    fn is_static(&self) -> bool {
        matches!(self, Motion::Static)
    }

    fn quiet(&self) -> Self {
        match *self {
            Motion::Static => Motion::Static,
            Motion::RandomWalk { .. } => Motion::RandomWalk { sigma_m: [0.0; 3] },
            Motion::ConstantVelocity { .. } => Motion::ConstantVelocity { q_mps2: [0.0; 3] },
        }
    }

    fn adds_noise(&self, axis: usize) -> bool {
        match *self {
            Motion::Static => false,
            Motion::RandomWalk { sigma_m } => sigma_m[axis] > 0.0,
            Motion::ConstantVelocity { q_mps2 } => q_mps2[axis] > 0.0,
        }
    }

    fn predict<R: Rng + RngCore + ?Sized>(&self, p: StateChunk<'_>, dt_s: f64, rng: &mut R) {
        let StateChunk { pos, vel } = p;
        match *self {
            Motion::Static => {}
            Motion::RandomWalk { sigma_m } => {
                // one chunk's column per call (fill_normals seeds its
                // streams per call)
                let mut buf = [0.0f64; crate::filter::CHUNK];
                for (col, &s) in pos.into_iter().zip(&sigma_m) {
                    if s > 0.0 {
                        for block in col.chunks_mut(buf.len()) {
                            let noise = &mut buf[..block.len()];
                            crate::filter::kernel::fill_normals(rng, noise);
                            block.iter_mut().zip(noise.iter()).for_each(|(x, n)| *x += s * n);
                        }
                    }
                }
            }
            Motion::ConstantVelocity { q_mps2 } => {
                let Some(vel) = vel else {
                    return; // no velocity columns: nothing moves
                };
                for (a, (pc, vc)) in pos.into_iter().zip(vel).enumerate() {
                    let q = q_mps2[a];
                    // Q = q^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]]; Cholesky factor L.
                    let l11 = q * (dt_s.powi(3) / 3.0).sqrt();
                    let l21 = if q > 0.0 { q * q * dt_s.powi(2) / 2.0 / l11 } else { 0.0 };
                    let l22 = (q * q * dt_s - l21 * l21).max(0.0).sqrt();
                    for (x, v) in pc.iter_mut().zip(vc.iter_mut()) {
                        *x += *v * dt_s;
                        if q > 0.0 {
                            let n1: f64 = StandardNormal.sample(rng);
                            let n2: f64 = StandardNormal.sample(rng);
                            *x += l11 * n1;
                            *v += l21 * n1 + l22 * n2;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::particles::Particles;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn ncv_noise_has_the_model_covariance() {
        let n = 200_000;
        let mut p = Particles {
            pos: [vec![0.0; n], vec![0.0; n], vec![0.0; n]],
            vel: Some([vec![1.0; n], vec![0.0; n], vec![0.0; n]]),
            log_amp: None,
            logw: vec![0.0; n],
        };
        let m = Motion::ConstantVelocity {
            q_mps2: [2.0, 0.0, 0.0],
        };
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        for chunk in p.state_chunks(1 << 30) {
            m.predict(chunk, 3.0, &mut rng);
        }
        let x = &p.pos[0];
        let v = &p.vel.as_ref().unwrap()[0];
        let mx = x.iter().sum::<f64>() / n as f64;
        let mv = v.iter().sum::<f64>() / n as f64;
        let vxx = x.iter().map(|a| (a - mx).powi(2)).sum::<f64>() / n as f64;
        let vvv = v.iter().map(|a| (a - mv).powi(2)).sum::<f64>() / n as f64;
        let cxv = x.iter().zip(v).map(|(a, b)| (a - mx) * (b - mv)).sum::<f64>() / n as f64;
        approx::assert_relative_eq!(mx, 3.0, epsilon = 0.05);
        approx::assert_relative_eq!(vxx, 4.0 * 27.0 / 3.0, max_relative = 0.02);
        approx::assert_relative_eq!(vvv, 4.0 * 3.0, max_relative = 0.02);
        approx::assert_relative_eq!(cxv, 4.0 * 9.0 / 2.0, max_relative = 0.02);
        assert!(p.pos[1].iter().all(|&y| y == 0.0));
    }
}
