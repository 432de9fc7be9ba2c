//! `trackbus up` supervises a lab: it restarts a crashed driver, applies a
//! lab file change by restarting only what changed, shows the bus to
//! `trackbus status`, and stops everything on SIGTERM.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use serde_json::Value;
use trackbus_tests::{TestBus, pid_alive, sim_lab, wait_for};

fn status_json(bus: &TestBus) -> Option<Value> {
    let mut p = bus.spawn(
        "trackbus",
        &["status", "--bus", &bus.name, "--json", "--timeout", "1s"],
    );
    let (status, _) = p.wait(Duration::from_secs(10));
    if !status?.success() {
        return None;
    }
    serde_json::from_str(&p.stdout()).ok()
}

fn device<'a>(s: &'a Value, id: &str) -> Option<&'a Value> {
    s["devices"].as_array()?.iter().find(|d| d["id"] == id)
}

fn pid_of(s: &Value, id: &str) -> Option<u64> {
    let d = device(s, id)?;
    (d["state"] == "streaming")
        .then(|| d["driver_pid"].as_u64())
        .flatten()
}

const RESTART: &str = "[restart]\ninitial_backoff_ms = 50\nmax_backoff_ms = 200\n";

#[test]
fn up_restarts_crashed_drivers_applies_lab_changes_and_stops_cleanly() {
    let bus = TestBus::new("launcher");
    let lab_text = sim_lab(&[("a", 100.0, ""), ("b", 100.0, "")], RESTART);
    let lab = bus.write("lab.toml", &lab_text);
    let mut up = bus.spawn(
        "trackbus",
        &["up", "--no-ui", "--bus", &bus.name, lab.to_str().unwrap()],
    );

    let s = wait_for(Duration::from_secs(30), "both devices streaming", || {
        let s = status_json(&bus)?;
        (pid_of(&s, "a").is_some() && pid_of(&s, "b").is_some()).then_some(s)
    });
    let (a1, b1) = (pid_of(&s, "a").unwrap(), pid_of(&s, "b").unwrap());
    assert_eq!(s["targets"].as_array().unwrap().len(), 2);

    // kill -9 a driver: the launcher restarts it, the fusion service sees a
    // new session under the same device id.
    // SAFETY: kill(2) on a pid the bus reported.
    unsafe { libc::kill(a1 as i32, libc::SIGKILL) };
    let s = wait_for(Duration::from_secs(30), "device a restarted", || {
        let s = status_json(&bus)?;
        let pid = pid_of(&s, "a")?;
        (pid != a1 && device(&s, "a")?["restarts"].as_u64()? >= 1).then_some(s)
    });
    let a2 = pid_of(&s, "a").unwrap();
    assert!(
        up.stdout().contains("a killed (SIGKILL); restarting"),
        "{}",
        up.stdout()
    );
    assert!(!pid_alive(a1 as u32), "the killed driver was not reaped");

    // Change only device b: only b restarts.
    let changed = lab_text.replacen(
        "[devices.b]\ndriver = \"sim\"\nrate_hz = 100",
        "[devices.b]\ndriver = \"sim\"\nrate_hz = 50",
        1,
    );
    assert_ne!(changed, lab_text);
    std::fs::write(&lab, changed).unwrap();
    let s = wait_for(
        Duration::from_secs(30),
        "device b restarted at 50 Hz",
        || {
            let s = status_json(&bus)?;
            let pid = pid_of(&s, "b")?;
            let expected = device(&s, "b")?["expected_rate_hz"].as_f64()?;
            (pid != b1 && (expected - 50.0).abs() < 0.5).then_some(s)
        },
    );
    assert_eq!(pid_of(&s, "a"), Some(a2), "device a was restarted too");
    assert!(
        up.stdout().contains("lab file changed: restarted b"),
        "{}",
        up.stdout()
    );

    // A broken edit is refused and nothing is restarted.
    std::fs::write(&lab, "[devices.a]\ndriver = \"sim\"\nbogus = 1\n").unwrap();
    wait_for(Duration::from_secs(10), "the refusal", || {
        up.stdout()
            .contains("lab file changed but is refused")
            .then_some(())
    });
    let s = status_json(&bus).unwrap();
    assert_eq!(pid_of(&s, "a"), Some(a2));

    // SIGTERM: everything stops, nothing is left.
    let b2 = pid_of(&s, "b").unwrap();
    let fusion = s["fusion_pid"].as_u64().unwrap();
    let (status, in_time) = up.terminate(Duration::from_secs(15));
    assert!(
        in_time && status.unwrap().success(),
        "{}\n{}",
        up.stdout(),
        up.stderr()
    );
    for pid in [a2, b2, fusion] {
        assert!(
            !pid_alive(pid as u32),
            "process {pid} survived the launcher"
        );
    }
    bus.assert_clean();
}

#[test]
fn a_driver_that_keeps_crashing_is_given_up_on_and_said_so() {
    let bus = TestBus::new("giveup");
    let lab_text = format!(
        "{RESTART}max_restarts = 2\n\n[devices.a]\ndriver = \"exec\"\ncommand = \"sh\"\nargs = [\"-c\", \"echo cannot open /dev/ttyUSB9 >&2; exit 1\", \"sh\"]\n"
    );
    let lab = bus.write("lab.toml", &lab_text);
    let mut up = bus.spawn(
        "trackbus",
        &["up", "--no-ui", "--bus", &bus.name, lab.to_str().unwrap()],
    );
    wait_for(Duration::from_secs(30), "the launcher to give up", || {
        up.stdout()
            .contains("gave up after 2 restarts")
            .then_some(())
    });
    assert!(
        up.running(),
        "the launcher must keep the rest of the lab running"
    );
    let (status, in_time) = up.terminate(Duration::from_secs(15));
    assert!(in_time && status.unwrap().success());
    bus.assert_clean();
}

#[test]
fn the_demo_lab_runs_and_latency_checks_the_budget() {
    let bus = TestBus::new("demo");
    let mut up = bus.spawn("trackbus", &["up", "--no-ui", "--bus", &bus.name]);
    wait_for(
        Duration::from_secs(30),
        "the demo's three devices streaming",
        || {
            let s = status_json(&bus)?;
            ["head-tracker", "wand-tracker", "prop-tracker"]
                .iter()
                .all(|d| pid_of(&s, d).is_some())
                .then_some(())
        },
    );
    let mut ok = bus.spawn(
        "trackbus",
        &[
            "latency",
            "--bus",
            &bus.name,
            "--duration",
            "2s",
            "--budget",
            "40ms",
            "--json",
        ],
    );
    let (status, _) = ok.wait(Duration::from_secs(30));
    assert!(
        status.unwrap().success(),
        "{}\n{}",
        ok.stdout(),
        ok.stderr()
    );
    let report: Value = serde_json::from_str(&ok.stdout()).unwrap();
    let targets = report["targets"].as_array().unwrap();
    assert_eq!(targets.len(), 3);
    for t in targets {
        assert!(t["poses"].as_u64().unwrap() > 50, "{t}");
        let stages = t["stages"].as_array().unwrap();
        assert_eq!(stages.len(), 6);
        let e2e = &stages[5];
        assert!(e2e["p50"].as_u64().unwrap() > 0);
        assert!(e2e["p50"].as_u64().unwrap() <= e2e["p99"].as_u64().unwrap());
    }
    // The head tracker models 4 ms of device latency: the first stage shows it.
    let head = targets.iter().find(|t| t["target"] == "head").unwrap();
    let first = head["stages"][0]["p50"].as_u64().unwrap();
    assert!(
        (3_900_000..=4_100_000).contains(&first),
        "sample → read p50 {first} ns"
    );

    // An impossible budget fails with exit code 3.
    let mut over = bus.spawn(
        "trackbus",
        &[
            "latency",
            "--bus",
            &bus.name,
            "--duration",
            "1s",
            "--budget",
            "1us",
        ],
    );
    let (status, _) = over.wait(Duration::from_secs(30));
    assert_eq!(
        status.unwrap().code(),
        Some(3),
        "{}\n{}",
        over.stdout(),
        over.stderr()
    );
    assert!(over.stderr().contains("over budget"), "{}", over.stderr());

    let (status, in_time) = up.terminate(Duration::from_secs(15));
    assert!(in_time && status.unwrap().success());
    bus.assert_clean();
}
