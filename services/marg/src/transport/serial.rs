//! The serial backend: 8N1, no flow control, opened exclusively.
//!
//! Reads are plain `read(2)` calls with the terminal's own read timer
//! (`VMIN = 0`, `VTIME = 1`): a read returns as soon as a byte is there, or
//! after [`SERIAL_READ_TIMEOUT`] with nothing. One system call per wake-up
//! and no `poll`, which matters at 1 kHz.

use std::io;
use std::os::fd::{AsRawFd, RawFd};
use std::path::{Path, PathBuf};
use std::time::Duration;

use serialport::{DataBits, FlowControl, Parity, SerialPort, StopBits, TTYPort};

use super::{Hints, OpenError, Opener, Transport, classify};

/// How long a serial read waits for a byte.
pub const SERIAL_READ_TIMEOUT: Duration = Duration::from_millis(100);

/// An open serial port.
pub struct SerialTransport {
    inner: TTYPort,
    fd: RawFd,
}

impl std::fmt::Debug for SerialTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialTransport")
            .field("port", &self.inner.name())
            .field("fd", &self.fd)
            .finish()
    }
}

impl Transport for SerialTransport {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        // SAFETY: `buf` is valid for writes of its length; `fd` is open for
        // as long as `self.inner` lives.
        let n = unsafe { libc::read(self.fd, buf.as_mut_ptr().cast(), buf.len()) };
        if n > 0 {
            return Ok(n as usize);
        }
        if n < 0 {
            let e = io::Error::last_os_error();
            return match e.kind() {
                io::ErrorKind::Interrupted | io::ErrorKind::WouldBlock => Ok(0),
                _ => Err(e),
            };
        }
        // 0: the read timer ran out, or the line was hung up (which also
        // reads as 0, at once and forever).
        if hung_up(self.fd) {
            Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "the port hung up (unplugged or closed)",
            ))
        } else {
            Ok(0)
        }
    }

    fn discard_input(&mut self) {
        let _ = self.inner.clear(serialport::ClearBuffer::Input);
    }
}

/// Opens a serial port by path.
#[derive(Debug, Clone)]
pub struct SerialOpener {
    path: PathBuf,
    baud: u32,
}

impl SerialOpener {
    /// An opener for `path` at `baud`.
    pub fn new(path: &Path, baud: u32) -> Self {
        Self {
            path: path.to_owned(),
            baud,
        }
    }
}

fn hints(path: &Path) -> Hints {
    Hints {
        absent: "does not exist",
        not_found:
            "check the cable and the `port` setting (`ls /dev/serial/by-id/` lists USB serial devices)"
                .into(),
        permission:
            "add your user to the dialout group (`sudo usermod -aG dialout $USER`, then log out and in again) or check the device's permissions"
                .into(),
        busy: format!(
            "another process has it open (another trackbus-marg, a serial monitor, ModemManager?); `fuser -v {}` shows which",
            path.display()
        ),
    }
}

impl Opener for SerialOpener {
    type Port = SerialTransport;

    fn open(&mut self) -> Result<SerialTransport, OpenError> {
        open(&self.path, self.baud)
    }

    fn describe(&self) -> String {
        format!("serial port {}", self.path.display())
    }
}

/// Opens `path` at `baud`, 8N1, no flow control, exclusively.
pub fn open(path: &Path, baud: u32) -> Result<SerialTransport, OpenError> {
    let device = format!("serial port {}", path.display());
    let h = hints(path);
    match std::fs::metadata(path) {
        Err(e) => return Err(classify(device, e.kind(), e.to_string(), &h)),
        Ok(m) if m.is_dir() => {
            return Err(OpenError::WrongKind {
                device,
                expected: "a serial port",
                what: "a directory".into(),
            });
        }
        Ok(m) if m.is_file() => {
            return Err(OpenError::WrongKind {
                device,
                expected: "a serial port",
                what: "a regular file".into(),
            });
        }
        Ok(_) => {}
    }
    let inner = serialport::new(path.to_string_lossy(), baud)
        .data_bits(DataBits::Eight)
        .parity(Parity::None)
        .stop_bits(StopBits::One)
        .flow_control(FlowControl::None)
        .timeout(SERIAL_READ_TIMEOUT)
        .open_native()
        .map_err(|e| match e.kind {
            // serialport's name for "already locked by someone else".
            serialport::ErrorKind::NoDevice => OpenError::Busy {
                device: device.clone(),
                hint: h.busy.clone(),
            },
            serialport::ErrorKind::InvalidInput => OpenError::Other {
                device: device.clone(),
                detail: format!("refused {baud} baud 8N1: {}", e.description),
            },
            serialport::ErrorKind::Io(kind) => {
                classify(device.clone(), kind, e.description.clone(), &h)
            }
            serialport::ErrorKind::Unknown if e.description.contains("Inappropriate ioctl") => {
                OpenError::WrongKind {
                    device: device.clone(),
                    expected: "a serial port",
                    what: "it has no terminal settings".into(),
                }
            }
            serialport::ErrorKind::Unknown => OpenError::Other {
                device: device.clone(),
                detail: e.description.clone(),
            },
        })?;
    let fd = inner.as_raw_fd();
    set_read_timer(fd).map_err(|e| OpenError::Other {
        device,
        detail: format!("cannot set the read timer: {e}"),
    })?;
    Ok(SerialTransport { inner, fd })
}

/// `VMIN = 0`, `VTIME` = [`SERIAL_READ_TIMEOUT`] in deciseconds, through
/// `termios2` so the baud rate serialport set (`BOTHER`) stays as it is.
fn set_read_timer(fd: RawFd) -> io::Result<()> {
    let vtime = (SERIAL_READ_TIMEOUT.as_millis() / 100).max(1) as libc::cc_t;
    // SAFETY: termios2 is plain data; TCGETS2 fills it for a valid fd and
    // TCSETS2 reads it; both fail cleanly (-1) on anything else.
    unsafe {
        let mut t: libc::termios2 = std::mem::zeroed();
        if libc::ioctl(fd, libc::TCGETS2, &mut t) != 0 {
            return Err(io::Error::last_os_error());
        }
        t.c_cc[libc::VMIN] = 0;
        t.c_cc[libc::VTIME] = vtime;
        if libc::ioctl(fd, libc::TCSETS2, &t) != 0 {
            return Err(io::Error::last_os_error());
        }
    }
    Ok(())
}

/// True when the terminal was hung up (unplugged adapter, closed pty).
fn hung_up(fd: RawFd) -> bool {
    let mut p = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd, zero timeout.
    let r = unsafe { libc::poll(&mut p, 1, 0) };
    r > 0 && p.revents & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_port_says_which_and_what_to_check() {
        let e = open(Path::new("/dev/ttyNOPE9"), 115_200).unwrap_err();
        assert!(e.is_absent());
        let t = e.to_string();
        assert!(t.contains("/dev/ttyNOPE9 does not exist"), "{t}");
        assert!(t.contains("/dev/serial/by-id"), "{t}");
    }

    #[test]
    fn a_regular_file_is_not_a_port() {
        let e = open(Path::new("/etc/hostname"), 9600).unwrap_err();
        assert!(
            e.to_string()
                .contains("is not a serial port (a regular file)"),
            "{e}"
        );
        let e = open(Path::new("/tmp"), 9600).unwrap_err();
        assert!(e.to_string().contains("a directory"), "{e}");
    }

    #[test]
    fn a_device_without_terminal_settings_is_not_a_port() {
        let e = open(Path::new("/dev/null"), 9600).unwrap_err();
        assert!(e.to_string().contains("/dev/null"), "{e}");
    }

    #[test]
    fn the_permission_hint_names_the_dialout_group() {
        assert!(
            hints(Path::new("/dev/ttyS0"))
                .permission
                .contains("dialout")
        );
        assert!(
            hints(Path::new("/dev/ttyS0"))
                .busy
                .contains("fuser -v /dev/ttyS0")
        );
    }
}
