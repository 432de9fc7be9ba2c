//! `trackbus record`: the whole bus into an MCAP file.

use std::collections::{BTreeMap, HashMap};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::{CallbackProgression, ipc};
use iceoryx2::service::Service;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::PortFactory;
use serde::Serialize;
use trackbus_client::Bus;
use trackbus_record::{
    CLOCK_OFFSET_KEY, Clock, INFO_METADATA, LAB_ATTACHMENT, REGISTRATION_ATTACHMENT,
    RecordingWriter, SUMMARY_METADATA, TOML_MEDIA_TYPE, WriteError,
};
use trackbus_schema::{BusStatus, Name, RawHeader, RawSample, explain, now_nanos};
use trackbus_support::lab::Lab;
use trackbus_support::{BusArgs, Shutdown};

use crate::stats::parse_duration;

/// Record everything on a bus into an MCAP file.
///
/// Writes every raw sample (/raw/DEVICE), the ground truth of simulated
/// devices (/truth/DEVICE), every pose (/pose/TARGET), the bus status
/// (/status), renderers' frame reports (/frames/RENDERER), and the lab
/// and registration files in force (attachments lab.toml and
/// registration.toml; a registration reloaded while recording is attached
/// again). Messages are JSON with a JSON Schema per channel: Foxglove and
/// the `mcap` tool open the file as it is (docs/record.md).
///
/// Runs until Ctrl-C (or --duration). Shows progress, and at the end what
/// each channel got and whether anything was lost on the way: sequence
/// gaps in raw samples and poses are counted and compared with what the
/// fusion service counted, so the recorder's own losses are told apart
/// from the devices'. The file is written in chunks of about a second:
/// if the recorder is killed, the file reads up to the last whole chunk.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// The MCAP file to write
    #[arg(value_name = "OUT.mcap")]
    output: PathBuf,
    #[command(flatten)]
    bus: BusArgs,
    /// The lab file in force, stored in the recording with its registration
    /// file [default: ./lab.toml, else the demo lab `trackbus up` runs on
    /// this bus]
    #[arg(long, value_name = "LAB.TOML")]
    config: Option<PathBuf>,
    /// The registration file in force [default: the lab's]
    #[arg(long, value_name = "REGISTRATION.TOML")]
    registration: Option<PathBuf>,
    /// Stop after this long, e.g. 30s, 5m [default: until Ctrl-C]
    #[arg(long, value_parser = parse_duration)]
    duration: Option<Duration>,
    /// How long to wait for the fusion service to create the bus's services
    #[arg(long, default_value = "30s", value_parser = parse_duration)]
    wait: Duration,
    /// Overwrite OUT.mcap if it exists
    #[arg(long)]
    overwrite: bool,
    /// Print the summary as JSON on stdout
    #[arg(long)]
    json: bool,
    /// No progress and no messages on stderr (errors still)
    #[arg(long, short)]
    quiet: bool,
}

type RawSub = Subscriber<ipc::Service, RawSample, RawHeader>;

/// Sequence bookkeeping of one stream (a device's raw samples, a target's poses).
#[derive(Debug, Default, Clone, Copy)]
struct Seq {
    session: u64,
    last: Option<u64>,
    gaps: u64,
}

impl Seq {
    fn see(&mut self, session: u64, seq: u64) {
        if session != self.session {
            self.session = session;
            self.last = None;
        }
        match self.last {
            Some(l) if seq > l => {
                self.gaps += seq - l - 1;
                self.last = Some(seq);
            }
            Some(_) => {}
            None => self.last = Some(seq),
        }
    }
}

#[derive(Debug, Default, Serialize)]
struct Losses {
    /// Raw samples missing from sequence gaps, seen by the recorder.
    raw_gaps: u64,
    /// The same as the fusion service counted it over the recording.
    fusion_raw_gaps: u64,
    /// Raw gaps the fusion service did not see: lost by the recorder.
    raw_lost_by_recorder: u64,
    /// Poses missing from the pose stream (sequence gaps): lost by the recorder.
    poses_lost: u64,
    /// Raw samples with a corrupt device id (not recordable).
    raw_bad_device: u64,
    /// Poses or frames with a corrupt name (not recordable).
    bad_names: u64,
    /// Receive errors from the bus.
    receive_errors: u64,
}

#[derive(Debug, Serialize)]
struct ChannelSummary {
    topic: String,
    messages: u64,
    json_bytes: u64,
}

#[derive(Debug, Serialize)]
struct Summary {
    file: String,
    bus: String,
    seconds: f64,
    messages: u64,
    file_bytes: u64,
    channels: Vec<ChannelSummary>,
    losses: Losses,
    lab: Option<String>,
    registration: Option<String>,
}

fn resolve_lab(args: &RecordArgs, bus: &str) -> anyhow::Result<Option<Lab>> {
    if let Some(p) = &args.config {
        return Lab::load(p)
            .map(Some)
            .with_context(|| format!("cannot use the lab file {}", p.display()));
    }
    let here = Path::new("lab.toml");
    if here.is_file() {
        return Lab::load(here)
            .map(Some)
            .context("cannot use ./lab.toml (pass --config to record another)");
    }
    if let Ok(dir) = crate::runtime::dir(bus) {
        let demo = dir.join("lab.toml");
        if demo.is_file() {
            return Lab::load(&demo)
                .map(Some)
                .with_context(|| format!("cannot use {}", demo.display()));
        }
    }
    Ok(None)
}

fn open_raw(
    bus: &Bus,
    shutdown: &Shutdown,
    wait: Duration,
    quiet: bool,
) -> anyhow::Result<Option<RawSub>> {
    let name = bus.name().raw_service()?;
    let deadline = Instant::now() + wait;
    let mut said = false;
    let service = loop {
        match bus
            .node()
            .service_builder(&name)
            .publish_subscribe::<RawSample>()
            .user_header::<RawHeader>()
            .open()
        {
            Ok(s) => break s,
            Err(PublishSubscribeOpenError::DoesNotExist) if Instant::now() < deadline => {
                if !said && !quiet {
                    trackbus_support::errln!(
                        "waiting for the fusion service on bus {} (start the lab with `trackbus up`)...",
                        bus.name()
                    );
                    said = true;
                }
                if !shutdown.sleep(Duration::from_millis(50)) {
                    return Ok(None);
                }
            }
            Err(PublishSubscribeOpenError::DoesNotExist) => anyhow::bail!(
                "nothing runs on bus {}: no fusion service created {name} within {:?} (start the lab with `trackbus up`, or pass the right --bus)",
                bus.name(),
                wait
            ),
            Err(e) => anyhow::bail!("cannot open {name}: {}", explain::pubsub_open(e)),
        }
    };
    // The deepest queue the service allows: the recorder drains it every
    // millisecond or so, and a chunk written to disk takes a few.
    let depth = service.static_config().subscriber_max_buffer_size();
    let sub = service
        .subscriber_builder()
        .buffer_size(depth)
        .create()
        .map_err(|e| {
            anyhow::anyhow!(
                "cannot read {name}: {e:?} (the raw service allows a few readers: is another recorder running?)"
            )
        })?;
    Ok(Some(sub))
}

/// Devices that publish ground truth on the bus now.
fn truth_devices(bus: &Bus) -> Vec<String> {
    let prefix = format!("{}/{}/truth/", bus.name(), trackbus_schema::LAYOUT_VERSION);
    let mut out = Vec::new();
    let _ = ipc::Service::list(bus.node().config(), |details| {
        if let Some(t) = details.static_details.name().as_str().strip_prefix(&prefix)
            && !out.iter().any(|o| o == t)
        {
            out.push(t.to_owned());
        }
        CallbackProgression::Continue
    });
    out
}

fn open_truth(bus: &Bus, device: &str) -> Option<RawSub> {
    let name = bus.name().truth_service(&Name::new(device).ok()?).ok()?;
    let service = bus
        .node()
        .service_builder(&name)
        .publish_subscribe::<RawSample>()
        .user_header::<RawHeader>()
        .open()
        .ok()?;
    let depth = service.static_config().subscriber_max_buffer_size();
    service
        .subscriber_builder()
        .buffer_size(depth)
        .create()
        .ok()
}

struct Progress {
    bar: Option<indicatif::ProgressBar>,
    next_line: Instant,
}

impl Progress {
    fn new(quiet: bool) -> Self {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let b = indicatif::ProgressBar::new_spinner();
            b.enable_steady_tick(Duration::from_millis(250));
            b
        });
        Self {
            bar,
            next_line: Instant::now() + Duration::from_secs(5),
        }
    }

    fn show(&mut self, quiet: bool, line: String) {
        match &self.bar {
            Some(b) => b.set_message(line),
            None if !quiet && Instant::now() >= self.next_line => {
                self.next_line = Instant::now() + Duration::from_secs(5);
                trackbus_support::errln!("recording: {line}");
            }
            None => {}
        }
    }

    fn done(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

fn fmt_bytes(b: u64) -> String {
    if b >= 10 << 20 {
        format!("{:.0} MB", b as f64 / 1e6)
    } else if b >= 1 << 20 {
        format!("{:.1} MB", b as f64 / 1e6)
    } else {
        format!("{:.0} kB", b as f64 / 1e3)
    }
}

fn read_text(path: &Path) -> Option<String> {
    std::fs::read_to_string(path).ok()
}

/// Sum of the fusion service's gap counts of the devices in `status`.
fn fusion_dropped(status: &BusStatus) -> HashMap<Name, u64> {
    status
        .devices()
        .iter()
        .map(|d| (d.device, d.dropped))
        .collect()
}

pub fn run(args: RecordArgs) -> anyhow::Result<()> {
    if args.output.exists() && !args.overwrite {
        anyhow::bail!(
            "{} exists; pass --overwrite to replace it",
            args.output.display()
        );
    }
    let quiet = args.quiet;
    let pre_bus = args.bus.resolve(None).context("invalid bus name")?;
    let lab = resolve_lab(&args, pre_bus.as_str())?;
    let bus_name = args.bus.resolve(lab.as_ref()).context("invalid bus name")?;
    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let bus = Bus::open_as(bus_name.as_str(), "record")
        .with_context(|| format!("cannot join bus {bus_name}"))?;
    let Some(raw) = open_raw(&bus, &shutdown, args.wait, quiet)? else {
        return Ok(());
    };
    // The fusion service creates the raw service first and the status
    // last: give it a moment to create the rest.
    let deadline = Instant::now() + Duration::from_secs(10);
    let (mut poses, mut status) = loop {
        match (bus.polled_pose_stream(), bus.status()) {
            (Ok(p), Ok(s)) => break (p, s),
            (p, s) if Instant::now() >= deadline => {
                p.with_context(|| format!("cannot read the pose stream of bus {bus_name}"))?;
                s.with_context(|| format!("cannot read the status of bus {bus_name}"))?;
            }
            _ => {
                if !shutdown.sleep(Duration::from_millis(20)) {
                    return Ok(());
                }
            }
        }
    };

    let lab_path = lab
        .as_ref()
        .and_then(|l| l.path.clone())
        .or_else(|| args.config.clone());
    let registration_path = args
        .registration
        .clone()
        .or_else(|| lab.as_ref().map(|l| l.registration_path()));

    let clock = Clock::measure();
    let start = now_nanos();
    let mut w = RecordingWriter::create(&args.output)?;
    let mut info = BTreeMap::new();
    info.insert("bus".to_owned(), bus_name.to_string());
    info.insert(
        CLOCK_OFFSET_KEY.to_owned(),
        clock.unix_minus_monotonic_nanos.to_string(),
    );
    info.insert("start_monotonic_nanos".to_owned(), start.to_string());
    info.insert(
        "recorder".to_owned(),
        format!("trackbus {}", env!("CARGO_PKG_VERSION")),
    );
    info.insert(
        "host".to_owned(),
        std::fs::read_to_string("/etc/hostname")
            .map(|h| h.trim().to_owned())
            .unwrap_or_default(),
    );
    if let Some(p) = &lab_path {
        info.insert("lab_path".to_owned(), p.display().to_string());
    }
    if let Some(p) = &registration_path {
        info.insert("registration_path".to_owned(), p.display().to_string());
    }
    w.metadata(INFO_METADATA, info)?;
    let mut lab_text = None;
    if let Some(p) = &lab_path
        && let Some(text) = read_text(p)
    {
        w.attach(
            LAB_ATTACHMENT,
            TOML_MEDIA_TYPE,
            text.as_bytes(),
            clock.unix(start),
        )?;
        lab_text = Some(p.display().to_string());
    }
    let mut reg_text = registration_path.as_deref().and_then(read_text);
    if let Some(text) = &reg_text {
        w.attach(
            REGISTRATION_ATTACHMENT,
            TOML_MEDIA_TYPE,
            text.as_bytes(),
            clock.unix(start),
        )?;
    }
    if !quiet {
        trackbus_support::errln!(
            "recording bus {bus_name} into {} (lab: {}, registration: {}); Ctrl-C stops",
            args.output.display(),
            lab_text.as_deref().unwrap_or("none found: pass --config"),
            match (&registration_path, &reg_text) {
                (Some(p), Some(_)) => p.display().to_string(),
                (Some(p), None) => format!("{} does not exist", p.display()),
                (None, _) => "none".to_owned(),
            }
        );
    }

    let mut truth: BTreeMap<String, RawSub> = BTreeMap::new();
    let mut frames: BTreeMap<String, trackbus_client::FrameReader<ipc::Service>> = BTreeMap::new();
    let mut raw_seq: HashMap<Name, Seq> = HashMap::new();
    let mut pose_seq: HashMap<Name, Seq> = HashMap::new();
    let mut losses = Losses::default();
    let mut first_status: Option<HashMap<Name, u64>> = None;
    let mut last_status: Option<HashMap<Name, u64>> = None;
    let mut last_status_t = 0u64;
    let mut reg_generation: Option<u64> = None;
    let mut progress = Progress::new(quiet);
    let mut next_tick = Instant::now();
    let began = Instant::now();
    let end = args.duration.map(|d| began + d);
    let mut total = 0u64;

    let result: Result<(), WriteError> = (|| {
        loop {
            let stopping = shutdown.requested() || end.is_some_and(|e| Instant::now() >= e);
            let mut n = 0u64;
            loop {
                match raw.receive() {
                    Ok(Some(s)) => {
                        let t = now_nanos();
                        let (h, p) = (*s.user_header(), *s.payload());
                        drop(s);
                        n += 1;
                        if !h.device.is_valid() {
                            losses.raw_bad_device += 1;
                            continue;
                        }
                        raw_seq.entry(h.device).or_default().see(h.session, h.seq);
                        w.write_raw(false, &h, &p, clock.unix(t), clock.unix(h.t_publish_nanos))?;
                    }
                    Ok(None) => break,
                    Err(_) => {
                        losses.receive_errors += 1;
                        break;
                    }
                }
            }
            while let Some(r) = poses.try_next() {
                n += 1;
                if !r.pose.target.is_valid() {
                    losses.bad_names += 1;
                    continue;
                }
                pose_seq
                    .entry(r.pose.target)
                    .or_default()
                    .see(r.header.fusion_session, r.header.seq);
                match w.write_pose(
                    &r.header,
                    &r.pose,
                    clock.unix(r.t_read_nanos),
                    clock.unix(r.header.t_fusion_out_nanos),
                ) {
                    Err(WriteError::Encode(_)) => losses.bad_names += 1,
                    other => other?,
                }
            }
            for sub in truth.values() {
                while let Ok(Some(s)) = sub.receive() {
                    let t = now_nanos();
                    let (h, p) = (*s.user_header(), *s.payload());
                    drop(s);
                    n += 1;
                    if h.device.is_valid() {
                        w.write_raw(true, &h, &p, clock.unix(t), clock.unix(h.t_publish_nanos))?;
                    } else {
                        losses.bad_names += 1;
                    }
                }
            }
            for reader in frames.values_mut() {
                while let Some(f) = reader.try_next() {
                    n += 1;
                    match w.write_frame(&f, clock.unix(now_nanos()), clock.unix(f.t_read_nanos)) {
                        Err(WriteError::Encode(_)) => losses.bad_names += 1,
                        other => other?,
                    }
                }
            }
            if let Some(s) = status.try_latest()
                && s.t_nanos != last_status_t
            {
                last_status_t = s.t_nanos;
                n += 1;
                w.write_status(&s, clock.unix(now_nanos()), clock.unix(s.t_nanos))?;
                let dropped = fusion_dropped(&s);
                if first_status.is_none() {
                    first_status = Some(dropped.clone());
                }
                last_status = Some(dropped);
                // A registration reloaded while recording: attach it again.
                if reg_generation.is_some_and(|g| g != s.registration_generation)
                    && let Some(text) = registration_path.as_deref().and_then(read_text)
                    && reg_text.as_deref() != Some(text.as_str())
                {
                    w.attach(
                        REGISTRATION_ATTACHMENT,
                        TOML_MEDIA_TYPE,
                        text.as_bytes(),
                        clock.unix(now_nanos()),
                    )?;
                    reg_text = Some(text);
                }
                reg_generation = Some(s.registration_generation);
            }
            total += n;
            if Instant::now() >= next_tick || stopping {
                next_tick = Instant::now() + Duration::from_secs(1);
                w.flush()?;
                for d in truth_devices(&bus) {
                    if !truth.contains_key(&d)
                        && let Some(sub) = open_truth(&bus, &d)
                    {
                        truth.insert(d, sub);
                    }
                }
                for r in bus.frame_renderers() {
                    if !frames.contains_key(&r)
                        && let Ok(reader) = bus.frame_reader(&r)
                    {
                        frames.insert(r, reader);
                    }
                }
                let counts = w.counts();
                let sum = |kind: &str| -> u64 {
                    counts
                        .iter()
                        .filter(|(t, _)| t.starts_with(kind))
                        .map(|(_, c)| c.messages)
                        .sum()
                };
                let gaps: u64 = raw_seq.values().map(|s| s.gaps).sum();
                let pose_gaps: u64 = pose_seq.values().map(|s| s.gaps).sum();
                progress.show(
                    quiet,
                    format!(
                        "{:.0} s, {total} messages, {} · raw {} · poses {} · truth {} · status {} · raw gaps {gaps} · poses lost {pose_gaps}",
                        began.elapsed().as_secs_f64(),
                        fmt_bytes(std::fs::metadata(&args.output).map(|m| m.len()).unwrap_or(0)),
                        sum("/raw/"),
                        sum("/pose/"),
                        sum("/truth/"),
                        sum("/status"),
                    ),
                );
            }
            if stopping {
                return Ok(());
            }
            if n == 0 {
                // Nothing waiting: the queues hold far more than a
                // millisecond of the bus.
                shutdown.sleep(Duration::from_millis(1));
            }
        }
    })();
    progress.done();

    losses.raw_gaps = raw_seq.values().map(|s| s.gaps).sum();
    losses.poses_lost = pose_seq.values().map(|s| s.gaps).sum();
    if let (Some(a), Some(b)) = (&first_status, &last_status) {
        losses.fusion_raw_gaps = b
            .iter()
            .filter(|(d, _)| raw_seq.contains_key(*d))
            .map(|(d, v)| v.saturating_sub(a.get(d).copied().unwrap_or(0)))
            .sum();
    }
    losses.raw_lost_by_recorder = losses.raw_gaps.saturating_sub(losses.fusion_raw_gaps);

    let counts = w.counts();
    let mut summary_meta = BTreeMap::new();
    summary_meta.insert(
        "seconds".to_owned(),
        format!("{:.3}", began.elapsed().as_secs_f64()),
    );
    summary_meta.insert("messages".to_owned(), total.to_string());
    for (k, v) in serde_json::to_value(&losses)?
        .as_object()
        .into_iter()
        .flatten()
    {
        summary_meta.insert(format!("loss.{k}"), v.to_string());
    }
    for (topic, c) in &counts {
        summary_meta.insert(format!("count.{topic}"), c.messages.to_string());
    }
    if let Err(e) = result {
        // Keep what was written readable, then report.
        let _ = w.metadata(SUMMARY_METADATA, summary_meta);
        let _ = w.finish();
        return Err(anyhow::Error::new(e).context(format!(
            "recording into {} stopped (the file is readable up to here)",
            args.output.display()
        )));
    }
    w.metadata(SUMMARY_METADATA, summary_meta)?;
    w.finish()?;

    let summary = Summary {
        file: args.output.display().to_string(),
        bus: bus_name.to_string(),
        seconds: began.elapsed().as_secs_f64(),
        messages: total,
        file_bytes: std::fs::metadata(&args.output)
            .map(|m| m.len())
            .unwrap_or(0),
        channels: counts
            .iter()
            .map(|(t, c)| ChannelSummary {
                topic: t.clone(),
                messages: c.messages,
                json_bytes: c.bytes,
            })
            .collect(),
        losses,
        lab: lab_text,
        registration: reg_text
            .is_some()
            .then(|| registration_path.map(|p| p.display().to_string()))
            .flatten(),
    };
    print_summary(&summary, args.json)
}

fn print_summary(s: &Summary, json: bool) -> anyhow::Result<()> {
    if json {
        trackbus_support::outln!("{}", serde_json::to_string_pretty(s)?);
        return Ok(());
    }
    trackbus_support::outln!(
        "recorded {} messages in {:.1} s into {} ({})",
        s.messages,
        s.seconds,
        s.file,
        fmt_bytes(s.file_bytes)
    );
    trackbus_support::outln!(
        "  {:<32} {:>10} {:>12}",
        "channel",
        "messages",
        "JSON bytes"
    );
    for c in &s.channels {
        trackbus_support::outln!("  {:<32} {:>10} {:>12}", c.topic, c.messages, c.json_bytes);
    }
    let l = &s.losses;
    if l.raw_lost_by_recorder == 0 && l.poses_lost == 0 {
        trackbus_support::outln!("nothing was lost by the recorder");
    } else {
        trackbus_support::outln!(
            "LOST by the recorder (its queue overflowed: the machine was too busy): {} raw samples, {} poses",
            l.raw_lost_by_recorder,
            l.poses_lost
        );
    }
    if l.raw_gaps > 0 {
        trackbus_support::outln!(
            "raw sequence gaps: {} (the fusion service counted {} over the same time: samples the devices or drivers lost before the bus)",
            l.raw_gaps,
            l.fusion_raw_gaps
        );
    }
    if l.raw_bad_device + l.bad_names + l.receive_errors > 0 {
        trackbus_support::outln!(
            "not recorded: {} raw samples with a corrupt device id, {} poses/frames with a corrupt name, {} receive errors",
            l.raw_bad_device,
            l.bad_names,
            l.receive_errors
        );
    }
    Ok(())
}
