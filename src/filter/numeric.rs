//! The filter's numerical helpers: weighted moments, log-weight
//! normalisation (plain, tempered, capped), the tempering search, the
//! chunked RNG streams and a jittered Cholesky factor. Pure functions of
//! their arguments; no filter state.

use super::*;

/// Weighted mean and unbiased covariance of `k` columns (reliability
/// weights: divided by 1 - sum w^2; equal weights give the N-1 form).
/// Sums run per chunk and combine in chunk order, so the result does not
/// depend on the number of threads.
pub(in crate::filter) fn weighted_moments<const K: usize>(cols: [&[f64]; K], w: &[f64]) -> ([f64; K], [[f64; K]; K]) {
    let n = w.len();
    if K == 3 && n > 0 {
        return moments_one_pass([cols[0], cols[1], cols[2]], w)
            .map(|(m, c)| {
                let mut mm = [0.0; K];
                let mut cc = [[0.0; K]; K];
                for a in 0..K {
                    mm[a] = m[a];
                    for b in 0..K {
                        cc[a][b] = c[a][b];
                    }
                }
                (mm, cc)
            })
            .expect("n > 0");
    }
    let chunks = n.div_ceil(CHUNK);
    let first = |c: usize| {
        let r = c * CHUNK..((c + 1) * CHUNK).min(n);
        let mut m = [0.0; K];
        for a in 0..K {
            m[a] = crate::filter::kernel::weighted_sum(&cols[a][r.clone()], &w[r.clone()]);
        }
        let s2 = crate::filter::kernel::weighted_sum(&w[r.clone()], &w[r]);
        (m, s2)
    };
    let parts: Vec<([f64; K], f64)> = if n >= PAR_MIN {
        (0..chunks).into_par_iter().map(first).collect()
    } else {
        (0..chunks).map(first).collect()
    };
    let mut mean = [0.0; K];
    let mut s2 = 0.0;
    for (m, q) in &parts {
        for a in 0..K {
            mean[a] += m[a];
        }
        s2 += q;
    }
    let mut cov = [[0.0; K]; K];
    let denom = 1.0 - s2;
    if denom <= 1e-12 {
        return (mean, cov);
    }
    let second = |c: usize| {
        let r = c * CHUNK..((c + 1) * CHUNK).min(n);
        let mut cc = [[0.0; K]; K];
        for a in 0..K {
            for b in a..K {
                cc[a][b] = crate::filter::kernel::weighted_cross(
                    &cols[a][r.clone()],
                    mean[a],
                    &cols[b][r.clone()],
                    mean[b],
                    &w[r.clone()],
                );
            }
        }
        cc
    };
    let parts: Vec<[[f64; K]; K]> = if n >= PAR_MIN {
        (0..chunks).into_par_iter().map(second).collect()
    } else {
        (0..chunks).map(second).collect()
    };
    for cc in &parts {
        for a in 0..K {
            for b in a..K {
                cov[a][b] += cc[a][b];
            }
        }
    }
    for a in 0..K {
        for b in a..K {
            cov[a][b] /= denom;
            cov[b][a] = cov[a][b];
        }
    }
    (mean, cov)
}

/// [`weighted_moments`] for three columns in one pass (shifted sums per
/// chunk, combined in chunk order): a third of the memory traffic.
pub(in crate::filter) fn moments_one_pass(cols: [&[f64]; 3], w: &[f64]) -> Option<([f64; 3], [[f64; 3]; 3])> {
    let n = w.len();
    if n == 0 {
        return None;
    }
    // The shift should lie inside the weighted cloud, or the shifted sums
    // cancel. Particle 0 usually does; if the mean lands far from it
    // relative to the spread, a second pass around the mean fixes it.
    let mut shift = [cols[0][0], cols[1][0], cols[2][0]];
    for _ in 0..2 {
        let (mean, cov) = shifted_moments(cols, w, shift);
        let far: f64 = (0..3).map(|a| (mean[a] - shift[a]).powi(2)).sum();
        let spread: f64 = cov[0][0] + cov[1][1] + cov[2][2];
        if far <= 1e4 * spread || far < 1e-6 {
            return Some((mean, cov));
        }
        shift = mean;
    }
    Some(shifted_moments(cols, w, shift))
}

pub(in crate::filter) fn shifted_moments(cols: [&[f64]; 3], w: &[f64], shift: [f64; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let n = w.len();
    let chunks = n.div_ceil(CHUNK);
    let part = |c: usize| {
        let r = c * CHUNK..((c + 1) * CHUNK).min(n);
        crate::filter::kernel::moments3(
            &cols[0][r.clone()],
            &cols[1][r.clone()],
            &cols[2][r.clone()],
            &w[r],
            shift,
        )
    };
    let parts: Vec<[f64; 10]> = if n >= PAR_MIN {
        (0..chunks).into_par_iter().map(part).collect()
    } else {
        (0..chunks).map(part).collect()
    };
    let mut t = [0.0; 10];
    for p in &parts {
        for k in 0..10 {
            t[k] += p[k];
        }
    }
    let s1 = [t[1], t[2], t[3]];
    let mean = [shift[0] + s1[0], shift[1] + s1[1], shift[2] + s1[2]];
    let mut cov = [[0.0; 3]; 3];
    let denom = 1.0 - t[0];
    if denom > 1e-12 {
        let idx = [[4, 5, 6], [5, 7, 8], [6, 8, 9]];
        for a in 0..3 {
            for b in a..3 {
                // sum w (x - m)(y - m) = S_ab - S_a S_b for normalised w
                cov[a][b] = (t[idx[a][b]] - s1[a] * s1[b]) / denom;
                cov[b][a] = cov[a][b];
            }
            cov[a][a] = cov[a][a].max(0.0);
        }
    }
    (mean, cov)
}

/// Normalise log-weights in place (log-sum-exp = 0) and write the linear
/// weights; returns (the log-sum-exp before, ESS), or `None` when no weight
/// is finite. Chunked and combined in a fixed order.
pub fn normalise(logw: &mut [f64], w: &mut Vec<f64>) -> Option<(f64, f64)> {
    use crate::filter::kernel::max_of;
    let maxes: Vec<f64> = if logw.len() >= PAR_MIN {
        logw.par_chunks(CHUNK).map(max_of).collect()
    } else {
        logw.chunks(CHUNK).map(max_of).collect()
    };
    normalise_below(logw, w, maxes.iter().copied().fold(f64::NEG_INFINITY, f64::max))
}

/// [`normalise`] of `out = logw + delta pending` (a pending NaN counting as
/// -inf), written into `out`: the tempered step of a tick in the passes of
/// the normalisation alone (no copy of the log-weights to step back to,
/// and the largest taken as the sum is written).
pub(in crate::filter) fn normalise_tempered(
    logw: &[f64],
    pending: &[f64],
    delta: f64,
    out: &mut Vec<f64>,
    w: &mut Vec<f64>,
) -> Option<(f64, f64)> {
    out.resize(logw.len(), 0.0);
    let max = tempered_into(logw, pending, delta, out);
    normalise_below(out, w, max)
}

/// `out = logw + delta pending` (a pending NaN counting as -inf) chunk by
/// chunk; returns the largest.
pub(in crate::filter) fn tempered_into(logw: &[f64], pending: &[f64], delta: f64, out: &mut [f64]) -> f64 {
    use crate::filter::kernel::tempered;
    let n = logw.len();
    let (pending, out) = (&pending[..n], &mut out[..n]);
    let maxes: Vec<f64> = if n >= PAR_MIN {
        logw.par_chunks(CHUNK)
            .zip(pending.par_chunks(CHUNK))
            .zip(out.par_chunks_mut(CHUNK))
            .map(|((l, p), o)| tempered(l, p, delta, o))
            .collect()
    } else {
        logw.chunks(CHUNK)
            .zip(pending.chunks(CHUNK))
            .zip(out.chunks_mut(CHUNK))
            .map(|((l, p), o)| tempered(l, p, delta, o))
            .collect()
    };
    maxes.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}

/// [`normalise`] given the largest log-weight.
pub(in crate::filter) fn normalise_below(logw: &mut [f64], w: &mut Vec<f64>, max: f64) -> Option<(f64, f64)> {
    use crate::filter::kernel::{exp_shifted, rescale};
    let n = logw.len();
    w.resize(n, 0.0);
    let par = n >= PAR_MIN;
    if !max.is_finite() {
        return None;
    }
    let sums: Vec<f64> = if par {
        logw.par_chunks(CHUNK)
            .zip(w.par_chunks_mut(CHUNK))
            .map(|(l, w)| exp_shifted(l, w, max))
            .collect()
    } else {
        logw.chunks(CHUNK)
            .zip(w.chunks_mut(CHUNK))
            .map(|(l, w)| exp_shifted(l, w, max))
            .collect()
    };
    let sum: f64 = sums.iter().sum();
    let lse = max + sum.ln();
    let scale = 1.0 / sum;
    let sq: Vec<f64> = if par {
        logw.par_chunks_mut(CHUNK)
            .zip(w.par_chunks_mut(CHUNK))
            .map(|(l, w)| rescale(l, w, lse, scale))
            .collect()
    } else {
        logw.chunks_mut(CHUNK)
            .zip(w.chunks_mut(CHUNK))
            .map(|(l, w)| rescale(l, w, lse, scale))
            .collect()
    };
    let s2: f64 = sq.iter().sum();
    Some((lse, 1.0 / s2))
}

/// `dst[j] = src[j]` where `take[j]`: a select per element, no branch.
pub(in crate::filter) fn select_into(dst: &mut [f64], src: &[f64], take: &[bool]) {
    for ((d, s), &t) in dst.iter_mut().zip(src).zip(take) {
        *d = if t { *s } else { *d };
    }
}

/// The next exponent to try in the search of a tempering stage, inside
/// the bracket [lo, hi] where ln(ESS / target) is `f_lo` >= 0 and `f_hi`
/// < 0: the secant point of ln ESS, which falls near its root in a few
/// tries (ln ESS is close to linear in the exponent), kept at least a tenth
/// of the bracket from either end so that the bracket shrinks by a tenth
/// or more at every try; the midpoint when the secant is not defined (an
/// ESS of 0 at `hi`).
pub(in crate::filter) fn next_temper_point(lo: f64, hi: f64, f_lo: f64, f_hi: f64) -> f64 {
    let width = hi - lo;
    let secant = if f_lo.is_finite() && f_hi.is_finite() && f_lo > f_hi {
        lo + width * f_lo / (f_lo - f_hi)
    } else {
        lo + 0.5 * width
    };
    secant.clamp(lo + 0.1 * width, hi - 0.1 * width)
}

/// ESS of the tempered weights exp(logw_i + delta pending_i) (a pending
/// NaN counts as -inf), 0 when none is finite: two passes (the largest,
/// then the exponentials), chunk by chunk and combined in chunk order, so
/// it does not depend on the number of threads. `lw` and `w` are scratch
/// columns of the cloud's length.
pub(in crate::filter) fn tempered_ess(logw: &[f64], pending: &[f64], delta: f64, lw: &mut [f64], w: &mut [f64]) -> f64 {
    use crate::filter::kernel::exp_shifted2;
    let n = logw.len();
    let (lw, w) = (&mut lw[..n], &mut w[..n]);
    let max = tempered_into(logw, pending, delta, lw);
    if !max.is_finite() {
        return 0.0;
    }
    let sums: Vec<(f64, f64)> = if n >= PAR_MIN {
        lw.par_chunks(CHUNK)
            .zip(w.par_chunks_mut(CHUNK))
            .map(|(l, w)| exp_shifted2(l, w, max))
            .collect()
    } else {
        lw.chunks(CHUNK)
            .zip(w.chunks_mut(CHUNK))
            .map(|(l, w)| exp_shifted2(l, w, max))
            .collect()
    };
    let (s1, s2) = sums.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    if s2 > 0.0 {
        s1 * s1 / s2
    } else {
        0.0
    }
}

/// Pearson correlation of two columns, summed in index order (0 when
/// either is constant).
pub(in crate::filter) fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    if n < 2 {
        return 0.0;
    }
    let (ma, mb) = (
        a[..n].iter().sum::<f64>() / n as f64,
        b[..n].iter().sum::<f64>() / n as f64,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a[..n].iter().zip(&b[..n]) {
        let (dx, dy) = (x - ma, y - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa > 0.0 && sbb > 0.0 {
        sab / (saa * sbb).sqrt()
    } else {
        0.0
    }
}

/// One independent RNG stream per chunk, derived from the master RNG.
pub(in crate::filter) fn chunk_rngs<R: RngCore>(master: &mut R, n: usize) -> Vec<Xoshiro256PlusPlus> {
    let base = master.next_u64();
    (0..n.div_ceil(CHUNK).max(1))
        .map(|c| Xoshiro256PlusPlus::seed_from_u64(base ^ (c as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)))
        .collect()
}

pub(in crate::filter) fn neg_inf() -> f64 {
    f64::NEG_INFINITY
}

#[inline]
pub(in crate::filter) fn nan_to_neg_inf(x: f64) -> f64 {
    if x.is_nan() {
        f64::NEG_INFINITY
    } else {
        x
    }
}

/// Cholesky factor of `cov` (lower, row-major), with a floor on the
/// diagonal (1e-6 of the prior width, squared) so a collapsed cloud still
/// gets a proposal, and a growing ridge if round-off leaves it indefinite.
pub(in crate::filter) fn cholesky_jittered(cov: &[Vec<f64>], bounds: &[(f64, f64)], active: &[usize]) -> Vec<Vec<f64>> {
    let k = cov.len();
    let mut c = nalgebra::DMatrix::from_fn(k, k, |r, s| cov[r][s]);
    for r in 0..k {
        let (lo, hi) = bounds[active[r]];
        let floor = (1e-6 * (hi - lo)).powi(2);
        if c[(r, r)].is_nan() || c[(r, r)] < floor {
            c[(r, r)] = floor;
        }
    }
    for attempt in 0..8 {
        if let Some(ch) = c.clone().cholesky() {
            let l = ch.l();
            return (0..k).map(|r| (0..k).map(|s| l[(r, s)]).collect()).collect();
        }
        for r in 0..k {
            c[(r, r)] *= 1.0 + 1e-9 * 10f64.powi(attempt);
        }
    }
    // last resort: the diagonal alone
    (0..k)
        .map(|r| {
            (0..k)
                .map(|s| if r == s { c[(r, r)].max(0.0).sqrt() } else { 0.0 })
                .collect()
        })
        .collect()
}
