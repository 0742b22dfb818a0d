//! Every PNG figure of the project, one plotting layer (plotters bitmap backend, embedded
//! DejaVu Sans): the simulator's line panels ([`panels_png`]) and the report's synchronised
//! time series with control-on shading, PDFs, premultiplied spectra against St, per-tap
//! and PIV field maps with a colour bar, error-bar sweeps, closed- versus open-loop
//! panels with a verdict, POD energy bars and the learning curve.
//!
//! Every function takes plain data and a path and returns an [`AnalysisError`](crate::AnalysisError): `Empty`
//! or `NotFinite` when there is nothing to draw, `Length` when series disagree, `Plot`
//! when the file cannot be written. Long series are thinned to a min/max envelope per
//! pixel column before drawing, so a 60 000-tick phase draws quickly and keeps its peaks.

mod charts;
mod draw;
mod maps;
mod timeseries;

pub use charts::{
    error_bars_png, learning_curve_png, mode_energy_bars_png, panels_png, pdf_png, premultiplied_psd_png, BarSet,
    ErrorPanel, ErrorSeries, LearningCurve, Panel, Samples,
};
pub use maps::{field_maps_png, tap_maps_png, FieldMap, TapLayout, TapMap};
pub use timeseries::{closed_vs_open_png, synced_timeseries_png, SyncedSeries, TracePanel};

/// One named curve.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text (empty: no legend entry).
    pub label: String,
    /// `(x, y)` points in drawing order, units of the axes.
    pub points: Vec<(f64, f64)>,
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
pub(crate) mod testing {
    /// Checks that `path` is a PNG of more than a few kB that decodes and is not one
    /// flat colour. With `REACT_ANALYSIS_FIGURES=DIR` set, the figure is also copied to DIR
    /// to be looked at.
    pub(crate) fn assert_png(path: &std::path::Path) {
        if let (Some(dir), Some(name)) = (std::env::var_os("REACT_ANALYSIS_FIGURES"), path.file_name()) {
            std::fs::copy(path, std::path::Path::new(&dir).join(name)).expect("copy figure");
        }
        let bytes = std::fs::read(path).expect("figure written");
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        assert!(bytes.len() > 4_000, "{} bytes only", bytes.len());
        let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = decoder.read_info().expect("PNG header");
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).expect("PNG data");
        let px = info.color_type.samples();
        let data = &buf[..info.buffer_size()];
        let first = &data[..px];
        let distinct = data.chunks(px).filter(|p| *p != first).count();
        assert!(distinct > 1000, "nearly flat image: {distinct} pixels differ from the first");
        let mut colours: Vec<&[u8]> = data.chunks(px).collect();
        colours.sort();
        colours.dedup();
        assert!(colours.len() > 8, "only {} colours", colours.len());
    }
}
