use super::*;

fn err_text(e: &LabError) -> String {
    let mut s = e.to_string();
    let mut src = std::error::Error::source(e);
    while let Some(c) = src {
        s.push_str(": ");
        s.push_str(&c.to_string());
        src = c.source();
    }
    s
}

#[test]
fn demo_lab_is_valid() {
    let lab = Lab::demo().unwrap();
    assert_eq!(lab.devices.len(), 3);
    assert_eq!(lab.targets.len(), 3);
    let head = lab
        .targets
        .iter()
        .find(|t| t.name.as_str() == "head")
        .unwrap();
    assert!(head.config.glasses);
    assert_eq!(head.device.as_str(), "head-tracker");
    assert_eq!(
        lab.device("head-tracker").unwrap().period_nanos(),
        Some(4_166_667)
    );
    assert!(DEMO_REGISTRATION.contains("[systems.head-tracker]"));
}

#[test]
fn unknown_key_names_key_and_line() {
    let text = "[lab]\nname = \"x\"\n\n[devices.a]\ndriver = \"sim\"\nrate = 100\n";
    let e = Lab::parse(text, Some(Path::new("lab.toml"))).unwrap_err();
    let msg = err_text(&e);
    assert!(matches!(e, LabError::Syntax { .. }));
    assert!(msg.contains("line 6"), "{msg}");
    assert!(msg.contains("rate"), "{msg}");
    assert!(msg.contains("lab.toml"), "{msg}");
}

#[test]
fn unknown_key_in_driver_options_names_line() {
    let text = "[devices.a]\ndriver = \"sim\"\n[devices.a.sim]\nposition_noise = 0.1\n";
    let e = Lab::parse(text, Some(Path::new("lab.toml"))).unwrap_err();
    let msg = err_text(&e);
    assert!(msg.contains("line 4"), "{msg}");
    assert!(msg.contains("position_noise"), "{msg}");
}

#[test]
fn target_with_unknown_device_names_line_and_known_devices() {
    let text = "[devices.a]\ndriver = \"sim\"\n\n[targets.t]\ndevice = \"b\"\n";
    let e = Lab::parse(text, Some(Path::new("lab.toml"))).unwrap_err();
    let msg = err_text(&e);
    assert!(
        matches!(
            &e,
            LabError::Invalid {
                line: Some(5),
                problem: LabProblem::UnknownDevice { .. },
                ..
            }
        ),
        "{msg}"
    );
    assert!(msg.contains("known: a"), "{msg}");
    assert!(msg.contains("lab.toml, line 5"), "{msg}");
}

#[test]
fn options_for_another_driver_are_refused() {
    let text = "[devices.a]\ndriver = \"fastrak\"\n[devices.a.sim]\nseed = 1\n";
    let e = Lab::parse(text, None).unwrap_err();
    assert!(
        matches!(
            &e,
            LabError::Invalid {
                problem: LabProblem::OptionsForOtherDriver { table: "sim", .. },
                ..
            }
        ),
        "{}",
        err_text(&e)
    );
}

#[test]
fn bad_values_are_refused() {
    for (text, needle) in [
        ("[devices.a]\ndriver = \"sim\"\nrate_hz = 0\n", "rate_hz"),
        ("[devices.a]\ndriver = \"sim\"\nrate_hz = 1e9\n", "rate_hz"),
        ("[devices.a]\ndriver = \"warp\"\n", "warp"),
        ("[devices.\"a b\"]\ndriver = \"sim\"\n", "not a valid name"),
        (
            "[devices.a]\ndriver = \"sim\"\n[devices.a.sim]\ndropout = 2\n",
            "dropout",
        ),
        ("[devices.a]\ndriver = \"exec\"\n", "command"),
        ("[lab]\nbus = \"a/b\"\n", "bus"),
        ("[fusion]\nwait = \"sometimes\"\n", "sometimes"),
        ("[fusion]\nworkspace_m = nan\n", "fusion.workspace_m"),
        ("[fusion]\nworkspace_m = 0\n", "fusion.workspace_m"),
        ("[fusion]\nraw_queue_ms = 0\n", "fusion.raw_queue_ms"),
        (
            "[fusion]\nmax_sample_age_ms = 0\n",
            "fusion.max_sample_age_ms",
        ),
        (
            "[devices.a]\ndriver = \"sim\"\n[targets.t]\ndevice = \"a\"\nvelocity_smoothing = 0\n",
            "velocity_smoothing",
        ),
    ] {
        let e = Lab::parse(text, None).unwrap_err();
        let msg = err_text(&e);
        assert!(msg.contains(needle), "{needle}: {msg}");
    }
}

#[test]
fn the_raw_queue_holds_a_second_of_the_fastest_device() {
    let lab = |extra: &str| {
        Lab::parse(
            &format!(
                "{extra}\n[devices.a]\ndriver = \"sim\"\nrate_hz = 2000\n[devices.b]\ndriver = \"sim\"\nrate_hz = 100\n[targets.t0]\ndevice = \"a\"\n[targets.t1]\ndevice = \"a\"\nsensor = 1\n"
            ),
            None,
        )
        .unwrap()
    };
    // Two sensors at 2 kHz: 4000 samples a second, more than the floor.
    let l = lab("");
    assert_eq!(l.fusion.raw_queue_for(&l.devices, &l.targets), 4000);
    let l = lab("[fusion]\nraw_queue_ms = 250");
    assert_eq!(l.fusion.raw_queue_for(&l.devices, &l.targets), 2048);
    let l = lab("[fusion]\nraw_queue = 16\nraw_queue_ms = 1");
    assert_eq!(l.fusion.raw_queue_for(&l.devices, &l.targets), 16);
}

#[test]
fn paths_resolve_against_the_lab_file() {
    let text = "[lab]\nregistration = \"reg/r.toml\"\n";
    let lab = Lab::parse(text, Some(Path::new("/labs/one/lab.toml"))).unwrap();
    assert_eq!(
        lab.registration_path(),
        PathBuf::from("/labs/one/reg/r.toml")
    );
    let lab = Lab::parse("", Some(Path::new("lab.toml"))).unwrap();
    assert_eq!(
        lab.registration_path(),
        PathBuf::from("./registration.toml")
    );
}

/// Issue 7: no error both shows a reason in its message and exposes it as
/// its source (a chain printer would show the reason twice).
#[test]
fn issue_7_a_bad_name_gives_its_reason_once() {
    for text in [
        "[devices.\"a b\"]\ndriver = \"sim\"\n",
        "[lab]\nbus = \"a/b\"\n",
    ] {
        let e = Lab::parse(text, None).unwrap_err();
        let LabError::Invalid { problem, .. } = &e else {
            panic!("{e}");
        };
        let mut chain = problem.to_string();
        let mut src = std::error::Error::source(problem);
        while let Some(c) = src {
            chain.push_str(": ");
            chain.push_str(&c.to_string());
            src = c.source();
        }
        let reason = match problem {
            LabProblem::BadName { reason, .. } | LabProblem::BadBus { reason, .. } => {
                reason.to_string()
            }
            other => panic!("{other}"),
        };
        assert_eq!(chain.matches(&reason).count(), 1, "{chain}");
        assert_eq!(err_text(&e).matches(&reason).count(), 1, "{e}");
    }
}

/// Found by the fuzz target's "every number of an accepted lab is finite"
/// check (tests/fuzz, corpus `lab/crash-nan-offset`): a target offset of
/// NaN or infinity was accepted and would have made every pose of it NaN.
#[test]
fn a_non_finite_target_offset_is_refused() {
    for bad in ["nan", "inf", "-inf"] {
        let text = format!(
            "[devices.a]\ndriver = \"sim\"\n\n[targets.t]\ndevice = \"a\"\noffset = {{ translation_m = [0, {bad}, 0] }}\n"
        );
        let e = Lab::parse(&text, Some(Path::new("lab.toml"))).unwrap_err();
        let msg = err_text(&e);
        assert!(msg.contains("targets.t.offset"), "{msg}");
        assert!(msg.contains("line 5"), "{msg}");
    }
    let text = "[devices.a]\ndriver = \"sim\"\n\n[targets.t]\ndevice = \"a\"\noffset = { rotation_deg = [0, 0, nan] }\n";
    assert!(Lab::parse(text, None).is_err());
}

/// Found by the fuzz lab target (corpus `lab/crash-huge-backoff`): integers
/// beyond any sensible range were accepted ([restart], [fusion] spin_us and
/// status_interval_ms, a target's lost_after_ms) and later overflowed where
/// the services turn them into nanoseconds (`spin_us * 1000`,
/// `status_interval_ms * 1_000_000`, `lost_after_ms * 1_000_000`).
#[test]
fn absurd_durations_are_refused() {
    let huge = "10000000000000000000";
    for (table, key) in [
        ("restart", "initial_backoff_ms"),
        ("restart", "max_backoff_ms"),
        ("restart", "window_s"),
        ("restart", "stop_timeout_ms"),
        ("fusion", "spin_us"),
        ("fusion", "status_interval_ms"),
    ] {
        let text = format!("[{table}]\n{key} = {huge}\n");
        let e = Lab::parse(&text, None).unwrap_err();
        let msg = err_text(&e);
        assert!(msg.contains(&format!("{table}.{key}")), "{msg}");
    }
    let text = format!(
        "[devices.a]\ndriver = \"sim\"\n[targets.t]\ndevice = \"a\"\nlost_after_ms = {huge}\n"
    );
    let msg = err_text(&Lab::parse(&text, None).unwrap_err());
    assert!(msg.contains("targets.t.lost_after_ms"), "{msg}");
    let e = Lab::parse(
        "[restart]\ninitial_backoff_ms = 5000\nmax_backoff_ms = 100\n",
        None,
    )
    .unwrap_err();
    assert!(err_text(&e).contains("restart.max_backoff_ms"));
    // The documented values and the chaos run's are fine.
    Lab::parse(
        "[restart]\ninitial_backoff_ms = 50\nmax_backoff_ms = 500\nmax_restarts = 1000000\nwindow_s = 1\nstop_timeout_ms = 3000\n[fusion]\nspin_us = 200\nstatus_interval_ms = 200\n",
        None,
    )
    .unwrap();
}

/// Found by AFL++ on the fuzz lab target (corpus `lab/crash-inf-center`):
/// a sim sensor's `center_m = [0, inf, 0]` (and its other pose numbers) were
/// not checked, so the simulated driver would publish non-finite poses.
#[test]
fn a_sim_sensor_with_non_finite_numbers_is_refused() {
    for field in [
        "center_m = [0, inf, 0]",
        "rotation_deg = [nan, 0, 0]",
        "phase_deg = -inf",
        "tremor_m = nan",
        "hold_error_m = [0, 0, inf]",
        "hold_error_deg = [nan, 0, 0]",
        "move_s = nan",
    ] {
        let text = format!(
            "[devices.a]\ndriver = \"sim\"\n[devices.a.sim]\nsensors = [{{ trajectory = \"static\", {field} }}]\n"
        );
        let e = Lab::parse(&text, None).unwrap_err();
        let msg = err_text(&e);
        assert!(msg.contains("sensors[0]"), "{field}: {msg}");
    }
}

/// Issue 9: a target's madgwick/filter tables are checked with the lab,
/// and a madgwick table on a device that sends no MARG samples is refused.
#[test]
fn target_filters_are_checked_and_madgwick_needs_a_marg_device() {
    let imu = "[devices.imu]\ndriver = \"sim\"\n[devices.imu.sim.imu]\ndip_deg = 60\n";
    let ok = format!(
        "{imu}[targets.hand]\ndevice = \"imu\"\nmadgwick = {{ beta = 0.05, zeta = 0.01, initial = \"accel-mag\" }}\nfilter = {{ kind = \"moving-average\", window = 8 }}\n"
    );
    let lab = Lab::parse(&ok, None).unwrap();
    assert_eq!(
        lab.targets[0].config.filter,
        Some(FilterOptions::MovingAverage { window: 8 })
    );
    assert_eq!(lab.targets[0].config.madgwick.unwrap().zeta, 0.01);
    for (bad, needle) in [
        (
            format!("{imu}[targets.hand]\ndevice = \"imu\"\nmadgwick = {{ beta = -1 }}\n"),
            "madgwick.beta",
        ),
        (
            format!("{imu}[targets.hand]\ndevice = \"imu\"\nfilter = {{ kind = \"moving-average\", window = 0 }}\n"),
            "filter.window",
        ),
        (
            "[devices.a]\ndriver = \"sim\"\n[targets.t]\ndevice = \"a\"\nmadgwick = { beta = 0.1 }\n"
                .to_owned(),
            "sends no MARG samples",
        ),
        (
            format!("{imu}[targets.hand]\ndevice = \"imu\"\nfilter = {{ kind = \"one-euro\", min_cutoff_hz = 1, speed = 2 }}\n"),
            "speed",
        ),
    ] {
        let msg = err_text(&Lab::parse(&bad, None).unwrap_err());
        assert!(msg.contains(needle), "{needle}: {msg}");
    }
}
