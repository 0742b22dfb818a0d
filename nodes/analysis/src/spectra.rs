//! Spectra: one-sided Welch PSD (Hann window, 50 % overlap, mean removed per segment),
//! averaged over one or several records (PIV bursts); the premultiplied spectrum f·S(f)
//! the paper plots; the Strouhal axis St = f·W/U with W the base width (0.216 m,
//! SIMULATOR.md "Geometry and scaling"); and the dominant Strouhal number of a signal in a
//! band (the benchmark table's St_max).

use rustfft::{num_complex::Complex, FftPlanner};
use serde::{Deserialize, Serialize};

use crate::AnalysisError;

/// Longest Welch segment used when a caller does not choose: 4096 samples (0.024 Hz bins
/// at 100 Hz, St bins of 3.5·10⁻⁴ at 15 m/s on W = 0.216 m).
pub const DEFAULT_MAX_SEGMENT: usize = 4096;

/// A one-sided power spectral density.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spectrum {
    /// Bin frequencies, Hz, from 0 to the Nyquist frequency in steps of fs/nperseg.
    pub freq_hz: Vec<f64>,
    /// PSD, (units of the signal)²/Hz; its sum times the bin width is the signal's variance.
    pub psd: Vec<f64>,
    /// Number of Welch segments averaged.
    pub segments: usize,
}

impl Spectrum {
    /// Bin width, Hz.
    pub fn df_hz(&self) -> f64 {
        self.freq_hz.get(1).copied().unwrap_or(0.0) - self.freq_hz.first().copied().unwrap_or(0.0)
    }

    /// Premultiplied spectrum f·S(f), (units)², per bin (same length as `freq_hz`).
    pub fn premultiplied(&self) -> Vec<f64> {
        premultiplied(&self.freq_hz, &self.psd)
    }

    /// Integrated power Σ S·Δf over all bins, (units)²: the variance of the signal.
    pub fn power(&self) -> f64 {
        self.psd.iter().sum::<f64>() * self.df_hz()
    }

    /// Integrated power over the bins with `f_lo ≤ f ≤ f_hi` Hz, (units)².
    pub fn band_power(&self, f_lo: f64, f_hi: f64) -> f64 {
        let df = self.df_hz();
        self.freq_hz.iter().zip(&self.psd).filter(|(f, _)| **f >= f_lo && **f <= f_hi).map(|(_, p)| p * df).sum()
    }

    /// The frequency axis as Strouhal numbers St = f·W/U.
    pub fn strouhal(&self, width_m: f64, u_mps: f64) -> Result<Vec<f64>, AnalysisError> {
        strouhal_axis(&self.freq_hz, width_m, u_mps)
    }

    /// `(St, f·S(f))` points, the curve of the premultiplied-PSD figure.
    pub fn premultiplied_vs_strouhal(&self, width_m: f64, u_mps: f64) -> Result<Vec<(f64, f64)>, AnalysisError> {
        Ok(self.strouhal(width_m, u_mps)?.into_iter().zip(self.premultiplied()).collect())
    }

    /// Adds another spectrum on the same frequency axis bin by bin (the POD identity
    /// Φ = Σ Φ_{a_i}); the segment count is kept from `self`.
    pub fn add(&mut self, other: &Spectrum) -> Result<(), AnalysisError> {
        if other.freq_hz.len() != self.freq_hz.len() {
            return Err(AnalysisError::length("spectrum to add", other.freq_hz.len(), self.freq_hz.len()));
        }
        for (a, b) in self.psd.iter_mut().zip(&other.psd) {
            *a += b;
        }
        Ok(())
    }
}

/// Welch PSD of one signal sampled at `fs` Hz, with `nperseg` samples per segment.
/// Errors: empty or non-finite samples, `fs ≤ 0`, `nperseg < 8`, record shorter than a
/// segment.
pub fn psd(x: &[f64], fs: f64, nperseg: usize) -> Result<Spectrum, AnalysisError> {
    psd_records(&[x], fs, nperseg)
}

/// Welch PSD averaged over several records of one signal (e.g. consecutive PIV bursts):
/// segments never cross a record boundary; records shorter than `nperseg` are skipped.
/// Errors as [`psd`], and when no record holds a whole segment.
pub fn psd_records(records: &[&[f64]], fs: f64, nperseg: usize) -> Result<Spectrum, AnalysisError> {
    AnalysisError::check_positive("sampling rate fs (Hz)", fs)?;
    if nperseg < 8 {
        return Err(AnalysisError::invalid("nperseg", format!("must be at least 8, got {nperseg}")));
    }
    if records.iter().all(|r| r.is_empty()) {
        return Err(AnalysisError::empty("signal"));
    }
    for (i, r) in records.iter().enumerate() {
        if let Some(k) = r.iter().position(|v| !v.is_finite()) {
            return Err(AnalysisError::invalid("signal", format!("record {i} sample {k} is not finite")));
        }
    }
    let s = welch_records(records, fs, nperseg);
    if s.segments == 0 {
        let longest = records.iter().map(|r| r.len()).max().unwrap_or(0);
        return Err(AnalysisError::invalid(
            "signal",
            format!("longest record has {longest} samples, shorter than one segment of {nperseg}"),
        ));
    }
    Ok(s)
}

/// The segment length to use for `n` samples: the largest power of two not above
/// `min(n, max)`, at least 8 (callers check `n ≥ 8`).
pub fn segment_length(n: usize, max: usize) -> usize {
    let cap = n.min(max).max(8);
    1usize << (usize::BITS - 1 - cap.leading_zeros())
}

fn welch_records(records: &[&[f64]], fs: f64, nperseg: usize) -> Spectrum {
    let window: Vec<f64> =
        (0..nperseg).map(|i| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / nperseg as f64).cos()).collect();
    let wss: f64 = window.iter().map(|w| w * w).sum();
    let fft = FftPlanner::new().plan_fft_forward(nperseg);
    let nfreq = nperseg / 2 + 1;
    let mut acc = vec![0.0; nfreq];
    let mut buf = vec![Complex::new(0.0, 0.0); nperseg];
    let step = nperseg / 2;
    let mut segments = 0usize;
    for x in records {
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
    }
    let scale = 1.0 / (fs * wss * segments.max(1) as f64);
    let psd = acc
        .iter()
        .enumerate()
        .map(|(k, a)| {
            let one_sided = if k == 0 || (nperseg.is_multiple_of(2) && k == nfreq - 1) { 1.0 } else { 2.0 };
            a * scale * one_sided
        })
        .collect();
    let freq_hz = (0..nfreq).map(|k| k as f64 * fs / nperseg as f64).collect();
    Spectrum { freq_hz, psd, segments }
}

/// Premultiplied spectrum f·S(f) bin by bin, (units)² (lengths: the shorter of the two).
pub fn premultiplied(freqs: &[f64], psd: &[f64]) -> Vec<f64> {
    freqs.iter().zip(psd).map(|(f, p)| f * p).collect()
}

/// Strouhal number St = f·W/U of one frequency (Hz), length `width_m` (m), speed `u_mps`.
pub fn strouhal(freq_hz: f64, width_m: f64, u_mps: f64) -> f64 {
    freq_hz * width_m / u_mps
}

/// A frequency axis (Hz) as Strouhal numbers St = f·W/U. Errors unless W and U are > 0.
pub fn strouhal_axis(freqs: &[f64], width_m: f64, u_mps: f64) -> Result<Vec<f64>, AnalysisError> {
    AnalysisError::check_positive("length scale W (m)", width_m)?;
    AnalysisError::check_positive("free-stream speed U (m/s)", u_mps)?;
    Ok(freqs.iter().map(|f| strouhal(*f, width_m, u_mps)).collect())
}

/// Dominant Strouhal number of a signal within `[st_lo, st_hi]`: the St of the largest
/// premultiplied PSD value f·S(f) there (the premultiplied peak, as in the paper's
/// spectra: a low-passed command peaks at its corner, not at the lowest bin). The signal
/// is sampled at `fs` Hz; the Welch segment is [`segment_length`] of its length and
/// `max_segment`. `Ok(None)` when the band holds no bin or no power (a constant signal).
pub fn dominant_strouhal(
    x: &[f64],
    fs: f64,
    width_m: f64,
    u_mps: f64,
    band: (f64, f64),
    max_segment: usize,
) -> Result<Option<f64>, AnalysisError> {
    if x.len() < 8 {
        return Err(AnalysisError::invalid("signal", format!("{} samples, need at least 8", x.len())));
    }
    let s = psd(x, fs, segment_length(x.len(), max_segment))?;
    if is_flat(x) {
        return Ok(None);
    }
    dominant_strouhal_of(&s, width_m, u_mps, band)
}

/// Whether a signal is constant to rounding (range ≤ 10⁻¹² of its magnitude, or of 1).
pub(crate) fn is_flat(x: &[f64]) -> bool {
    let (lo, hi) = x.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
    hi - lo <= 1e-12 * lo.abs().max(hi.abs()).max(1.0)
}

/// [`dominant_strouhal`] on a spectrum already computed (`Ok(None)` when the band holds
/// no bin or only zeros).
pub fn dominant_strouhal_of(
    s: &Spectrum,
    width_m: f64,
    u_mps: f64,
    band: (f64, f64),
) -> Result<Option<f64>, AnalysisError> {
    let st = s.strouhal(width_m, u_mps)?;
    let pre = s.premultiplied();
    let best = st.iter().zip(&pre).filter(|(st, _)| **st >= band.0 && **st <= band.1).max_by(|a, b| a.1.total_cmp(b.1));
    Ok(best.filter(|(_, p)| **p > 0.0).map(|(st, _)| *st))
}

/// Frequency of the largest PSD value within `[f_lo, f_hi]`.
pub fn peak_frequency(freqs: &[f64], psd: &[f64], f_lo: f64, f_hi: f64) -> Option<f64> {
    freqs.iter().zip(psd).filter(|(f, _)| **f >= f_lo && **f <= f_hi).max_by(|a, b| a.1.total_cmp(b.1)).map(|(f, _)| *f)
}

/// Mean of `psd` over bands `edges[i]..edges[i+1]` (NaN for an empty band).
pub fn band_means(freqs: &[f64], psd: &[f64], edges: &[f64]) -> Vec<f64> {
    edges
        .windows(2)
        .map(|e| {
            let vals: Vec<f64> =
                freqs.iter().zip(psd).filter(|(f, _)| **f >= e[0] && **f < e[1]).map(|(_, p)| *p).collect();
            crate::mean(&vals)
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
pub(crate) mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Deterministic standard normal samples (xorshift64* and Box–Muller) for tests.
    pub(crate) fn normal(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed.max(1);
        let mut uniform = move || {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            ((s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        (0..n).map(|_| (-2.0 * uniform().ln()).sqrt() * (2.0 * PI * uniform()).cos()).collect()
    }

    #[test]
    fn welch_finds_a_sine_and_preserves_power() {
        let fs = 100.0;
        let x: Vec<f64> = (0..20_000).map(|i| (2.0 * PI * 7.0 * i as f64 / fs).sin()).collect();
        let s = psd(&x, fs, 1024).expect("long enough");
        let peak = peak_frequency(&s.freq_hz, &s.psd, 1.0, 40.0).expect("peak");
        assert!((peak - 7.0).abs() < 0.1, "{peak}");
        assert!(psd(&x[..10], fs, 1024).is_err());
    }

    #[test]
    fn a_sinusoid_peaks_at_its_frequency_with_power_a_squared_over_two() {
        let (fs, a, f0) = (100.0, 2.5, 3.3);
        let x: Vec<f64> = (0..30_000).map(|i| 0.7 + a * (2.0 * PI * f0 * i as f64 / fs + 0.4).sin()).collect();
        let s = psd(&x, fs, 2048).expect("valid");
        let peak = peak_frequency(&s.freq_hz, &s.psd, 0.5, 45.0).expect("peak");
        assert!((peak - f0).abs() <= s.df_hz(), "peak {peak} vs {f0}, bin {}", s.df_hz());
        let power = s.power();
        assert!((power / (a * a / 2.0) - 1.0).abs() < 0.02, "power {power} vs {}", a * a / 2.0);
        // The premultiplied peak is at the same bin for a line spectrum.
        let pre = s.premultiplied();
        let k = pre.iter().enumerate().max_by(|x, y| x.1.total_cmp(y.1)).map(|(k, _)| k).expect("bins");
        assert!((s.freq_hz[k] - f0).abs() <= s.df_hz());
    }

    #[test]
    fn white_noise_has_a_flat_level_of_variance_over_half_the_sampling_rate() {
        let (fs, sigma) = (100.0, 0.8);
        let x: Vec<f64> = normal(200_000, 7).into_iter().map(|v| sigma * v).collect();
        let s = psd(&x, fs, 256).expect("valid");
        let expected = sigma * sigma / (fs / 2.0);
        let interior = &s.psd[2..s.psd.len() - 2];
        let level = crate::mean(interior);
        assert!((level / expected - 1.0).abs() < 0.03, "level {level} vs {expected}");
        // Flat: every interior bin within 25 % of the level (≈ 780 segments averaged).
        assert!(interior.iter().all(|p| (p / expected - 1.0).abs() < 0.25));
    }

    #[test]
    fn strouhal_axis_and_dominant_actuation_strouhal_number() {
        let (w, u) = (0.216, 15.0);
        assert!((strouhal(7.0, w, u) - 0.1008).abs() < 1e-12);
        assert!(strouhal_axis(&[1.0], 0.0, u).is_err() && strouhal_axis(&[1.0], w, f64::NAN).is_err());
        // A command at St = 0.02 (1.39 Hz at 15 m/s) on top of white noise: found within a bin.
        let fs = 100.0;
        let f0 = 0.02 * u / w;
        let noise = normal(60_000, 3);
        let x: Vec<f64> = (0..60_000).map(|i| (2.0 * PI * f0 * i as f64 / fs).sin() + 0.3 * noise[i]).collect();
        let st = dominant_strouhal(&x, fs, w, u, (0.005, 1.0), DEFAULT_MAX_SEGMENT).expect("valid").expect("peak");
        let bin_st = fs / 4096.0 * w / u;
        assert!((st - 0.02).abs() <= bin_st, "{st}");
        // A constant command has no dominant frequency; bad input is an error.
        assert_eq!(dominant_strouhal(&[0.3; 1000], fs, w, u, (0.005, 1.0), 4096).expect("valid"), None);
        assert!(dominant_strouhal(&[1.0, f64::NAN, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], fs, w, u, (0.0, 1.0), 8).is_err());
        assert!(dominant_strouhal(&[1.0; 4], fs, w, u, (0.0, 1.0), 8).is_err());
    }

    #[test]
    fn records_average_without_crossing_boundaries() {
        let fs = 1000.0;
        let a: Vec<f64> = (0..512).map(|i| (2.0 * PI * 125.0 * i as f64 / fs).sin()).collect();
        let s = psd_records(&[&a, &a[..100], &a], fs, 256).expect("valid");
        assert_eq!(s.segments, 6);
        assert!((s.power() - 0.5).abs() < 0.02);
        assert!(psd_records(&[&a[..100]], fs, 256).is_err());
        assert!(psd_records(&[], fs, 256).is_err());
        assert_eq!(segment_length(60_000, 4096), 4096);
        assert_eq!(segment_length(3000, 4096), 2048);
        let mut t = s.clone();
        t.add(&s).expect("same axis");
        assert!((t.power() - 2.0 * s.power()).abs() < 1e-12);
    }
}
