//! The filter's hot loops, generic part: vectorisable `ln`, `exp`,
//! `sin_cos`, normal draws and the reductions over the weights and the
//! particle columns. The Eq. 8 likelihood pass over the particle cloud is
//! [`likelihood`], built on these.
//!
//! The loops are plain, branch-free `f64` code that LLVM vectorises; the
//! `multiversion` crate compiles each for AVX2+FMA and SSE4.1 as well as the
//! x86-64 baseline and picks one at run time, so the binary runs on any
//! x86-64 and uses the vector units it finds. libm's `ln`, `exp` and
//! `sin_cos` are calls that stop vectorisation, so this module has its own
//! polynomial versions, accurate to ~1e-14 (tests below check them against
//! libm to 1e-12 and the whole pass against the scalar reference
//! `log_likelihood_one` of [`crate::model::measurement::EmitterModel`] to 1e-9).
//! No crate offers vectorisable `f64` `sin_cos`/`ln`/`exp` of this accuracy on
//! stable Rust; these are 60 lines of textbook range reduction.
//!
//! The AVX2+FMA clones evaluate the polynomials with fused multiply-adds
//! ([`mad`]), the others with a multiply and an add, so results are
//! reproducible bit for bit on machines of one kernel class (the class is
//! printed by `emloc bench`) and for any thread count, and agree across
//! classes to the polynomials' accuracy.

use multiversion::multiversion;
use multiversion::target::target_cfg_f;

pub mod likelihood;

const LN2: f64 = std::f64::consts::LN_2;
pub(crate) const LN_2PI: f64 = 1.837_877_066_409_345_3;
const TAU: f64 = std::f64::consts::TAU;

/// ln(x) for positive, normal x. Exponent from the bits (as a float, by the
/// 2^52 magic-number trick, which vectorises), mantissa reduced to
/// [sqrt(1/2), sqrt(2)), then 2 atanh(s) as an odd series in s = (m-1)/(m+1),
/// |s| < 0.1716, to s^13: truncation error < 2e-12.
#[inline(always)]
pub fn fast_ln<const FMA: bool>(x: f64) -> f64 {
    let (e, m) = ln_parts(x);
    ln_finish::<FMA>(e, (m - 1.0) / (m + 1.0))
}

/// The range reduction of [`fast_ln`]: x = 2^e m with m in
/// [sqrt(1/2), sqrt(2)), e as a float (the 2^52 magic-number trick).
#[inline(always)]
fn ln_parts(x: f64) -> (f64, f64) {
    let bits = x.to_bits();
    let exp_bits = (bits >> 52) & 0x7ff;
    let e = f64::from_bits(exp_bits | 0x4330_0000_0000_0000) - (4_503_599_627_370_496.0 + 1023.0);
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    let big = m > std::f64::consts::SQRT_2;
    let m = if big { m * 0.5 } else { m };
    let e = if big { e + 1.0 } else { e };
    (e, m)
}

/// ln x = e ln 2 + 2 atanh(s) from [`ln_parts`] and s = (m - 1) / (m + 1).
#[inline(always)]
fn ln_finish<const FMA: bool>(e: f64, s: f64) -> f64 {
    let s2 = s * s;
    let p = horner::<FMA>(
        s2,
        &[
            1.0 / 17.0,
            1.0 / 15.0,
            1.0 / 13.0,
            1.0 / 11.0,
            1.0 / 9.0,
            1.0 / 7.0,
            1.0 / 5.0,
            1.0 / 3.0,
            1.0,
        ],
    );
    mad::<FMA>(e, LN2, 2.0 * s * p)
}

/// a b + c: fused (one rounding) when `FMA`, for the kernels compiled for
/// FMA hardware; two roundings otherwise (a fused multiply-add without the
/// instruction is a slow libm call). The two give results that differ in
/// the last bits, so a run is reproducible on machines of one kernel class
/// (`emloc bench` prints the class it uses).
#[inline(always)]
pub fn mad<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// The polynomial with coefficients `c` (highest degree first) at x, by
/// Horner's rule with [`mad`].
#[inline(always)]
fn horner<const FMA: bool>(x: f64, c: &[f64]) -> f64 {
    let mut p = c[0];
    for &k in &c[1..] {
        p = mad::<FMA>(p, x, k);
    }
    p
}

/// exp(x) for x in about [-708, 709]; below that it returns 0 (the weights
/// of hopeless particles), never NaN for finite or -inf input. Cody-Waite
/// reduction x = k ln2 + r, |r| <= ln2/2, Taylor to r^11 (error < 1e-14
/// relative), 2^k built in the exponent bits.
#[inline(always)]
pub fn fast_exp<const FMA: bool>(x: f64) -> f64 {
    // max/min, not clamp: NaN maps to -708 (weight 0) instead of NaN
    #[allow(clippy::manual_clamp)]
    let x = x.max(-708.0).min(709.0);
    let k = (x * std::f64::consts::LOG2_E).round_ties_even();
    let r = (x - k * 0.693_147_180_369_123_8) - k * 1.908_214_929_270_587_7e-10;
    let p = horner::<FMA>(
        r,
        &[
            1.0 / 39_916_800.0,
            1.0 / 3_628_800.0,
            1.0 / 362_880.0,
            1.0 / 40_320.0,
            1.0 / 5_040.0,
            1.0 / 720.0,
            1.0 / 120.0,
            1.0 / 24.0,
            1.0 / 6.0,
            0.5,
            1.0,
            1.0,
        ],
    );
    // 2^k: k + 1023 into the exponent field (k + 2^52 + 1023 as a float has
    // the integer in its low mantissa bits)
    let kb = (k + (4_503_599_627_370_496.0 + 1023.0)).to_bits() << 52;
    let y = p * f64::from_bits(kb);
    if x <= -708.0 {
        0.0
    } else {
        y
    }
}

/// (sin, cos) of 2 pi t for |t| <= 1/2 (turns). Quadrant q = round(4t),
/// remainder x = 2 pi (t - q/4) in [-pi/4, pi/4], Taylor to x^13 / x^14
/// (error < 3e-14), then a branch-free quadrant swap.
#[inline(always)]
pub fn fast_sin_cos_turns<const FMA: bool>(t: f64) -> (f64, f64) {
    let q = (4.0 * t).round_ties_even();
    let x = TAU * (t - 0.25 * q);
    let x2 = x * x;
    let s = x * horner::<FMA>(
        x2,
        &[
            -1.0 / 1_307_674_368_000.0,
            1.0 / 6_227_020_800.0,
            -1.0 / 39_916_800.0,
            1.0 / 362_880.0,
            -1.0 / 5040.0,
            1.0 / 120.0,
            -1.0 / 6.0,
            1.0,
        ],
    );
    let c = horner::<FMA>(
        x2,
        &[
            1.0 / 20_922_789_888_000.0,
            -1.0 / 87_178_291_200.0,
            1.0 / 479_001_600.0,
            -1.0 / 3_628_800.0,
            1.0 / 40_320.0,
            -1.0 / 720.0,
            1.0 / 24.0,
            -0.5,
            1.0,
        ],
    );
    // quadrant k = q mod 4 in {0, 1, 2, 3}
    let k = q - 4.0 * (0.25 * q).floor();
    let swap = k == 1.0 || k == 3.0;
    let (sv, cv) = if swap { (c, s) } else { (s, c) };
    let sv = if k >= 2.0 { -sv } else { sv };
    let cv = if k == 1.0 || k == 2.0 { -cv } else { cv };
    (sv, cv)
}

/// Standard normal draws by Box-Muller: uniforms from [`NORMAL_LANES`]
/// xoshiro256++ streams seeded from `rng` (one set per call, stepped side
/// by side so the integer work vectorises), then the transform over each
/// block with [`fast_ln`] and [`fast_sin_cos_turns`] (vectorised). Two
/// normals per pair of uniforms. Deterministic for a given `rng` state and
/// `out` length; call it on long slices (a chunk's column), since each call
/// draws `4 x NORMAL_LANES` words from `rng` for the seeds.
pub fn fill_normals<R: rand::RngCore + ?Sized>(rng: &mut R, out: &mut [f64]) {
    let mut state = [[0u64; NORMAL_LANES]; 4];
    for word in state.iter_mut() {
        for lane in word.iter_mut() {
            *lane = rng.next_u64();
        }
    }
    for l in 0..NORMAL_LANES {
        // xoshiro's only bad state is all zeros
        if state.iter().all(|w| w[l] == 0) {
            state[0][l] = 1;
        }
    }
    let mut u1 = [0.0f64; NORMAL_BLOCK / 2];
    let mut u2 = [0.0f64; NORMAL_BLOCK / 2];
    for block in out.chunks_mut(NORMAL_BLOCK) {
        let pairs = block.len().div_ceil(2);
        uniform_pairs(&mut state, &mut u1, &mut u2);
        box_muller(&u1[..pairs], &u2[..pairs], block);
    }
}

/// ln u for uniforms u in (0, 1] (53-bit, never 0) drawn from `rng`, with
/// [`fast_ln`]: the accept step of a Metropolis sweep without libm.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn fill_log_uniforms<R: rand::RngCore + ?Sized>(rng: &mut R, out: &mut [f64]) {
    const FMA: bool = target_cfg_f!(target_feature = "fma");
    for v in out.iter_mut() {
        *v = ((rng.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64);
    }
    for v in out.iter_mut() {
        *v = fast_ln::<FMA>(*v);
    }
}

/// `out_i += c + g.d_i + 1/2 d_i' H d_i` with d_i = (x_i, y_i, z_i, a_i) -
/// theta0 over columns (a: the log-amplitude column, or none: then the
/// fourth coordinate is left out, as `g[3]` and `H[3]` are zero for a known
/// amplitude): a Taylor summary evaluated over a block of particles in one
/// vectorised pass.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
#[allow(clippy::too_many_arguments)]
pub fn add_quadratic(
    theta0: &[f64; 4],
    c: f64,
    g: &[f64; 4],
    h: &[[f64; 4]; 4],
    x: &[f64],
    y: &[f64],
    z: &[f64],
    a: Option<&[f64]>,
    out: &mut [f64],
) {
    let n = out.len();
    let (x, y, z) = (&x[..n], &y[..n], &z[..n]);
    let hh = |i: usize, j: usize| if i == j { 0.5 * h[i][i] } else { h[i][j] };
    let (h00, h11, h22, h01, h02, h12) = (hh(0, 0), hh(1, 1), hh(2, 2), hh(0, 1), hh(0, 2), hh(1, 2));
    match a {
        None => {
            for i in 0..n {
                let (d0, d1, d2) = (x[i] - theta0[0], y[i] - theta0[1], z[i] - theta0[2]);
                let lin = c + g[0] * d0 + g[1] * d1 + g[2] * d2;
                let quad = d0 * (h00 * d0 + h01 * d1 + h02 * d2) + d1 * (h11 * d1 + h12 * d2) + h22 * d2 * d2;
                out[i] += lin + quad;
            }
        }
        Some(a) => {
            let a = &a[..n];
            let (h33, h03, h13, h23) = (hh(3, 3), hh(0, 3), hh(1, 3), hh(2, 3));
            for i in 0..n {
                let (d0, d1, d2, d3) = (x[i] - theta0[0], y[i] - theta0[1], z[i] - theta0[2], a[i] - theta0[3]);
                let lin = c + g[0] * d0 + g[1] * d1 + g[2] * d2 + g[3] * d3;
                let quad = d0 * (h00 * d0 + h01 * d1 + h02 * d2 + h03 * d3)
                    + d1 * (h11 * d1 + h12 * d2 + h13 * d3)
                    + d2 * (h22 * d2 + h23 * d3)
                    + h33 * d3 * d3;
                out[i] += lin + quad;
            }
        }
    }
}

/// Independent xoshiro256++ streams of [`fill_normals`].
pub const NORMAL_LANES: usize = 8;
/// Normals per Box-Muller block of [`fill_normals`].
const NORMAL_BLOCK: usize = 256;

/// One pair of uniforms per 64-bit draw of the lane streams, for a whole
/// block: u1 in (0, 1] (never ln 0; 32 bits cap |z| at 6.7 sigma, a tail of
/// probability 2^-32), u2 in [-1/2, 1/2) turns. Integers become floats by
/// the 2^52 trick (exact for 32 bits; a u64 -> f64 conversion does not
/// vectorise before AVX-512).
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn uniform_pairs(s: &mut [[u64; NORMAL_LANES]; 4], u1: &mut [f64; NORMAL_BLOCK / 2], u2: &mut [f64; NORMAL_BLOCK / 2]) {
    const TWO52: f64 = 4_503_599_627_370_496.0;
    const SCALE: f64 = 1.0 / 4_294_967_296.0;
    for (g1, g2) in u1.chunks_exact_mut(NORMAL_LANES).zip(u2.chunks_exact_mut(NORMAL_LANES)) {
        let [s0, s1, s2, s3] = s;
        for l in 0..NORMAL_LANES {
            let r = s0[l].wrapping_add(s3[l]).rotate_left(23).wrapping_add(s0[l]);
            let t = s1[l] << 17;
            s2[l] ^= s0[l];
            s3[l] ^= s1[l];
            s1[l] ^= s2[l];
            s0[l] ^= s3[l];
            s2[l] ^= t;
            s3[l] = s3[l].rotate_left(45);
            let hi = f64::from_bits(0x4330_0000_0000_0000 | (r >> 32)) - TWO52;
            let lo = f64::from_bits(0x4330_0000_0000_0000 | (r & 0xffff_ffff)) - TWO52;
            g1[l] = (hi + 1.0) * SCALE;
            g2[l] = lo * SCALE - 0.5;
        }
    }
}

#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
fn box_muller(u1: &[f64], u2: &[f64], out: &mut [f64]) {
    const FMA: bool = target_cfg_f!(target_feature = "fma");
    let pairs = u1.len();
    let mut a = [0.0f64; 128];
    let mut b = [0.0f64; 128];
    for j in 0..pairs {
        let r = (-2.0 * fast_ln::<FMA>(u1[j])).sqrt();
        let (s, c) = fast_sin_cos_turns::<FMA>(u2[j]);
        a[j] = r * c;
        b[j] = r * s;
    }
    // the cosine half, then the sine half (two contiguous copies)
    let (first, second) = out.split_at_mut(pairs.min(out.len()));
    first.copy_from_slice(&a[..first.len()]);
    second.copy_from_slice(&b[..second.len()]);
}

/// Sum of `f(i)` for i in 0..n, vectorisable: values go to a stack block
/// (an element-wise loop), the block is added into 8 independent
/// accumulators (a single accumulator is a serial chain LLVM may not
/// reorder). The grouping is fixed, so the result does not depend on the
/// thread count.
#[inline(always)]
fn lanes_sum(n: usize, f: impl Fn(usize) -> f64) -> f64 {
    const B: usize = 256;
    let mut acc = [0.0f64; 8];
    let mut tmp = [0.0f64; B];
    let mut start = 0;
    while start < n {
        let len = B.min(n - start);
        for (j, t) in tmp[..len].iter_mut().enumerate() {
            *t = f(start + j);
        }
        tmp[len..].iter_mut().for_each(|t| *t = 0.0);
        for c in 0..B / 8 {
            for (l, a) in acc.iter_mut().enumerate() {
                *a += tmp[c * 8 + l];
            }
        }
        start += len;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// The largest entry (NaN ignored; -inf for an empty slice).
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn max_of(v: &[f64]) -> f64 {
    let mut m = [f64::NEG_INFINITY; 8];
    let full = v.len() / 8;
    for c in 0..full {
        for (l, a) in m.iter_mut().enumerate() {
            let x = v[c * 8 + l];
            *a = if x > *a { x } else { *a };
        }
    }
    let mut max = m.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    for &x in &v[full * 8..] {
        max = if x > max { x } else { max };
    }
    max
}

/// logw_i += pending_i (NaN counts as -inf), pending_i = 0; returns the
/// largest new logw. One pass for what would be three.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn add_pending(logw: &mut [f64], pending: &mut [f64]) -> f64 {
    let n = logw.len();
    let pending = &mut pending[..n];
    for i in 0..n {
        let l = pending[i];
        logw[i] += if l.is_nan() { f64::NEG_INFINITY } else { l };
        pending[i] = 0.0;
    }
    max_of(logw)
}

/// out_i = logw_i + delta pending_i, a pending NaN counting as -inf (the
/// tempered log-weights of `resample_move`, delta > 0); returns the largest.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn tempered(logw: &[f64], pending: &[f64], delta: f64, out: &mut [f64]) -> f64 {
    let n = logw.len();
    let (pending, out) = (&pending[..n], &mut out[..n]);
    for i in 0..n {
        let l = pending[i];
        out[i] = logw[i] + if l.is_nan() { f64::NEG_INFINITY } else { delta * l };
    }
    max_of(out)
}

/// w_i = exp(logw_i - max) (0 for NaN) over `w[..logw.len()]`, which it
/// returns; inlined into the kernels below.
#[inline(always)]
fn fill_exp_shifted<'w, const FMA: bool>(logw: &[f64], w: &'w mut [f64], max: f64) -> &'w [f64] {
    let n = logw.len();
    let w = &mut w[..n];
    for i in 0..n {
        let l = logw[i];
        w[i] = if l.is_nan() { 0.0 } else { fast_exp::<FMA>(l - max) };
    }
    w
}

/// w_i = exp(logw_i - max) (0 for NaN); returns (sum w, sum w^2).
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn exp_shifted2(logw: &[f64], w: &mut [f64], max: f64) -> (f64, f64) {
    const FMA: bool = target_cfg_f!(target_feature = "fma");
    let w = fill_exp_shifted::<FMA>(logw, w, max);
    (lanes_sum(w.len(), |i| w[i]), lanes_sum(w.len(), |i| w[i] * w[i]))
}

/// w_i = exp(logw_i - max) (0 for NaN), returning their sum.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn exp_shifted(logw: &[f64], w: &mut [f64], max: f64) -> f64 {
    const FMA: bool = target_cfg_f!(target_feature = "fma");
    let w = fill_exp_shifted::<FMA>(logw, w, max);
    lanes_sum(w.len(), |i| w[i])
}

/// logw_i -= lse (NaN becomes -inf), w_i *= scale; returns sum w_i^2.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn rescale(logw: &mut [f64], w: &mut [f64], lse: f64, scale: f64) -> f64 {
    let n = logw.len();
    let w = &mut w[..n];
    for i in 0..n {
        let l = logw[i];
        logw[i] = if l.is_nan() { f64::NEG_INFINITY } else { l - lse };
        w[i] *= scale;
    }
    let w = &*w;
    lanes_sum(n, |i| w[i] * w[i])
}

/// One pass over three columns and their weights: [sum w^2, sum w dx,
/// sum w dy, sum w dz, sum w dx dx, dx dy, dx dz, dy dy, dy dz, dz dz] with
/// d = value - shift (a point inside the cloud, so no cancellation).
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn moments3(x: &[f64], y: &[f64], z: &[f64], w: &[f64], shift: [f64; 3]) -> [f64; 10] {
    let n = x.len();
    let (y, z, w) = (&y[..n], &z[..n], &w[..n]);
    // eight lanes per sum (point i into lane i mod 8, in index order),
    // straight into the accumulators: no staging buffer to clear (a macro,
    // not a closure: a closure would not get the target's features)
    let mut acc = [[0.0f64; 8]; 10];
    macro_rules! lanes {
        ($w:expr, $x:expr, $y:expr, $z:expr, $len:expr) => {
            for l in 0..$len {
                let wi = $w[l];
                let dx = $x[l] - shift[0];
                let dy = $y[l] - shift[1];
                let dz = $z[l] - shift[2];
                acc[0][l] += wi * wi;
                acc[1][l] += wi * dx;
                acc[2][l] += wi * dy;
                acc[3][l] += wi * dz;
                acc[4][l] += wi * dx * dx;
                acc[5][l] += wi * dx * dy;
                acc[6][l] += wi * dx * dz;
                acc[7][l] += wi * dy * dy;
                acc[8][l] += wi * dy * dz;
                acc[9][l] += wi * dz * dz;
            }
        };
    }
    let full = n / 8 * 8;
    for (((wv, xv), yv), zv) in w[..full]
        .chunks_exact(8)
        .zip(x[..full].chunks_exact(8))
        .zip(y[..full].chunks_exact(8))
        .zip(z[..full].chunks_exact(8))
    {
        lanes!(wv, xv, yv, zv, 8);
    }
    let (wt, xt, yt, zt) = (&w[full..], &x[full..], &y[full..], &z[full..]);
    lanes!(wt, xt, yt, zt, n - full);
    let mut out = [0.0; 10];
    for k in 0..10 {
        let a = &acc[k];
        out[k] = ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]));
    }
    out
}

/// sum w_i x_i.
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn weighted_sum(x: &[f64], w: &[f64]) -> f64 {
    let w = &w[..x.len()];
    lanes_sum(x.len(), |i| w[i] * x[i])
}

/// sum w_i (x_i - mx) (y_i - my).
#[multiversion(targets("x86_64+avx512f+avx512dq+avx512vl+avx2+fma", "x86_64+avx2+fma", "x86_64+sse4.1"))]
pub fn weighted_cross(x: &[f64], mx: f64, y: &[f64], my: f64, w: &[f64]) -> f64 {
    let (y, w) = (&y[..x.len()], &w[..x.len()]);
    lanes_sum(x.len(), |i| w[i] * (x[i] - mx) * (y[i] - my))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn fast_normals_are_standard() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(4);
        let mut v = vec![0.0; 400_001];
        fill_normals(&mut rng, &mut v);
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
        let k4 = v.iter().map(|x| (x - m).powi(4)).sum::<f64>() / n / (var * var);
        assert!(m.abs() < 0.01, "mean {m}");
        assert!((var - 1.0).abs() < 0.01, "var {var}");
        assert!((k4 - 3.0).abs() < 0.05, "kurtosis {k4}");
        let tail = v.iter().filter(|x| x.abs() > 3.0).count() as f64 / n;
        assert!((tail - 0.0027).abs() < 0.0005, "tail {tail}");
        assert!(v.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn fast_ln_matches_libm() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
        for _ in 0..100_000 {
            let x = 10f64.powf(rng.random_range(-10.0..14.0));
            for a in [fast_ln::<false>(x), fast_ln::<true>(x)] {
                let b = x.ln();
                assert!((a - b).abs() <= 1e-11 * b.abs().max(1.0), "{x}: {a} vs {b}");
            }
        }
        assert_eq!(fast_ln::<false>(1.0), 0.0);
        assert_eq!(fast_ln::<true>(1.0), 0.0);
    }

    #[test]
    fn fast_exp_matches_libm() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(2);
        for _ in 0..100_000 {
            let x: f64 = rng.random_range(-700.0..700.0);
            for a in [fast_exp::<false>(x), fast_exp::<true>(x)] {
                let b = x.exp();
                assert!((a - b).abs() <= 1e-13 * b, "{x}: {a} vs {b}");
            }
        }
        for f in [fast_exp::<false>, fast_exp::<true>] {
            assert_eq!(f(f64::NEG_INFINITY), 0.0);
            assert_eq!(f(-1000.0), 0.0);
            assert_eq!(f(0.0), 1.0);
        }
    }

    #[test]
    fn fast_sin_cos_matches_libm() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        let mut worst: f64 = 0.0;
        for i in 0..200_000 {
            let t: f64 = if i < 9 {
                -0.5 + 0.125 * i as f64
            } else {
                rng.random_range(-0.5..0.5)
            };
            let (s0, c0) = (TAU * t).sin_cos();
            for (s, c) in [fast_sin_cos_turns::<false>(t), fast_sin_cos_turns::<true>(t)] {
                worst = worst.max((s - s0).abs()).max((c - c0).abs());
            }
        }
        assert!(worst < 1e-13, "worst {worst}");
    }
}
