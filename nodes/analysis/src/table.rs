//! The benchmark table (paper, Table 1) in Markdown: one row per controller, each metric
//! as `mean ± std` over its repeats, and a parser that reads such a table back into
//! numbers (the system test checks the report's table with it).
//!
//! Format, columns found by header name (order free, unknown columns ignored):
//!
//! ```text
//! | Controller | n | St_max | ΔD (%) | ΔP (%) | P_act/P_saved (%) | E_net (J/10 min) |
//! |---|---:|---:|---:|---:|---:|---:|
//! | react | 3 | 0.021 ± 0.002 | -3.64 ± 0.09 | 7.20 ± 0.26 | 15.8 ± 1.2 | 372.4 ± 10.1 |
//! ```
//!
//! A cell is `mean ± std`, or `mean` for a single repeat, followed by ` (n=k)` when the
//! metric had fewer repeats than the row (St_max without actuation, P_act/P_saved without a
//! saving), or `n/a` when no repeat had it. ΔD is the change of drag (negative = reduction).

use crate::metrics::{Stat, Summary};
use crate::AnalysisError;

/// One controller's row: its name and the summary of its repeats.
#[derive(Debug, Clone, PartialEq)]
pub struct TableRow {
    /// Controller name (a `|` in it is escaped in the table).
    pub controller: String,
    /// The metrics over its repeats.
    pub summary: Summary,
}

/// Header of each column, with the decimals printed.
const COLUMNS: [(&str, usize); 5] =
    [("St_max", 3), ("ΔD (%)", 2), ("ΔP (%)", 2), ("P_act/P_saved (%)", 1), ("E_net (J/10 min)", 1)];

fn metrics(s: &Summary) -> [Option<Stat>; 5] {
    [s.st_max, s.delta_drag_pct, s.delta_pressure_pct, s.actuation_pct_of_saved, s.e_net_10min_j]
}

/// One table cell: `mean ± std` (just the mean for one repeat), `(n=k)` when the metric
/// had fewer repeats than the row.
pub fn cell(stat: Option<Stat>, row_n: usize, decimals: usize) -> String {
    match stat {
        Some(s) if s.mean.is_finite() && s.std.is_finite() => {
            let mut c = if s.n > 1 {
                format!("{:.*} ± {:.*}", decimals, s.mean, decimals, s.std)
            } else {
                format!("{:.*}", decimals, s.mean)
            };
            if s.n != row_n {
                c.push_str(&format!(" (n={})", s.n));
            }
            c
        }
        _ => "n/a".into(),
    }
}

/// The benchmark table in Markdown (header, alignment row, one line per row, trailing newline).
pub fn render_table(rows: &[TableRow]) -> String {
    let mut out = String::from("| Controller | n |");
    for (h, _) in COLUMNS {
        out.push_str(&format!(" {h} |"));
    }
    out.push_str("\n|---|---:|");
    out.push_str(&"---:|".repeat(COLUMNS.len()));
    out.push('\n');
    for r in rows {
        out.push_str(&format!("| {} | {} |", r.controller.replace('|', "\\|"), r.summary.n));
        for (stat, (_, decimals)) in metrics(&r.summary).into_iter().zip(COLUMNS) {
            out.push_str(&format!(" {} |", cell(stat, r.summary.n, decimals)));
        }
        out.push('\n');
    }
    out
}

fn split_row(line: &str) -> Vec<String> {
    let t = line.trim();
    let t = t.strip_prefix('|').unwrap_or(t);
    let t = t.strip_suffix('|').filter(|s| !s.ends_with('\\')).unwrap_or(t);
    let mut cells = Vec::new();
    let mut cur = String::new();
    let mut chars = t.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\\' if chars.peek() == Some(&'|') => {
                chars.next();
                cur.push('|');
            }
            '|' => cells.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    cells.push(cur);
    cells.into_iter().map(|s| s.trim().to_string()).collect()
}

fn number(line: usize, what: &str, s: &str) -> Result<f64, AnalysisError> {
    let v: f64 = s
        .trim()
        .replace('−', "-")
        .parse()
        .map_err(|_| AnalysisError::Table { line, why: format!("{what}: {s:?} is not a number") })?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(AnalysisError::Table { line, why: format!("{what}: {s:?} is not finite") })
    }
}

fn parse_cell(line: usize, what: &str, s: &str, row_n: usize) -> Result<Option<Stat>, AnalysisError> {
    let s = s.trim();
    if s.eq_ignore_ascii_case("n/a") || s == "—" || s == "-" || s.is_empty() {
        return Ok(None);
    }
    let (body, n) = match s.rsplit_once("(n=") {
        Some((body, rest)) => {
            let k = rest.trim_end().strip_suffix(')').unwrap_or(rest);
            let n = k
                .trim()
                .parse::<usize>()
                .map_err(|_| AnalysisError::Table { line, why: format!("{what}: bad count in {s:?}") })?;
            (body.trim(), n)
        }
        None => (s, row_n),
    };
    let (mean, std) = match body.split_once('±').or_else(|| body.split_once("+/-")) {
        Some((m, sd)) => (number(line, what, m)?, number(line, what, sd)?),
        None => (number(line, what, body)?, 0.0),
    };
    Ok(Some(Stat { mean, std, n }))
}

/// Reads the first benchmark table in `markdown` (text before and after it is ignored).
/// Errors: no table with a `Controller` header, a missing column, a row with too few
/// cells, a value that is not a finite number.
pub fn parse_table(markdown: &str) -> Result<Vec<TableRow>, AnalysisError> {
    let lines: Vec<&str> = markdown.lines().collect();
    let start = lines
        .iter()
        .position(|l| {
            l.trim_start().starts_with('|')
                && split_row(l).first().is_some_and(|c| c.eq_ignore_ascii_case("controller"))
        })
        .ok_or(AnalysisError::Table { line: 1, why: "no table with a \"Controller\" column".into() })?;
    let header = split_row(lines[start]);
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h == name)
            .ok_or(AnalysisError::Table { line: start + 1, why: format!("no column {name:?}") })
    };
    let n_col = col("n")?;
    let metric_cols = COLUMNS.iter().map(|(h, _)| col(h)).collect::<Result<Vec<_>, _>>()?;
    let mut rows = Vec::new();
    for (i, l) in lines.iter().enumerate().skip(start + 1) {
        let line = i + 1;
        if !l.trim_start().starts_with('|') {
            break;
        }
        let cells = split_row(l);
        if cells.iter().all(|c| c.chars().all(|ch| matches!(ch, '-' | ':' | ' '))) {
            continue; // the alignment row
        }
        if cells.len() < header.len() {
            return Err(AnalysisError::Table {
                line,
                why: format!("{} cells, header has {}", cells.len(), header.len()),
            });
        }
        let n = cells[n_col]
            .parse::<usize>()
            .map_err(|_| AnalysisError::Table { line, why: format!("n: {:?} is not a count", cells[n_col]) })?;
        let mut m = [None; 5];
        for (k, c) in metric_cols.iter().enumerate() {
            m[k] = parse_cell(line, COLUMNS[k].0, &cells[*c], n)?;
        }
        rows.push(TableRow {
            controller: cells[0].clone(),
            summary: Summary {
                n,
                st_max: m[0],
                delta_drag_pct: m[1],
                delta_pressure_pct: m[2],
                actuation_pct_of_saved: m[3],
                e_net_10min_j: m[4],
            },
        });
    }
    Ok(rows)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn stat(mean: f64, std: f64, n: usize) -> Option<Stat> {
        Some(Stat { mean, std, n })
    }

    #[test]
    fn table_round_trips_within_the_printed_precision() {
        let rows = vec![
            TableRow {
                controller: "react".into(),
                summary: Summary {
                    n: 3,
                    st_max: stat(0.0213, 0.0021, 3),
                    delta_drag_pct: stat(-3.6412, 0.0934, 3),
                    delta_pressure_pct: stat(7.2049, 0.2561, 3),
                    actuation_pct_of_saved: stat(15.83, 1.17, 2),
                    e_net_10min_j: stat(372.44, 10.06, 3),
                },
            },
            TableRow {
                controller: "neutral | held".into(),
                summary: Summary {
                    n: 1,
                    st_max: None,
                    delta_drag_pct: stat(0.3, 0.0, 1),
                    delta_pressure_pct: stat(-0.5, 0.0, 1),
                    actuation_pct_of_saved: None,
                    e_net_10min_j: stat(-12.0, 0.0, 1),
                },
            },
        ];
        let md = render_table(&rows);
        assert!(
            md.contains("| react | 3 | 0.021 ± 0.002 | -3.64 ± 0.09 | 7.20 ± 0.26 | 15.8 ± 1.2 (n=2) | 372.4 ± 10.1 |"),
            "{md}"
        );
        let text = format!("# Report\n\nSome words.\n\n{md}\nMore words.\n");
        let back = parse_table(&text).expect("parses");
        assert_eq!(back.len(), 2);
        for (a, b) in rows.iter().zip(&back) {
            assert_eq!(a.controller, b.controller);
            assert_eq!(a.summary.n, b.summary.n);
            for ((x, y), (_, d)) in metrics(&a.summary).iter().zip(metrics(&b.summary)).zip(COLUMNS) {
                match (x, y) {
                    (Some(x), Some(y)) => {
                        let tol = 0.5 * 10f64.powi(-(d as i32)) + 1e-12;
                        assert!((x.mean - y.mean).abs() <= tol && (x.std - y.std).abs() <= tol, "{x:?} {y:?}");
                        assert_eq!(x.n, y.n);
                        assert!(y.mean.is_finite() && y.std.is_finite());
                    }
                    (None, None) => {}
                    other => panic!("mismatch {other:?}"),
                }
            }
        }
    }

    #[test]
    fn malformed_tables_are_errors() {
        assert!(parse_table("no table here").is_err());
        let header = "| Controller | n | St_max | ΔD (%) | ΔP (%) | P_act/P_saved (%) | E_net (J/10 min) |\n|---|---|---|---|---|---|---|\n";
        assert!(parse_table(&format!("{header}| a | 1 | 0.1 | x | 1 | 1 | 1 |\n")).is_err());
        assert!(parse_table(&format!("{header}| a | 1 | 0.1 |\n")).is_err());
        assert!(parse_table(&format!("{header}| a | 1 | 0.1 | inf | 1 | 1 | 1 |\n")).is_err());
        assert!(parse_table("| Controller | n |\n|---|---|\n").is_err());
        let ok =
            parse_table(&format!("{header}| a | 2 | 0.1 +/- 0.01 | −1.5 ± 0.2 | 1 | n/a | 3 |\n")).expect("parses");
        assert_eq!(ok[0].summary.delta_drag_pct, stat(-1.5, 0.2, 2));
        assert_eq!(ok[0].summary.actuation_pct_of_saved, None);
        assert_eq!(ok[0].summary.st_max, stat(0.1, 0.01, 2));
        assert!(parse_table(header).expect("empty table").is_empty());
    }
}
