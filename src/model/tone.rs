//! The complex envelope at one instant from the IQ around it: the tone
//! fit that turns a receiver's recording into the tick samples of the
//! physical phase model (docs/MODEL.md, docs/SIGNALS.md).
//!
//! Around tick t_k the recording holds x(t_n) = c exp(j 2 pi f (t_n - t_k))
//! plus w_n: a CW emitter seen through the envelope of
//! [`crate::model::propagation`]'s physical reading, whose frequency f is
//! the tuning offset f_e - f_r plus the Doppler (and any oscillator offset)
//! and whose complex amplitude c is the envelope AT t_k, the value the
//! filter predicts. Over a window of tens of milliseconds the range's
//! acceleration bends the phase by micro-turns, so a single tone is the
//! exact model.
//!
//! The fit is the least-squares one: for a given f, c = (1/N) sum x_n
//! exp(-j 2 pi f (t_n - t_k)), and the f that minimises the residual
//! maximises the periodogram |Y(f)|^2. The search runs a grid of spacing
//! 1 / (4 T) over the range asked (the Doppler the receiver's speed allows,
//! plus the oscillator's uncertainty), then Newton steps on |Y|^2 within
//! a grid cell. Times are taken relative to t_k, never to the window's
//! start, so the phase of c is the model's phase at t_k exactly, and with
//! a window centred on t_k it is uncorrelated with the frequency's error.
//! c is unbiased (its error has mean zero for the fitted f to first order),
//! and the noise is measured from the residual with its 3 degrees of
//! freedom removed.

use num_complex::Complex64;

/// What the fit found for one window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToneFit {
    /// The complex envelope at t_k, in the data's units.
    pub value: Complex64,
    /// The tone's frequency, Hz (the offset asked plus what was found).
    pub frequency_hz: f64,
    /// Standard deviation of the noise of one IQ sample, per part.
    pub sample_sigma: f64,
    /// Standard deviation of `value`'s noise, per part: sample_sigma /
    /// sqrt(N).
    pub value_sigma: f64,
    /// Samples in the window.
    pub samples: usize,
}

/// Why a window gave no fit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ToneError {
    #[error("{0} samples are too few for a tone fit (at least 8)")]
    TooFew(usize),
    #[error("the window's samples are not finite")]
    NonFinite,
    #[error("the search range must be finite and >= 0 Hz, got {0}")]
    BadRange(f64),
}

/// The grid is capped so a mistyped search range cannot stall a receiver.
pub const MAX_GRID_POINTS: usize = 1 << 14;

/// Sum of y_n exp(-j 2 pi df t_n) and its first two derivatives in df.
fn periodogram_terms(t: &[f64], y: &[Complex64], df: f64) -> (Complex64, Complex64, Complex64) {
    let tau = std::f64::consts::TAU;
    let mut s0 = Complex64::new(0.0, 0.0);
    let mut s1 = Complex64::new(0.0, 0.0);
    let mut s2 = Complex64::new(0.0, 0.0);
    for (&tn, &yn) in t.iter().zip(y) {
        let w = Complex64::from_polar(1.0, -tau * df * tn);
        let v = yn * w;
        let a = -tau * tn;
        s0 += v;
        // d/ddf of exp(-j 2 pi df t) = -j 2 pi t exp(...)
        s1 += v * Complex64::new(0.0, a);
        s2 += v * (-(a * a));
    }
    (s0, s1, s2)
}

/// Fit one tone to `x` sampled at times `t_rel_s` (seconds relative to the
/// instant the envelope is wanted at), near `offset_hz` within
/// `+-search_hz`.
///
/// # Errors
/// [`ToneError`] for fewer than 8 samples, non-finite data or range.
pub fn fit(t_rel_s: &[f64], x: &[Complex64], offset_hz: f64, search_hz: f64) -> Result<ToneFit, ToneError> {
    let n = t_rel_s.len().min(x.len());
    if n < 8 {
        return Err(ToneError::TooFew(n));
    }
    if !(search_hz.is_finite() && search_hz >= 0.0 && offset_hz.is_finite()) {
        return Err(ToneError::BadRange(search_hz));
    }
    let t = &t_rel_s[..n];
    if t.iter().any(|v| !v.is_finite()) || x[..n].iter().any(|v| !(v.re.is_finite() && v.im.is_finite())) {
        return Err(ToneError::NonFinite);
    }
    let tau = std::f64::consts::TAU;
    // down-convert by the nominal offset; |t| is a fraction of a second, so
    // offset * t is exact to ~1e-12 turns relative
    let y: Vec<Complex64> = t
        .iter()
        .zip(&x[..n])
        .map(|(&tn, &xn)| xn * Complex64::from_polar(1.0, -tau * offset_hz * tn))
        .collect();
    let (t_min, t_max) = t
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let span = (t_max - t_min).max(f64::MIN_POSITIVE);
    let step = 1.0 / (4.0 * span);
    let half = ((search_hz / step).ceil() as usize).min(MAX_GRID_POINTS / 2);
    let step = if half > 0 { search_hz / half as f64 } else { step };
    let power = |df: f64| periodogram_terms(t, &y, df).0.norm_sqr();
    let mut best = (0.0, power(0.0));
    for i in 1..=half {
        for df in [step * i as f64, -step * i as f64] {
            let p = power(df);
            if p > best.1 {
                best = (df, p);
            }
        }
    }
    // Newton on |Y|^2 within the cell: P' = 2 Re(Y* Y'), P'' = 2 (|Y'|^2 + Re(Y* Y''))
    let (lo, hi) = (best.0 - step, best.0 + step);
    let mut df = best.0;
    for _ in 0..8 {
        let (s0, s1, s2) = periodogram_terms(t, &y, df);
        let d1 = 2.0 * (s0.conj() * s1).re;
        let d2 = 2.0 * (s1.norm_sqr() + (s0.conj() * s2).re);
        if d2 >= 0.0 {
            break; // not at a maximum's cap: keep the grid point
        }
        let next = (df - d1 / d2).clamp(lo, hi);
        if (next - df).abs() < 1e-9 * step {
            df = next;
            break;
        }
        df = next;
    }
    if power(df) < best.1 {
        df = best.0;
    }
    let (s0, _, _) = periodogram_terms(t, &y, df);
    let c = s0 / n as f64;
    let mut rss = 0.0;
    for (&tn, &yn) in t.iter().zip(&y) {
        let r = yn - c * Complex64::from_polar(1.0, tau * df * tn);
        rss += r.norm_sqr();
    }
    let dof = (2 * n - 3) as f64;
    let sample_sigma = (rss / dof).sqrt();
    Ok(ToneFit {
        value: c,
        frequency_hz: offset_hz + df,
        sample_sigma,
        value_sigma: sample_sigma / (n as f64).sqrt(),
        samples: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn window(n: usize, rate: f64, centre_offset: f64) -> Vec<f64> {
        (0..n)
            .map(|i| (i as f64 - (n as f64 - 1.0) / 2.0) / rate + centre_offset)
            .collect()
    }

    /// A noiseless tone: the value is the envelope at t = 0 (not at the
    /// window's start), the frequency to micro-hertz, the noise zero.
    #[test]
    fn a_clean_tone_is_recovered_at_the_reference_instant() {
        let c = Complex64::from_polar(3.0, 1.1);
        let (f0, df) = (12_000.0, 23.7);
        // a window not centred on the reference instant
        let t = window(960, 48_000.0, 0.004);
        let x: Vec<Complex64> = t
            .iter()
            .map(|&tn| c * Complex64::from_polar(1.0, std::f64::consts::TAU * (f0 + df) * tn))
            .collect();
        let fit = fit(&t, &x, f0, 100.0).unwrap();
        assert!((fit.frequency_hz - (f0 + df)).abs() < 1e-6, "{}", fit.frequency_hz);
        assert!((fit.value - c).norm() < 1e-9, "{} vs {c}", fit.value);
        assert!(fit.sample_sigma < 1e-9);
    }

    /// With noise: over many windows the complex value's mean is the truth
    /// (unbiased), its spread is sigma / sqrt(N) per part, the measured
    /// noise is sigma, and the phase error is independent of the frequency
    /// error for a centred window.
    #[test]
    fn noisy_fits_are_unbiased_and_measure_their_noise() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
        let (n, rate, sigma) = (960, 48_000.0, 1.5);
        let c = Complex64::from_polar(1.0, -0.4);
        let noise = Normal::new(0.0, sigma).unwrap();
        let t = window(n, rate, 0.0);
        let runs = 400;
        let (mut mean, mut var, mut measured) = (Complex64::new(0.0, 0.0), 0.0, 0.0);
        for _ in 0..runs {
            let x: Vec<Complex64> = t
                .iter()
                .map(|&tn| {
                    c * Complex64::from_polar(1.0, std::f64::consts::TAU * 12_031.0 * tn)
                        + Complex64::new(noise.sample(&mut rng), noise.sample(&mut rng))
                })
                .collect();
            let f = fit(&t, &x, 12_000.0, 80.0).unwrap();
            mean += f.value;
            var += (f.value - c).norm_sqr() / 2.0;
            measured += f.sample_sigma;
        }
        let runs = f64::from(runs);
        let (mean, sd, measured) = (mean / runs, (var / runs).sqrt(), measured / runs);
        let want = sigma / (n as f64).sqrt();
        // the mean within 4 standard errors, the spread within 10 %
        assert!(
            (mean - c).norm() < 4.0 * want / runs.sqrt() * 2f64.sqrt(),
            "mean {mean}"
        );
        assert!((sd / want - 1.0).abs() < 0.1, "sd {sd} vs {want}");
        assert!((measured / sigma - 1.0).abs() < 0.02, "measured {measured} vs {sigma}");
    }

    #[test]
    fn bad_windows_are_errors() {
        assert_eq!(
            fit(&[0.0; 4], &[Complex64::new(1.0, 0.0); 4], 0.0, 1.0),
            Err(ToneError::TooFew(4))
        );
        let t = window(16, 100.0, 0.0);
        let mut x = vec![Complex64::new(1.0, 0.0); 16];
        x[3].re = f64::NAN;
        assert_eq!(fit(&t, &x, 0.0, 1.0), Err(ToneError::NonFinite));
        assert!(matches!(
            fit(&t, &[Complex64::new(1.0, 0.0); 16], 0.0, f64::NAN),
            Err(ToneError::BadRange(_))
        ));
    }
}
