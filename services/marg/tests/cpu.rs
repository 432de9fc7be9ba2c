//! CPU use of the driver at 1 kHz (a measurement, not a pass/fail timing
//! test): the emulator streams 1000 samples a second on a pty, and the
//! driver's user + system time is read from /proc/<pid>/stat over 10 s.
//!
//! `cargo test --release -p trackbus_marg --test cpu -- --ignored --nocapture`

#![allow(clippy::unwrap_used)]

mod common;

use std::time::{Duration, Instant};

use common::{Bus, Driver, Emulator, Gate, Out, TempDir, bus_name, lab_text};
use trackbus_marg::binary;
use trackbus_marg::reading::Reading;
use trackbus_marg::text::format_line;

/// utime + stime of `pid`, in clock ticks.
fn cpu_ticks(pid: u32) -> u64 {
    let (u, s) = cpu_split(pid);
    u + s
}

/// utime and stime of `pid`, in clock ticks.
fn cpu_split(pid: u32) -> (u64, u64) {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command name in parentheses.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the whole line: 11 and 12 here.
    (f[11].parse::<u64>().unwrap(), f[12].parse::<u64>().unwrap())
}

fn reading(i: u64) -> Reading {
    let a = i as f64 * 0.001;
    Reading {
        t_device_ticks: Some(i * 1000),
        seq: None,
        gyro: Some([0.1 * a.sin(), 0.2, -0.3 * a.cos()]),
        accel: Some([0.01, -0.02, 9.81]),
        mag: Some([20.0 + a.sin(), -3.0, -40.0]),
        temperature_c: Some(25.0),
    }
}

fn measure(tag: &str, extra: &str, item: fn(u64) -> Vec<u8>) -> f64 {
    let dir = TempDir::new(tag);
    let gate = Gate::default();
    let go = gate.clone();
    let emu = Emulator::start(dir.path(), 1000.0, move |i| {
        if go.is_open() {
            Out::Bytes(item(i))
        } else {
            Out::Pause(Duration::from_millis(5))
        }
    });
    let lab = dir.write("lab.toml", &lab_text(&emu.link, 1000, extra));
    let name = bus_name(tag);
    let mut bus = Bus::create(&name);
    let driver = Driver::start(&lab, &name);
    driver.when_publishing(&gate);
    // Warm up, then measure 10 s.
    let settle = Instant::now() + Duration::from_secs(2);
    while Instant::now() < settle {
        bus.drain();
        std::thread::sleep(Duration::from_millis(10));
    }
    if let Ok(tool) = std::env::var("MARG_CPU_PROFILE") {
        // For example "strace -c -f" or "perf record -g -o /tmp/perf.data":
        // attached for 3 s before the measurement.
        let mut args: Vec<String> = tool.split_whitespace().map(str::to_owned).collect();
        args.extend(["-p".into(), driver.pid().to_string()]);
        let mut c = std::process::Command::new(&args[0])
            .args(&args[1..])
            .spawn()
            .unwrap();
        let until = Instant::now() + Duration::from_secs(3);
        while Instant::now() < until {
            bus.drain();
            std::thread::sleep(Duration::from_millis(10));
        }
        // SAFETY: signalling our own child.
        unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGINT) };
        let _ = c.wait();
    }
    let got0 = bus.got.len();
    let t0 = Instant::now();
    let s0 = cpu_split(driver.pid());
    let c0 = s0.0 + s0.1;
    while t0.elapsed() < Duration::from_secs(10) {
        bus.drain();
        std::thread::sleep(Duration::from_millis(10));
    }
    let s1 = cpu_split(driver.pid());
    let c1 = s1.0 + s1.1;
    let secs = t0.elapsed().as_secs_f64();
    bus.drain();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let pct = 100.0 * (c1 - c0) as f64 / hz / secs;
    let rate = (bus.got.len() - got0) as f64 / secs;
    println!(
        "{tag}: {rate:.0} samples/s received, driver CPU {pct:.2} % of a core over {secs:.1} s (user {:.2} %, system {:.2} %)",
        100.0 * (s1.0 - s0.0) as f64 / hz / secs,
        100.0 * (s1.1 - s0.1) as f64 / hz / secs
    );
    assert!(rate > 900.0, "{rate}: {}", driver.log());
    drop(driver);
    drop(emu);
    pct
}

/// The floor: `cat` reading the same 1 kHz stream wakes once per sample
/// and does nothing else.
#[test]
#[ignore = "a measurement: run with --ignored --nocapture"]
fn cpu_floor_cat_at_1_khz() {
    let dir = TempDir::new("cpucat");
    let emu = Emulator::start(dir.path(), 1000.0, |i| {
        Out::Bytes(format_line("MARG", &reading(i)).into_bytes())
    });
    let mut cat = std::process::Command::new("cat")
        .arg(&emu.link)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(2));
    if let Ok(tool) = std::env::var("MARG_CPU_PROFILE") {
        let mut args: Vec<String> = tool.split_whitespace().map(str::to_owned).collect();
        args.extend(["-p".into(), cat.id().to_string()]);
        let mut c = std::process::Command::new(&args[0])
            .args(&args[1..])
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_secs(3));
        // SAFETY: signalling our own child.
        unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGINT) };
        let _ = c.wait();
    }
    let c0 = cpu_ticks(cat.id());
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs(10));
    let c1 = cpu_ticks(cat.id());
    let secs = t0.elapsed().as_secs_f64();
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    println!(
        "cat floor: {:.2} % of a core over {secs:.1} s",
        100.0 * (c1 - c0) as f64 / hz / secs
    );
    let _ = cat.kill();
    let _ = cat.wait();
    drop(emu);
}

#[test]
#[ignore = "a measurement: run with --ignored --nocapture"]
fn cpu_at_1_khz_text_lines() {
    measure("cputext", "baud = 921600\n", |i| {
        format_line("MARG", &reading(i)).into_bytes()
    });
}

#[test]
#[ignore = "a measurement: run with --ignored --nocapture"]
fn cpu_at_1_khz_binary_frames() {
    measure("cpubin", "baud = 921600\nformat = \"binary\"\n", |i| {
        binary::encode(i as u16, &reading(i)).to_vec()
    });
}
