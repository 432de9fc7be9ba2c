//! The interactive wizard driven through a pseudo-terminal: keys go in,
//! the screen comes out (ANSI codes stripped) and is read like a person
//! would. The basic step is captured with space, the glasses hands-free
//! (the simulated person picks them up, brings them to the known point and
//! holds still); the interocular distance is typed; the result is saved
//! and checked against the simulator's truth. A second run redoes a step
//! and quits without saving.

#![allow(clippy::unwrap_used)] // tests unwrap: a failure is the report

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use nalgebra::{Point3, Vector3};
use trackbus_registration::file::backup_path;
use trackbus_registration::{Registration, SystemRegistration};
use trackbus_support::lab::Offset;
use trackbus_tests::{TestBus, bin, wait_for};

const T: Offset = Offset {
    translation_m: [-0.2, 0.5, 0.3],
    rotation_deg: [-40.0, 15.0, 120.0],
};
const MOUNT: Offset = Offset {
    translation_m: [0.0, 0.08, 0.03],
    rotation_deg: [0.0, 90.0, 0.0],
};
const K: [f64; 3] = [0.0, 0.0, 0.3048];

fn offset(o: &Offset) -> String {
    format!(
        "{{ translation_m = {:?}, rotation_deg = {:?} }}",
        o.translation_m, o.rotation_deg
    )
}

/// Sensor 0 held at the known point; sensor 1 on glasses that the person
/// holds at the known point for 3 s, takes away and brings back.
fn lab() -> String {
    format!(
        r#"
[lab]
name = "pty-test"

[devices.tracker]
driver = "sim"
rate_hz = 100
[devices.tracker.sim]
seed = 11
position_noise_m = 0.0002
orientation_noise_deg = 0.03
tracker_from_display = {t}
sensors = [
  {{ trajectory = "hold", center_m = {K:?}, tremor_m = 0.0005, hold_error_m = [0.0005, 0.0, 0.0] }},
  {{ trajectory = "hold", center_m = {K:?}, tremor_m = 0.0005, hold_s = 3.0, move_s = 0.8, mount = {mount} }},
]

[targets.wand]
device = "tracker"
sensor = 0

[targets.head]
device = "tracker"
sensor = 1
glasses = true
"#,
        t = offset(&T),
        mount = offset(&MOUNT),
    )
}

/// A program running on a pseudo-terminal.
struct Pty {
    master: File,
    child: Child,
    output: Arc<Mutex<Vec<u8>>>,
    /// Where the screen is read from (output before it is old).
    mark: usize,
}

/// `s` without ANSI escape sequences and carriage returns.
fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\x1b' => {
                if chars.peek() == Some(&'[') {
                    chars.next();
                    for d in chars.by_ref() {
                        if ('\x40'..='\x7e').contains(&d) {
                            break;
                        }
                    }
                }
            }
            '\r' | '\x07' => {}
            c => out.push(c),
        }
    }
    out
}

impl Pty {
    fn spawn(program: &Path, args: &[&str], dir: &Path) -> Self {
        let mut master: libc::c_int = -1;
        let mut slave: libc::c_int = -1;
        let ws = libc::winsize {
            ws_row: 60,
            ws_col: 160,
            ws_xpixel: 0,
            ws_ypixel: 0,
        };
        // SAFETY: openpty with valid out-pointers and a valid winsize; no
        // name buffer, default termios.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                std::ptr::null_mut(),
                std::ptr::null(),
                &ws,
            )
        };
        assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
        // SAFETY: both fds were just opened by openpty and are owned here.
        let (master, slave) =
            unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        let mut cmd = Command::new(program);
        cmd.args(args)
            .current_dir(dir)
            .env("TERM", "xterm")
            .env("TRACKBUS_LOG", "warn")
            .env_remove("TRACKBUS_BUS")
            .stdin(Stdio::from(slave.try_clone().unwrap()))
            .stdout(Stdio::from(slave.try_clone().unwrap()))
            .stderr(Stdio::from(slave));
        // SAFETY: between fork and exec only async-signal-safe calls: a new
        // session with the pty as its controlling terminal, as a terminal
        // emulator does.
        unsafe {
            cmd.pre_exec(|| {
                libc::setsid();
                libc::ioctl(0, libc::TIOCSCTTY, 0);
                Ok(())
            });
        }
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", program.display()));
        drop(cmd);
        let master = File::from(master);
        let output = Arc::new(Mutex::new(Vec::new()));
        let mut reader = master.try_clone().unwrap();
        let out = output.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 8192];
            // Ends with EIO once the program (the last holder of the slave) exits.
            while let Ok(n) = reader.read(&mut buf) {
                if n == 0 {
                    break;
                }
                out.lock().unwrap().extend_from_slice(&buf[..n]);
            }
        });
        Self {
            master,
            child,
            output,
            mark: 0,
        }
    }

    fn raw(&self) -> Vec<u8> {
        self.output.lock().unwrap().clone()
    }

    /// Everything shown since the last key, ANSI stripped.
    fn since_mark(&self) -> String {
        let raw = self.raw();
        strip_ansi(&String::from_utf8_lossy(&raw[self.mark.min(raw.len())..]))
    }

    /// The current screen: the last complete frame (frames start at the
    /// cursor-home escape, `ESC [ H` or `ESC [ 1 ; 1 H`), ANSI stripped.
    fn screen(&self) -> String {
        let raw = self.raw();
        let text = String::from_utf8_lossy(&raw).into_owned();
        let start = ["\x1b[H", "\x1b[1;1H"]
            .iter()
            .filter_map(|home| text.rfind(home))
            .max()
            .unwrap_or(0);
        strip_ansi(&text[start..])
    }

    /// Waits until the screen shows every one of `texts`.
    fn wait_screen(&self, texts: &[&str], timeout: Duration) -> String {
        let mut last = String::new();
        let found = (|| {
            let deadline = std::time::Instant::now() + timeout;
            while std::time::Instant::now() < deadline {
                last = self.screen();
                if texts.iter().all(|t| last.contains(t)) {
                    return true;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            false
        })();
        assert!(
            found,
            "the screen never showed {texts:?}; it shows:\n{last}"
        );
        last
    }

    /// Types `keys`; what is shown from now on is new.
    fn press(&mut self, keys: &str) {
        self.mark = self.raw().len();
        self.master.write_all(keys.as_bytes()).unwrap();
        self.master.flush().unwrap();
    }

    /// The terminal's local flags (as the program left them).
    fn lflag(&self) -> libc::tcflag_t {
        // SAFETY: a zeroed termios is a valid out-parameter; tcgetattr on
        // the master reads the pty's settings.
        let mut t: libc::termios = unsafe { std::mem::zeroed() };
        // SAFETY: tcgetattr on an open pty master with a valid pointer.
        assert_eq!(
            unsafe { libc::tcgetattr(self.master.as_raw_fd(), &mut t) },
            0
        );
        t.c_lflag
    }

    fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        wait_for(timeout, "the wizard to exit", || {
            self.child.try_wait().unwrap()
        })
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn wizard(bus: &TestBus, lab: &Path) -> Pty {
    Pty::spawn(
        &bin("trackbus"),
        &[
            "register",
            "--bus",
            &bus.name,
            "--config",
            lab.to_str().unwrap(),
            "--countdown",
            "1s",
            "--still-for",
            "0.5s",
        ],
        &bus.dir,
    )
}

const LONG: Duration = Duration::from_secs(30);

#[test]
fn basic_and_glasses_steps_through_a_terminal() {
    let bus = TestBus::new("reg-pty");
    let lab_path = bus.write("lab.toml", &lab());
    let reg_path = bus.dir.join("registration.toml");
    let mut fusion = bus.fusion(&lab_path);
    let mut driver = bus.sim(&lab_path, "tracker");
    {
        let mut w = wizard(&bus, &lab_path);
        w.wait_screen(&["Registration by example", "space: begin"], LONG);
        // Raw mode while the wizard runs: no echo, no line buffering.
        assert_eq!(w.lflag() & (libc::ECHO | libc::ICANON), 0);

        // Step 1, with space.
        w.press(" ");
        w.wait_screen(
            &[
                "Step 1 of 4 — basic registration",
                "Live: tracker:0",
                "System tracker has no registration yet",
                "Pick the sensor up",
            ],
            LONG,
        );
        w.press(" ");
        let s = w.wait_screen(&["Captured:", "Result: the tracker's origin"], LONG);
        assert!(s.contains("samples over"), "{s}");
        let shown = w.since_mark();
        assert!(
            shown.contains("Hold still — capture in 1"),
            "no countdown:\n{shown}"
        );
        assert!(shown.contains("█████"), "no big countdown digit:\n{shown}");
        let bells_after_basic = w.raw().iter().filter(|b| **b == 0x07).count();
        assert!(bells_after_basic >= 2, "{bells_after_basic} bells");

        // Step 2, hands-free: no key until the result is there.
        w.press(" ");
        w.wait_screen(
            &[
                "Step 2 of 4 — glasses registration",
                "mm from the known point",
            ],
            LONG,
        );
        let s = w.wait_screen(&["Result: the mid-eye point", "Eyes at the capture"], LONG);
        assert!(s.contains("Captured:"), "{s}");
        assert!(w.since_mark().contains("Hold still — capture in 1"));
        assert!(w.raw().iter().filter(|b| **b == 0x07).count() >= bells_after_basic + 2);

        // Step 3: type the interocular distance.
        w.press(" ");
        w.wait_screen(&["Step 3 of 4 — interocular distance", "63.0 mm"], LONG);
        w.press("64");
        w.wait_screen(&["New value: 64_ mm"], LONG);
        w.press("\r");
        w.wait_screen(&["64.0 mm (set now)"], LONG);

        // Step 4 skipped; review; save.
        w.press(" ");
        w.wait_screen(&["Step 4 of 4 — multi-point"], LONG);
        w.press(" ");
        let s = w.wait_screen(&["Review and save", "space: save"], LONG);
        assert!(s.contains("system tracker: basic registration"), "{s}");
        assert!(s.contains("target head: glasses mount offset"), "{s}");
        assert!(s.contains("interocular distance: 64.0 mm"), "{s}");
        assert!(!reg_path.exists(), "saved before being asked to");
        w.press(" ");
        w.wait_screen(&["Saved", "The fusion service loaded it"], LONG);
        w.press(" ");
        let status = w.wait_exit(LONG);
        assert!(status.success(), "{status}:\n{}", w.screen());
        // The terminal is as it was, and the summary is on the normal screen.
        assert_ne!(w.lflag() & libc::ECHO, 0);
        assert_ne!(w.lflag() & libc::ICANON, 0);
        wait_for(Duration::from_secs(5), "the summary", || {
            w.since_mark().contains("saved").then_some(())
        });
    }

    let reg = Registration::load(&reg_path).unwrap();
    assert!((reg.interocular_m - 0.064).abs() < 1e-12);
    let m = reg.systems["tracker"].display_from_tracker.isometry;
    let m_true = T.isometry().inverse();
    let k = Point3::from(Vector3::from(K));
    let err_m = (m * m_true.inverse_transform_point(&k) - k).norm();
    let err_deg = m.rotation.angle_to(&m_true.rotation).to_degrees();
    let o = reg.targets["head"].sensor_from_target;
    let o_err_m = (o.translation.vector - MOUNT.isometry().translation.vector).norm();
    let o_err_deg = o.rotation.angle_to(&MOUNT.isometry().rotation).to_degrees();
    eprintln!(
        "pty: M off by {:.2} mm, {:.3}°; O off by {:.2} mm, {:.3}°",
        err_m * 1e3,
        err_deg,
        o_err_m * 1e3,
        o_err_deg
    );
    // The person held the sensor 0.5 mm off; tremor and noise average out.
    assert!(err_m < 0.0012 && err_deg < 0.15, "{err_m} m {err_deg}°");
    assert!(
        o_err_m < 0.0015 && o_err_deg < 0.2,
        "{o_err_m} m {o_err_deg}°"
    );
    assert_eq!(reg.targets["head"].devices, ["tracker:1"]);

    driver.terminate(Duration::from_secs(5));
    fusion.terminate(Duration::from_secs(5));
    bus.assert_clean();
}

#[test]
fn redo_a_step_then_quit_without_saving_leaves_the_file_alone() {
    let bus = TestBus::new("reg-pty-quit");
    let lab_path = bus.write("lab.toml", &lab());
    let reg_path = bus.dir.join("registration.toml");
    // A registration in force: the exact one, so the readout can show the
    // alignment to the screen.
    let mut r = Registration::default();
    r.systems.insert(
        "tracker".into(),
        SystemRegistration::new(nalgebra::Similarity3::from_isometry(
            T.isometry().inverse(),
            1.0,
        )),
    );
    r.save_atomic(&reg_path).unwrap();
    let before = std::fs::read(&reg_path).unwrap();
    let mut fusion = bus.fusion(&lab_path);
    let mut driver = bus.sim(&lab_path, "tracker");
    {
        let mut w = wizard(&bus, &lab_path);
        w.wait_screen(&["space: begin"], LONG);
        w.press(" ");
        // With a registration in force the readout says how far off the pose is.
        w.wait_screen(
            &[
                "mm from the known point",
                "axes off by",
                "the pose is right",
            ],
            LONG,
        );
        w.press(" ");
        w.wait_screen(
            &[
                "Captured:",
                "Against the current file: the known point moves by",
            ],
            LONG,
        );
        w.press("r");
        w.wait_screen(&["Hold sensor 0 at the known point", "capture again"], LONG);
        w.press(" ");
        w.wait_screen(&["Captured:"], LONG);
        w.press("q");
        w.wait_screen(&["Quit without saving what you captured?"], LONG);
        w.press("y");
        let status = w.wait_exit(LONG);
        assert!(status.success(), "{status}");
        assert_ne!(w.lflag() & libc::ECHO, 0, "the terminal was not restored");
        wait_for(Duration::from_secs(5), "the summary", || {
            w.since_mark().contains("not saved").then_some(())
        });
    }
    assert_eq!(
        std::fs::read(&reg_path).unwrap(),
        before,
        "the file changed"
    );
    assert!(!backup_path(&reg_path).exists());
    driver.terminate(Duration::from_secs(5));
    fusion.terminate(Duration::from_secs(5));
    bus.assert_clean();
}

#[test]
fn without_a_fusion_service_the_wizard_says_so_and_ctrl_c_restores_the_terminal() {
    let bus = TestBus::new("reg-pty-int");
    let lab_path = bus.write("lab.toml", &lab());
    {
        let mut w = wizard(&bus, &lab_path);
        w.wait_screen(&["space: begin"], LONG);
        w.press(" ");
        w.wait_screen(
            &[
                "Waiting for the fusion service on bus",
                "trackbus up LAB.TOML",
            ],
            LONG,
        );
        assert_eq!(w.lflag() & libc::ECHO, 0);
        // Ctrl-C (a key in raw mode, SIGINT otherwise): the wizard quits
        // cleanly.
        w.press("\x03");
        let status = w.wait_exit(LONG);
        assert!(status.success(), "{status}");
        assert_ne!(w.lflag() & libc::ECHO, 0, "the terminal was not restored");
        assert_ne!(w.lflag() & libc::ICANON, 0, "the terminal was not restored");
        wait_for(Duration::from_secs(5), "the summary", || {
            w.since_mark().contains("nothing done").then_some(())
        });
    }
    assert!(!bus.dir.join("registration.toml").exists());
    bus.assert_clean();
}
