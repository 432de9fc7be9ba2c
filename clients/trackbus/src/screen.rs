//! The tables `up` and `status` print.

use std::collections::BTreeMap;
use std::fmt::Write;

use trackbus_schema::{
    BusStatus, Contributors, DeviceState, DeviceStatus, PoseState, RejectReason,
    TARGET_SENSOR_SILENT, TARGET_UNREGISTERED, now_nanos,
};

use crate::monitor::TargetWindow;
use crate::stats::fmt_nanos;

/// What the device table needs to know about a supervised process.
#[derive(Debug, Clone)]
pub struct ProcRow {
    /// Device id or `fusion`.
    pub key: String,
    /// Driver kind.
    pub kind: String,
    /// `running`, `restarting in ..`, `gave up`, ...
    pub state: String,
    /// Pid when running.
    pub pid: Option<u32>,
    /// Restarts so far.
    pub restarts: u32,
    /// The last warning or error it logged.
    pub problem: Option<String>,
}

fn wait_name(code: u32) -> &'static str {
    match code {
        0 => "event",
        1 => "spin",
        2 => "spin-then-block",
        _ => "?",
    }
}

/// A text table whose columns that read `-` in every row are left out (a
/// one-shot `status` has no pose stream: its latency columns would be
/// dashes only).
pub(crate) struct Table {
    headers: Vec<(&'static str, bool)>,
    rows: Vec<Vec<String>>,
}

/// A [`Table`]'s columns that are not dashes only: header, right-aligned,
/// width; and the rows' cells of those columns.
pub(crate) struct Visible {
    pub columns: Vec<(&'static str, bool, usize)>,
    pub rows: Vec<Vec<String>>,
}

impl Table {
    /// The columns kept (not `-` in every row) with their widths, and the
    /// rows' cells of those columns.
    pub(crate) fn visible(&self) -> Visible {
        let n = self.headers.len();
        let keep: Vec<usize> = (0..n)
            .filter(|&c| self.rows.is_empty() || self.rows.iter().any(|r| r[c] != "-"))
            .collect();
        let columns = keep
            .iter()
            .map(|&c| {
                let w = self
                    .rows
                    .iter()
                    .map(|r| r[c].chars().count())
                    .chain([self.headers[c].0.len()])
                    .max()
                    .unwrap_or(0);
                (self.headers[c].0, self.headers[c].1, w)
            })
            .collect();
        let rows = self
            .rows
            .iter()
            .map(|r| keep.iter().map(|&c| r[c].clone()).collect())
            .collect();
        Visible { columns, rows }
    }

    /// Columns: name and right-aligned.
    fn new(headers: &[(&'static str, bool)]) -> Self {
        Self {
            headers: headers.to_vec(),
            rows: Vec::new(),
        }
    }

    fn row(&mut self, cells: Vec<String>) {
        self.rows.push(cells);
    }

    fn render(&self, out: &mut String) {
        let n = self.headers.len();
        let keep: Vec<bool> = (0..n)
            .map(|c| self.rows.is_empty() || self.rows.iter().any(|r| r[c] != "-"))
            .collect();
        let width: Vec<usize> = (0..n)
            .map(|c| {
                self.rows
                    .iter()
                    .map(|r| r[c].chars().count())
                    .chain([self.headers[c].0.len()])
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        let line = |cells: Vec<&str>| {
            let mut l = String::new();
            for (c, cell) in cells.into_iter().enumerate() {
                if !keep[c] {
                    continue;
                }
                if !l.is_empty() {
                    l.push_str("  ");
                }
                let pad = width[c].saturating_sub(cell.chars().count());
                if self.headers[c].1 {
                    l.push_str(&" ".repeat(pad));
                    l.push_str(cell);
                } else {
                    l.push_str(cell);
                    l.push_str(&" ".repeat(pad));
                }
            }
            l.trim_end().to_owned()
        };
        let _ = writeln!(out, "{}", line(self.headers.iter().map(|h| h.0).collect()));
        for r in &self.rows {
            let _ = writeln!(out, "{}", line(r.iter().map(String::as_str).collect()));
        }
    }
}

/// A device's measured rate per sensor and its sensor count: the fusion
/// service counts the samples of all its sensors, the lab and the driver
/// give the rate of one (a Fastrak with two stations at 120 Hz sends 240
/// samples a second).
pub fn rate_per_sensor(d: &DeviceStatus) -> (f32, u32) {
    let sensors = d.sensors.count_ones().max(1);
    (d.rate_hz / sensors as f32, sensors)
}

/// The devices and targets tables of a status snapshot, with pose latency
/// when a stream reader is running.
pub fn render_status(
    status: Option<&BusStatus>,
    procs: &[ProcRow],
    windows: Option<&BTreeMap<String, TargetWindow>>,
) -> String {
    let mut out = String::new();
    let now = now_nanos();
    let Some(s) = status else {
        let _ = writeln!(out, "no status from the fusion service yet");
        return out;
    };
    let _ = writeln!(
        out,
        "fusion pid {}  wait {}  registration generation {}{}  status age {}",
        s.fusion_pid,
        wait_name(s.wait_strategy),
        s.registration_generation,
        if s.registration_refused > 0 {
            format!(" ({} refused reloads)", s.registration_refused)
        } else {
            String::new()
        },
        fmt_nanos(now.saturating_sub(s.t_nanos)),
    );
    let _ = writeln!(out);
    devices_table(s, procs).render(&mut out);
    let _ = writeln!(out);
    targets_table(s, windows).render(&mut out);
    let notes = status_notes(s);
    if !notes.is_empty() {
        let _ = writeln!(out);
        for n in notes {
            let _ = writeln!(out, "! {n}");
        }
    }
    out
}

/// The device table of a status snapshot.
pub(crate) fn devices_table(s: &BusStatus, procs: &[ProcRow]) -> Table {
    let mut devices = Table::new(&[
        ("DEVICE", false),
        ("DRIVER", false),
        ("PID", true),
        ("STATE", false),
        ("RATE Hz/sensor", true),
        ("SEQ", true),
        ("DROPPED", true),
        ("REJECTED", true),
        ("RESTARTS", true),
        ("BUS p50", true),
    ]);
    for d in s.devices() {
        let name = d.device.as_str();
        let proc = procs.iter().find(|p| p.key == name);
        let state = match (d.state(), proc) {
            (DeviceState::Gone, Some(p)) if p.pid.is_none() => p.state.clone(),
            (st, _) => st.as_str().to_owned(),
        };
        let (rate, sensors) = rate_per_sensor(d);
        let rate = if d.state() == DeviceState::Disabled {
            "-".to_owned()
        } else if sensors > 1 {
            format!("{rate:.0}/{:.0} ×{sensors}", d.expected_rate_hz)
        } else {
            format!("{rate:.0}/{:.0}", d.expected_rate_hz)
        };
        devices.row(vec![
            name.to_owned(),
            proc.map(|p| p.kind.as_str())
                .unwrap_or(if d.configured == 0 { "(extra)" } else { "-" })
                .to_owned(),
            if d.driver_pid > 0 {
                d.driver_pid.to_string()
            } else {
                "-".into()
            },
            state,
            rate,
            d.last_seq.to_string(),
            d.dropped.to_string(),
            d.rejected.to_string(),
            d.restarts.to_string(),
            if d.bus_p50_nanos > 0 {
                fmt_nanos(d.bus_p50_nanos)
            } else {
                "-".into()
            },
        ]);
    }
    devices
}

/// The target table of a status snapshot, with pose latency when a stream
/// reader is running.
pub(crate) fn targets_table(
    s: &BusStatus,
    windows: Option<&BTreeMap<String, TargetWindow>>,
) -> Table {
    let mut targets = Table::new(&[
        ("TARGET", false),
        ("STATE", false),
        ("AGE", true),
        ("RATE", true),
        ("FLAPS", true),
        ("SYSTEM", false),
        ("POSITION m (display)", false),
        ("SOURCES", false),
        ("e2e p50 / p99", true),
        ("to fusion out p50/p99", true),
    ]);
    for t in s.targets() {
        let name = t.target.as_str();
        let w = windows.and_then(|m| m.get(name));
        // Age of the newest pose when the snapshot was taken (the snapshot's
        // own age is in the header line).
        let age = if t.t_sample_nanos > 0 {
            fmt_nanos(s.t_nanos.saturating_sub(t.t_sample_nanos))
        } else {
            "-".into()
        };
        let pair = |p: &crate::stats::Percentiles| {
            if p.n > 0 {
                format!("{} / {}", fmt_nanos(p.p50), fmt_nanos(p.p99))
            } else {
                "-".into()
            }
        };
        let (pos, e2e, fus) = match w {
            Some(w) => {
                let st = w.stats();
                (
                    if w.poses > 0 {
                        format!(
                            "{:+.3} {:+.3} {:+.3}",
                            w.position[0], w.position[1], w.position[2]
                        )
                    } else {
                        "-".into()
                    },
                    pair(&st.end_to_end),
                    pair(&st.to_fusion_out),
                )
            }
            None => ("-".into(), "-".into(), "-".into()),
        };
        let unregistered = t.flags & TARGET_UNREGISTERED != 0;
        let system = match (t.system.as_str(), unregistered) {
            ("", true) => "UNREGISTERED".to_owned(),
            ("", false) => "-".to_owned(),
            (sys, true) => format!("{sys} UNREGISTERED"),
            (sys, false) => sys.to_owned(),
        };
        targets.row(vec![
            name.to_owned(),
            PoseState::from_u32(t.state).as_str().to_owned(),
            age,
            format!("{:.0}", t.rate_hz),
            t.flaps.to_string(),
            system,
            pos,
            Contributors(t.contributors).describe(),
            e2e,
            fus,
        ]);
    }
    targets
}

/// The tracking systems with no registration and the targets that publish
/// their raw coordinates as display coordinates, system by system.
pub fn unregistered_systems(s: &BusStatus) -> Vec<(String, Vec<String>)> {
    let mut by_system: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for t in s.targets() {
        if t.flags & TARGET_UNREGISTERED != 0 {
            let sys = match t.system.as_str() {
                "" => "(unknown system)".to_owned(),
                s => s.to_owned(),
            };
            by_system.entry(sys).or_default().push(t.target.to_string());
        }
    }
    by_system.into_iter().collect()
}

/// What the fusion service refused or could not place, and targets that
/// are not what they seem: one line each, for the screens.
pub fn status_notes(s: &BusStatus) -> Vec<String> {
    let mut notes = Vec::new();
    for d in s.devices() {
        if d.rejected > 0 {
            notes.push(format!(
                "device {}: {} samples refused, the last one because: {}",
                d.device,
                d.rejected,
                d.last_reject().as_str()
            ));
        }
    }
    if s.invalid_samples > 0 {
        notes.push(format!(
            "{} raw samples refused before reaching any device, the last one because: {} (some process publishes garbage on the raw service)",
            s.invalid_samples,
            RejectReason::from_u32(s.last_invalid).as_str()
        ));
    }
    if s.untracked_samples > 0 {
        notes.push(format!(
            "{} samples of devices that did not fit in the device table ({} devices not in the lab were forgotten after falling silent)",
            s.untracked_samples, s.expired_devices
        ));
    }
    for t in s.targets() {
        if t.flags & TARGET_SENSOR_SILENT != 0 {
            notes.push(format!(
                "target {}: its device streams, but the sensor it reads has never sent (check `sensor` in lab.toml and that the station is plugged in)",
                t.target
            ));
        }
    }
    for (system, targets) in unregistered_systems(s) {
        notes.push(format!(
            "system {system} is UNREGISTERED: no registration maps it to display coordinates, so {} {} its raw tracker coordinates as display coordinates (run `trackbus register`)",
            if targets.len() == 1 { "target" } else { "targets" },
            if targets.len() == 1 {
                format!("{} publishes", targets[0])
            } else {
                format!("{} publish", targets.join(", "))
            }
        ));
    }
    notes
}

/// `1 device`, `3 devices`.
pub fn plural(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackbus_schema::{Name, TargetStatus};

    fn snapshot() -> BusStatus {
        let mut s = BusStatus::empty();
        s.t_nanos = now_nanos();
        s.device_count = 3;
        s.devices[0] = DeviceStatus {
            device: Name::new("fastrak").unwrap(),
            state: DeviceState::Streaming as u32,
            rate_hz: 240.0,
            expected_rate_hz: 120.0,
            sensors: 0b11,
            configured: 1,
            ..DeviceStatus::default()
        };
        s.devices[1] = DeviceStatus {
            device: Name::new("spare").unwrap(),
            state: DeviceState::Disabled as u32,
            expected_rate_hz: 10.0,
            configured: 1,
            ..DeviceStatus::default()
        };
        s.devices[2] = DeviceStatus {
            device: Name::new("wand-dev").unwrap(),
            state: DeviceState::Streaming as u32,
            rate_hz: 90.0,
            expected_rate_hz: 90.0,
            sensors: 1,
            configured: 1,
            ..DeviceStatus::default()
        };
        s.target_count = 3;
        for (i, (name, sys, flags)) in [
            ("head", "magnetic", TARGET_UNREGISTERED),
            ("hand", "magnetic", TARGET_UNREGISTERED),
            ("wand", "optical", 0),
        ]
        .into_iter()
        .enumerate()
        {
            s.targets[i] = TargetStatus {
                target: Name::new(name).unwrap(),
                state: PoseState::Ok as u32,
                system: Name::new(sys).unwrap(),
                flags,
                flaps: i as u32,
                ..TargetStatus::default()
            };
        }
        s
    }

    fn row<'a>(screen: &'a str, first: &str) -> &'a str {
        screen
            .lines()
            .find(|l| l.split_whitespace().next() == Some(first))
            .unwrap_or_else(|| panic!("no row {first} in\n{screen}"))
    }

    #[test]
    fn disabled_devices_read_disabled_and_rates_are_per_sensor() {
        let screen = render_status(Some(&snapshot()), &[], None);
        let spare = row(&screen, "spare");
        assert!(spare.contains("disabled"), "{spare}");
        assert!(
            !spare.contains("gone") && !spare.contains("0/10"),
            "{spare}"
        );
        let fastrak = row(&screen, "fastrak");
        assert!(fastrak.contains("120/120 ×2"), "{fastrak}");
        assert!(!fastrak.contains("240"), "{fastrak}");
        assert!(row(&screen, "wand-dev").contains("90/90"));
    }

    #[test]
    fn unregistered_systems_are_named_on_the_screen() {
        let screen = render_status(Some(&snapshot()), &[], None);
        assert!(
            row(&screen, "head").contains("magnetic UNREGISTERED"),
            "{screen}"
        );
        let wand = row(&screen, "wand");
        assert!(
            wand.contains("optical") && !wand.contains("UNREGISTERED"),
            "{wand}"
        );
        let note = screen
            .lines()
            .find(|l| l.starts_with("! system magnetic is UNREGISTERED"))
            .unwrap_or_else(|| panic!("{screen}"));
        assert!(note.contains("targets head, hand publish"), "{note}");
        assert!(!screen.contains("system optical is"), "{screen}");
    }

    #[test]
    fn columns_that_are_dashes_only_are_left_out_and_flaps_shown() {
        let screen = render_status(Some(&snapshot()), &[], None);
        // No pose stream (one-shot status): no position or latency columns.
        assert!(!screen.contains("POSITION"), "{screen}");
        assert!(!screen.contains("e2e p50"), "{screen}");
        assert!(!screen.contains("BUS p50"), "{screen}");
        assert!(screen.contains("FLAPS"), "{screen}");
        let wand = row(&screen, "wand");
        assert!(wand.split_whitespace().any(|w| w == "2"), "{wand}");
        // With a stream reader the position appears.
        let mut w = BTreeMap::new();
        let mut wand = TargetWindow::default();
        wand.poses = 1;
        wand.position = [0.1, 0.2, 0.3];
        w.insert("wand".to_owned(), wand);
        let screen = render_status(Some(&snapshot()), &[], Some(&w));
        assert!(
            screen.contains("POSITION") && screen.contains("+0.100 +0.200 +0.300"),
            "{screen}"
        );
    }
}
