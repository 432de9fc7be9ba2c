//! A bad lab file is refused with the key and its line, with a non-zero exit
//! code, and nothing is started.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use trackbus_tests::{TestBus, sim_lab};

fn up(bus: &TestBus, args: &[&str]) -> (Option<std::process::ExitStatus>, String) {
    let mut all = vec!["up", "--no-ui", "--bus", &bus.name];
    all.extend_from_slice(args);
    let mut p = bus.spawn("trackbus", &all);
    let (status, in_time) = p.wait(Duration::from_secs(20));
    assert!(in_time, "trackbus up did not exit on a bad lab");
    (status, p.stderr())
}

#[test]
fn an_unknown_key_is_an_error_naming_key_and_line_and_nothing_starts() {
    let bus = TestBus::new("bad-lab");
    let bad = bus.write(
        "lab.toml",
        "[lab]\nname = \"x\"\n\n[devices.a]\ndriver = \"sim\"\nrate_hz = 100\nsample_rate = 100\n",
    );
    let (status, stderr) = up(&bus, &[bad.to_str().unwrap()]);
    assert!(!status.unwrap().success());
    assert!(stderr.contains("line 7"), "{stderr}");
    assert!(stderr.contains("sample_rate"), "{stderr}");
    assert!(stderr.contains("lab.toml"), "{stderr}");
    // Nothing joined the bus.
    let status = bus
        .spawn(
            "trackbus",
            &["status", "--bus", &bus.name, "--timeout", "300ms"],
        )
        .wait(Duration::from_secs(10))
        .0;
    assert!(!status.unwrap().success());
    bus.assert_clean();
}

#[test]
fn semantic_errors_name_the_line_and_check_mode_validates() {
    let bus = TestBus::new("bad-lab2");
    let text = sim_lab(&[("a", 100.0, "")], "") + "\n[targets.b]\ndevice = \"nope\"\n";
    let bad = bus.write("lab.toml", &text);
    let line = text.lines().position(|l| l.contains("\"nope\"")).unwrap() + 1;
    let (status, stderr) = up(&bus, &["--check", bad.to_str().unwrap()]);
    assert!(!status.unwrap().success());
    assert!(stderr.contains(&format!("line {line}")), "{stderr}");
    assert!(
        stderr.contains("nope") && stderr.contains("known: a"),
        "{stderr}"
    );

    let good = bus.write("good.toml", &sim_lab(&[("a", 100.0, "")], ""));
    let mut p = bus.spawn("trackbus", &["up", "--check", good.to_str().unwrap()]);
    let (status, _) = p.wait(Duration::from_secs(20));
    assert!(status.unwrap().success(), "{}", p.stderr());
    assert!(p.stdout().contains("is valid"), "{}", p.stdout());
    bus.assert_clean();
}
