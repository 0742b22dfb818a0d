//! Elementary statistics on sampled signals: means, standard deviations, the trailing
//! moving mean of the figures (0.6 s on drag), histogram densities and the switching count
//! of a bistable signal. Plain slices in, plain numbers out; these never fail (an empty
//! input gives NaN where a number has no meaning).

use crate::AnalysisError;

/// Trailing moving mean over `n` samples: `out[i]` is the mean of `x[i+1-n ..= i]`, the
/// first `n − 1` outputs averaging what exists. `n = 0` is treated as 1. Units of `x`.
pub fn moving_mean(x: &[f64], n: usize) -> Vec<f64> {
    let n = n.max(1);
    let mut out = Vec::with_capacity(x.len());
    let mut sum = 0.0;
    for i in 0..x.len() {
        sum += x[i];
        if i >= n {
            sum -= x[i - n];
        }
        out.push(sum / (i + 1).min(n) as f64);
    }
    out
}

/// Number of samples in a moving-mean window of `window_s` seconds at sample interval
/// `dt_s` seconds (rounded, at least 1): 0.6 s at 100 Hz is 60 samples.
pub fn moving_mean_window(window_s: f64, dt_s: f64) -> Result<usize, AnalysisError> {
    AnalysisError::check_positive("moving-mean window (s)", window_s)?;
    AnalysisError::check_positive("sample interval dt (s)", dt_s)?;
    Ok(((window_s / dt_s).round() as usize).max(1))
}

/// The signal with each non-finite sample replaced by the last finite one before it (the
/// first finite value before that); `None` when no sample is finite.
pub fn hold_gaps(x: &[f64]) -> Option<Vec<f64>> {
    let mut last = *x.iter().find(|v| v.is_finite())?;
    Some(
        x.iter()
            .map(|v| {
                if v.is_finite() {
                    last = *v;
                }
                last
            })
            .collect(),
    )
}

/// Arithmetic mean; NaN for an empty slice.
pub fn mean(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    x.iter().sum::<f64>() / x.len() as f64
}

/// Pearson correlation of two equally long series (NaN when either does not vary).
pub fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let (ma, mb) = (mean(a), mean(b));
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

/// Mean of the finite values only; `None` when there are none.
pub fn finite_mean(x: &[f64]) -> Option<f64> {
    let (sum, n) = x.iter().filter(|v| v.is_finite()).fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// Population standard deviation (divides by `n`); NaN for an empty slice.
pub fn std_dev(x: &[f64]) -> f64 {
    let m = mean(x);
    (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / x.len().max(1) as f64).sqrt()
}

/// Sample standard deviation (divides by `n − 1`), the spread quoted over repeats;
/// 0 for a single value, NaN for an empty slice.
pub fn sample_std(x: &[f64]) -> f64 {
    match x.len() {
        0 => f64::NAN,
        1 => 0.0,
        n => {
            let m = mean(x);
            (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (n - 1) as f64).sqrt()
        }
    }
}

/// Histogram density on `bins` equal bins over `[lo, hi)` (values outside, and NaN, are
/// ignored): integrates to 1 over the range when any value falls in it. Units: 1/units of x.
pub fn density(x: &[f64], lo: f64, hi: f64, bins: usize) -> Vec<f64> {
    let mut h = vec![0.0; bins];
    if bins == 0 || hi.is_nan() || lo.is_nan() || hi <= lo {
        return h;
    }
    let w = (hi - lo) / bins as f64;
    let mut n = 0usize;
    for v in x {
        if *v >= lo && *v < hi {
            h[(((v - lo) / w) as usize).min(bins - 1)] += 1.0;
            n += 1;
        }
    }
    for c in &mut h {
        *c /= (n.max(1) as f64) * w;
    }
    h
}

/// Switches of a bistable signal with hysteresis: a switch is counted when the signal
/// goes from below `-threshold` to above `threshold` or back. Returns the switch times
/// (sample indices).
pub fn switches(x: &[f64], threshold: f64) -> Vec<usize> {
    let mut state = 0i8;
    let mut out = Vec::new();
    for (i, v) in x.iter().enumerate() {
        let s = if *v > threshold {
            1
        } else if *v < -threshold {
            -1
        } else {
            continue;
        };
        if state != 0 && s != state {
            out.push(i);
        }
        state = s;
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn moving_mean_and_switches() {
        assert_eq!(moving_mean(&[1.0, 3.0, 5.0, 7.0], 2), vec![1.0, 2.0, 4.0, 6.0]);
        let x = [-1.0, -0.9, 0.1, 0.9, 1.0, 0.2, -0.95, -1.0, 0.3];
        assert_eq!(switches(&x, 0.5), vec![3, 6]);
        let d = density(&[0.1, 0.2, 0.6], 0.0, 1.0, 2);
        assert!((d[0] - 4.0 / 3.0).abs() < 1e-12 && (d[1] - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn the_figures_0_6_s_moving_mean_lags_a_ramp_by_half_a_window() {
        let dt = 0.01;
        let n = moving_mean_window(0.6, dt).expect("valid");
        assert_eq!(n, 60);
        // A step reaches its new level exactly one window after it happens.
        let step: Vec<f64> = (0..200).map(|i| if i >= 100 { 1.0 } else { 0.0 }).collect();
        let m = moving_mean(&step, n);
        assert!((m[100] - 1.0 / 60.0).abs() < 1e-12);
        assert!((m[158] - 59.0 / 60.0).abs() < 1e-12);
        assert!((m[159] - 1.0).abs() < 1e-12);
        // A ramp of slope s (per second) is delayed by (n − 1)/2 samples once the window is full.
        let ramp: Vec<f64> = (0..300).map(|i| 2.0 * i as f64 * dt).collect();
        let m = moving_mean(&ramp, n);
        for (i, v) in m.iter().enumerate().skip(60) {
            assert!((v - 2.0 * (i as f64 - 29.5) * dt).abs() < 1e-9);
        }
        assert!(moving_mean_window(0.0, dt).is_err() && moving_mean_window(0.6, f64::NAN).is_err());
    }

    #[test]
    fn spreads_and_finite_means() {
        assert!((sample_std(&[1.0, 2.0, 3.0, 4.0]) - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(sample_std(&[3.0]), 0.0);
        assert!(sample_std(&[]).is_nan() && mean(&[]).is_nan());
        assert!((std_dev(&[1.0, 3.0]) - 1.0).abs() < 1e-12);
        assert_eq!(finite_mean(&[1.0, f64::NAN, 3.0]), Some(2.0));
        assert_eq!(finite_mean(&[f64::NAN]), None);
        assert_eq!(hold_gaps(&[f64::NAN, 2.0, f64::INFINITY, 3.0]), Some(vec![2.0, 2.0, 2.0, 3.0]));
        assert_eq!(hold_gaps(&[f64::NAN]), None);
        assert_eq!(density(&[1.0], 1.0, 1.0, 3), vec![0.0; 3]);
    }
}
