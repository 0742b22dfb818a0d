//! Pass/fail tables shared by `react check-rig` and `react faults`: a row per check
//! (measured against expected), the bar real-time rows are held to, and the printing.

use serde_json::json;

/// Which bar the real-time rows are held to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Judging {
    /// The rig PC (release builds, nothing else running): every row judged, the real-time
    /// ones included.
    RigPc,
    /// A rehearsal on a machine that is not the rig PC (a laptop, a CI runner, debug
    /// builds): real-time rows (latencies, milliseconds to neutral) are measured and
    /// shown, not judged. Speeds are measured by the `react bench` commands.
    NoTiming,
}

impl Judging {
    /// A real-time row: judged by `pass` on the rig PC, shown only in a rehearsal.
    pub fn timed(self, name: impl Into<String>, pass: bool, measured: String, expected: &str) -> Check {
        match self {
            Judging::RigPc => check(name, pass, measured, expected),
            Judging::NoTiming => Check {
                name: name.into(),
                pass: None,
                measured,
                expected: format!("{expected} (not judged: --no-timing)"),
            },
        }
    }
}

/// One row of a table.
#[derive(Debug, Clone)]
pub struct Check {
    pub name: String,
    /// None: not applicable or not judged (skip).
    pub pass: Option<bool>,
    pub measured: String,
    pub expected: String,
}

impl Check {
    pub fn verdict(&self) -> &'static str {
        match self.pass {
            Some(true) => "pass",
            Some(false) => "fail",
            None => "skip",
        }
    }
}

pub fn check(name: impl Into<String>, pass: bool, measured: String, expected: &str) -> Check {
    Check { name: name.into(), pass: Some(pass), measured, expected: expected.into() }
}

/// Prints the table (or one JSON object per row, each with `context`'s fields) and the
/// summary line; returns whether no row failed.
pub fn print(
    title: &str,
    rows: &[Check],
    context: &serde_json::Map<String, serde_json::Value>,
    json_out: bool,
) -> bool {
    let failed = rows.iter().filter(|r| r.pass == Some(false)).count();
    if json_out {
        for r in rows {
            let mut o = context.clone();
            o.insert("check".into(), json!(r.name));
            o.insert("result".into(), json!(r.verdict()));
            o.insert("measured".into(), json!(r.measured));
            o.insert("expected".into(), json!(r.expected));
            println!("{}", serde_json::Value::Object(o));
        }
        return failed == 0;
    }
    let width = rows.iter().map(|r| r.name.chars().count()).max().unwrap_or(0).max(5);
    println!("{title}");
    println!("{:<width$} {:<6} {:<58} expected", "check", "result", "measured");
    for r in rows {
        println!("{:<width$} {:<6} {:<58} {}", r.name, r.verdict().to_uppercase(), r.measured, r.expected);
    }
    println!("{}", if failed == 0 { "all checks passed".to_string() } else { format!("{failed} check(s) FAILED") });
    failed == 0
}

/// The rows as a Markdown table (for the README and run folders).
pub fn markdown(rows: &[Check]) -> String {
    let mut s = String::from("| check | expected | measured | result |\n|---|---|---|---|\n");
    for r in rows {
        s.push_str(&format!("| {} | {} | {} | {} |\n", r.name, r.expected, r.measured, r.verdict()));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rehearsal_shows_a_timed_row_without_judging_it() {
        let rig = Judging::RigPc.timed("t", false, "9 ms".into(), "< 8 ms");
        let rehearsal = Judging::NoTiming.timed("t", false, "9 ms".into(), "< 8 ms");
        assert_eq!((rig.verdict(), rehearsal.verdict()), ("fail", "skip"));
        assert!(rehearsal.expected.ends_with("(not judged: --no-timing)"));
        assert_eq!(markdown(&[rig]).lines().nth(2), Some("| t | < 8 ms | 9 ms | fail |"));
    }
}
