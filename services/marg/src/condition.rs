//! From what the device sent to what is published: units to rad/s, m/s²
//! and µT, axis remapping, the magnetometer calibration, and the
//! plausibility checks that catch unit mix-ups.
//!
//! A sensor's part of a sample is published as valid only when it passes:
//! - every axis is a finite number within the sensor's range
//!   (`limits.gyro_rad_s`, `accel_m_s2`, `mag_ut`), and
//! - for accel and mag, the median norm of the recent samples lies in its
//!   band (`limits.gravity_m_s2`, `limits.field_ut`): an accelerometer held
//!   by a person reads about 9.81 m/s², Earth's field is 25 to 65 µT. A
//!   device sending g where m/s² is configured reads 1.0; one sending mG
//!   where µT is configured reads 250 to 650.
//!
//! A part that fails is zeroed, its `valid` bit is cleared and the reason is
//! set in `device_status` ([`status`]); the rest of the sample is published.
//! A sample with no valid part left is not published. Each failure is
//! counted and explained once per summary line, with the unit that would
//! fit.

use trackbus_schema::Marg;
use trackbus_support::lab::marg::{
    AccelUnit, Axes, GyroUnit, Limits, MagCalibration, MagUnit, STANDARD_GRAVITY, Units,
};

use crate::reading::Reading;

/// Bits of `RawSample::device_status` a MARG sample carries.
pub mod status {
    /// A gyro axis was beyond `limits.gyro_rad_s` or not a number.
    pub const GYRO_OUT_OF_RANGE: u32 = 1 << 0;
    /// An accel axis was beyond `limits.accel_m_s2` or not a number.
    pub const ACCEL_OUT_OF_RANGE: u32 = 1 << 1;
    /// A mag axis was beyond `limits.mag_ut` or not a number.
    pub const MAG_OUT_OF_RANGE: u32 = 1 << 2;
    /// The median accel norm is outside `limits.gravity_m_s2` (units?).
    pub const ACCEL_NORM_SUSPECT: u32 = 1 << 3;
    /// The median mag norm is outside `limits.field_ut` (units?).
    pub const MAG_NORM_SUSPECT: u32 = 1 << 4;
    /// The sample has no device timestamp (or it is ignored): `t_sample`
    /// is the arrival time minus wire transit and device latency.
    pub const HOST_STAMPED: u32 = 1 << 8;
    /// The device-time mapping has not seen enough of the stream yet to
    /// estimate drift (the first `clock.window_s / 7.5` seconds).
    pub const CLOCK_SETTLING: u32 = 1 << 9;
    /// This sample re-anchored the device-time mapping (the device's
    /// counter was reset or jumped).
    pub const CLOCK_RESET: u32 = 1 << 10;
}

/// Median norm of recent samples, recomputed every few samples.
#[derive(Debug, Clone)]
struct NormWindow {
    ring: Vec<f64>,
    next: usize,
    since: usize,
    median: Option<f64>,
    scratch: Vec<f64>,
}

/// Samples the median is taken over.
const NORM_WINDOW: usize = 256;
/// Once the window is full, the median is recomputed every this many samples.
const NORM_EVERY: usize = 32;

impl NormWindow {
    fn new() -> Self {
        Self {
            ring: Vec::with_capacity(NORM_WINDOW),
            next: 0,
            since: 0,
            median: None,
            scratch: Vec::with_capacity(NORM_WINDOW),
        }
    }

    fn clear(&mut self) {
        self.ring.clear();
        self.next = 0;
        self.since = 0;
        self.median = None;
    }

    /// Adds a norm; returns the current median.
    fn push(&mut self, norm: f64) -> f64 {
        if self.ring.len() < NORM_WINDOW {
            self.ring.push(norm);
        } else {
            self.ring[self.next] = norm;
            self.next = (self.next + 1) % NORM_WINDOW;
        }
        self.since += 1;
        // While the window fills, every sample is judged on all there is;
        // after, the median moves slowly and is refreshed now and then.
        if self.median.is_none() || self.ring.len() < NORM_EVERY || self.since >= NORM_EVERY {
            self.since = 0;
            self.scratch.clear();
            self.scratch.extend_from_slice(&self.ring);
            let mid = self.scratch.len() / 2;
            let (_, m, _) = self.scratch.select_nth_unstable_by(mid, f64::total_cmp);
            self.median = Some(*m);
        }
        self.median.unwrap_or(norm)
    }
}

/// Counts of one summary window, with what is needed to explain them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ConditionWindow {
    /// Samples conditioned.
    pub samples: u64,
    /// Samples with a gyro axis out of range.
    pub gyro_out_of_range: u64,
    /// Samples with an accel axis out of range.
    pub accel_out_of_range: u64,
    /// Samples with a mag axis out of range.
    pub mag_out_of_range: u64,
    /// Samples whose accel was refused for its median norm.
    pub accel_suspect: u64,
    /// Samples whose mag was refused for its median norm.
    pub mag_suspect: u64,
    /// Samples with at least one part refused.
    pub flagged: u64,
    /// Samples with no valid part left (not published).
    pub empty: u64,
    /// Largest gyro axis magnitude seen, rad/s.
    pub gyro_peak: f64,
    /// Largest accel axis magnitude seen, m/s².
    pub accel_peak: f64,
    /// Largest mag axis magnitude seen, µT.
    pub mag_peak: f64,
    /// Last median accel norm, m/s².
    pub accel_median: Option<f64>,
    /// Last median mag norm, µT.
    pub mag_median: Option<f64>,
}

/// A conditioned sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditioned {
    /// What is published.
    pub marg: Marg,
    /// [`status`] bits.
    pub status: u32,
}

/// Converts, remaps, calibrates and checks samples.
#[derive(Debug, Clone)]
pub struct Conditioner {
    units: Units,
    axes: Axes,
    calibration: Option<MagCalibration>,
    limits: Limits,
    field_band: [f64; 2],
    accel_norms: NormWindow,
    mag_norms: NormWindow,
    window: ConditionWindow,
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn scale(v: [f64; 3], k: f64) -> [f64; 3] {
    [v[0] * k, v[1] * k, v[2] * k]
}

fn in_range(v: [f64; 3], limit: f64) -> bool {
    v.iter().all(|x| x.is_finite() && x.abs() <= limit)
}

fn peak(v: [f64; 3]) -> f64 {
    v.iter()
        .map(|x| {
            if x.is_finite() {
                x.abs()
            } else {
                f64::INFINITY
            }
        })
        .fold(0.0, f64::max)
}

impl Conditioner {
    /// A conditioner for the device's units, axes, calibration and limits.
    pub fn new(
        units: Units,
        axes: Axes,
        calibration: Option<MagCalibration>,
        limits: Limits,
    ) -> Self {
        // A calibration that knows the local field narrows the band to
        // ±50 % of it.
        let field_band = match calibration.as_ref().and_then(|c| c.field_ut) {
            Some(f) => [
                limits.field_ut[0].max(0.5 * f),
                limits.field_ut[1].min(1.5 * f),
            ],
            None => limits.field_ut,
        };
        Self {
            units,
            axes,
            calibration,
            limits,
            field_band,
            accel_norms: NormWindow::new(),
            mag_norms: NormWindow::new(),
            window: ConditionWindow::default(),
        }
    }

    /// Forgets the recent norms (after the device was reopened).
    pub fn clear(&mut self) {
        self.accel_norms.clear();
        self.mag_norms.clear();
    }

    /// The band the median mag norm must lie in, µT.
    pub fn field_band(&self) -> [f64; 2] {
        self.field_band
    }

    /// The gyro, accel and mag of `r` in rad/s, m/s², µT, remapped, the mag
    /// uncalibrated: what a calibration is fitted to.
    pub fn convert(&self, r: &Reading) -> ([Option<[f64; 3]>; 3], Option<f64>) {
        let u = &self.units;
        (
            [
                r.gyro
                    .map(|v| self.axes.gyro.apply(scale(v, u.gyro.rad_s_per_unit()))),
                r.accel
                    .map(|v| self.axes.accel.apply(scale(v, u.accel.m_s2_per_unit()))),
                r.mag
                    .map(|v| self.axes.mag.apply(scale(v, u.mag.ut_per_unit()))),
            ],
            r.temperature_c,
        )
    }

    /// Conditions one reading.
    pub fn condition(&mut self, r: &Reading) -> Conditioned {
        let ([gyro, accel, mag], temperature) = self.convert(r);
        let mag = match (&self.calibration, mag) {
            (Some(c), Some(m)) => Some(c.apply(m)),
            (_, m) => m,
        };
        let mut out = Marg {
            gyro_rad_s: [0.0; 3],
            accel_m_s2: [0.0; 3],
            mag_ut: [0.0; 3],
            temperature_c: f64::NAN,
            valid: 0,
            reserved: 0,
        };
        let mut status = 0;
        let w = &mut self.window;
        w.samples += 1;
        if let Some(g) = gyro {
            w.gyro_peak = w.gyro_peak.max(peak(g));
            if in_range(g, self.limits.gyro_rad_s) {
                out.gyro_rad_s = g;
                out.valid |= Marg::GYRO;
            } else {
                status |= status::GYRO_OUT_OF_RANGE;
                w.gyro_out_of_range += 1;
            }
        }
        if let Some(a) = accel {
            w.accel_peak = w.accel_peak.max(peak(a));
            if !in_range(a, self.limits.accel_m_s2) {
                status |= status::ACCEL_OUT_OF_RANGE;
                w.accel_out_of_range += 1;
            } else {
                let m = self.accel_norms.push(norm(a));
                w.accel_median = Some(m);
                let [lo, hi] = self.limits.gravity_m_s2;
                if (lo..=hi).contains(&m) {
                    out.accel_m_s2 = a;
                    out.valid |= Marg::ACCEL;
                } else {
                    status |= status::ACCEL_NORM_SUSPECT;
                    w.accel_suspect += 1;
                }
            }
        }
        if let Some(b) = mag {
            w.mag_peak = w.mag_peak.max(peak(b));
            if !in_range(b, self.limits.mag_ut) {
                status |= status::MAG_OUT_OF_RANGE;
                w.mag_out_of_range += 1;
            } else {
                let m = self.mag_norms.push(norm(b));
                w.mag_median = Some(m);
                let [lo, hi] = self.field_band;
                if (lo..=hi).contains(&m) {
                    out.mag_ut = b;
                    out.valid |= Marg::MAG;
                    if self.calibration.is_some() {
                        out.valid |= Marg::MAG_CALIBRATED;
                    }
                } else {
                    status |= status::MAG_NORM_SUSPECT;
                    w.mag_suspect += 1;
                }
            }
        }
        if let Some(t) = temperature
            && t.is_finite()
        {
            out.temperature_c = t;
            out.valid |= Marg::TEMPERATURE;
        }
        if status != 0 {
            w.flagged += 1;
        }
        if out.valid & (Marg::GYRO | Marg::ACCEL | Marg::MAG) == 0 {
            w.empty += 1;
        }
        Conditioned { marg: out, status }
    }

    /// The counts since the last call, and a new window starts.
    pub fn take_window(&mut self) -> ConditionWindow {
        std::mem::take(&mut self.window)
    }

    /// One sentence per problem of `w`, saying what it probably is and what
    /// to set; empty when there is none.
    pub fn explain(&self, w: &ConditionWindow) -> Vec<String> {
        let mut out = Vec::new();
        let l = &self.limits;
        let u = &self.units;
        if w.gyro_out_of_range > 0 {
            let raw = w.gyro_peak / u.gyro.rad_s_per_unit();
            let fit = GyroUnit::ALL
                .into_iter()
                .filter(|c| *c != u.gyro && raw * c.rad_s_per_unit() <= l.gyro_rad_s)
                .max_by(|a, b| a.rad_s_per_unit().total_cmp(&b.rad_s_per_unit()));
            out.push(format!(
                "gyro: {} samples with an axis beyond limits.gyro_rad_s = {} (peak {:.1} rad/s with units.gyro = \"{}\"){}; their gyro is not published",
                w.gyro_out_of_range,
                l.gyro_rad_s,
                w.gyro_peak,
                u.gyro.as_str(),
                match fit {
                    Some(c) if w.gyro_peak.is_finite() => format!(
                        ": if the device sends {}, set units.gyro = \"{}\"",
                        c.as_str(),
                        c.as_str()
                    ),
                    _ => String::new(),
                }
            ));
        }
        if w.accel_out_of_range > 0 {
            out.push(format!(
                "accel: {} samples with an axis beyond limits.accel_m_s2 = {} (peak {:.1} m/s² with units.accel = \"{}\"){}; their accel is not published",
                w.accel_out_of_range,
                l.accel_m_s2,
                w.accel_peak,
                u.accel.as_str(),
                self.accel_hint(w.accel_peak.min(1e12) / 3f64.sqrt()),
            ));
        }
        if w.accel_suspect > 0 {
            let m = w.accel_median.unwrap_or(f64::NAN);
            out.push(format!(
                "accel: median |a| = {m:.3} m/s² is outside limits.gravity_m_s2 = [{:.2}, {:.2}] ({} samples; at rest it reads {STANDARD_GRAVITY:.2}){}; their accel is not published",
                l.gravity_m_s2[0],
                l.gravity_m_s2[1],
                w.accel_suspect,
                self.accel_hint(m),
            ));
        }
        if w.mag_out_of_range > 0 {
            out.push(format!(
                "mag: {} samples with an axis beyond limits.mag_ut = {} (peak {:.1} µT with units.mag = \"{}\"){}; their mag is not published",
                w.mag_out_of_range,
                l.mag_ut,
                w.mag_peak,
                u.mag.as_str(),
                self.mag_hint(w.mag_peak.min(1e12)),
            ));
        }
        if w.mag_suspect > 0 {
            let m = w.mag_median.unwrap_or(f64::NAN);
            out.push(format!(
                "mag: median |B| = {m:.2} µT is outside [{:.1}, {:.1}] µT ({} samples; Earth's field is 25 to 65 µT){}; their mag is not published",
                self.field_band[0],
                self.field_band[1],
                w.mag_suspect,
                self.mag_hint(m),
            ));
        }
        out
    }

    /// Which accel unit would make a norm of `m` (m/s² as configured)
    /// read about 1 g.
    fn accel_hint(&self, m: f64) -> String {
        let raw = m / self.units.accel.m_s2_per_unit();
        let [lo, hi] = self.limits.gravity_m_s2;
        AccelUnit::ALL
            .into_iter()
            .filter(|c| *c != self.units.accel)
            .map(|c| (c, raw * c.m_s2_per_unit()))
            .filter(|(_, v)| (lo..=hi).contains(v))
            .min_by(|a, b| {
                (a.1 / STANDARD_GRAVITY)
                    .ln()
                    .abs()
                    .total_cmp(&(b.1 / STANDARD_GRAVITY).ln().abs())
            })
            .map(|(c, _)| {
                format!(
                    ": the device probably sends {0}; set units.accel = \"{0}\"",
                    c.as_str()
                )
            })
            .unwrap_or_else(|| {
                ": is the device at rest, and are units.accel and the scale right?".into()
            })
    }

    /// Which mag unit would make a norm of `m` (µT as configured) read
    /// like Earth's field.
    fn mag_hint(&self, m: f64) -> String {
        let raw = m / self.units.mag.ut_per_unit();
        MagUnit::ALL
            .into_iter()
            .filter(|c| *c != self.units.mag)
            .map(|c| (c, raw * c.ut_per_unit()))
            .filter(|(_, v)| (15.0..=120.0).contains(v))
            .min_by(|a, b| (a.1 / 45.0).ln().abs().total_cmp(&(b.1 / 45.0).ln().abs()))
            .map(|(c, _)| {
                format!(
                    ": the device probably sends {0}; set units.mag = \"{0}\"",
                    c.as_str()
                )
            })
            .unwrap_or_else(|| ": a magnet or steel nearby, or a wrong units.mag or scale?".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackbus_support::lab::marg::{AxisMap, SignedAxis};

    fn reading(g: [f64; 3], a: [f64; 3], m: [f64; 3]) -> Reading {
        Reading {
            gyro: Some(g),
            accel: Some(a),
            mag: Some(m),
            temperature_c: Some(21.0),
            ..Reading::default()
        }
    }

    fn si() -> Conditioner {
        Conditioner::new(Units::default(), Axes::default(), None, Limits::default())
    }

    #[test]
    fn si_values_pass_unchanged() {
        let mut c = si();
        let out = c.condition(&reading(
            [0.1, 0.2, 0.3],
            [0.0, 0.0, 9.81],
            [20.0, 0.0, -40.0],
        ));
        assert_eq!(out.status, 0);
        assert_eq!(out.marg.gyro_rad_s, [0.1, 0.2, 0.3]);
        assert_eq!(out.marg.accel_m_s2, [0.0, 0.0, 9.81]);
        assert_eq!(out.marg.mag_ut, [20.0, 0.0, -40.0]);
        assert_eq!(out.marg.temperature_c, 21.0);
        assert_eq!(
            out.marg.valid,
            Marg::GYRO | Marg::ACCEL | Marg::MAG | Marg::TEMPERATURE
        );
    }

    #[test]
    fn units_axes_and_calibration_are_applied_in_that_order() {
        let units = Units {
            gyro: GyroUnit::DegPerS,
            accel: AccelUnit::MilliG,
            mag: MagUnit::MilliGauss,
        };
        let axes = Axes {
            gyro: AxisMap([SignedAxis::NegY, SignedAxis::X, SignedAxis::Z]),
            accel: AxisMap::IDENTITY,
            mag: AxisMap([SignedAxis::Z, SignedAxis::Y, SignedAxis::NegX]),
        };
        let cal = MagCalibration {
            offset_ut: [1.0, 2.0, 3.0],
            matrix: [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.5]],
            field_ut: None,
            residual_ut: None,
            samples: None,
        };
        let mut c = Conditioner::new(units, axes, Some(cal), Limits::default());
        let out = c.condition(&reading(
            [90.0, 180.0, 0.0],
            [0.0, 0.0, 1000.0],
            [100.0, 200.0, 300.0],
        ));
        let g = out.marg.gyro_rad_s;
        let pi = std::f64::consts::PI;
        assert!(
            (g[0] + pi).abs() < 1e-12 && (g[1] - pi / 2.0).abs() < 1e-12,
            "{g:?}"
        );
        assert!((out.marg.accel_m_s2[2] - STANDARD_GRAVITY).abs() < 1e-12);
        // mG -> µT: [10, 20, 30]; remap: [30, 20, -10]; calibrate.
        let m = out.marg.mag_ut;
        for (got, want) in m.iter().zip([58.0, 18.0, -6.5]) {
            assert!((got - want).abs() < 1e-9, "{m:?}");
        }
        assert_eq!(out.marg.valid & Marg::MAG_CALIBRATED, Marg::MAG_CALIBRATED);
        assert_eq!(out.status, 0);
    }

    #[test]
    fn accel_in_g_configured_as_m_s2_is_refused_and_explained() {
        let mut c = si();
        for i in 0..100 {
            let wobble = 0.01 * f64::from(i % 7);
            let out = c.condition(&reading([0.0; 3], [wobble, 0.0, 1.0], [20.0, 0.0, -40.0]));
            assert_eq!(out.status, status::ACCEL_NORM_SUSPECT);
            assert_eq!(out.marg.valid & Marg::ACCEL, 0);
            assert_eq!(out.marg.accel_m_s2, [0.0; 3]);
            assert_ne!(out.marg.valid & Marg::GYRO, 0);
        }
        let w = c.take_window();
        assert_eq!(w.accel_suspect, 100);
        let text = c.explain(&w).join("\n");
        assert!(text.contains("units.accel = \"g\""), "{text}");
        assert!(text.contains("median |a| = 1.0"), "{text}");
    }

    #[test]
    fn mag_in_milligauss_configured_as_microtesla_is_refused_and_explained() {
        let mut c = si();
        for _ in 0..50 {
            let out = c.condition(&reading([0.0; 3], [0.0, 0.0, 9.8], [200.0, 0.0, -400.0]));
            assert_eq!(out.status, status::MAG_NORM_SUSPECT);
        }
        let w = c.take_window();
        let text = c.explain(&w).join("\n");
        assert!(text.contains("units.mag = \"mG\""), "{text}");
    }

    #[test]
    fn mag_in_gauss_configured_as_microtesla_is_refused_and_explained() {
        let mut c = si();
        c.condition(&reading([0.0; 3], [0.0, 0.0, 9.8], [0.2, 0.0, -0.4]));
        let w = c.take_window();
        assert_eq!(w.mag_suspect, 1);
        assert!(
            c.explain(&w)[0].contains("units.mag = \"G\""),
            "{:?}",
            c.explain(&w)
        );
    }

    #[test]
    fn gyro_in_deg_s_configured_as_rad_s_is_caught_when_moving() {
        let mut c = si();
        // Turning at 2 rad/s = 115 deg/s.
        let out = c.condition(&reading(
            [0.0, 114.6, 0.0],
            [0.0, 0.0, 9.8],
            [20.0, 0.0, -40.0],
        ));
        assert_eq!(out.status, status::GYRO_OUT_OF_RANGE);
        assert_eq!(out.marg.valid & Marg::GYRO, 0);
        let w = c.take_window();
        let text = c.explain(&w).join("\n");
        assert!(text.contains("units.gyro = \"deg/s\""), "{text}");
    }

    #[test]
    fn a_moving_device_is_not_flagged_for_brief_peaks() {
        let mut c = si();
        for i in 0..1000 {
            // Shaken: every fifth sample reads 3 g.
            let a = if i % 5 == 4 { 29.4 } else { 9.8 };
            let out = c.condition(&reading(
                [3.0, -2.0, 1.0],
                [0.0, 0.0, a],
                [20.0, 0.0, -40.0],
            ));
            assert_eq!(out.status, 0, "sample {i}");
        }
    }

    #[test]
    fn non_numbers_and_missing_sensors() {
        let mut c = si();
        let out = c.condition(&Reading {
            gyro: Some([f64::NAN, 0.0, 0.0]),
            accel: None,
            mag: Some([f64::INFINITY, 0.0, 0.0]),
            temperature_c: Some(f64::NAN),
            ..Reading::default()
        });
        assert_eq!(
            out.status,
            status::GYRO_OUT_OF_RANGE | status::MAG_OUT_OF_RANGE
        );
        assert_eq!(out.marg.valid, 0);
        assert!(out.marg.temperature_c.is_nan());
        let w = c.take_window();
        assert_eq!(w.empty, 1);
        assert!(!c.explain(&w).is_empty());
    }

    #[test]
    fn a_calibrated_field_strength_narrows_the_band() {
        let cal = MagCalibration {
            offset_ut: [0.0; 3],
            matrix: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            field_ut: Some(48.0),
            residual_ut: None,
            samples: None,
        };
        let c = Conditioner::new(
            Units::default(),
            Axes::default(),
            Some(cal),
            Limits::default(),
        );
        assert_eq!(c.field_band(), [24.0, 72.0]);
    }
}
