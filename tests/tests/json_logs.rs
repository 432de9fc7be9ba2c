//! JSON log lines keep their fields' types (issue 12): under the launcher
//! (`TRACKBUS_LOG_FORMAT=json`, here `--log-format json`) a driver's rate is
//! a JSON number and the fusion service's list of registered systems is a
//! JSON array, not strings.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::time::Duration;

use serde_json::Value;
use trackbus_registration::{Registration, SystemRegistration};
use trackbus_tests::{TestBus, wait_for};

const LONG: Duration = Duration::from_secs(60);

/// The first JSON line of `log` whose message is `message`.
fn line_with(log: &str, message: &str) -> Option<Value> {
    log.lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .find(|v| v["message"] == message)
}

#[test]
fn a_rate_is_a_number_and_a_list_is_a_list() {
    let bus = TestBus::new("json-logs");
    let lab = bus.write(
        "lab.toml",
        "[devices.a]\ndriver = \"sim\"\nrate_hz = 50\n\n[targets.t]\ndevice = \"a\"\n",
    );
    let mut r = Registration::default();
    r.systems.insert(
        "a".into(),
        SystemRegistration::new(nalgebra::Similarity3::identity()),
    );
    r.save_atomic(&bus.dir.join("registration.toml")).unwrap();
    let lab = lab.to_str().unwrap();
    let json = ["--bus", &bus.name, "--config", lab, "--log-format", "json"];
    let mut fusion = bus.spawn("trackbus-fusion", &json);
    let mut sim = bus.spawn("trackbus-sim", &[&json[..], &["--device-id", "a"]].concat());

    let summary = wait_for(LONG, "the driver's summary line", || {
        line_with(&sim.stderr(), "summary")
    });
    assert!(summary["rate_hz"].is_number(), "{summary}");
    assert!(summary["rate_hz"].as_f64().unwrap() > 0.0, "{summary}");
    assert!(summary["published"].is_u64(), "{summary}");
    assert_eq!(summary["span"]["device_id"], "a", "{summary}");
    assert!(summary["span"]["pid"].is_u64(), "{summary}");

    let loaded = wait_for(LONG, "the registration loaded line", || {
        line_with(&fusion.stderr(), "registration loaded")
    });
    assert_eq!(loaded["systems"], serde_json::json!(["a"]), "{loaded}");
    assert_eq!(loaded["targets"], serde_json::json!([]), "{loaded}");
    assert!(loaded["generation"].is_u64(), "{loaded}");
    assert!(loaded["interocular_m"].is_f64(), "{loaded}");

    sim.terminate(Duration::from_secs(10));
    fusion.terminate(Duration::from_secs(10));
    bus.assert_clean();
}
