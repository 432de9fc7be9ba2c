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
    assert!(example.lines().count() <= 20);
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
