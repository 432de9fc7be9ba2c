//! The README shows the renderer example and the test command CI runs; keep
//! them the same as the real files.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

#[test]
fn readme_example_is_the_compiled_example() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let readme = std::fs::read_to_string(format!("{root}/README.md")).unwrap();
    let example =
        std::fs::read_to_string(format!("{root}/clients/renderer/examples/head.rs")).unwrap();
    assert!(
        readme.contains(&format!("```rust\n{example}```")),
        "README.md's renderer example differs from clients/renderer/examples/head.rs"
    );
    assert!(example.lines().count() <= 30);
}

#[test]
fn ci_runs_the_readme_test_command() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let readme = std::fs::read_to_string(format!("{root}/README.md")).unwrap();
    let ci = std::fs::read_to_string(format!("{root}/.ci/run")).unwrap();
    let command = ci.lines().last().unwrap().trim();
    assert!(
        readme.contains(command),
        "README.md does not show `{command}`"
    );
}

/// A renderer linking the client must not pull in drivers, serial or HID
/// code, a CLI parser or a logging subscriber.
#[test]
fn the_client_and_the_schema_stay_light() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    for (krate, allowed) in [
        (
            "clients/renderer",
            &["trackbus_schema", "iceoryx2", "nalgebra", "thiserror"][..],
        ),
        ("schema", &["iceoryx2", "nalgebra", "libc", "thiserror"][..]),
    ] {
        let text = std::fs::read_to_string(format!("{root}/{krate}/Cargo.toml")).unwrap();
        let deps = text
            .split("[dependencies]")
            .nth(1)
            .unwrap()
            .split("\n[")
            .next()
            .unwrap();
        for line in deps
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
        {
            let name = line.split(['=', '.', ' ']).next().unwrap();
            assert!(
                allowed.contains(&name),
                "{krate} depends on {name}, which it must not"
            );
        }
    }
}

/// The demo lab and its registration agree: every system is registered and
/// the registration undoes each simulated tracker frame.
#[test]
fn the_demo_registration_undoes_the_demo_tracker_frames() {
    use trackbus_support::lab::{DEMO_LAB, DEMO_REGISTRATION, Lab};
    let lab = Lab::parse(DEMO_LAB, None).unwrap();
    let reg =
        trackbus_registration::Registration::parse(DEMO_REGISTRATION, std::path::Path::new("demo"))
            .unwrap();
    for d in &lab.devices {
        let m = reg.systems[d.config.system_or(d.id.as_str())].display_from_tracker;
        let t = d.config.sim_options().tracker_from_display.isometry();
        let product = m.to_homogeneous() * t.to_homogeneous();
        assert!(
            (product - nalgebra::Matrix4::identity()).abs().max() < 1e-12,
            "{}: {product}",
            d.id
        );
    }
    let head = lab.device("head-tracker").unwrap().config.sim_options();
    let o = reg.targets["head"].sensor_from_target;
    let mount = head.sensors[0].mount.isometry();
    assert!((o.to_homogeneous() - mount.to_homogeneous()).abs().max() < 1e-12);
}

/// Issue 12: the README's example, run with no lab on its bus, waits its
/// 10 s and then prints the client's message — what is wrong and what to do
/// — not a `Debug` dump of the error (`main` returning the error printed
/// `Error: TargetNotFound { target: "head", .. }`).
#[test]
fn the_readme_example_prints_a_missing_target_as_a_message() {
    use std::time::Duration;
    let example = trackbus_tests::bin("trackbus")
        .parent()
        .unwrap()
        .join("examples/head");
    assert!(
        example.is_file(),
        "{} is not built: `cargo test --workspace` builds it (or `cargo build -p trackbus_client --examples`)",
        example.display()
    );
    let bus = trackbus_tests::TestBus::new("readme-err");
    let mut child = std::process::Command::new(&example)
        .env("TRACKBUS_BUS", &bus.name)
        .current_dir(&bus.dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // It gives up after its own 10 s; a deadline against a hang, not a timing.
    trackbus_tests::wait_for(Duration::from_secs(120), "the example to give up", || {
        child.try_wait().unwrap()
    });
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.starts_with(&format!(
            "error: target \"head\" is not published on bus {} (targets there now: none); is the fusion service running, and is the target in lab.toml?",
            bus.name
        )),
        "{stderr}"
    );
    assert!(!stderr.contains("TargetNotFound"), "{stderr}");
    bus.assert_clean();
}
