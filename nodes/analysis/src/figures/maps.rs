//! Colour maps on the base and in the wake: per-tap values at their (z, h) positions
//! (paper Fig. 2h–i: Δ mean Cp and Δ std Cp) and PIV fields on the x–z grid (mean, POD
//! modes, TKE, production; Fig. 4), each panel with its own colour bar. Values that change
//! sign use a diverging blue–white–red map centred on zero, others a sequential one.

use std::path::Path;

use plotters::prelude::*;

use super::draw::{finite_range, grid_cells, render, Area, ColourScale, Msg};
use crate::flow::Grid;
use crate::AnalysisError;

/// Where the taps are on the base, seen from behind (`react_messages::rig::Tap`).
#[derive(Debug, Clone, PartialEq)]
pub struct TapLayout {
    /// Spanwise positions z, m from the base centre (+ towards the right flap).
    pub z_m: Vec<f64>,
    /// Vertical positions (the paper's y; the rig's `h_m`), m from the base centre.
    pub h_m: Vec<f64>,
}

/// One map of per-tap values.
#[derive(Debug, Clone, PartialEq)]
pub struct TapMap {
    /// Panel caption (e.g. "Δ mean Cp (%)").
    pub title: String,
    /// Colour-bar description with units.
    pub unit: String,
    /// One value per tap, in layout order (NaN drawn grey).
    pub values: Vec<f64>,
}

/// One map of a field on the PIV grid.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldMap {
    /// Panel caption (e.g. "TKE, uncontrolled").
    pub title: String,
    /// Colour-bar description with units.
    pub unit: String,
    /// One value per grid point, `index = ix·nz + iz` (NaN drawn grey).
    pub values: Vec<f64>,
}

/// A filled rectangle `[x0, x1] × [y0, y1]` with a value.
type Cell = (f64, f64, f64, f64, f64);

struct Heat<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    unit: &'a str,
    x: (f64, f64),
    y: (f64, f64),
    scale: ColourScale,
    cells: Vec<Cell>,
}

fn heat_panel(area: &Area<'_>, h: &Heat<'_>) -> Result<(), String> {
    let (w, _) = area.dim_in_pixel();
    let (main, bar) = area.split_horizontally(w.saturating_sub(110).max(1));
    let mut chart = ChartBuilder::on(&main)
        .caption(h.title, ("sans-serif", 17))
        .margin(10)
        .x_label_area_size(38)
        .y_label_area_size(62)
        .build_cartesian_2d(h.x.0..h.x.1, h.y.0..h.y.1)
        .msg()?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(h.x_label)
        .y_desc(h.y_label)
        .label_style(("sans-serif", 12))
        .draw()
        .msg()?;
    chart
        .draw_series(
            h.cells
                .iter()
                .map(|(x0, x1, y0, y1, v)| Rectangle::new([(*x0, *y0), (*x1, *y1)], h.scale.colour(*v).filled())),
        )
        .msg()?;
    // The colour bar: 128 steps of the scale with its value axis on the right.
    let mut cb = ChartBuilder::on(&bar)
        .margin_top(40)
        .margin_bottom(48)
        .margin_right(6)
        .set_label_area_size(LabelAreaPosition::Right, 62)
        .build_cartesian_2d(0.0f64..1.0, h.scale.lo..h.scale.hi)
        .msg()?;
    cb.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_desc(h.unit)
        .y_labels(6)
        .label_style(("sans-serif", 12))
        .draw()
        .msg()?;
    let steps = 128;
    let dv = (h.scale.hi - h.scale.lo) / steps as f64;
    cb.draw_series((0..steps).map(|i| {
        let v0 = h.scale.lo + i as f64 * dv;
        Rectangle::new([(0.0, v0), (1.0, v0 + dv)], h.scale.colour(v0 + 0.5 * dv).filled())
    }))
    .msg()?;
    Ok(())
}

/// Distinct sorted values of `a` and half the smallest gap between them (or of `fallback`).
fn half_gap(a: &[f64], fallback: f64) -> f64 {
    let mut v: Vec<f64> = a.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    v.dedup_by(|x, y| (*x - *y).abs() < 1e-9);
    let gap = v.windows(2).map(|w| w[1] - w[0]).fold(f64::INFINITY, f64::min);
    if gap.is_finite() && gap > 0.0 {
        0.5 * gap
    } else {
        0.5 * fallback
    }
}

fn draw_maps<'a>(
    path: &Path,
    n: usize,
    cols: usize,
    mut heat: impl FnMut(usize) -> Result<Heat<'a>, AnalysisError>,
) -> Result<(), AnalysisError> {
    let cols = cols.clamp(1, n);
    let rows = n.div_ceil(cols) as u32;
    let heats = (0..n).map(&mut heat).collect::<Result<Vec<_>, _>>()?;
    render(path, (620 * cols as u32, 440 * rows), |root| {
        for (h, area) in heats.iter().zip(grid_cells(root, n, cols)) {
            heat_panel(&area, h)?;
        }
        Ok(())
    })
}

/// Per-tap maps in `cols` columns, each tap a cell centred on its position, z across and
/// h up (as seen from behind the body). Errors: no map, layout lengths that differ or
/// hold a non-finite coordinate, a map of the wrong length or without a finite value.
pub fn tap_maps_png(
    path: impl AsRef<Path>,
    layout: &TapLayout,
    maps: &[TapMap],
    cols: usize,
) -> Result<(), AnalysisError> {
    if maps.is_empty() {
        return Err(AnalysisError::empty("tap maps"));
    }
    AnalysisError::check_all_finite("tap layout z_m", &layout.z_m)?;
    if layout.h_m.len() != layout.z_m.len() {
        return Err(AnalysisError::length("tap layout h_m", layout.h_m.len(), layout.z_m.len()));
    }
    AnalysisError::check_all_finite("tap layout h_m", &layout.h_m)?;
    for m in maps {
        if m.values.len() != layout.z_m.len() {
            return Err(AnalysisError::length(format!("tap map {:?}", m.title), m.values.len(), layout.z_m.len()));
        }
        AnalysisError::check_some_finite(&format!("tap map {:?}", m.title), &m.values)?;
    }
    let (zr, hr) = (finite_range(layout.z_m.iter().copied()), finite_range(layout.h_m.iter().copied()));
    let ((z0, z1), (h0, h1)) = (zr.unwrap_or((0.0, 0.0)), hr.unwrap_or((0.0, 0.0)));
    let (dz, dh) = (half_gap(&layout.z_m, (z1 - z0).max(0.02)), half_gap(&layout.h_m, (h1 - h0).max(0.02)));
    draw_maps(path.as_ref(), maps.len(), cols, |i| {
        let m = &maps[i];
        let scale = ColourScale::for_values(&m.values, true).ok_or_else(|| AnalysisError::not_finite(&m.title))?;
        Ok(Heat {
            title: &m.title,
            x_label: "z (m)",
            y_label: "h (m)",
            unit: &m.unit,
            x: (z0 - dz, z1 + dz),
            y: (h0 - dh, h1 + dh),
            scale,
            cells: layout
                .z_m
                .iter()
                .zip(&layout.h_m)
                .zip(&m.values)
                .map(|((z, h), v)| (z - dz, z + dz, h - dh, h + dh, *v))
                .collect(),
        })
    })
}

/// Cell edges of a (possibly non-uniform) axis: midpoints between stations, the ends
/// extended by half the neighbouring gap.
fn edges(a: &[f64]) -> Vec<f64> {
    if a.len() == 1 {
        return vec![a[0] - 0.5, a[0] + 0.5];
    }
    let mut e = Vec::with_capacity(a.len() + 1);
    e.push(a[0] - 0.5 * (a[1] - a[0]));
    e.extend(a.windows(2).map(|w| 0.5 * (w[0] + w[1])));
    e.push(a[a.len() - 1] + 0.5 * (a[a.len() - 1] - a[a.len() - 2]));
    e
}

/// PIV field maps on `grid` in `cols` columns, x (streamwise) across and z (spanwise) up.
/// Errors: no map, a map of the wrong length or without a finite value.
pub fn field_maps_png(
    path: impl AsRef<Path>,
    grid: &Grid,
    maps: &[FieldMap],
    cols: usize,
) -> Result<(), AnalysisError> {
    if maps.is_empty() {
        return Err(AnalysisError::empty("field maps"));
    }
    for m in maps {
        grid.check(&format!("field map {:?}", m.title), &m.values)?;
        AnalysisError::check_some_finite(&format!("field map {:?}", m.title), &m.values)?;
    }
    let (ex, ez) = (edges(&grid.x_m), edges(&grid.z_m));
    let x = (ex[0], ex[ex.len() - 1]);
    let z = (ez[0], ez[ez.len() - 1]);
    draw_maps(path.as_ref(), maps.len(), cols, |i| {
        let m = &maps[i];
        let scale = ColourScale::for_values(&m.values, false).ok_or_else(|| AnalysisError::not_finite(&m.title))?;
        let mut cells = Vec::with_capacity(grid.cells());
        for ix in 0..grid.nx() {
            for iz in 0..grid.nz() {
                cells.push((ex[ix], ex[ix + 1], ez[iz], ez[iz + 1], m.values[grid.index(ix, iz)]));
            }
        }
        Ok(Heat { title: &m.title, x_label: "x (m)", y_label: "z (m)", unit: &m.unit, x, y: z, scale, cells })
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::figures::testing::assert_png;

    #[test]
    fn tap_maps_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("taps.png");
        let (mut z, mut h) = (Vec::new(), Vec::new());
        for row in 0..8 {
            for col in 0..8 {
                z.push(((col as f64 + 0.5) / 8.0 - 0.5) * 0.216);
                h.push((0.5 - (row as f64 + 0.5) / 8.0) * 0.16);
            }
        }
        let layout = TapLayout { z_m: z.clone(), h_m: h.clone() };
        let mean: Vec<f64> = z.iter().zip(&h).map(|(z, h)| 8.0 + 30.0 * z - 20.0 * h * h).collect();
        let mut std: Vec<f64> = z.iter().map(|z| -12.0 + 100.0 * z * z).collect();
        std[9] = f64::NAN;
        let maps = [
            TapMap { title: "Δ mean Cp".into(), unit: "%".into(), values: mean },
            TapMap { title: "Δ std Cp".into(), unit: "%".into(), values: std },
        ];
        tap_maps_png(&path, &layout, &maps, 2).expect("drawn");
        assert_png(&path);
        assert!(tap_maps_png(&path, &layout, &[], 2).is_err());
        let short = TapMap { values: vec![1.0; 63], ..maps[0].clone() };
        assert!(matches!(tap_maps_png(&path, &layout, &[short], 1), Err(AnalysisError::Length { .. })));
        let nan = TapMap { values: vec![f64::NAN; 64], ..maps[0].clone() };
        assert!(matches!(tap_maps_png(&path, &layout, &[nan], 1), Err(AnalysisError::NotFinite { .. })));
        let zero = TapMap { values: vec![0.0; 64], ..maps[0].clone() };
        tap_maps_png(dir.path().join("zero.png"), &layout, &[zero], 1).expect("a flat map still draws");
    }

    #[test]
    fn piv_field_maps_figure() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("piv.png");
        let grid = Grid::uniform(30, 24, 0.0, 0.0, 0.0043, 0.0108).expect("grid");
        let field = |f: &dyn Fn(f64, f64) -> f64| {
            let mut v = Vec::new();
            for ix in 0..grid.nx() {
                for iz in 0..grid.nz() {
                    v.push(f(grid.x_m[ix] / 0.13, grid.z_m[iz] / 0.26));
                }
            }
            v
        };
        let maps = [
            FieldMap {
                title: "mean u".into(),
                unit: "m/s".into(),
                values: field(&|x, z| 15.0 * (1.0 - (-(z - 0.5).powi(2) * 10.0).exp() * (1.0 - x))),
            },
            FieldMap {
                title: "mode 1 (u)".into(),
                unit: "1".into(),
                values: field(&|x, z| (3.0 * x).sin() * (6.0 * z).sin()),
            },
            FieldMap {
                title: "TKE".into(),
                unit: "m²/s²".into(),
                values: field(&|x, z| x * (-(z - 0.5).powi(2) * 20.0).exp()),
            },
        ];
        field_maps_png(&path, &grid, &maps, 3).expect("drawn");
        assert_png(&path);
        assert!(field_maps_png(&path, &grid, &[], 3).is_err());
        let short = FieldMap { values: vec![1.0; 10], ..maps[0].clone() };
        assert!(matches!(field_maps_png(&path, &grid, &[short], 1), Err(AnalysisError::Length { .. })));
        let nan = FieldMap { values: vec![f64::NAN; grid.cells()], ..maps[0].clone() };
        assert!(field_maps_png(&path, &grid, &[nan], 1).is_err());
        assert_eq!(edges(&[0.0, 1.0, 3.0]), vec![-0.5, 0.5, 2.0, 4.0]);
    }
}
