//! The vectorised Eq. 8 pass: `out[i] += log p(d | particle i)` over a
//! struct-of-arrays cloud, for the closed forms a measurement model
//! declares ([`KernelForm`]), and the per-particle reference otherwise.
//! Tests check it against the scalar `log_likelihood_one` to 1e-9.

use multiversion::multiversion;
use multiversion::target::target_cfg_f;

use super::{fast_ln, fast_sin_cos_turns, mad, LN_2PI};
use crate::model::measurement::{KernelForm, MeasurementModel, PreparedSample};

/// `out[i] += log p(obs | x_i)` over a slice of particles: the vectorised
/// kernel when the model has one for this sample and the amplitude is
/// known, the model's per-particle reference otherwise.
pub fn add_log_likelihood<M: MeasurementModel>(
    model: &M,
    s: &M::Prepared,
    x: &[f64],
    y: &[f64],
    z: &[f64],
    log_amp: Option<&[f64]>,
    out: &mut [f64],
) {
    match (log_amp, model.kernel_form(s)) {
        (None, Some(KernelForm::Amplitude { s, scale, rel_sd })) => add_amplitude(s, scale, rel_sd, x, y, z, out),
        (None, Some(KernelForm::Complex { s, scale, sigma })) => add_complex(s, scale, sigma, x, y, z, out),
        _ => model.add_log_likelihood(s, x, y, z, log_amp, out),
    }
}

/// `out[i] += log p(d | particle i)` for the amplitude likelihood with a
/// known emitter strength `scale` = k |s| (see `measurement.rs`):
/// log p = -(|d| - a)^2 / (2 (r a)^2) - ln(r a) - ln(2 pi)/2, a = scale / dist.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn add_amplitude(s: &PreparedSample, scale: f64, r: f64, x: &[f64], y: &[f64], z: &[f64], out: &mut [f64]) {
    const FMA: bool = target_cfg_f!(target_feature = "fma");
    let n = out.len();
    let (x, y, z) = (&x[..n], &y[..n], &z[..n]);
    let m_over_scale = s.modulus / scale;
    let inv_r = 1.0 / r;
    let c0 = -(r * scale).ln() - 0.5 * LN_2PI;
    for i in 0..n {
        let dx = x[i] - s.p[0];
        let dy = y[i] - s.p[1];
        let dz = z[i] - s.p[2];
        let d2 = mad::<FMA>(dx, dx, mad::<FMA>(dy, dy, dz * dz));
        let d = d2.sqrt();
        // (|d| - a) / (r a) = (|d| dist / scale - 1) / r
        let zz = mad::<FMA>(m_over_scale, d, -1.0) * inv_r;
        out[i] += mad::<FMA>(-0.5 * zz, zz, mad::<FMA>(0.5, fast_ln::<FMA>(d2), c0));
    }
}

/// `out[i] += log p(d | particle i)` for Eq. 8 (the complex likelihood) with
/// a known emitter strength `scale` = k |s|.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn add_complex(s: &PreparedSample, scale: f64, r: f64, x: &[f64], y: &[f64], z: &[f64], out: &mut [f64]) {
    const FMA: bool = target_cfg_f!(target_feature = "fma");
    let n = out.len();
    let (x, y, z) = (&x[..n], &y[..n], &z[..n]);
    let inv_scale = 1.0 / scale;
    let inv_2r2 = 1.0 / (2.0 * r * r);
    let m2 = s.re * s.re + s.im * s.im;
    let c0 = -LN_2PI - 2.0 * (r * scale).ln();
    let speed = if s.has_speed { 1.0 } else { 0.0 };
    let (vx, vy, vz) = (s.v[0] * speed, s.v[1] * speed, s.v[2] * speed);
    let k = s.f_over_c;
    for i in 0..n {
        let dx = x[i] - s.p[0];
        let dy = y[i] - s.p[1];
        let dz = z[i] - s.p[2];
        let d2 = mad::<FMA>(dx, dx, mad::<FMA>(dy, dy, dz * dz));
        let d = d2.sqrt();
        let inv_d = 1.0 / d;
        // delay in turns, reduced mod 1 with an exact two-product
        let p = k * d;
        let e = k.mul_add(d, -p);
        let delay = (p - p.floor()) + e;
        let vcos = -mad::<FMA>(dx, vx, mad::<FMA>(dy, vy, dz * vz)) * inv_d;
        let turns = mad::<FMA>(vcos, s.doppler_factor, s.const_turns - delay);
        let t = turns - turns.round_ties_even();
        let (sin, cos) = fast_sin_cos_turns::<FMA>(t);
        // |d - a e^{j phi}|^2 / (2 r^2 a^2) with 1/a = dist / scale
        let inv_a = d * inv_scale;
        let proj = mad::<FMA>(s.re, cos, s.im * sin);
        let q = mad::<FMA>(m2 * inv_a - 2.0 * proj, inv_a, 1.0) * inv_2r2;
        out[i] += (c0 - q) + fast_ln::<FMA>(d2);
    }
}
