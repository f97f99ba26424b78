//! Weights in log space and the four O(N) resampling schemes.
//!
//! All schemes take normalised weights and write N ancestor indices in
//! non-decreasing order. The cumulative sum is never trusted to reach 1:
//! the walk stops at the last index whatever round-off left in the sum
//! (the filterpy bug, its PR #186).

use rand::Rng;
use rand_distr::{Distribution, Exp1};
use serde::{Deserialize, Serialize};

/// log(sum(exp(v))), robust to -inf entries; `-inf` when every entry is
/// -inf or the slice is empty, NaN never (NaN entries are ignored).
pub fn log_sum_exp(v: &[f64]) -> f64 {
    let max = v
        .iter()
        .copied()
        .filter(|x| !x.is_nan())
        .fold(f64::NEG_INFINITY, f64::max);
    if max == f64::NEG_INFINITY || max.is_nan() {
        return f64::NEG_INFINITY;
    }
    if max == f64::INFINITY {
        return f64::INFINITY;
    }
    let s: f64 = v.iter().filter(|x| !x.is_nan()).map(|x| (x - max).exp()).sum();
    max + s.ln()
}

/// Normalised linear weights from log-weights into `w`; returns the
/// effective sample size 1 / sum(w^2). NaN log-weights count as zero
/// weight. Returns `None` when no weight is finite.
pub fn normalised_weights(logw: &[f64], w: &mut Vec<f64>) -> Option<f64> {
    let lse = log_sum_exp(logw);
    if !lse.is_finite() {
        return None;
    }
    w.clear();
    w.extend(logw.iter().map(|l| if l.is_nan() { 0.0 } else { (l - lse).exp() }));
    let s2: f64 = w.iter().map(|x| x * x).sum();
    Some(1.0 / s2)
}

/// Effective sample size of log-weights (0 when degenerate).
pub fn ess_of_log_weights(logw: &[f64]) -> f64 {
    let lse = log_sum_exp(logw);
    if !lse.is_finite() {
        return 0.0;
    }
    let s2: f64 = logw
        .iter()
        .filter(|l| !l.is_nan())
        .map(|l| (2.0 * (l - lse)).exp())
        .sum();
    1.0 / s2
}

/// Walk the cumulative weights once, assigning each sorted point u in
/// [0, 1) the first index whose cumulative weight exceeds it. O(N + M).
fn walk(w: &[f64], sorted_points: &[f64], out: &mut Vec<u32>) {
    let last = w.len() - 1;
    let n = sorted_points.len();
    let start = out.len();
    // one slot past the points: the step below writes before it knows
    // whether it emits
    out.resize(start + n + 1, 0);
    let slots = &mut out[start..];
    let mut i = 0usize;
    let mut cum = w[0];
    let mut k = 0usize;
    // A merge of the points with the cumulative weights without a
    // data-dependent branch (the weights after a collapse put runs of
    // points on few particles: a branch per step mispredicts): each step
    // either moves to the next particle or emits the current one for the
    // next point, the same sequence of sums as a nested loop.
    while k < n {
        let advance = sorted_points[k] >= cum && i < last;
        slots[k] = i as u32;
        k += usize::from(!advance);
        i += usize::from(advance);
        cum += if advance { w[i] } else { 0.0 };
    }
    out.truncate(start + n);
}

/// Resampling scheme (Algorithm 1, line 14).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Resampling {
    /// The paper's "standard" scheme: N independent draws.
    Multinomial,
    Systematic,
    Stratified,
    Residual,
}

/// Draw `n` ancestor indices from normalised weights `w` with `kind`.
///
/// # Panics
/// If `w` is empty.
pub fn resample<R: Rng + ?Sized>(kind: Resampling, w: &[f64], n: usize, rng: &mut R, out: &mut Vec<u32>) {
    assert!(!w.is_empty(), "resampling needs at least one weight");
    // systematic writes every element of `out` itself: no clear and refill
    // of a column that already has the length
    if kind != Resampling::Systematic {
        out.clear();
        out.reserve(n);
    }
    let nf = n as f64;
    match kind {
        Resampling::Systematic => {
            let u0: f64 = rng.random::<f64>();
            systematic_chunked(w, n, u0, out);
        }
        Resampling::Stratified => {
            let pts: Vec<f64> = (0..n).map(|k| (k as f64 + rng.random::<f64>()) / nf).collect();
            walk(w, &pts, out);
        }
        Resampling::Multinomial => multinomial(w, n, rng, out),
        Resampling::Residual => {
            let mut residual = Vec::with_capacity(w.len());
            for (i, &wi) in w.iter().enumerate() {
                let copies = (wi * nf).floor();
                for _ in 0..copies as usize {
                    out.push(i as u32);
                }
                residual.push(wi * nf - copies);
            }
            let rest = n - out.len().min(n);
            out.truncate(n);
            if rest > 0 {
                let total: f64 = residual.iter().sum();
                if total > 0.0 {
                    residual.iter_mut().for_each(|r| *r /= total);
                    let mut extra = Vec::with_capacity(rest);
                    multinomial(&residual, rest, rng, &mut extra);
                    out.extend(extra);
                } else {
                    let mut extra = Vec::with_capacity(rest);
                    multinomial(w, rest, rng, &mut extra);
                    out.extend(extra);
                }
                out.sort_unstable();
            }
        }
    }
}

/// Systematic resampling, points (u0 + k) / n, k = 0..n, cut into fixed
/// chunks of weights so chunks can walk in parallel: chunk c owns the points
/// that fall in its slice of the cumulative sum, computed from the same
/// prefix sums on both sides of each boundary, so the slices partition
/// 0..n exactly. Points are scaled to the actual total weight, which
/// absorbs round-off in the sum.
pub fn systematic_chunked(w: &[f64], n: usize, u0: f64, out: &mut Vec<u32>) {
    use rayon::prelude::*;
    const C: usize = crate::filter::CHUNK;
    let par = w.len() >= crate::filter::PAR_MIN;
    let sums: Vec<f64> = if par {
        w.par_chunks(C).map(|c| c.iter().sum()).collect()
    } else {
        w.chunks(C).map(|c| c.iter().sum()).collect()
    };
    let mut prefix = Vec::with_capacity(sums.len() + 1);
    let mut acc = 0.0;
    prefix.push(0.0);
    for s in &sums {
        acc += s;
        prefix.push(acc);
    }
    let total = acc;
    let nf = n as f64;
    // first point index at or above cumulative weight c: ceil(c / total * n - u0)
    let first = |c: f64| -> usize { ((c / total * nf - u0).ceil().max(0.0) as usize).min(n) };
    let mut bounds: Vec<usize> = prefix.iter().map(|&c| first(c)).collect();
    *bounds.last_mut().expect("at least one chunk boundary") = n;
    bounds[0] = 0;
    // every element is written below (each piece is zeroed, then filled):
    // no fill of the whole vector when it already has the length
    if out.len() != n {
        out.clear();
        out.resize(n, 0);
    }
    let mut pieces: Vec<&mut [u32]> = Vec::with_capacity(sums.len());
    let mut rest: &mut [u32] = out.as_mut_slice();
    for c in 0..sums.len() {
        let len = bounds[c + 1].saturating_sub(bounds[c]);
        let (head, tail) = rest.split_at_mut(len.min(rest.len()));
        pieces.push(head);
        rest = tail;
    }
    let scale = nf / total;
    // Point k belongs to the first particle i whose cumulative weight
    // exceeds (u0 + k) / scale, so out[k] = lo + #{i in chunk : end_i <= k}
    // with end_i = ceil(cum_i * scale - u0): count the ends into the output
    // slice and take a running sum. No data-dependent branch per point.
    let work = |(c, piece): (usize, &mut [u32])| {
        let lo = c * C;
        let hi = ((c + 1) * C).min(w.len());
        let base = bounds[c] as f64;
        let len = piece.len();
        piece.iter_mut().for_each(|x| *x = 0);
        let mut cum = prefix[c];
        for &wi in &w[lo..hi - 1] {
            cum += wi;
            let end = (ceil_fast(cum * scale - u0) - base).max(0.0);
            if end < len as f64 {
                piece[end as usize] += 1;
            }
        }
        let mut acc = lo as u32;
        let last = (hi - 1) as u32;
        for x in piece.iter_mut() {
            acc += *x;
            *x = acc.min(last);
        }
    };
    if par {
        pieces.into_par_iter().enumerate().for_each(work);
    } else {
        pieces.into_iter().enumerate().for_each(work);
    }
}

/// ceil(x) for |x| < 2^63 by truncation (`f64::ceil` is a libm call on
/// the x86-64 baseline, which has no rounding instruction): the same value
/// as `x.ceil()` on that range.
#[inline(always)]
fn ceil_fast(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t < x {
        t + 1.0
    } else {
        t
    }
}

/// N independent draws in O(N): sorted uniforms from normalised
/// exponential spacings, then one walk.
fn multinomial<R: Rng + ?Sized>(w: &[f64], n: usize, rng: &mut R, out: &mut Vec<u32>) {
    let mut spacings: Vec<f64> = (0..=n).map(|_| Exp1.sample(rng)).collect();
    let total: f64 = spacings.iter().sum();
    let mut acc = 0.0;
    for s in spacings.iter_mut().take(n) {
        acc += *s;
        *s = acc / total;
    }
    spacings.truncate(n);
    walk(w, &spacings, out);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ceil_fast_is_ceil() {
        let mut xs = vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            0.5,
            -0.5,
            1e-300,
            -1e-300,
            4_095.999_999_999,
            1e15 + 0.5,
            -7.25,
        ];
        xs.extend((0..1000).map(|k| (k as f64) * 0.37 - 100.0));
        xs.extend([1.0f64, 2.0, 1e6].iter().flat_map(|&v| [v.next_up(), v.next_down()]));
        for x in xs {
            assert_eq!(ceil_fast(x), x.ceil(), "{x}");
        }
    }
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    const KINDS: [Resampling; 4] = [
        Resampling::Multinomial,
        Resampling::Systematic,
        Resampling::Stratified,
        Resampling::Residual,
    ];

    #[test]
    fn lse_is_stable_and_never_nan() {
        approx::assert_relative_eq!(log_sum_exp(&[1000.0, 1000.0]), 1000.0 + 2f64.ln());
        assert_eq!(log_sum_exp(&[f64::NEG_INFINITY; 3]), f64::NEG_INFINITY);
        assert_eq!(log_sum_exp(&[]), f64::NEG_INFINITY);
        approx::assert_relative_eq!(log_sum_exp(&[f64::NAN, 0.0]), 0.0);
    }

    #[test]
    fn round_off_in_the_last_cumulative_weight_is_harmless() {
        // weights whose float sum is below 1: the walk must not run off the end
        let w = vec![0.1; 10];
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let mut out = Vec::new();
        for kind in KINDS {
            for _ in 0..200 {
                resample(kind, &w, 10, &mut rng, &mut out);
                assert!(out.iter().all(|&i| i < 10));
            }
        }
        // a single non-zero weight at the end
        let mut w = vec![0.0; 5];
        w[4] = 1.0 - 1e-16;
        resample(Resampling::Systematic, &w, 5, &mut rng, &mut out);
        assert_eq!(out, vec![4; 5]);
    }

    proptest! {
        #[test]
        fn weights_normalise(logw in prop::collection::vec(-700.0f64..700.0, 1..200)) {
            let mut w = Vec::new();
            let ess = normalised_weights(&logw, &mut w).unwrap();
            let s: f64 = w.iter().sum();
            prop_assert!((s - 1.0).abs() < 1e-12);
            prop_assert!(ess >= 1.0 - 1e-9 && ess <= logw.len() as f64 + 1e-9);
        }

        #[test]
        fn resampling_keeps_n_and_indices_valid(
            raw in prop::collection::vec(0.0f64..1.0, 1..100),
            n in 1usize..300,
            seed in any::<u64>(),
        ) {
            let total: f64 = raw.iter().sum();
            prop_assume!(total > 1e-9);
            let w: Vec<f64> = raw.iter().map(|x| x / total).collect();
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
            let mut out = Vec::new();
            for kind in KINDS {
                resample(kind, &w, n, &mut rng, &mut out);
                prop_assert_eq!(out.len(), n);
                prop_assert!(out.iter().all(|&i| (i as usize) < w.len()));
                prop_assert!(out.iter().all(|&i| w[i as usize] > 0.0), "{:?} picked a zero weight", kind);
            }
        }
    }

    /// Systematic resampling gives particle i either floor(N w_i) or
    /// ceil(N w_i) copies, also across the chunks that walk in parallel.
    #[test]
    fn systematic_copies_are_floor_or_ceil_across_chunks() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(21);
        for &len in &[3usize, 5000, 50_000] {
            let raw: Vec<f64> = (0..len).map(|_| rand::Rng::random::<f64>(&mut rng).powi(4)).collect();
            let total: f64 = raw.iter().sum();
            let w: Vec<f64> = raw.iter().map(|x| x / total).collect();
            for &n in &[len, len / 2 + 1, 2 * len] {
                let mut out = Vec::new();
                systematic_chunked(&w, n, rand::Rng::random(&mut rng), &mut out);
                assert_eq!(out.len(), n);
                assert!(out.windows(2).all(|p| p[0] <= p[1]));
                let mut counts = vec![0usize; len];
                out.iter().for_each(|&i| counts[i as usize] += 1);
                for (i, &c) in counts.iter().enumerate() {
                    let e = n as f64 * w[i];
                    assert!(
                        c as f64 >= e.floor() - 1e-6 && c as f64 <= e.ceil() + 1e-6,
                        "len {len} n {n} i {i}: {c} copies, expected {e}"
                    );
                }
            }
        }
    }

    /// Unbiasedness: the mean number of copies of each particle over many
    /// resamplings equals N w_i, within 5 standard errors.
    #[test]
    fn resampling_is_unbiased() {
        let w = [0.05, 0.3, 0.01, 0.14, 0.5];
        let n = 50;
        let reps = 4000;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        let mut out = Vec::new();
        for kind in KINDS {
            let mut counts = [0.0f64; 5];
            let mut sq = [0.0f64; 5];
            for _ in 0..reps {
                resample(kind, &w, n, &mut rng, &mut out);
                let mut c = [0.0f64; 5];
                out.iter().for_each(|&i| c[i as usize] += 1.0);
                for k in 0..5 {
                    counts[k] += c[k];
                    sq[k] += c[k] * c[k];
                }
            }
            for k in 0..5 {
                let mean = counts[k] / reps as f64;
                let var = (sq[k] / reps as f64 - mean * mean).max(1e-4);
                let se = (var / reps as f64).sqrt();
                let want = n as f64 * w[k];
                assert!(
                    (mean - want).abs() < 5.0 * se + 1e-9,
                    "{kind:?} index {k}: {mean} vs {want} (se {se})"
                );
            }
        }
    }
}
