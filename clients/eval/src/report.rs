//! Reports of `trackbus eval` (serialised for `--json`) and their terminal
//! tables, in the shape of the papers' tables: seed 001 Table 1 (position
//! and orientation RMSE around the mean per axis, original and filtered)
//! and seed 002 Table 1 (trueness and precision of position and
//! orientation, static and dynamic).

use std::fmt::Write as _;

use serde::Serialize;

use crate::stats::Accuracy;

/// The figures of one series (a target's poses, filtered or unfiltered).
#[derive(Debug, Clone, Serialize)]
pub struct Evaluated {
    /// What was evaluated.
    pub series: String,
    /// Poses used.
    pub poses: usize,
    /// Poses refused as invalid.
    pub rejected: usize,
    /// Poses skipped because they were not fresh (predicted, stale, lost).
    pub not_fresh: usize,
    /// Poses with no reference at their instant.
    pub no_reference: usize,
    /// Spread around the mean pose (seed 001 eq. 10); for `static`.
    pub about_mean: Option<Accuracy>,
    /// Against the reference (seed 002 Table 1).
    pub against_reference: Option<Accuracy>,
}

/// The report of `eval static` or `eval dynamic`.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyReport {
    /// `static` or `dynamic`.
    pub test: &'static str,
    /// The target.
    pub target: String,
    /// Where the data came from.
    pub origin: String,
    /// How long the measurement lasted, s.
    pub duration_s: f64,
    /// What the reference is, if any.
    pub reference: Option<String>,
    /// The target's poses as published.
    pub filtered: Option<Evaluated>,
    /// Its poses before the filter, where published.
    pub unfiltered: Option<Evaluated>,
    /// Things the reader must know (no unfiltered stream, calibration...).
    pub notes: Vec<String>,
}

fn f(v: f64, scale: f64) -> String {
    format!("{:.3}", v * scale)
}

fn opt(v: Option<f64>, scale: f64) -> String {
    v.map_or_else(|| "—".into(), |v| f(v, scale))
}

/// Seed 001 Table 1: per-axis RMSE around the mean (eq. 10), original
/// (unfiltered) and filtered.
pub fn table_rmse(original: Option<&Accuracy>, filtered: Option<&Accuracy>) -> String {
    let mut s = String::new();
    let cell = |a: Option<&Accuracy>, pos: bool, k: usize| match a {
        Some(a) if pos => f(a.position_m.sd[k], 1e3),
        Some(a) => f(a.orientation_deg.sd[k], 1.0),
        None => "—".into(),
    };
    let _ = writeln!(
        s,
        "  {:<6} {:>9} {:>9}    {:<16} {:>9} {:>9}",
        "Axis", "Original", "Filtered", "Angle", "Original", "Filtered"
    );
    let _ = writeln!(
        s,
        "  {:<6} {:>19}    {:<16} {:>19}",
        "", "position RMSE [mm]", "", "orientation RMSE [°]"
    );
    for (k, (axis, angle)) in [
        ("X", "pitch (about x)"),
        ("Y", "yaw (about y)"),
        ("Z", "roll (about z)"),
    ]
    .iter()
    .enumerate()
    {
        let _ = writeln!(
            s,
            "  {:<6} {:>9} {:>9}    {:<16} {:>9} {:>9}",
            axis,
            cell(original, true, k),
            cell(filtered, true, k),
            angle,
            cell(original, false, k),
            cell(filtered, false, k),
        );
    }
    s
}

/// Seed 002 Table 1: trueness and precision (plus RMSE and jitter) per row.
pub fn table_accuracy(rows: &[(&str, &Accuracy)]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "  {:<20} {:>9} {:>9} {:>9} {:>9}   {:>9} {:>9} {:>9} {:>9}",
        "", "trueness", "precis.", "RMSE", "jitter", "trueness", "precis.", "RMSE", "jitter"
    );
    let _ = writeln!(
        s,
        "  {:<20} {:>39}   {:>39}",
        "", "position [mm]", "orientation [°]"
    );
    for (label, a) in rows {
        let (p, o) = (&a.position_m, &a.orientation_deg);
        let _ = writeln!(
            s,
            "  {:<20} {:>9} {:>9} {:>9} {:>9}   {:>9} {:>9} {:>9} {:>9}",
            label,
            opt(p.trueness, 1e3),
            f(p.precision, 1e3),
            f(p.rmse, 1e3),
            f(p.jitter, 1e3),
            opt(o.trueness, 1.0),
            f(o.precision, 1.0),
            f(o.rmse, 1.0),
            f(o.jitter, 1.0),
        );
    }
    s
}

/// The per-axis bias of rows that have a reference.
pub fn table_bias(rows: &[(&str, &Accuracy)]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "  {:<20} {:>8} {:>8} {:>8}   {:>8} {:>8} {:>8}",
        "bias (mean error)", "x [mm]", "y [mm]", "z [mm]", "x [°]", "y [°]", "z [°]"
    );
    for (label, a) in rows {
        if let (Some(p), Some(o)) = (a.position_m.bias, a.orientation_deg.bias) {
            let _ = writeln!(
                s,
                "  {:<20} {:>8} {:>8} {:>8}   {:>8} {:>8} {:>8}",
                label,
                f(p[0], 1e3),
                f(p[1], 1e3),
                f(p[2], 1e3),
                f(o[0], 1.0),
                f(o[1], 1.0),
                f(o[2], 1.0),
            );
        }
    }
    s
}

impl AccuracyReport {
    /// The report as terminal tables.
    pub fn to_table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} accuracy of {} ({}, {:.1} s)",
            self.test, self.target, self.origin, self.duration_s
        );
        for e in [&self.unfiltered, &self.filtered].into_iter().flatten() {
            let _ = writeln!(
                s,
                "  {}: {} poses{}{}{}",
                e.series,
                e.poses,
                if e.rejected > 0 {
                    format!(", {} refused as invalid", e.rejected)
                } else {
                    String::new()
                },
                if e.not_fresh > 0 {
                    format!(", {} not fresh (skipped)", e.not_fresh)
                } else {
                    String::new()
                },
                if e.no_reference > 0 {
                    format!(", {} without a reference at their instant", e.no_reference)
                } else {
                    String::new()
                },
            );
        }
        let mean = |e: &Option<Evaluated>| e.as_ref().and_then(|e| e.about_mean);
        if mean(&self.filtered).is_some() {
            let _ = writeln!(s, "\nRMSE around the mean (seed 001 eq. 10, Table 1)");
            s.push_str(&table_rmse(
                mean(&self.unfiltered).as_ref(),
                mean(&self.filtered).as_ref(),
            ));
        }
        let reference = |e: &Option<Evaluated>| e.as_ref().and_then(|e| e.against_reference);
        let mut rows: Vec<(&str, Accuracy)> = Vec::new();
        if let Some(a) = reference(&self.unfiltered) {
            rows.push(("unfiltered", a));
        }
        if let Some(a) = reference(&self.filtered) {
            rows.push((
                if self.unfiltered.is_some() {
                    "filtered"
                } else {
                    self.test
                },
                a,
            ));
        }
        if !rows.is_empty() {
            let _ = writeln!(
                s,
                "\nagainst {} (ISO 5725, seed 002 Table 1)",
                self.reference.as_deref().unwrap_or("the reference")
            );
            let r: Vec<(&str, &Accuracy)> = rows.iter().map(|(l, a)| (*l, a)).collect();
            s.push_str(&table_accuracy(&r));
            s.push_str(&table_bias(&r));
        } else if mean(&self.filtered).is_some() {
            let rows = [mean(&self.unfiltered), mean(&self.filtered)];
            let labels = ["unfiltered", "filtered"];
            let r: Vec<(&str, &Accuracy)> = labels
                .iter()
                .zip(rows.iter())
                .filter_map(|(l, a)| a.as_ref().map(|a| (*l, a)))
                .collect();
            let _ = writeln!(s, "\nprecision and jitter (no reference: trueness unknown)");
            s.push_str(&table_accuracy(&r));
        }
        for n in &self.notes {
            let _ = writeln!(s, "note: {n}");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::Figures;

    fn acc(sd_mm: f64, trueness_mm: Option<f64>) -> Accuracy {
        let fig = |sd: f64, t: Option<f64>| Figures {
            bias: t.map(|t| [t, 0.0, 0.0]),
            trueness: t,
            sd: [sd, sd * 2.0, sd * 3.0],
            precision: sd,
            rmse: sd,
            jitter: sd,
            max: sd,
        };
        Accuracy {
            n: 100,
            span_s: 1.0,
            position_m: fig(sd_mm * 1e-3, trueness_mm.map(|t| t * 1e-3)),
            orientation_deg: fig(sd_mm, trueness_mm),
        }
    }

    #[test]
    fn the_rmse_table_has_the_papers_rows_and_columns() {
        let t = table_rmse(Some(&acc(0.288, None)), Some(&acc(0.148, None)));
        let lines: Vec<&str> = t.lines().collect();
        assert!(lines[0].contains("Original") && lines[0].contains("Filtered"));
        assert!(
            lines[2].starts_with("  X") && lines[2].contains("0.288") && lines[2].contains("0.148")
        );
        assert!(lines[3].contains("0.576") && lines[3].contains("yaw"));
        assert!(lines[4].contains("0.864") && lines[4].contains("roll"));
    }

    #[test]
    fn trueness_shows_as_a_dash_without_a_reference() {
        let t = table_accuracy(&[
            ("static", &acc(0.361, Some(1.699))),
            ("mean", &acc(0.1, None)),
        ]);
        assert!(t.contains("1.699") && t.contains("0.361"));
        assert!(t.lines().last().unwrap().contains('—'));
    }
}
