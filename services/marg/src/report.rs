//! Decoding HID input reports with the layout of `[devices.<id>.marg.hid]`:
//! each field at its byte offset, of its number type and byte order,
//! `value = raw × scale (+ add)`.

use trackbus_support::lab::marg::{Endian, HidField, HidOptions, HidVector, NumType};

use crate::reading::{ParseCounters, Reading, Record};

/// Reads a number of type `ty` at `at`; `None` when the report is too short.
#[inline]
pub fn read_num(report: &[u8], at: usize, ty: NumType, endian: Endian) -> Option<f64> {
    let n = ty.size();
    let bytes = report.get(at..at + n)?;
    let mut raw: u64 = 0;
    match endian {
        Endian::Little => {
            for (i, b) in bytes.iter().enumerate() {
                raw |= u64::from(*b) << (8 * i);
            }
        }
        Endian::Big => {
            for b in bytes {
                raw = (raw << 8) | u64::from(*b);
            }
        }
    }
    let sign_extend = |bits: u32| ((raw << (64 - bits)) as i64 >> (64 - bits)) as f64;
    Some(match ty {
        NumType::U8 | NumType::U16 | NumType::U24 | NumType::U32 | NumType::U64 => raw as f64,
        NumType::I8 => sign_extend(8),
        NumType::I16 => sign_extend(16),
        NumType::I24 => sign_extend(24),
        NumType::I32 => sign_extend(32),
        NumType::I64 => raw as i64 as f64,
        NumType::F32 => f64::from(f32::from_bits(raw as u32)),
        NumType::F64 => f64::from_bits(raw),
    })
}

/// Reads an unsigned counter (for the time field) at `at`.
#[inline]
fn read_counter(report: &[u8], f: &HidField, endian: Endian) -> Option<u64> {
    let v = read_num(report, f.offset, f.ty, f.endian.unwrap_or(endian))?;
    let v = v * f.scale;
    (v.is_finite() && v >= 0.0).then_some(v as u64)
}

/// A layout, checked, ready to decode reports.
#[derive(Debug, Clone)]
pub struct ReportDecoder {
    layout: HidOptions,
    min_len: usize,
    counters: ParseCounters,
    /// Report length last seen too short, for the log.
    pub last_short_len: Option<usize>,
}

impl ReportDecoder {
    /// A decoder for `layout` (validated by `MargOptions::problems`).
    pub fn new(layout: &HidOptions) -> Self {
        Self {
            layout: layout.clone(),
            min_len: layout.min_report_len(),
            counters: ParseCounters::default(),
            last_short_len: None,
        }
    }

    /// Shortest report the layout needs, bytes.
    pub fn min_len(&self) -> usize {
        self.min_len
    }

    /// Counters so far.
    pub fn counters(&self) -> ParseCounters {
        self.counters
    }

    /// Width of the time field's counter in bits, when the layout has one
    /// and it is an integer counter that wraps there.
    pub fn time_bits(&self) -> Option<u8> {
        let t = self.layout.time.as_ref()?;
        // A scaled counter wraps at a multiple that is not a power of two of
        // the scaled unit; only an unscaled counter wraps at 2^bits ticks.
        (t.scale == 1.0).then_some((8 * t.ty.size()) as u8)
    }

    /// Decodes one report.
    pub fn decode(&self, report: &[u8]) -> Result<Reading, ReportError> {
        let l = &self.layout;
        if let Some(id) = l.report_id {
            match report.first() {
                Some(b) if *b == id => {}
                Some(b) => return Err(ReportError::OtherId(*b)),
                None => return Err(ReportError::Short { len: 0 }),
            }
        }
        if report.len() < self.min_len {
            return Err(ReportError::Short { len: report.len() });
        }
        let e = l.endian;
        let vector = |v: &Option<HidVector>| -> Option<[f64; 3]> {
            let v = v.as_ref()?;
            let o = v.axis_offsets()?;
            let end = v.endian.unwrap_or(e);
            let r = |i: usize| read_num(report, o[i], v.ty, end).map(|x| x * v.scale);
            Some([r(0)?, r(1)?, r(2)?])
        };
        let temperature_c = match &l.temperature {
            Some(f) => {
                read_num(report, f.offset, f.ty, f.endian.unwrap_or(e)).map(|x| x * f.scale + f.add)
            }
            None => None,
        };
        Ok(Reading {
            t_device_ticks: l.time.as_ref().and_then(|f| read_counter(report, f, e)),
            seq: None,
            gyro: vector(&l.gyro),
            accel: vector(&l.accel),
            mag: vector(&l.mag),
            temperature_c,
        })
    }

    /// Decodes one report as read from the device, counting the outcome.
    pub fn feed(&mut self, report: &[u8], out: &mut impl FnMut(Record)) {
        match self.decode(report) {
            Ok(reading) => {
                self.counters.records += 1;
                out(Record {
                    reading,
                    wire_len: report.len(),
                    bytes_after: 0,
                });
            }
            Err(ReportError::OtherId(_)) => self.counters.ignored += 1,
            Err(ReportError::Short { len }) => {
                self.counters.malformed += 1;
                self.last_short_len = Some(len);
            }
        }
    }
}

/// Why a report is not decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReportError {
    /// The report has another id (another report of the same device).
    #[error("report id {0} is not the configured one")]
    OtherId(u8),
    /// Shorter than the layout needs.
    #[error("report of {len} bytes is shorter than the layout needs")]
    Short {
        /// Its length.
        len: usize,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(text: &str) -> HidOptions {
        let o: trackbus_support::lab::MargOptions = toml::from_str(&format!(
            "transport = \"hid\"\n[hid]\nvid = 1\npid = 2\n{text}"
        ))
        .unwrap();
        assert!(o.problems().is_empty(), "{:?}", o.problems());
        o.hid.unwrap()
    }

    #[test]
    fn numbers_of_every_type_and_order() {
        let b = [0xFF, 0xFE, 0x01, 0x80, 0x00, 0x00, 0x80, 0x3F];
        use Endian::{Big, Little};
        use NumType::*;
        for (at, ty, e, want) in [
            (0, U8, Little, 255.0),
            (0, I8, Little, -1.0),
            (0, I16, Little, -257.0), // 0xFEFF
            (0, U16, Little, 65279.0),
            (0, I16, Big, -2.0),            // 0xFFFE
            (2, I16, Little, -32767.0),     // 0x8001
            (2, I16, Big, 384.0),           // 0x0180
            (1, I24, Little, -8_388_098.0), // 0x8001FE
            (0, U32, Little, 2_147_614_463.0),
            (0, I32, Big, -130_688.0), // 0xFFFE0180
            (4, F32, Little, 1.0),     // 0x3F800000
            (4, F32, Big, 4.6006e-41),
            (8, I16, Little, f64::NAN), // past the end
        ] {
            let got = read_num(&b, at, ty, e);
            if want.is_nan() {
                assert_eq!(got, None);
            } else if ty == F32 && e == Big {
                assert!((got.unwrap() - want).abs() < 1e-44, "{got:?}");
            } else {
                assert_eq!(got, Some(want), "{at} {ty:?} {e:?}");
            }
        }
        let d = 1234.5678f64.to_le_bytes();
        assert_eq!(read_num(&d, 0, F64, Little), Some(1234.5678));
        let q = (-5i64).to_be_bytes();
        assert_eq!(read_num(&q, 0, I64, Big), Some(-5.0));
    }

    /// A report as an LSM9DS1 board might send it: id 1, u32 µs counter,
    /// then raw i16 registers.
    fn lsm_report() -> Vec<u8> {
        let mut r = vec![1u8];
        r.extend_from_slice(&123_456u32.to_le_bytes());
        for v in [100i16, -200, 300] {
            r.extend_from_slice(&v.to_le_bytes()); // gyro, 70 mdps/LSB
        }
        for v in [0i16, 0, 16384] {
            r.extend_from_slice(&v.to_le_bytes()); // accel, 0.061 mg/LSB
        }
        for v in [2000i16, -1000, -4000] {
            r.extend_from_slice(&v.to_le_bytes()); // mag, 0.14 mgauss/LSB
        }
        r.extend_from_slice(&(16i16 * 3).to_le_bytes()); // temperature, 16 LSB/°C
        r.resize(32, 0);
        r
    }

    #[test]
    fn an_lsm9ds1_style_report_decodes_to_known_values() {
        let d = ReportDecoder::new(&layout(
            r#"report_id = 1
time = { offset = 1, type = "u32" }
gyro = { offset = 5, type = "i16", scale = 70.0 }
accel = { offset = 11, type = "i16", scale = 0.061 }
mag = { offset = 17, type = "i16", scale = 0.14 }
temperature = { offset = 23, type = "i16", scale = 0.0625, add = 25.0 }
"#,
        ));
        assert_eq!(d.min_len(), 25);
        assert_eq!(d.time_bits(), Some(32));
        let r = d.decode(&lsm_report()).unwrap();
        assert_eq!(r.t_device_ticks, Some(123_456));
        assert_eq!(r.gyro, Some([7000.0, -14000.0, 21000.0])); // mdeg/s
        let a = r.accel.unwrap();
        assert!((a[2] - 999.424).abs() < 1e-9, "{a:?}"); // mg
        let m = r.mag.unwrap();
        assert!(
            (m[0] - 280.0).abs() < 1e-9 && (m[2] + 560.0).abs() < 1e-9,
            "{m:?}"
        ); // mG
        assert_eq!(r.temperature_c, Some(28.0));
    }

    #[test]
    fn scattered_big_endian_axes_and_floats() {
        let d = ReportDecoder::new(&layout(
            r#"endian = "big"
gyro = { offsets = [4, 0, 2], type = "i16" }
mag = { offset = 6, type = "f32", endian = "little" }
"#,
        ));
        let mut r = vec![0x00, 0x02, 0xFF, 0xFF, 0x01, 0x00];
        for v in [1.5f32, -2.5, 40.0] {
            r.extend_from_slice(&v.to_le_bytes());
        }
        let got = d.decode(&r).unwrap();
        assert_eq!(got.gyro, Some([256.0, 2.0, -1.0]));
        assert_eq!(got.mag, Some([1.5, -2.5, 40.0]));
        assert_eq!((got.accel, got.t_device_ticks), (None, None));
    }

    #[test]
    fn other_ids_and_short_reports_are_counted() {
        let mut d = ReportDecoder::new(&layout(
            "report_id = 1\ngyro = { offset = 1, type = \"i16\" }\n",
        ));
        let mut got = 0;
        d.feed(&[1, 1, 0, 2, 0, 3, 0], &mut |_| got += 1);
        d.feed(&[2, 1, 0, 2, 0, 3, 0], &mut |_| got += 1);
        d.feed(&[1, 1, 0, 2], &mut |_| got += 1);
        d.feed(&[], &mut |_| got += 1);
        assert_eq!(got, 1);
        let c = d.counters();
        assert_eq!((c.records, c.ignored, c.malformed), (1, 1, 2));
        assert_eq!(d.last_short_len, Some(0));
        assert_eq!(
            d.decode(&[2, 0, 0, 0, 0, 0, 0]),
            Err(ReportError::OtherId(2))
        );
    }

    #[test]
    fn a_scaled_time_field_is_not_taken_to_wrap_at_its_width() {
        let d = ReportDecoder::new(&layout(
            "time = { offset = 0, type = \"u16\", scale = 10.0 }\ngyro = { offset = 2, type = \"i8\" }\n",
        ));
        assert_eq!(d.time_bits(), None);
        let r = d.decode(&[0x10, 0x00, 0xFF, 0x01, 0x02]).unwrap();
        assert_eq!(r.t_device_ticks, Some(160));
        assert_eq!(r.gyro, Some([-1.0, 1.0, 2.0]));
    }
}
