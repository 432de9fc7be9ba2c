//! `trackbus status`: the bus as it is, from any terminal.

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::Context;
use iceoryx2::node::{Node, NodeState, NodeView};
use iceoryx2::prelude::{CallbackProgression, ipc};
use serde::Serialize;
use trackbus_client::Bus;
use trackbus_schema::bridge::bridged_state_str;
use trackbus_schema::{
    BridgeStatus, BusStatus, Contributors, PoseState, RejectReason, TARGET_SENSOR_SILENT,
    TARGET_UNREGISTERED, now_nanos,
};
use trackbus_support::BusArgs;

use crate::screen::{ProcRow, render_status};

/// Show the bus as it is: devices, drivers, rates, losses, targets, pose ages.
///
/// Devices with their driver pids, states, rates and losses; targets with
/// their state and pose age.
///
/// Reads the status snapshot the fusion service publishes; when there is
/// none, lists the processes that are on the bus.
#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    #[command(flatten)]
    bus: BusArgs,
    /// Lab file whose `[lab] bus` is the default bus (like `trackbus up LAB.TOML`)
    #[arg(long, value_name = "LAB.TOML")]
    config: Option<std::path::PathBuf>,
    /// Print JSON instead of tables
    #[arg(long)]
    json: bool,
    /// Refresh every second until Ctrl-C (the screen is redrawn in place
    /// on a terminal; into a pipe each snapshot is printed after the last)
    #[arg(long)]
    watch: bool,
    /// How long to wait for a status snapshot
    #[arg(long, value_name = "DURATION", default_value = "2s", value_parser = crate::stats::parse_duration)]
    timeout: Duration,
}

#[derive(Debug, Serialize)]
struct DeviceJson {
    id: String,
    configured: bool,
    driver_pid: u32,
    state: &'static str,
    /// Samples per second, all sensors.
    rate_hz: f32,
    /// Samples per second of one sensor (`rate_hz` / sensors seen): what
    /// `expected_rate_hz` is.
    rate_per_sensor_hz: f32,
    expected_rate_hz: f32,
    last_seq: u64,
    received: u64,
    dropped: u64,
    rejected: u64,
    superseded: u64,
    restarts: u32,
    /// Why the newest refused sample was refused ("none" when none was).
    last_reject: &'static str,
    sensors: Vec<u32>,
    age_ms: Option<f64>,
    bus_p50_us: f64,
    /// The driver's newest warning or error, from its report on the bus
    /// (`null` when its driver reports none or publishes no report).
    last_problem: Option<ProblemJson>,
}

#[derive(Debug, Serialize)]
struct ProblemJson {
    /// `warning` or `error`.
    level: &'static str,
    /// In full, with its fields.
    message: String,
    /// How long ago it was logged, ms.
    age_ms: f64,
    /// Warnings and errors the driver logged since it started.
    count: u64,
}

/// The newest report of every device's driver that publishes one (waiting
/// at most two report intervals for the first).
fn driver_reports(
    bus: &Bus,
    name: &trackbus_schema::BusName,
    s: &BusStatus,
) -> BTreeMap<String, trackbus_schema::DriverReport> {
    use trackbus_support::report::{REPORT_INTERVAL, open_report};
    let subs: Vec<_> = s
        .devices()
        .iter()
        .filter_map(|d| open_report(bus.node(), name, &d.device).map(|r| (d.device, r)))
        .collect();
    let mut out = BTreeMap::new();
    let deadline = std::time::Instant::now() + 2 * REPORT_INTERVAL + Duration::from_millis(100);
    while out.len() < subs.len() && std::time::Instant::now() < deadline {
        for (device, sub) in &subs {
            while let Ok(Some(r)) = sub.receive() {
                // Only a report of the device asked for is believed.
                if r.payload().device == *device {
                    out.insert(device.to_string(), *r.payload());
                }
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    out
}

fn problem_json(r: &trackbus_schema::DriverReport) -> Option<ProblemJson> {
    (r.level > 0).then(|| ProblemJson {
        level: r.level_str(),
        message: r.message(),
        age_ms: now_nanos().saturating_sub(r.t_problem_nanos) as f64 / 1e6,
        count: r.problems,
    })
}

#[derive(Debug, Serialize)]
struct TargetJson {
    name: String,
    state: &'static str,
    sources: String,
    rate_hz: f32,
    poses: u64,
    age_ms: Option<f64>,
    /// The sensor this target reads never sent while its device streams.
    sensor_silent: bool,
    /// No registration for its tracking system: raw tracker coordinates.
    unregistered: bool,
    /// Its tracking system (`system` of its device, else the device id).
    system: String,
    /// Times it went stale and fresh again since the fusion service started.
    flaps: u32,
    /// Silence after which it is declared stale, ms (two periods, the
    /// `[fusion]` floor and hysteresis applied).
    stale_after_ms: f64,
}

#[derive(Debug, Serialize)]
struct StatusJson {
    bus: String,
    fusion_pid: u32,
    fusion_session: u64,
    registration_generation: u64,
    registration_refused: u64,
    status_age_ms: f64,
    /// Samples of devices that did not fit in the table.
    untracked_samples: u64,
    /// Samples refused before reaching any device (bad device ids...).
    invalid_samples: u64,
    /// Why the newest of those was refused.
    last_invalid: &'static str,
    /// Devices not in the lab forgotten after they fell silent.
    expired_devices: u32,
    devices: Vec<DeviceJson>,
    targets: Vec<TargetJson>,
}

fn to_json(
    bus: &str,
    s: &BusStatus,
    reports: &BTreeMap<String, trackbus_schema::DriverReport>,
) -> StatusJson {
    let now = now_nanos();
    let age = |t: u64| (t > 0).then(|| now.saturating_sub(t) as f64 / 1e6);
    StatusJson {
        bus: bus.to_owned(),
        fusion_pid: s.fusion_pid,
        fusion_session: s.fusion_session,
        registration_generation: s.registration_generation,
        registration_refused: s.registration_refused,
        status_age_ms: now.saturating_sub(s.t_nanos) as f64 / 1e6,
        untracked_samples: s.untracked_samples,
        invalid_samples: s.invalid_samples,
        last_invalid: RejectReason::from_u32(s.last_invalid).as_str(),
        expired_devices: s.expired_devices,
        devices: s
            .devices()
            .iter()
            .map(|d| DeviceJson {
                id: d.device.to_string(),
                configured: d.configured != 0,
                driver_pid: d.driver_pid,
                state: d.state().as_str(),
                rate_hz: d.rate_hz,
                rate_per_sensor_hz: crate::screen::rate_per_sensor(d).0,
                expected_rate_hz: d.expected_rate_hz,
                last_seq: d.last_seq,
                received: d.received,
                dropped: d.dropped,
                rejected: d.rejected,
                superseded: d.superseded,
                restarts: d.restarts,
                last_reject: d.last_reject().as_str(),
                sensors: (0..32).filter(|i| d.sensors & (1 << i) != 0).collect(),
                age_ms: age(d.t_last_nanos),
                bus_p50_us: d.bus_p50_nanos as f64 / 1e3,
                last_problem: reports.get(d.device.as_str()).and_then(problem_json),
            })
            .collect(),
        targets: s
            .targets()
            .iter()
            .map(|t| TargetJson {
                name: t.target.to_string(),
                state: PoseState::from_u32(t.state).as_str(),
                sources: Contributors(t.contributors).describe(),
                rate_hz: t.rate_hz,
                poses: t.poses,
                age_ms: age(t.t_sample_nanos),
                sensor_silent: t.flags & TARGET_SENSOR_SILENT != 0,
                unregistered: t.flags & TARGET_UNREGISTERED != 0,
                system: t.system.to_string(),
                flaps: t.flaps,
                stale_after_ms: f64::from(t.stale_after_us) / 1e3,
            })
            .collect(),
    }
}

/// `(node name, pid, executable)` of every live process on the bus but this one.
fn live_nodes(bus: &Bus) -> Vec<(String, i32, String)> {
    let mut out = Vec::new();
    let _ = Node::<ipc::Service>::list(bus.node().config(), |state| {
        if let NodeState::Alive(v) = state
            && let Some(d) = v.details()
        {
            out.push((
                d.name().as_str().to_owned(),
                d.process_id().value(),
                d.executable().to_string(),
            ));
        }
        CallbackProgression::Continue
    });
    out.retain(|(_, pid, _)| *pid != std::process::id() as i32);
    out.sort();
    out
}

/// Driver rows for the device table, from the live `driver/<id>` nodes.
fn driver_rows(nodes: &[(String, i32, String)]) -> Vec<ProcRow> {
    nodes
        .iter()
        .filter_map(|(name, pid, exe)| {
            let id = name.strip_prefix("driver/")?;
            Some(ProcRow {
                key: id.to_owned(),
                kind: exe.strip_prefix("trackbus-").unwrap_or(exe).to_owned(),
                state: "running".into(),
                pid: Some(*pid as u32),
                restarts: 0,
                problem: None,
            })
        })
        .collect()
}

/// The status snapshot of every bridge on the bus (`<bus>/v1/bridge/*`).
fn bridges(bus: &Bus, timeout: Duration) -> Vec<BridgeStatus> {
    use iceoryx2::prelude::ServiceName;
    use iceoryx2::service::Service as _;
    let prefix = bus.name().bridge_prefix();
    let mut names = Vec::new();
    let _ = ipc::Service::list(bus.node().config(), |d| {
        let n = d.static_details.name().as_str();
        if n.starts_with(&prefix) && matches!(
            d.static_details.messaging_pattern(),
            iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(_)
        ) {
            names.push(n.to_owned());
        }
        CallbackProgression::Continue
    });
    names.sort();
    names.dedup();
    let mut out = Vec::new();
    for n in names {
        let Ok(name) = ServiceName::new(&n) else {
            continue;
        };
        let Ok(service) = bus
            .node()
            .service_builder(&name)
            .publish_subscribe::<BridgeStatus>()
            .open()
        else {
            continue;
        };
        let Ok(sub) = service.subscriber_builder().create() else {
            continue;
        };
        let deadline = std::time::Instant::now() + timeout.min(Duration::from_millis(600));
        let mut got = None;
        while got.is_none() && std::time::Instant::now() < deadline {
            while let Ok(Some(s)) = sub.receive() {
                got = Some(*s.payload());
            }
            if got.is_none() {
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        out.extend(got);
    }
    out
}

fn bridge_json(b: &BridgeStatus) -> serde_json::Value {
    let now = now_nanos();
    serde_json::json!({
        "host_domain": format!("{:08x}", b.domain),
        "role": b.role_str(),
        "pid": b.pid,
        "status_age_ms": now.saturating_sub(b.t_nanos) as f64 / 1e6,
        "received": b.received,
        "sent": b.sent,
        "malformed": b.malformed,
        "refused": b.refused,
        "unsynced": b.unsynced,
        "publish_errors": b.publish_errors,
        "lost_network": b.lost_network,
        "lost_stream": b.lost_stream,
        "lost_local": b.lost_local,
        "raw_in": b.raw_in,
        "raw_out": b.raw_out,
        "peers": b.peers().iter().map(|p| serde_json::json!({
            "host": p.host.to_string(),
            "domain": format!("{:08x}", p.domain),
            "synced": p.synced != 0,
            "offset_ns": p.offset_nanos,
            "uncertainty_ns": p.uncertainty_nanos,
            "rtt_ns": p.rtt_nanos,
            "exchanges": p.exchanges,
            "age_ms": now.saturating_sub(p.t_last_nanos) as f64 / 1e6,
        })).collect::<Vec<_>>(),
        "targets": b.targets().iter().map(|t| serde_json::json!({
            "name": t.target.to_string(),
            "state": bridged_state_str(t.state),
            "from_domain": format!("{:08x}", t.domain),
            "poses": t.poses,
            "hop_ns": t.hop_nanos,
            "other_origin": t.other_origin,
            "age_ms": (t.t_last_nanos > 0).then(|| now.saturating_sub(t.t_last_nanos) as f64 / 1e6),
        })).collect::<Vec<_>>(),
    })
}

fn print_bridges(list: &[BridgeStatus]) {
    let now = now_nanos();
    for b in list {
        println!(
            "bridge ({}, pid {}): received {}, sent {}, malformed {}, refused {}, unsynced {}, raw in {}, raw out {}",
            b.role_str(),
            b.pid,
            b.received,
            b.sent,
            b.malformed,
            b.refused,
            b.unsynced,
            b.raw_in,
            b.raw_out
        );
        let lost = b.lost_network + b.lost_stream + b.lost_local + b.publish_errors;
        if lost > 0 {
            println!(
                "  lost: {} pose messages on the network, {} poses before export (local stream), {} not put on the pose stream, {} publish errors",
                b.lost_network, b.lost_local, b.lost_stream, b.publish_errors
            );
        }
        for p in b.peers() {
            let age = now.saturating_sub(p.t_last_nanos) as f64 / 1e9;
            if p.synced == 0 {
                println!(
                    "  peer {}: clock not synced yet (last heard {age:.1} s ago)",
                    p.host
                );
            } else {
                println!(
                    "  peer {}: clock offset {:+.3} ms ± {:.3} ms (rtt {:.3} ms, {} exchanges; last heard {age:.1} s ago)",
                    p.host,
                    p.offset_nanos as f64 / 1e6,
                    p.uncertainty_nanos as f64 / 1e6,
                    p.rtt_nanos as f64 / 1e6,
                    p.exchanges
                );
            }
        }
        for t in b.targets() {
            println!(
                "  target {:<16} {:<9} {} poses, hop {:.3} ms{}",
                t.target.to_string(),
                bridged_state_str(t.state),
                t.poses,
                t.hop_nanos as f64 / 1e6,
                if t.other_origin > 0 {
                    format!(", {} from a second origin dropped", t.other_origin)
                } else {
                    String::new()
                }
            );
        }
    }
}

pub fn run(args: StatusArgs) -> anyhow::Result<()> {
    let lab = match &args.config {
        Some(p) => Some(trackbus_support::lab::Lab::load(p)?),
        None => None,
    };
    let bus_name = args.bus.resolve(lab.as_ref()).context("invalid bus name")?;
    let bus = Bus::open_as(bus_name.as_str(), "status")?;
    let shutdown = if args.watch {
        Some(trackbus_support::Shutdown::install().context("cannot install the signal handler")?)
    } else {
        None
    };
    // Screen codes only for a terminal: `status --watch | head` gets text.
    let redraw = args.watch && std::io::IsTerminal::is_terminal(&std::io::stdout());
    let mut reader = match bus.status() {
        Ok(r) => r,
        Err(_) => return no_fusion(&bus, args.json, args.timeout),
    };
    loop {
        let Some(s) = reader.latest(args.timeout) else {
            return no_fusion(&bus, args.json, args.timeout);
        };
        let bridge_list = bridges(&bus, args.timeout);
        if args.json {
            let reports = driver_reports(&bus, &bus_name, &s);
            let mut v = serde_json::to_value(to_json(bus_name.as_str(), &s, &reports))?;
            if let Some(o) = v.as_object_mut() {
                o.insert(
                    "bridges".into(),
                    bridge_list.iter().map(bridge_json).collect(),
                );
            }
            println!("{}", serde_json::to_string_pretty(&v)?);
        } else {
            if redraw {
                let _ = crossterm::execute!(
                    std::io::stdout(),
                    crossterm::cursor::MoveTo(0, 0),
                    crossterm::terminal::Clear(crossterm::terminal::ClearType::All)
                );
            } else if args.watch {
                println!();
            }
            println!("bus {bus_name}");
            print!(
                "{}",
                render_status(Some(&s), &driver_rows(&live_nodes(&bus)), None)
            );
            for (device, r) in driver_reports(&bus, &bus_name, &s) {
                if let Some(p) = problem_json(&r) {
                    println!(
                        "! device {device}: its driver's last {} ({} ago, {} in all): {}",
                        p.level,
                        crate::stats::fmt_nanos((p.age_ms * 1e6) as u64),
                        p.count,
                        p.message
                    );
                }
            }
            print_bridges(&bridge_list);
        }
        if !args.watch {
            return Ok(());
        }
        // Ctrl-C or SIGTERM ends the watch cleanly: the node leaves the bus.
        if !shutdown
            .as_ref()
            .is_some_and(|s| s.sleep(Duration::from_secs(1)))
        {
            return Ok(());
        }
    }
}

fn no_fusion(bus: &Bus, json: bool, timeout: Duration) -> anyhow::Result<()> {
    // A render node may run a bridge and no fusion service.
    let bridge_list = bridges(bus, timeout);
    if !bridge_list.is_empty() {
        if json {
            let v = serde_json::json!({
                "bus": bus.name().to_string(),
                "fusion_pid": 0,
                "bridges": bridge_list.iter().map(bridge_json).collect::<Vec<_>>(),
            });
            println!("{}", serde_json::to_string_pretty(&v)?);
        } else {
            println!("bus {} (no fusion service on this bus)", bus.name());
            print_bridges(&bridge_list);
        }
        return Ok(());
    }
    let nodes = live_nodes(bus);
    let mut msg = format!(
        "no fusion service is publishing status on bus {} (start one with `trackbus up`)",
        bus.name()
    );
    if nodes.is_empty() {
        msg.push_str("; no process is on this bus");
    } else {
        msg.push_str("; processes on the bus:");
        for (name, pid, exe) in nodes {
            msg.push_str(&format!("\n  {name:<28} pid {pid:<8} {exe}"));
        }
    }
    anyhow::bail!(msg)
}
