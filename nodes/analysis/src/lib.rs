//! Signal analysis shared by the simulator's calibration, the report and notebooks:
//! Welch PSD, moving means, densities, switching statistics.
//!
//! Plain `f64` slices in, plain numbers out. No bus, no tensors.

pub mod plot;

use rustfft::{num_complex::Complex, FftPlanner};

/// One-sided power spectral density by Welch's method (Hann window, 50 % overlap,
/// mean removed per segment). Returns `(frequencies, psd)` in units²/Hz, or `None` when
/// the record is shorter than one segment.
pub fn welch_psd(x: &[f64], fs: f64, nperseg: usize) -> Option<(Vec<f64>, Vec<f64>)> {
    if nperseg < 8 || x.len() < nperseg || fs <= 0.0 {
        return None;
    }
    let window: Vec<f64> =
        (0..nperseg).map(|i| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / nperseg as f64).cos()).collect();
    let wss: f64 = window.iter().map(|w| w * w).sum();
    let fft = FftPlanner::new().plan_fft_forward(nperseg);
    let nfreq = nperseg / 2 + 1;
    let mut acc = vec![0.0; nfreq];
    let mut buf = vec![Complex::new(0.0, 0.0); nperseg];
    let step = nperseg / 2;
    let mut segments = 0usize;
    let mut start = 0;
    while start + nperseg <= x.len() {
        let seg = &x[start..start + nperseg];
        let mean = seg.iter().sum::<f64>() / nperseg as f64;
        for ((b, v), w) in buf.iter_mut().zip(seg).zip(&window) {
            *b = Complex::new((v - mean) * w, 0.0);
        }
        fft.process(&mut buf);
        for (a, b) in acc.iter_mut().zip(&buf) {
            *a += b.norm_sqr();
        }
        segments += 1;
        start += step;
    }
    let scale = 1.0 / (fs * wss * segments as f64);
    let psd: Vec<f64> = acc
        .iter()
        .enumerate()
        .map(|(k, a)| {
            let one_sided = if k == 0 || (nperseg.is_multiple_of(2) && k == nfreq - 1) { 1.0 } else { 2.0 };
            a * scale * one_sided
        })
        .collect();
    let freqs = (0..nfreq).map(|k| k as f64 * fs / nperseg as f64).collect();
    Some((freqs, psd))
}

/// Centred-free trailing moving mean over `n` samples (the first `n-1` use what exists).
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

pub fn mean(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    x.iter().sum::<f64>() / x.len() as f64
}

pub fn std_dev(x: &[f64]) -> f64 {
    let m = mean(x);
    (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / x.len().max(1) as f64).sqrt()
}

/// Histogram density on `bins` equal bins over `[lo, hi]` (values outside are ignored).
pub fn density(x: &[f64], lo: f64, hi: f64, bins: usize) -> Vec<f64> {
    let mut h = vec![0.0; bins];
    let w = (hi - lo) / bins as f64;
    let mut n = 0usize;
    for v in x {
        if *v >= lo && *v < hi {
            h[((v - lo) / w) as usize % bins] += 1.0;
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

/// Frequency of the largest PSD value within `[f_lo, f_hi]`.
pub fn peak_frequency(freqs: &[f64], psd: &[f64], f_lo: f64, f_hi: f64) -> Option<f64> {
    freqs.iter().zip(psd).filter(|(f, _)| **f >= f_lo && **f <= f_hi).max_by(|a, b| a.1.total_cmp(b.1)).map(|(f, _)| *f)
}

/// Mean of `psd` over log-spaced bands `edges[i]..edges[i+1]` (NaN for an empty band).
pub fn band_means(freqs: &[f64], psd: &[f64], edges: &[f64]) -> Vec<f64> {
    edges
        .windows(2)
        .map(|e| {
            let vals: Vec<f64> =
                freqs.iter().zip(psd).filter(|(f, _)| **f >= e[0] && **f < e[1]).map(|(_, p)| *p).collect();
            if vals.is_empty() {
                f64::NAN
            } else {
                mean(&vals)
            }
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn welch_finds_a_sine_and_preserves_power() {
        let fs = 100.0;
        let x: Vec<f64> = (0..20_000).map(|i| (2.0 * std::f64::consts::PI * 7.0 * i as f64 / fs).sin()).collect();
        let (f, p) = welch_psd(&x, fs, 1024).expect("long enough");
        let peak = peak_frequency(&f, &p, 1.0, 40.0).expect("peak");
        assert!((peak - 7.0).abs() < 0.1, "{peak}");
        // Parseval: the integral of the PSD is the variance (0.5 for a unit sine).
        let df = f[1] - f[0];
        let power: f64 = p.iter().sum::<f64>() * df;
        assert!((power - 0.5).abs() < 0.02, "{power}");
        assert!(welch_psd(&x[..10], fs, 1024).is_none());
    }

    #[test]
    fn moving_mean_and_switches() {
        assert_eq!(moving_mean(&[1.0, 3.0, 5.0, 7.0], 2), vec![1.0, 2.0, 4.0, 6.0]);
        let x = [-1.0, -0.9, 0.1, 0.9, 1.0, 0.2, -0.95, -1.0, 0.3];
        assert_eq!(switches(&x, 0.5), vec![3, 6]);
        let d = density(&[0.1, 0.2, 0.6], 0.0, 1.0, 2);
        assert!((d[0] - 4.0 / 3.0).abs() < 1e-12 && (d[1] - 2.0 / 3.0).abs() < 1e-12);
    }
}
