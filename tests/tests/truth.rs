//! The screens and commands tell the truth (issue 12): `up --check` checks
//! `exec` commands and counts in the singular; `status` and `latency` take
//! their bus from a lab file; a disabled device reads `disabled`, an
//! unregistered system is named; `latency --budget` fails a target with no
//! pose; `status --watch` into a pipe writes no screen codes.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use serde_json::Value;
use trackbus_tests::{TestBus, runtime_dir, wait_for};

const LONG: Duration = Duration::from_secs(30);

#[test]
fn up_check_refuses_an_exec_command_that_does_not_exist() {
    let bus = TestBus::new("truth-exec");
    let lab = bus.write(
        "lab.toml",
        "[devices.a]\ndriver = \"exec\"\ncommand = \"./nope\"\n\n[targets.t]\ndevice = \"a\"\n",
    );
    let mut p = bus.spawn(
        "trackbus",
        &["up", "--check", "--bus", &bus.name, lab.to_str().unwrap()],
    );
    let (status, in_time) = p.wait(LONG);
    assert!(in_time);
    assert!(!status.unwrap().success(), "{}", p.stdout());
    let err = p.stderr();
    // Resolved relative to the lab file, as `up` runs it.
    let resolved = bus.dir.join("./nope");
    assert!(
        err.contains(&resolved.display().to_string()) && err.contains("does not exist"),
        "{err}"
    );
    assert!(err.contains("device a"), "{err}");

    // A script that is there but not executable is refused too.
    bus.write("drv.sh", "#!/bin/sh\nexit 0\n");
    let lab = bus.write(
        "lab2.toml",
        "[devices.a]\ndriver = \"exec\"\ncommand = \"./drv.sh\"\n",
    );
    let mut p = bus.spawn("trackbus", &["up", "--check", lab.to_str().unwrap()]);
    let (status, _) = p.wait(LONG);
    assert!(!status.unwrap().success());
    assert!(p.stderr().contains("not executable"), "{}", p.stderr());
    bus.assert_clean();
}

#[test]
fn up_check_counts_in_the_singular_and_names_the_demo_registration_it_uses() {
    let bus = TestBus::new("truth-check");
    let lab = bus.write(
        "lab.toml",
        "[devices.a]\ndriver = \"sim\"\nrate_hz = 50\n\n[targets.t]\ndevice = \"a\"\n",
    );
    let mut p = bus.spawn("trackbus", &["up", "--check", lab.to_str().unwrap()]);
    let (status, _) = p.wait(LONG);
    assert!(status.unwrap().success(), "{}", p.stderr());
    let out = p.stdout();
    assert!(
        out.contains("1 device (a [sim])") && out.contains("1 target (t)"),
        "{out}"
    );
    assert!(
        out.contains(&bus.dir.join("registration.toml").display().to_string()),
        "{out}"
    );

    // The demo runs from the runtime directory: that is its registration.
    let mut p = bus.spawn("trackbus", &["up", "--check", "--bus", &bus.name]);
    let (status, _) = p.wait(LONG);
    assert!(status.unwrap().success(), "{}", p.stderr());
    let out = p.stdout();
    let used = runtime_dir(&bus.name).join("registration.toml");
    assert!(out.contains(&used.display().to_string()), "{out}");
    assert!(
        out.contains("3 devices") && out.contains("3 targets"),
        "{out}"
    );
    assert!(
        !runtime_dir(&bus.name).exists(),
        "--check must not create the runtime directory"
    );
    bus.assert_clean();
}

fn run(bus: &TestBus, args: &[&str]) -> (Option<i32>, String, String) {
    let mut p = bus.spawn("trackbus", args);
    let (status, in_time) = p.wait(LONG);
    assert!(in_time, "trackbus {args:?} did not finish");
    (status.and_then(|s| s.code()), p.stdout(), p.stderr())
}

#[test]
fn status_and_latency_read_the_lab_bus_and_show_disabled_unregistered_and_missing_poses() {
    let bus = TestBus::new("truth-lab");
    // The bus is named only in the lab file; the tools get --config alone.
    let lab = bus.write(
        "lab.toml",
        &format!(
            "[lab]\nbus = \"{}\"\n\n[devices.a]\ndriver = \"sim\"\nrate_hz = 100\n\n[devices.off]\ndriver = \"sim\"\nrate_hz = 10\nenabled = false\n\n[targets.t-a]\ndevice = \"a\"\n\n[targets.t-off]\ndevice = \"off\"\n",
            bus.name
        ),
    );
    let lab_s = lab.to_str().unwrap();
    let mut fusion = bus.fusion(&lab);
    let mut sim = bus.sim(&lab, "a");
    let s: Value = wait_for(LONG, "device a streaming", || {
        let (code, out, _) = run(
            &bus,
            &["status", "--config", lab_s, "--json", "--timeout", "1s"],
        );
        let v: Value = serde_json::from_str(&out).ok()?;
        let a = v["devices"].as_array()?.iter().find(|d| d["id"] == "a")?;
        (code == Some(0) && a["state"] == "streaming").then_some(v)
    });
    assert_eq!(s["bus"], bus.name.as_str());
    let off = s["devices"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["id"] == "off")
        .unwrap();
    assert_eq!(off["state"], "disabled", "{off}");
    let t = s["targets"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == "t-a")
        .unwrap();
    assert_eq!(t["system"], "a", "{t}");
    assert_eq!(t["unregistered"], true, "{t}");
    assert!(t["flaps"].is_u64() && t["stale_after_ms"].as_f64().unwrap() >= 20.0);

    // The table: disabled, the unregistered system named, no dash columns.
    let (code, out, err) = run(&bus, &["status", "--config", lab_s]);
    assert_eq!(code, Some(0), "{err}");
    let off_row = out.lines().find(|l| l.starts_with("off ")).unwrap();
    assert!(
        off_row.contains("disabled") && !off_row.contains("gone"),
        "{out}"
    );
    assert!(out.contains("a UNREGISTERED"), "{out}");
    assert!(out.contains("! system a is UNREGISTERED"), "{out}");
    assert!(
        !out.contains("POSITION") && !out.contains("e2e p50"),
        "{out}"
    );

    // --watch into a pipe: snapshots one after the other, no screen codes.
    let mut watch = bus.spawn("trackbus", &["status", "--config", lab_s, "--watch"]);
    wait_for(LONG, "two snapshots", || {
        (watch.stdout().matches("fusion pid").count() >= 2).then_some(())
    });
    watch.terminate(LONG);
    assert!(!watch.stdout().contains('\x1b'), "{:?}", watch.stdout());

    // latency --budget: t-a streams, t-off has no pose at all — over budget.
    let (code, out, err) = run(
        &bus,
        &[
            "latency",
            "--config",
            lab_s,
            "--duration",
            "1s",
            "--budget",
            "10s",
        ],
    );
    assert_eq!(code, Some(3), "{out}\n{err}");
    assert!(out.contains("budget 10.00 s: OVER"), "{out}");
    assert!(err.contains("t-off"), "{err}");
    // Only the streaming target: within the budget, with a histogram.
    let (code, out, err) = run(
        &bus,
        &[
            "latency",
            "--config",
            lab_s,
            "--duration",
            "1s",
            "--budget",
            "10s",
            "--target",
            "t-a",
        ],
    );
    assert_eq!(code, Some(0), "{out}\n{err}");
    assert!(out.contains("budget 10.00 s: within"), "{out}");
    assert!(out.contains("sample → client (e2e), poses:"), "{out}");

    sim.terminate(LONG);
    fusion.terminate(LONG);
    bus.assert_clean();
}

#[test]
fn a_vrpn_driver_asking_for_a_tracker_the_server_does_not_have_says_so_in_status() {
    let bus = TestBus::new("truth-vrpn");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    // trackbus-vrpn-serve serves target t-a as tracker "t-a"; the driver of
    // device v asks that server for "Wrong".
    let lab = bus.write(
        "lab.toml",
        &format!(
            "[devices.a]\ndriver = \"sim\"\nrate_hz = 100\n\n[targets.t-a]\ndevice = \"a\"\n\n[outputs.vrpn]\nport = {port}\ntargets = [\"t-a\"]\n\n[devices.v]\ndriver = \"vrpn\"\nrate_hz = 100\n[devices.v.vrpn]\ntracker = \"Wrong@tcp://127.0.0.1:{port}\"\n"
        ),
    );
    let mut up = bus.spawn(
        "trackbus",
        &["up", "--no-ui", "--bus", &bus.name, lab.to_str().unwrap()],
    );
    let problem = wait_for(
        Duration::from_secs(60),
        "device v's problem in status",
        || {
            let (code, out, _) = run(
                &bus,
                &["status", "--bus", &bus.name, "--json", "--timeout", "1s"],
            );
            if code != Some(0) {
                return None;
            }
            let v: Value = serde_json::from_str(&out).ok()?;
            let d = v["devices"].as_array()?.iter().find(|d| d["id"] == "v")?;
            let msg = d["last_problem"]["message"].as_str()?.to_owned();
            msg.contains("no device named")
                .then_some((d["last_problem"].clone(), msg))
        },
    );
    let (p, msg) = problem;
    assert_eq!(p["level"], "warning", "{p}");
    assert!(
        msg.contains("\"Wrong\"") && msg.contains("\"t-a\""),
        "{msg}"
    );
    // The table says it too, in full.
    let (_, out, _) = run(&bus, &["status", "--bus", &bus.name]);
    let line = out
        .lines()
        .find(|l| l.starts_with("! device v: its driver's last warning"))
        .unwrap_or_else(|| panic!("{out}"));
    assert!(line.contains("check the name before the @"), "{line}");
    let (status, in_time) = up.terminate(LONG);
    assert!(in_time && status.unwrap().success(), "{}", up.stderr());
    bus.assert_clean();
}
