//! `trackbus replay`: a recording's raw samples back onto a bus, as if its
//! drivers were running.

use std::collections::{BTreeMap, HashMap};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::node::{Node, NodeState, NodeView};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::{CallbackProgression, ipc};
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use serde::Serialize;
use trackbus_client::Bus;
use trackbus_record::{Body, Entry, RecordingReader};
use trackbus_schema::{BusName, BusStatus, Name, RawHeader, RawSample, explain, now_nanos};
use trackbus_support::{BusArgs, Shutdown, driver_node_name, join};

use crate::stats::parse_duration;

/// Put a recording's raw samples back on a bus, as if its drivers ran.
///
/// Every recorded raw sample is published on BUS/v1/raw under its recorded
/// device id, with its recorded sequence numbers, at its original pace
/// (--speed X: X times faster; --asap: as fast as the fusion service takes
/// them), so the fusion service and renderers run against a real session.
/// Ground truth of simulated devices is replayed too (--no-truth: not).
///
/// Stamps are moved to now: each sample keeps its place in time relative
/// to the others (divided by X with --speed) and its measured stage
/// intervals; t_publish is the moment it is published. The recorded driver
/// session is kept when the fusion service has not seen it (or a newer
/// one) yet; otherwise, and for every pass after the first with --loop, the
/// sessions move to now with the stamps, so the fusion service takes each
/// pass as a driver restart and accepts it.
///
/// Refuses to publish a device that a live driver publishes on the bus
/// (two sources under one id), unless --force.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The recording (written by `trackbus record`)
    #[arg(value_name = "IN.mcap")]
    input: PathBuf,
    #[command(flatten)]
    bus: BusArgs,
    /// Play X times faster (0.1 to 100)
    #[arg(long, default_value_t = 1.0, value_name = "X", conflicts_with = "asap")]
    speed: f64,
    /// As fast as possible (in batches the fusion service's queue holds);
    /// stamps are then compressed in time, so velocities are not the recorded ones
    #[arg(long)]
    asap: bool,
    /// Start again at the end, until Ctrl-C (each pass a new driver session)
    #[arg(long = "loop")]
    looped: bool,
    /// Start this far into the recording, e.g. 10s
    #[arg(long, value_parser = parse_duration, value_name = "T")]
    from: Option<Duration>,
    /// Stop this far into the recording, e.g. 1m
    #[arg(long, value_parser = parse_duration, value_name = "T")]
    until: Option<Duration>,
    /// Replay only these devices (repeatable) [default: all]
    #[arg(long = "device", value_name = "ID")]
    devices: Vec<String>,
    /// Do not replay the ground truth of simulated devices
    #[arg(long)]
    no_truth: bool,
    /// Publish even where a live driver already publishes the same device id
    #[arg(long)]
    force: bool,
    /// How long to wait for the fusion service to create the raw service
    #[arg(long, default_value = "30s", value_parser = parse_duration)]
    wait: Duration,
    /// Print the summary as JSON on stdout
    #[arg(long)]
    json: bool,
}

/// What a first pass over the file found.
#[derive(Debug, Default)]
struct Scan {
    /// Recorded device ids, with whether they have ground truth.
    devices: BTreeMap<Name, bool>,
    raw: u64,
    undecodable: u64,
    first_publish: Option<u64>,
    last_publish: u64,
    start: Option<u64>,
    truncated: bool,
}

fn scan(path: &std::path::Path) -> anyhow::Result<Scan> {
    let mut s = Scan::default();
    let mut reader = RecordingReader::open(path)?;
    for entry in reader.by_ref() {
        match entry? {
            Entry::Message(m) => match &m.body {
                Body::Raw(h, _) => {
                    s.devices.entry(h.device).or_insert(false);
                    s.raw += 1;
                    // The earliest, not the first in the file: samples of
                    // several devices arrive slightly out of order.
                    let first = s.first_publish.get_or_insert(h.t_publish_nanos);
                    *first = (*first).min(h.t_publish_nanos);
                    s.last_publish = s.last_publish.max(h.t_publish_nanos);
                }
                Body::Truth(h, _) => {
                    s.devices.insert(h.device, true);
                }
                Body::Undecodable(_) => s.undecodable += 1,
                _ => {}
            },
            Entry::Metadata { name, entries } if name == trackbus_record::INFO_METADATA => {
                s.start = entries
                    .get("start_monotonic_nanos")
                    .and_then(|v| v.parse().ok());
            }
            _ => {}
        }
    }
    s.truncated = reader.truncated();
    Ok(s)
}

/// Live driver processes on the bus, by device: `(device, pid)`.
fn live_drivers(bus: &BusName) -> Vec<(Name, u32)> {
    let mut live = Vec::new();
    let _ = Node::<ipc::Service>::list(&bus.iceoryx_config(), |state| {
        if let NodeState::Alive(view) = state
            && let Some(d) = view.details()
            && let Some(dev) = d.name().as_str().strip_prefix("driver/")
            && let Ok(name) = Name::new(dev)
        {
            live.push((name, d.process_id().value() as u32));
        }
        CallbackProgression::Continue
    });
    live
}

/// One replayed device: a driver node of its own (so the fusion service
/// sees a driver come and go), its raw publisher, and its truth publisher.
struct Device {
    _node: Node<ipc::Service>,
    raw: Publisher<ipc::Service, RawSample, RawHeader>,
    wake: Notifier<ipc::Service>,
    truth: Option<Publisher<ipc::Service, RawSample, RawHeader>>,
    published: u64,
    truth_published: u64,
    failed: u64,
}

fn open_device(
    bus: &BusName,
    device: Name,
    truth: bool,
    shutdown: &Shutdown,
    wait: Duration,
) -> anyhow::Result<Option<Device>> {
    let node = join::<ipc::Service>(bus, &driver_node_name(&device))?;
    let name = bus.raw_service()?;
    let deadline = Instant::now() + wait;
    let mut said = false;
    let service = loop {
        match node
            .service_builder(&name)
            .publish_subscribe::<RawSample>()
            .user_header::<RawHeader>()
            .open()
        {
            Ok(s) => break s,
            Err(PublishSubscribeOpenError::DoesNotExist) if Instant::now() < deadline => {
                if !said {
                    trackbus_support::errln!(
                        "waiting for the fusion service on bus {bus} to create {name}..."
                    );
                    said = true;
                }
                if !shutdown.sleep(Duration::from_millis(50)) {
                    return Ok(None);
                }
            }
            Err(PublishSubscribeOpenError::DoesNotExist) => anyhow::bail!(
                "no fusion service runs on bus {bus} ({name} does not exist after {wait:?}): start one (`trackbus up`, or trackbus-fusion --config LAB) first"
            ),
            Err(e) => anyhow::bail!("cannot open {name}: {}", explain::pubsub_open(e)),
        }
    };
    let event = loop {
        match node.service_builder(&name).event().open() {
            Ok(e) => break e,
            Err(EventOpenError::DoesNotExist) if Instant::now() < deadline => {
                if !shutdown.sleep(Duration::from_millis(10)) {
                    return Ok(None);
                }
            }
            Err(e) => anyhow::bail!(
                "cannot open the event service {name}: {}",
                explain::event_open(e)
            ),
        }
    };
    let raw = service.publisher_builder().create().map_err(|e| {
        anyhow::anyhow!(
            "cannot publish {device} on {name}: {e:?} (the raw service has a publisher slot per configured device and spare; raise [fusion] spare_devices)"
        )
    })?;
    let wake = event
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("cannot wake the fusion service on {name}: {e:?}"))?;
    let truth = if truth {
        let tname = bus.truth_service(&device)?;
        // The simulator's settings, so either may create it.
        node.service_builder(&tname)
            .publish_subscribe::<RawSample>()
            .user_header::<RawHeader>()
            .max_publishers(2)
            .max_subscribers(8)
            .subscriber_max_buffer_size(1024)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .ok()
            .and_then(|s| s.publisher_builder().create().ok())
    } else {
        None
    };
    Ok(Some(Device {
        _node: node,
        raw,
        wake,
        truth,
        published: 0,
        truth_published: 0,
        failed: 0,
    }))
}

fn send(
    publisher: &Publisher<ipc::Service, RawSample, RawHeader>,
    header: RawHeader,
    sample: &RawSample,
) -> bool {
    let Ok(mut chunk) = publisher.loan_uninit() else {
        return false;
    };
    *chunk.user_header_mut() = header;
    let mut chunk = chunk.write_payload(*sample);
    chunk.user_header_mut().t_publish_nanos = now_nanos();
    chunk.send().is_ok()
}

/// Recorded time → replay time of one pass.
#[derive(Debug, Clone, Copy)]
struct Timebase {
    /// Replay-clock time of the pass's first sample.
    start: u64,
    /// Its recorded t_publish.
    first: u64,
    /// Speed (1 = original timing); ignored when `asap`.
    speed: f64,
    asap: bool,
}

impl Timebase {
    /// When a sample published at recorded time `t` is due.
    fn due(&self, t: u64) -> u64 {
        if self.asap {
            return 0;
        }
        let dt = t as i128 - self.first as i128;
        (self.start as i128 + (dt as f64 / self.speed) as i128).max(1) as u64
    }

    /// A recorded stamp of a sample recorded-published at `t_pub`, sent now.
    fn stamp(&self, t: u64, t_pub: u64, now: u64) -> u64 {
        if t == 0 {
            return 0;
        }
        if self.asap {
            // Keep the stage interval before publishing.
            return now.saturating_sub(t_pub.saturating_sub(t)).max(1);
        }
        self.due(t)
    }
}

/// How one recorded driver session was replayed.
#[derive(Debug, Clone, Serialize)]
struct SessionMap {
    pass: u64,
    recorded: u64,
    replayed: u64,
    /// Replayed sequence number = recorded − this.
    seq_offset: u64,
}

#[derive(Debug, Default, Serialize)]
struct DeviceSummary {
    device: String,
    sessions: Vec<SessionMap>,
    published: u64,
    truth_published: u64,
    failed: u64,
    fusion_lost: u64,
}

#[derive(Debug, Default, Serialize)]
struct Summary {
    file: String,
    bus: String,
    passes: u64,
    published: u64,
    undecodable_skipped: u64,
    /// Times the replay fell more than 200 ms behind and moved its clock.
    fell_behind: u64,
    truncated_file: bool,
    devices: Vec<DeviceSummary>,
}

const BEHIND_NANOS: u64 = 200_000_000;
/// With --until: how far past it the file is read for samples of other
/// devices recorded slightly out of order.
const UNTIL_SLACK_NANOS: u64 = 1_000_000_000;
/// With --asap: samples published before the replay lets the fusion
/// service catch up for a millisecond.
const ASAP_BATCH: u64 = 64;

fn status_now(status: &mut trackbus_client::StatusReader<ipc::Service>) -> Option<Box<BusStatus>> {
    status.latest(Duration::from_millis(600))
}

pub fn run(args: ReplayArgs) -> anyhow::Result<()> {
    if !(args.speed.is_finite() && (0.1..=100.0).contains(&args.speed)) {
        anyhow::bail!("--speed {} is out of range: 0.1 to 100", args.speed);
    }
    let bus_name = args.bus.resolve(None).context("invalid bus name")?;
    let quiet = args.json;
    let found = scan(&args.input)
        .with_context(|| format!("cannot read the recording {}", args.input.display()))?;
    let wanted: Vec<Name> = if args.devices.is_empty() {
        found.devices.keys().copied().collect()
    } else {
        let mut v = Vec::new();
        for d in &args.devices {
            let n = Name::new(d).map_err(|e| anyhow::anyhow!("--device {d:?}: {e}"))?;
            if !found.devices.contains_key(&n) {
                anyhow::bail!(
                    "device {d} is not in {} (it has: {})",
                    args.input.display(),
                    found
                        .devices
                        .keys()
                        .map(|n| n.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            v.push(n);
        }
        v
    };
    let Some(first_publish) = found.first_publish else {
        anyhow::bail!("{} holds no raw samples to replay", args.input.display());
    };
    if found.truncated && !quiet {
        trackbus_support::errln!(
            "note: {} ends inside a record (its recorder was killed?): replaying what is there",
            args.input.display()
        );
    }
    let t0 = found.start.unwrap_or(first_publish).min(first_publish);
    // A window beyond the u64 nanosecond range (585 years) saturates: it
    // is past the end of any recording and refused as such below.
    let after_start =
        |d: std::time::Duration| t0.saturating_add(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
    let from = args.from.map(after_start).unwrap_or(t0);
    let until = args.until.map(after_start);
    if until.is_some_and(|u| u < from) {
        anyhow::bail!("--until is before --from");
    }
    if from > found.last_publish {
        anyhow::bail!(
            "--from is past the end: the recording lasts {:.1} s",
            (found.last_publish - t0) as f64 * 1e-9
        );
    }

    let live: Vec<(Name, u32)> = live_drivers(&bus_name)
        .into_iter()
        .filter(|(d, _)| wanted.contains(d))
        .collect();
    if !live.is_empty() && !args.force {
        let list = live
            .iter()
            .map(|(d, pid)| format!("{d} (pid {pid})"))
            .collect::<Vec<_>>()
            .join(", ");
        anyhow::bail!(
            "a live driver already publishes {list} on bus {bus_name}: replaying under the same id would mix two sources. Stop it (or its lab), replay onto another bus (--bus), replay other devices only (--device), or pass --force to publish alongside it"
        );
    }

    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let bus = Bus::open_as(bus_name.as_str(), "replay")
        .with_context(|| format!("cannot join bus {bus_name}"))?;
    let mut devices: HashMap<Name, Device> = HashMap::new();
    for d in &wanted {
        let truth = found.devices.get(d).copied().unwrap_or(false) && !args.no_truth;
        match open_device(&bus_name, *d, truth, &shutdown, args.wait)? {
            Some(dev) => {
                devices.insert(*d, dev);
            }
            None => return Ok(()),
        }
    }
    let mut status = bus
        .status()
        .with_context(|| format!("cannot read the status of bus {bus_name}"))?;
    let first_status = status_now(&mut status);
    let dropped_before: HashMap<Name, u64> = first_status
        .as_ref()
        .map(|s| s.devices().iter().map(|d| (d.device, d.dropped)).collect())
        .unwrap_or_default();

    let span = found.last_publish.min(until.unwrap_or(u64::MAX)) - from;
    if !quiet {
        trackbus_support::errln!(
            "replaying {} ({} devices, {:.1} s{}) onto bus {bus_name} {}; Ctrl-C stops",
            args.input.display(),
            devices.len(),
            span as f64 * 1e-9,
            if args.looped { ", looped" } else { "" },
            if args.asap {
                "as fast as possible".to_owned()
            } else {
                format!("at {}x", args.speed)
            }
        );
    }
    let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
        let b = indicatif::ProgressBar::new(span.max(1) / 1_000_000);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    });

    let mut summary = Summary {
        file: args.input.display().to_string(),
        bus: bus_name.to_string(),
        truncated_file: found.truncated,
        ..Summary::default()
    };
    // Recorded (device, session) → replayed session, per pass.
    let mut sessions_used: BTreeMap<Name, Vec<SessionMap>> = BTreeMap::new();
    // The newest session given to each device in any pass: the status the
    // fusion service publishes lags, so each pass's sessions must also be
    // newer than the last pass's.
    let mut latest_assigned: HashMap<Name, u64> = HashMap::new();
    let mut next_line = Instant::now() + Duration::from_secs(5);
    'passes: loop {
        // What the fusion service knows now: a session it saw (or a newer
        // one) would have its samples ignored as repeats.
        let known: HashMap<Name, u64> = status_now(&mut status)
            .map(|s| s.devices().iter().map(|d| (d.device, d.session)).collect())
            .unwrap_or_default();
        let mut assigned: HashMap<(Name, u64), (u64, u64)> = HashMap::new();
        for (d, s) in known {
            let l = latest_assigned.entry(d).or_insert(0);
            *l = (*l).max(s);
        }
        let mut tb: Option<Timebase> = None;
        let mut batch = 0u64;
        let mut reader = RecordingReader::open(&args.input)?;
        for entry in reader.by_ref() {
            if shutdown.requested() {
                break 'passes;
            }
            let Entry::Message(m) = entry? else { continue };
            let (truth, h, s) = match &m.body {
                Body::Raw(h, s) => (false, *h, *s),
                Body::Truth(h, s) => (true, *h, *s),
                Body::Undecodable(_) => {
                    if summary.passes == 0 {
                        summary.undecodable_skipped += 1;
                    }
                    continue;
                }
                _ => continue,
            };
            if h.t_publish_nanos < from {
                continue;
            }
            if let Some(u) = until
                && h.t_publish_nanos > u
            {
                // Samples of several devices are slightly out of order in
                // the file: one past the end does not end the others.
                if h.t_publish_nanos > u.saturating_add(UNTIL_SLACK_NANOS) {
                    break;
                }
                continue;
            }
            let Some(dev) = devices.get_mut(&h.device) else {
                continue;
            };
            if truth && dev.truth.is_none() {
                continue;
            }
            let tb = tb.get_or_insert_with(|| Timebase {
                start: now_nanos() + 2_000_000,
                first: h.t_publish_nanos,
                speed: args.speed,
                asap: args.asap,
            });
            // Pace.
            if args.asap {
                batch += 1;
                if batch.is_multiple_of(ASAP_BATCH) {
                    shutdown.sleep(Duration::from_millis(1));
                }
            } else {
                let due = tb.due(h.t_publish_nanos);
                let now = now_nanos();
                if due > now {
                    let d = Duration::from_nanos(due - now);
                    if !shutdown.sleep(d) {
                        break 'passes;
                    }
                } else if now - due > BEHIND_NANOS {
                    // Too far behind for the fusion service's age check:
                    // move the clock, say so at the end.
                    tb.start += now - due;
                    summary.fell_behind += 1;
                }
            }
            // Session: the recorded one when the fusion service has not
            // seen it, else one moved to now with its sequence numbers
            // starting at 0 (so no gap is counted before the first).
            let key = (h.device, h.session);
            let (session, base_seq) = match assigned.get(&key) {
                Some(s) => *s,
                None => {
                    let now = now_nanos();
                    let seen = latest_assigned.get(&h.device).copied().unwrap_or(0);
                    let kept = summary.passes == 0 && h.session <= now && h.session > seen;
                    let s = if kept {
                        (h.session, 0)
                    } else {
                        let moved = if args.asap {
                            now.saturating_sub(tb.first.saturating_sub(h.session))
                        } else {
                            tb.due(h.session).min(now)
                        };
                        (moved.max(seen + 1), h.seq)
                    };
                    assigned.insert(key, s);
                    latest_assigned.insert(h.device, s.0);
                    sessions_used.entry(h.device).or_default().push(SessionMap {
                        pass: summary.passes,
                        recorded: h.session,
                        replayed: s.0,
                        seq_offset: s.1,
                    });
                    s
                }
            };
            let now = now_nanos();
            let mut out = h;
            out.session = session;
            out.seq = h.seq.saturating_sub(base_seq);
            out.t_sample_nanos = tb.stamp(h.t_sample_nanos, h.t_publish_nanos, now);
            out.t_read_nanos = tb.stamp(h.t_read_nanos, h.t_publish_nanos, now);
            out.driver_pid = std::process::id();
            if !args.asap && out.period_nanos > 0 {
                out.period_nanos = ((out.period_nanos as f64 / args.speed) as u64).max(1);
            }
            if truth {
                if let Some(p) = &dev.truth
                    && send(p, out, &s)
                {
                    dev.truth_published += 1;
                }
            } else if send(&dev.raw, out, &s) {
                dev.published += 1;
                summary.published += 1;
                let _ = dev.wake.notify();
            } else {
                dev.failed += 1;
            }
            let pos = h.t_publish_nanos.saturating_sub(from) / 1_000_000;
            if let Some(b) = &bar {
                b.set_position(pos);
                b.set_message(format!(
                    "{:.1} s, pass {}, {} samples",
                    pos as f64 * 1e-3,
                    summary.passes + 1,
                    summary.published
                ));
            } else if !quiet && Instant::now() >= next_line {
                next_line = Instant::now() + Duration::from_secs(5);
                trackbus_support::errln!(
                    "replaying: {:.1} of {:.1} s, pass {}, {} samples published",
                    pos as f64 * 1e-3,
                    span as f64 * 1e-9,
                    summary.passes + 1,
                    summary.published
                );
            }
        }
        summary.passes += 1;
        if !args.looped || shutdown.requested() {
            break;
        }
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    // Give the fusion service a status period to count what it got.
    std::thread::sleep(Duration::from_millis(300));
    let last_status = status_now(&mut status);
    for (name, dev) in &devices {
        let lost = last_status
            .as_ref()
            .and_then(|s| {
                s.devices()
                    .iter()
                    .find(|d| d.device == *name)
                    .map(|d| d.dropped)
            })
            .map(|d| d.saturating_sub(dropped_before.get(name).copied().unwrap_or(0)))
            .unwrap_or(0);
        summary.devices.push(DeviceSummary {
            device: name.to_string(),
            sessions: sessions_used.get(name).cloned().unwrap_or_default(),
            published: dev.published,
            truth_published: dev.truth_published,
            failed: dev.failed,
            fusion_lost: lost,
        });
    }
    summary.devices.sort_by(|a, b| a.device.cmp(&b.device));
    if args.json {
        trackbus_support::outln!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    trackbus_support::outln!(
        "replayed {} raw samples in {} pass{} onto bus {}",
        summary.published,
        summary.passes,
        if summary.passes == 1 { "" } else { "es" },
        summary.bus
    );
    for d in &summary.devices {
        trackbus_support::outln!(
            "  {:<24} {:>8} samples  {:>8} truth  sessions {}",
            d.device,
            d.published,
            d.truth_published,
            d.sessions
                .iter()
                .map(|m| if m.recorded == m.replayed {
                    format!("{} (as recorded)", m.replayed)
                } else {
                    format!("{} (recorded {})", m.replayed, m.recorded)
                })
                .collect::<Vec<_>>()
                .join(", ")
        );
        if d.failed > 0 || d.fusion_lost > 0 {
            trackbus_support::outln!(
                "    {} could not be published; the fusion service counted {} missing (gaps in the recording count too)",
                d.failed,
                d.fusion_lost
            );
        }
    }
    if summary.undecodable_skipped > 0 {
        trackbus_support::outln!(
            "skipped {} messages this build cannot decode",
            summary.undecodable_skipped
        );
    }
    if summary.fell_behind > 0 {
        trackbus_support::outln!(
            "fell more than 200 ms behind the recorded timing {} times (the machine was busy): the stamps moved on by as much",
            summary.fell_behind
        );
    }
    Ok(())
}
