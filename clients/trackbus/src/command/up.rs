//! `trackbus up`: run a lab — the fusion service and one process per device
//! — supervise it, show it live, apply lab file changes, stop it cleanly.

use std::collections::VecDeque;
use std::ffi::OsString;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use trackbus_client::Bus;
use trackbus_support::lab::{DEMO_LAB, DEMO_REGISTRATION, Lab};
use trackbus_support::{BusArgs, Shutdown, shutdown};

use crate::monitor::spawn_stream_reader;
use crate::runtime;
use crate::screen::plural;
use crate::screen::{ProcRow, render_status};
use crate::supervisor::{Proc, ProcSpec, ProcState, find_binary, find_command};

/// Run a lab: the fusion service and one driver process per device.
///
/// With no LAB file, runs the embedded demo lab of three simulated trackers
/// (`--print-demo` prints it, to start a lab of your own). Crashed processes
/// are restarted with backoff; when the lab file changes, only what changed
/// is restarted; Ctrl-C stops everything.
#[derive(Debug, clap::Args)]
pub struct UpArgs {
    /// Lab file [default: the embedded demo lab]
    #[arg(value_name = "LAB.TOML")]
    lab: Option<PathBuf>,
    #[command(flatten)]
    bus: BusArgs,
    /// Validate the lab file (and that every driver program exists), then exit
    #[arg(long)]
    check: bool,
    /// Print the embedded demo lab and exit
    #[arg(long)]
    print_demo: bool,
    /// Don't draw the live screen; print a status line every few seconds
    #[arg(long)]
    no_ui: bool,
    /// Stop by itself after this long (e.g. 30s); for scripts and tests
    #[arg(long, value_name = "DURATION", value_parser = crate::stats::parse_duration)]
    run_for: Option<Duration>,
}

struct Running {
    lab: Lab,
    lab_path: PathBuf,
    bus: String,
    log_dir: PathBuf,
    procs: Vec<Proc>,
    messages: VecDeque<String>,
}

fn fingerprint<T: serde::Serialize>(v: &T) -> String {
    toml::to_string(v).unwrap_or_default()
}

fn fusion_fingerprint(lab: &Lab) -> String {
    // The fusion service depends on the targets, its own section, the
    // registration path and which devices exist with which system.
    let devices: Vec<(String, String)> = lab
        .devices
        .iter()
        .filter(|d| d.config.enabled)
        .map(|d| {
            (
                d.id.to_string(),
                d.config.system_or(d.id.as_str()).to_owned(),
            )
        })
        .collect();
    let targets: Vec<String> = lab
        .targets
        .iter()
        .map(|t| format!("{}={}", t.name, fingerprint(&t.config)))
        .collect();
    format!(
        "{}|{}|{:?}|{:?}|{}",
        fingerprint(&lab.fusion),
        fingerprint(&lab.lab),
        devices,
        targets,
        lab.registration_path().display()
    )
}

/// The processes a lab needs, fusion first.
fn specs(lab: &Lab, lab_path: &Path, bus: &str) -> anyhow::Result<Vec<ProcSpec>> {
    let mut out = vec![ProcSpec {
        key: "fusion".into(),
        kind: "fusion".into(),
        program: find_binary("trackbus-fusion").map_err(anyhow::Error::msg)?,
        args: vec![
            "--bus".into(),
            bus.into(),
            "--config".into(),
            lab_path.into(),
        ],
        fingerprint: fusion_fingerprint(lab),
    }];
    for d in lab.devices.iter().filter(|d| d.config.enabled) {
        let kind = d.config.kind();
        let (program, mut args): (PathBuf, Vec<OsString>) = match kind.binary() {
            Some(b) => (find_binary(b).map_err(anyhow::Error::msg)?, Vec::new()),
            None => {
                let command = d
                    .config
                    .command
                    .clone()
                    .context("driver = \"exec\" without command")?;
                let resolved = find_command(&command, &lab.base_dir())
                    .map_err(|e| anyhow::anyhow!("device {}: {e}", d.id))?;
                (resolved, d.config.args.iter().map(OsString::from).collect())
            }
        };
        args.extend([
            "--bus".into(),
            bus.into(),
            "--device-id".into(),
            d.id.as_str().into(),
            "--config".into(),
            lab_path.into(),
        ]);
        out.push(ProcSpec {
            key: d.id.to_string(),
            kind: kind.as_str().to_owned(),
            program,
            args,
            fingerprint: fingerprint(&d.config),
        });
    }
    out.extend(output_specs(lab, lab_path, bus)?);
    Ok(out)
}

/// `[outputs]`: the VRPN server and the UDP senders, each reading its own
/// table of the lab file.
fn output_specs(lab: &Lab, lab_path: &Path, bus: &str) -> anyhow::Result<Vec<ProcSpec>> {
    let args = |extra: &[&str]| -> Vec<OsString> {
        let mut a: Vec<OsString> = vec![
            "--bus".into(),
            bus.into(),
            "--config".into(),
            lab_path.into(),
        ];
        a.extend(extra.iter().map(OsString::from));
        a
    };
    let mut out = Vec::new();
    if let Some(v) = lab.outputs.vrpn.as_ref().map(|v| v.get_ref())
        && v.enabled
    {
        // Without a target list it serves every target: those count too.
        let targets: Vec<&str> = lab.targets.iter().map(|t| t.name.as_str()).collect();
        out.push(ProcSpec {
            key: "out:vrpn".into(),
            kind: "vrpn-serve".into(),
            program: find_binary("trackbus-vrpn-serve").map_err(anyhow::Error::msg)?,
            args: args(&[]),
            fingerprint: format!("{}|{targets:?}", fingerprint(v)),
        });
    }
    for (name, u) in &lab.outputs.udp {
        if u.get_ref().enabled {
            out.push(ProcSpec {
                key: format!("out:udp:{name}"),
                kind: "udp-out".into(),
                program: find_binary("trackbus-udp-out").map_err(anyhow::Error::msg)?,
                args: args(&["--output", name]),
                fingerprint: fingerprint(u.get_ref()),
            });
        }
    }
    if let Some(b) = lab.bridge.as_ref()
        && b.enabled
    {
        out.push(ProcSpec {
            key: "bridge".into(),
            kind: "bridge".into(),
            program: find_binary("trackbus-bridge").map_err(anyhow::Error::msg)?,
            args: args(&[]),
            fingerprint: fingerprint(b),
        });
    }
    Ok(out)
}

fn file_stamp(path: &Path) -> Option<(std::time::SystemTime, u64)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.modified().ok()?, m.len()))
}

pub fn run(args: UpArgs) -> anyhow::Result<()> {
    if args.print_demo {
        print!("{DEMO_LAB}");
        return Ok(());
    }
    let (lab, user_file) = match &args.lab {
        Some(p) => (Lab::load(p)?, true),
        None => (Lab::demo()?, false),
    };
    let bus = args.bus.resolve(Some(&lab)).context("invalid bus name")?;

    if args.check {
        let specs = specs(
            &lab,
            args.lab.as_deref().unwrap_or(Path::new("demo")),
            bus.as_str(),
        )?;
        // The demo runs from the runtime directory, with its registration there.
        let registration = if user_file {
            lab.registration_path()
        } else {
            runtime::path(bus.as_str()).join("registration.toml")
        };
        println!(
            "{} is valid: bus {}, {} ({}), {} ({}), registration {}",
            args.lab
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|| "the demo lab".into()),
            bus,
            plural(lab.devices.len(), "device", "devices"),
            lab.devices
                .iter()
                .map(|d| format!("{} [{}]", d.id, d.config.kind().as_str()))
                .collect::<Vec<_>>()
                .join(", "),
            plural(lab.targets.len(), "target", "targets"),
            lab.targets
                .iter()
                .map(|t| t.name.to_string())
                .collect::<Vec<_>>()
                .join(", "),
            registration.display(),
        );
        for s in &specs {
            println!("  {:<16} {}", s.key, s.program.display());
        }
        for t in &lab.targets {
            if let Some(line) = target_filters(&lab, t, bus.as_str()) {
                println!("  target {:<9} {line}", t.name);
            }
        }
        return Ok(());
    }

    let dir = runtime::dir(bus.as_str())
        .with_context(|| format!("cannot create the runtime directory for bus {bus}"))?;
    let log_dir = dir.join("logs");
    let lab_path = match &args.lab {
        Some(p) => std::fs::canonicalize(p).unwrap_or_else(|_| p.clone()),
        None => {
            // The demo runs from the runtime directory: its lab file and the
            // registration that goes with it (kept if you re-register).
            let path = dir.join("lab.toml");
            std::fs::write(&path, DEMO_LAB).context("cannot write the demo lab")?;
            let reg = dir.join("registration.toml");
            if !reg.exists() {
                std::fs::write(&reg, DEMO_REGISTRATION)
                    .context("cannot write the demo registration")?;
            }
            path
        }
    };
    let lab = Lab::load(&lab_path)?;

    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let mut running = Running {
        procs: specs(&lab, &lab_path, bus.as_str())?
            .into_iter()
            .map(|s| Proc::new(s, &log_dir))
            .collect(),
        lab,
        lab_path: lab_path.clone(),
        bus: bus.to_string(),
        log_dir,
        messages: VecDeque::new(),
    };
    for p in &mut running.procs {
        p.start()
            .with_context(|| format!("cannot start {}", p.spec.program.display()))?;
    }
    // The TUI takes the terminal (raw mode, alternate screen) until it is
    // dropped below, or a panic gives it back. A terminal that cannot be
    // taken over gets the plain output (the processes are already running).
    let mut screen = if !args.no_ui && std::io::stdout().is_terminal() {
        match crate::tui::Screen::enter() {
            Ok(s) => Some(s),
            Err(e) => {
                tracing::warn!("cannot draw the live screen, printing plain status: {e}");
                None
            }
        }
    } else {
        None
    };
    let ui = screen.is_some();
    let stop = Arc::new(AtomicBool::new(false));
    // Woken per pose only for a screen someone watches (issue 13).
    let (windows, reader) = spawn_stream_reader(
        running.bus.clone(),
        Duration::from_secs(2),
        ui,
        stop.clone(),
    );
    let monitor = Bus::open_as(bus.as_str(), "launcher").ok();
    if let Some(m) = &monitor {
        // What a launcher killed before us left (see the sweep below).
        shutdown::restore_missing_node_details(m.node());
        m.node().try_cleanup_dead_nodes();
        shutdown::remove_stale_node_dirs(m.node().config());
    }
    let mut status_reader = None;
    let mut status = None;

    let started = Instant::now();
    let mut next_draw = Instant::now();
    let mut next_lab_check = Instant::now() + Duration::from_millis(500);
    let mut lab_stamp = file_stamp(&lab_path);
    let mut next_sweep = Instant::now() + Duration::from_secs(1);
    if !ui {
        trackbus_support::outln!(
            "trackbus up: lab {} on bus {}; logs in {}",
            running.lab_path.display(),
            running.bus,
            running.log_dir.display()
        );
    }
    while !shutdown.requested() && args.run_for.is_none_or(|d| started.elapsed() < d) {
        if screen.as_mut().is_some_and(|s| s.quit_requested()) {
            break;
        }
        let policy = running.lab.restart.clone();
        for p in &mut running.procs {
            if let Some(msg) = p.poll(&policy, false) {
                if !ui {
                    trackbus_support::outln!("trackbus up: {msg}");
                }
                running.messages.push_back(msg);
            }
        }
        while running.messages.len() > 6 {
            running.messages.pop_front();
        }

        if user_file && Instant::now() >= next_lab_check {
            next_lab_check = Instant::now() + Duration::from_millis(500);
            let stamp = file_stamp(&running.lab_path);
            if stamp != lab_stamp {
                lab_stamp = stamp;
                let msg = apply_lab_change(&mut running);
                if !ui {
                    trackbus_support::outln!("trackbus up: {msg}");
                }
                running.messages.push_back(msg);
            }
        }

        if Instant::now() >= next_sweep {
            next_sweep = Instant::now() + Duration::from_secs(1);
            if let Some(m) = &monitor {
                // Clean what crashed processes left behind, even while the
                // fusion service itself is down, and the node directories
                // iceoryx2's cleanup cannot see or cannot finish.
                shutdown::restore_missing_node_details(m.node());
                m.node().try_cleanup_dead_nodes();
                shutdown::remove_stale_node_dirs(m.node().config());
                if status_reader.is_none() {
                    status_reader = m.status().ok();
                }
            }
        }
        if let Some(r) = status_reader.as_mut()
            && let Some(s) = r.try_latest()
        {
            status = Some(s);
        }

        if Instant::now() >= next_draw {
            let rows = proc_rows(&running.procs);
            let snapshot = windows.lock().ok().map(|w| w.clone());
            if let Some(screen) = screen.as_mut() {
                next_draw = Instant::now() + Duration::from_millis(500);
                let events: Vec<String> = running.messages.iter().cloned().collect();
                let log_dir = running.log_dir.display().to_string();
                let view = crate::tui::UpView {
                    lab: running.lab.lab.name.as_deref().unwrap_or("?"),
                    bus: &running.bus,
                    uptime: started.elapsed(),
                    status: status.as_deref(),
                    procs: &rows,
                    windows: snapshot.as_ref(),
                    events: &events,
                    log_dir: &log_dir,
                };
                if let Err(e) = screen.draw(&view) {
                    tracing::warn!("cannot draw the screen: {e}");
                }
            } else {
                next_draw = Instant::now() + Duration::from_secs(5);
                let body = render_status(status.as_deref(), &rows, snapshot.as_ref());
                trackbus_support::outln!("{body}");
            }
            let _ = std::io::Write::flush(&mut std::io::stdout());
        }
        std::thread::sleep(Duration::from_millis(50));
    }

    stop.store(true, Ordering::Relaxed);
    // Give the terminal back before the stopping lines.
    drop(screen);
    trackbus_support::outln!("trackbus up: stopping");
    let timeout = Duration::from_millis(running.lab.restart.stop_timeout_ms);
    // Drivers first, then the fusion service, so readers see stale targets
    // rather than a vanished bus.
    for p in running.procs.iter_mut().rev() {
        p.terminate();
    }
    for p in running.procs.iter_mut().rev() {
        p.stop(timeout);
    }
    let _ = reader.join();
    drop(status_reader);
    if let Some(m) = &monitor {
        shutdown::restore_missing_node_details(m.node());
        m.node().try_cleanup_dead_nodes();
        shutdown::remove_stale_node_dirs(m.node().config());
    }
    drop(monitor);
    // The bus's node counter segment outlives every node; the last one out
    // removes it. Another process of the bus (a renderer, a driver started
    // by hand) keeps it.
    let config = bus.iceoryx_config();
    if shutdown::remove_global_mgmt_if_idle(&config) {
        tracing::debug!("removed the bus's management segment");
    }
    trackbus_support::outln!("trackbus up: stopped");
    Ok(())
}

fn proc_rows(procs: &[Proc]) -> Vec<ProcRow> {
    procs
        .iter()
        .map(|p| ProcRow {
            key: p.spec.key.clone(),
            kind: p.spec.kind.clone(),
            state: match &p.state {
                ProcState::Running(_) => "running".into(),
                ProcState::Backoff { until } => format!(
                    "restarting in {} ms",
                    until.saturating_duration_since(Instant::now()).as_millis()
                ),
                ProcState::Exited(how) => format!("exited ({how})"),
                ProcState::GaveUp(_) => "gave up".into(),
                ProcState::Stopped => "stopped".into(),
            },
            pid: p.pid(),
            restarts: p.restarts_total,
            problem: p
                .tail
                .lock()
                .ok()
                .and_then(|t| t.last_problem.clone())
                .map(|(l, m)| format!("{l} {m}")),
        })
        .collect()
}

/// Reloads the lab file and restarts only what changed.
fn apply_lab_change(r: &mut Running) -> String {
    let new = match Lab::load(&r.lab_path) {
        Ok(l) => l,
        Err(e) => {
            let mut msg = format!("{e}");
            let mut src = std::error::Error::source(&e);
            while let Some(s) = src {
                msg.push_str(&format!(": {s}"));
                src = s.source();
            }
            return format!(
                "lab file changed but is refused, nothing restarted: {}",
                msg.replace('\n', " ")
            );
        }
    };
    if new.lab.bus.as_deref().is_some_and(|b| b != r.bus) {
        return "lab file changed its bus; restart `trackbus up` to move to another bus (nothing restarted)".into();
    }
    let specs = match specs(&new, &r.lab_path, &r.bus) {
        Ok(s) => s,
        Err(e) => return format!("lab file changed but cannot be run, nothing restarted: {e:#}"),
    };
    let timeout = Duration::from_millis(new.restart.stop_timeout_ms);
    let mut changed = Vec::new();
    // Stop what went away or changed.
    let mut kept = Vec::new();
    for mut p in std::mem::take(&mut r.procs) {
        match specs.iter().find(|s| s.key == p.spec.key) {
            Some(s) if *s == p.spec => kept.push(p),
            Some(_) => {
                p.stop(timeout);
                changed.push(format!("restarted {}", p.spec.key));
            }
            None => {
                p.stop(timeout);
                changed.push(format!("stopped {}", p.spec.key));
            }
        }
    }
    // Start what is new or changed, in lab order.
    let mut procs = Vec::new();
    for s in specs {
        if let Some(i) = kept.iter().position(|p| p.spec.key == s.key) {
            procs.push(kept.remove(i));
            continue;
        }
        if !changed.iter().any(|c| c.ends_with(&s.key)) {
            changed.push(format!("started {}", s.key));
        }
        let mut p = Proc::new(s, &r.log_dir);
        if let Err(e) = p.start() {
            changed.push(format!("cannot start {}: {e}", p.spec.key));
        }
        procs.push(p);
    }
    r.procs = procs;
    r.lab = new;
    if changed.is_empty() {
        "lab file changed; nothing to restart".into()
    } else {
        format!("lab file changed: {}", changed.join(", "))
    }
}

/// What the fusion service does to a target's samples beyond registration,
/// for `--check`: the Madgwick filter on a MARG device, the smoothing filter
/// (and where its unfiltered poses go).
fn target_filters(lab: &Lab, t: &trackbus_support::lab::Target, bus: &str) -> Option<String> {
    let marg = lab
        .device(t.device.as_str())
        .is_some_and(|d| match d.config.kind() {
            trackbus_support::lab::DriverKind::Marg => true,
            trackbus_support::lab::DriverKind::Sim => d.config.sim_options().imu.is_some(),
            _ => t.config.madgwick.is_some(),
        });
    let mut parts = Vec::new();
    if marg {
        let m = t.config.madgwick.unwrap_or_default();
        parts.push(format!(
            "orientation from MARG samples by Madgwick (beta {}, zeta {}, initial {}, {})",
            m.beta,
            m.zeta,
            match m.initial {
                trackbus_support::lab::InitialAlignment::Identity => "identity",
                trackbus_support::lab::InitialAlignment::AccelMag => "accel-mag",
            },
            if m.use_mag {
                "with magnetometer"
            } else {
                "IMU only"
            }
        ));
    }
    if let Some(f) = &t.config.filter {
        parts.push(format!(
            "smoothed by {} (lag in the pose stamps; unfiltered poses on {bus}/v1/pose/{}/unfiltered)",
            f.describe(),
            t.name
        ));
    }
    (!parts.is_empty()).then(|| parts.join("; "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fusion_fingerprint_ignores_device_options_but_not_targets() {
        let a = Lab::parse(DEMO_LAB, None).unwrap();
        let b = Lab::parse(&DEMO_LAB.replace("rate_hz = 240", "rate_hz = 120"), None).unwrap();
        assert_eq!(fusion_fingerprint(&a), fusion_fingerprint(&b));
        assert_ne!(
            fingerprint(&a.devices[0].config),
            fingerprint(&b.devices[0].config)
        );
        let c = Lab::parse(&DEMO_LAB.replace("glasses = true", "glasses = false"), None).unwrap();
        assert_ne!(fusion_fingerprint(&a), fusion_fingerprint(&c));
    }
}
