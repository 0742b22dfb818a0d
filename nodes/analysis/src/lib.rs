//! Analysis for REACT-rs: the numbers and figures of the simulator's calibration, the
//! benchmark report and notebooks. Spectra (Welch PSD, premultiplied, Strouhal axis),
//! the paper's benchmark metrics (ΔD, ΔP, St_max, actuation power, cumulative and net
//! energy, the symmetric and antisymmetric actuation and how it follows CoP_z), POD and
//! turbulence statistics of PIV bursts, PNG figures with an embedded font,
//! and the benchmark table in Markdown (render and parse).
//!
//! Plain `f64` slices and plain structs in, numbers and figures out: this crate depends on
//! no bus, message or tensor crate, only on numerics (rustfft, nalgebra), plotters, serde
//! (derives on the result structs) and thiserror. Fallible input gives an
//! [`AnalysisError`] that names what was wrong, never a panic.

#![warn(missing_docs)]

pub mod actuation;
mod error;
pub mod evaluation;
pub mod figures;
pub mod flow;
pub mod holdcurve;
pub mod metrics;
pub mod phase;
pub mod pod;
pub mod signal;
pub mod spectra;
pub mod table;

pub use error::AnalysisError;
pub use signal::{
    correlation, density, finite_mean, hold_gaps, mean, moving_mean, moving_mean_window, sample_std, std_dev, switches,
};
pub use spectra::{band_means, peak_frequency, psd, Spectrum};
