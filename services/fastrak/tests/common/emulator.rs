//! A Fastrak emulator on a pseudo-terminal.
//!
//! It answers the status request, accepts the configuration commands (and
//! logs every one), streams binary records for known poses when it is in
//! binary continuous mode with the output list the driver must set, and on
//! request injects garbage, partial or corrupt records, stalls, and
//! disconnects (the pty goes away and a new one appears behind the same
//! symlink, as a USB adapter re-plugged behind `/dev/serial/by-id`).

use std::collections::VecDeque;
use std::os::fd::RawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use trackbus_fastrak::protocol::{RECORD_LEN, encode};

/// One record the emulator put on the wire.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sent {
    /// Global record number.
    pub k: u64,
    pub station: u8,
    pub status: u8,
    pub pos: [f32; 3],
    pub wxyz: [f32; 4],
    /// Every byte went out unaltered.
    pub intact: bool,
    pub at: Instant,
}

/// Something to do before the next record.
#[derive(Debug, Clone)]
pub enum Action {
    /// A normal record.
    Good,
    /// Raw bytes, then a normal record.
    Garbage(Vec<u8>),
    /// The first `n` bytes of a record that is then abandoned.
    Partial(usize),
    /// A full-length record with byte `at` replaced by `with`.
    Corrupt { at: usize, with: u8 },
    /// A record whose quaternion is not unit length.
    NotUnit,
    /// A record with a NaN position.
    Nan,
    /// A record with status letter `b`.
    Status(u8),
    /// Say nothing (and ignore commands) for this long.
    Stall(Duration),
    /// Close the pty; a new one appears behind the link after `Duration`.
    Disconnect(Duration),
}

/// What the test can see and steer.
#[derive(Debug, Default)]
pub struct State {
    /// Every command, as received (single bytes, or lines without CR).
    pub commands: Vec<Vec<u8>>,
    /// Every record written.
    pub sent: Vec<Sent>,
    pub actions: VecDeque<Action>,
    /// Answer this many status requests with garbage.
    pub bad_status: u32,
    /// Status requests received.
    pub status_requests: u32,
    /// Times a new pty was made.
    pub ptys: u32,
    /// Bytes dropped because nobody read the port.
    pub dropped_bytes: u64,
}

#[derive(Debug, Default)]
struct Mode {
    continuous: bool,
    binary: bool,
    /// Stations whose output list is `2,11,0`.
    formatted: [bool; 5],
}

/// The emulator; stops and cleans up on drop.
#[derive(Debug)]
pub struct Emulator {
    link: PathBuf,
    dir: PathBuf,
    state: Arc<Mutex<State>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

struct Pty {
    master: RawFd,
    slave: RawFd,
}

impl Pty {
    fn open(link: &Path) -> Pty {
        let mut master: libc::c_int = -1;
        let mut slave: libc::c_int = -1;
        // SAFETY: zeroed termios is a valid value to pass to cfmakeraw.
        let mut t: libc::termios = unsafe { std::mem::zeroed() };
        // SAFETY: `t` is a valid termios; openpty writes two fds.
        unsafe {
            libc::cfmakeraw(&mut t);
            let r = libc::openpty(
                &mut master,
                &mut slave,
                std::ptr::null_mut(),
                &t,
                std::ptr::null(),
            );
            assert_eq!(r, 0, "openpty: {}", std::io::Error::last_os_error());
            let fl = libc::fcntl(master, libc::F_GETFL);
            libc::fcntl(master, libc::F_SETFL, fl | libc::O_NONBLOCK);
            // Not inherited by the driver process: a copy of the master
            // there would keep the pty alive after a "disconnect".
            libc::fcntl(master, libc::F_SETFD, libc::FD_CLOEXEC);
            libc::fcntl(slave, libc::F_SETFD, libc::FD_CLOEXEC);
        }
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: buffer and length match.
        let r = unsafe { libc::ttyname_r(slave, name.as_mut_ptr(), name.len()) };
        assert_eq!(r, 0, "ttyname_r");
        // SAFETY: ttyname_r wrote a NUL-terminated string.
        let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }
            .to_string_lossy()
            .into_owned();
        let tmp = link.with_extension("new");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&path, &tmp).expect("symlink");
        std::fs::rename(&tmp, link).expect("rename symlink");
        Pty { master, slave }
    }

    fn close(self, link: &Path) {
        let _ = std::fs::remove_file(link);
        // SAFETY: both fds are ours and closed once.
        unsafe {
            libc::close(self.master);
            libc::close(self.slave);
        }
    }

    /// Reads what the driver sent.
    fn read(&self, buf: &mut [u8]) -> usize {
        // SAFETY: buf is valid for its length.
        let n = unsafe { libc::read(self.master, buf.as_mut_ptr().cast(), buf.len()) };
        if n > 0 { n as usize } else { 0 }
    }

    /// Writes; returns how many bytes went out (the rest is lost, as on a
    /// serial line nobody reads).
    fn write(&self, bytes: &[u8]) -> usize {
        // SAFETY: bytes is valid for its length.
        let n = unsafe { libc::write(self.master, bytes.as_ptr().cast(), bytes.len()) };
        if n > 0 { n as usize } else { 0 }
    }
}

/// The pose of record `k` of `station`, inches and `[w, x, y, z]`.
pub fn pose_of(k: u64, station: u8) -> ([f32; 3], [f32; 4]) {
    let pos = [k as f32 * 0.01, -10.0 - f32::from(station), 20.0];
    let a = (k % 6283) as f32 * 0.001;
    let (s, c) = (a / 2.0).sin_cos();
    (pos, [c, s * 0.48, s * 0.6, s * 0.64])
}

/// The record number of a published x position in metres (inches).
pub fn k_of(x_m: f64) -> u64 {
    (x_m / 0.0254 / 0.01).round() as u64
}

/// The unit's 55-byte answer to `S`.
pub fn status_answer() -> Vec<u8> {
    let mut v = b"21S  ".to_vec();
    v.extend_from_slice(&[b'0'; 48]);
    v.extend_from_slice(b"\r\n");
    v
}

impl Emulator {
    /// Starts an emulator streaming `rate_hz` records per second, round
    /// robin over `stations`, behind the link `dir/fastrak`.
    pub fn start(dir: &Path, rate_hz: f64, stations: &[u8]) -> Emulator {
        assert_eq!(status_answer().len(), 55);
        let link = dir.join("fastrak");
        let state = Arc::new(Mutex::new(State::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let pty = Pty::open(&link);
        state.lock().unwrap().ptys = 1;
        let thread = {
            let state = state.clone();
            let stop = stop.clone();
            let link = link.clone();
            let stations = stations.to_vec();
            std::thread::spawn(move || run(pty, &link, &state, &stop, rate_hz, &stations))
        };
        Emulator {
            link,
            dir: dir.to_owned(),
            state,
            stop,
            thread: Some(thread),
        }
    }

    /// The port to give the driver.
    pub fn port(&self) -> &Path {
        &self.link
    }

    pub fn state(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap()
    }

    pub fn act(&self, a: Action) {
        self.state().actions.push_back(a);
    }

    /// True once the emulator has streamed `n` records.
    pub fn sent(&self) -> usize {
        self.state().sent.len()
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = std::fs::remove_file(&self.link);
        let _ = &self.dir;
    }
}

fn run(
    pty: Pty,
    link: &Path,
    state: &Mutex<State>,
    stop: &AtomicBool,
    rate_hz: f64,
    stations: &[u8],
) {
    let mut pty = Some(pty);
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let mut mode = Mode::default();
    let mut line = Vec::new();
    let mut buf = [0u8; 1024];
    let mut next = Instant::now();
    let mut k: u64 = 0;
    let mut silent_until: Option<Instant> = None;
    let mut reappear_at: Option<Instant> = None;
    while !stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        if let Some(t) = reappear_at {
            if now >= t {
                pty = Some(Pty::open(link));
                state.lock().unwrap().ptys += 1;
                mode = Mode::default();
                reappear_at = None;
            } else {
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
        }
        let Some(p) = pty.as_ref() else { break };
        let silent = silent_until.is_some_and(|t| now < t);
        // Commands.
        let n = p.read(&mut buf);
        if !silent {
            for &b in &buf[..n] {
                if line.is_empty() && is_single(b) {
                    state.lock().unwrap().commands.push(vec![b]);
                    single(b, p, &mut mode, state);
                } else if b == b'\r' {
                    state.lock().unwrap().commands.push(line.clone());
                    command_line(&line, &mut mode);
                    line.clear();
                } else {
                    line.push(b);
                }
            }
        }
        // Records.
        let streaming = mode.continuous
            && mode.binary
            && stations.iter().all(|s| mode.formatted[usize::from(*s)]);
        if now >= next {
            next += period;
            if next < now {
                next = now + period;
            }
            if silent || !streaming {
                continue;
            }
            let action = state.lock().unwrap().actions.pop_front();
            let station = stations[(k % stations.len() as u64) as usize];
            let (pos, wxyz) = pose_of(k, station);
            let mut status = b' ';
            let mut bytes = encode(station, status, pos, wxyz).to_vec();
            let mut intact = true;
            match action {
                None | Some(Action::Good) => {}
                Some(Action::Garbage(g)) => {
                    let mut s = state.lock().unwrap();
                    let w = p.write(&g);
                    s.dropped_bytes += (g.len() - w) as u64;
                }
                Some(Action::Partial(m)) => bytes.truncate(m.min(RECORD_LEN - 1)),
                Some(Action::Corrupt { at, with }) => {
                    bytes[at] = with;
                    intact = false;
                }
                Some(Action::NotUnit) => {
                    bytes = encode(station, status, pos, [1.0, 0.2, 0.0, 0.0]).to_vec();
                    intact = false;
                }
                Some(Action::Nan) => {
                    bytes = encode(station, status, [f32::NAN, 0.0, 0.0], wxyz).to_vec();
                    intact = false;
                }
                Some(Action::Status(letter)) => {
                    status = letter;
                    bytes = encode(station, status, pos, wxyz).to_vec();
                }
                Some(Action::Stall(d)) => {
                    silent_until = Some(now + d);
                    continue;
                }
                Some(Action::Disconnect(d)) => {
                    if let Some(p) = pty.take() {
                        p.close(link);
                    }
                    reappear_at = Some(now + d);
                    line.clear();
                    continue;
                }
            }
            if bytes.len() < RECORD_LEN {
                intact = false;
            }
            let w = p.write(&bytes);
            let mut s = state.lock().unwrap();
            if w < bytes.len() {
                intact = false;
                s.dropped_bytes += (bytes.len() - w) as u64;
            }
            s.sent.push(Sent {
                k,
                station,
                status,
                pos,
                wxyz,
                intact,
                at: now,
            });
            k += 1;
        }
        let wait = next.saturating_duration_since(Instant::now());
        std::thread::sleep(wait.min(Duration::from_millis(1)));
    }
    if let Some(p) = pty {
        p.close(link);
    }
}

fn is_single(b: u8) -> bool {
    matches!(
        b,
        b'c' | b'C' | b'f' | b'F' | b'S' | b'U' | b'u' | 0x19 | b'P'
    )
}

fn single(b: u8, p: &Pty, mode: &mut Mode, state: &Mutex<State>) {
    match b {
        b'c' => mode.continuous = false,
        b'C' => mode.continuous = true,
        b'f' => mode.binary = true,
        b'F' => mode.binary = false,
        0x19 => *mode = Mode::default(),
        b'S' => {
            let mut s = state.lock().unwrap();
            s.status_requests += 1;
            if s.bad_status > 0 {
                s.bad_status -= 1;
                p.write(b"\x9f\xe3garbage at the wrong baud\xff");
            } else {
                p.write(&status_answer());
            }
        }
        _ => {}
    }
}

fn command_line(line: &[u8], mode: &mut Mode) {
    if let Some(rest) = line.strip_prefix(b"O") {
        let text = String::from_utf8_lossy(rest);
        let mut it = text.splitn(2, ',');
        let station: usize = it.next().and_then(|s| s.parse().ok()).unwrap_or(0);
        let list = it.next().unwrap_or("");
        if (1..=4).contains(&station) {
            mode.formatted[station] = list == "2,11,0";
        }
    }
}
