//! The terminal for the wizard: raw mode through termios (no echo, no line
//! buffering, keys read as they are pressed), the alternate screen, drawing
//! with ANSI escapes, the bell. The terminal is restored when the
//! [`RawTerminal`] is dropped, and by a panic hook if the program panics.

use std::io::{self, Write};
use std::sync::{Mutex, Once};
use std::time::Duration;

/// The settings before raw mode, while raw mode is on.
static SAVED: Mutex<Option<libc::termios>> = Mutex::new(None);
static HOOK: Once = Once::new();

const ENTER_SCREEN: &str = "\x1b[?1049h\x1b[?25l\x1b[H\x1b[2J";
const LEAVE_SCREEN: &str = "\x1b[0m\x1b[?25h\x1b[?1049l";

/// ANSI styles.
pub const BOLD: &str = "\x1b[1m";
/// Green.
pub const GREEN: &str = "\x1b[32m";
/// Yellow.
pub const YELLOW: &str = "\x1b[33m";
/// Red.
pub const RED: &str = "\x1b[31m";
/// Dim.
pub const DIM: &str = "\x1b[2m";
/// Back to normal.
pub const RESET: &str = "\x1b[0m";

/// A key press.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Key {
    /// A printable character (space included).
    Char(char),
    /// Return.
    Enter,
    /// Backspace or delete.
    Backspace,
    /// Escape alone.
    Esc,
    /// Tab.
    Tab,
    /// Arrow up.
    Up,
    /// Arrow down.
    Down,
    /// Arrow left.
    Left,
    /// Arrow right.
    Right,
}

/// Restores the saved settings and leaves the alternate screen (once).
fn restore() {
    let saved = SAVED.lock().map(|mut s| s.take()).unwrap_or(None);
    if let Some(t) = saved {
        // SAFETY: tcsetattr on stdin with settings tcgetattr returned for it.
        unsafe {
            libc::tcsetattr(libc::STDIN_FILENO, libc::TCSANOW, &t);
        }
        let mut out = io::stdout();
        let _ = out.write_all(LEAVE_SCREEN.as_bytes());
        let _ = out.flush();
    }
}

/// Raw mode on stdin, alternate screen on stdout, until dropped.
#[derive(Debug)]
pub struct RawTerminal {
    last_frame: String,
    pending: Vec<u8>,
}

impl RawTerminal {
    /// Switches the terminal to raw mode and the alternate screen.
    pub fn enter() -> io::Result<Self> {
        // SAFETY: a zeroed termios is a valid out-parameter; tcgetattr fills it.
        let mut t: libc::termios = unsafe { std::mem::zeroed() };
        // SAFETY: tcgetattr on stdin with a valid pointer.
        if unsafe { libc::tcgetattr(libc::STDIN_FILENO, &mut t) } != 0 {
            return Err(io::Error::last_os_error());
        }
        HOOK.call_once(|| {
            let previous = std::panic::take_hook();
            std::panic::set_hook(Box::new(move |info| {
                restore();
                previous(info);
            }));
        });
        if let Ok(mut s) = SAVED.lock() {
            *s = Some(t);
        }
        let mut raw = t;
        // No echo, no line editing; Ctrl-C still raises SIGINT (handled as a
        // clean quit). Output processing stays on, so "\n" is a new line.
        raw.c_lflag &= !(libc::ICANON | libc::ECHO | libc::IEXTEN);
        raw.c_iflag &= !(libc::IXON | libc::ICRNL);
        raw.c_cc[libc::VMIN] = 0;
        raw.c_cc[libc::VTIME] = 0;
        // SAFETY: tcsetattr on stdin with a termios derived from its own.
        if unsafe { libc::tcsetattr(libc::STDIN_FILENO, libc::TCSANOW, &raw) } != 0 {
            let e = io::Error::last_os_error();
            restore();
            return Err(e);
        }
        let mut out = io::stdout();
        out.write_all(ENTER_SCREEN.as_bytes())?;
        out.flush()?;
        Ok(Self {
            last_frame: String::new(),
            pending: Vec::new(),
        })
    }

    /// Keys pressed, waiting up to `timeout` for the first.
    pub fn keys(&mut self, timeout: Duration) -> io::Result<Vec<Key>> {
        let mut fds = libc::pollfd {
            fd: libc::STDIN_FILENO,
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = libc::c_int::try_from(timeout.as_millis()).unwrap_or(libc::c_int::MAX);
        // SAFETY: poll on one valid pollfd.
        let n = unsafe { libc::poll(&mut fds, 1, ms) };
        if n < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::Interrupted {
                return Ok(Vec::new());
            }
            return Err(e);
        }
        if n > 0
            && fds.revents & (libc::POLLHUP | libc::POLLERR) != 0
            && fds.revents & libc::POLLIN == 0
        {
            return Err(io::Error::new(
                io::ErrorKind::BrokenPipe,
                "the terminal was closed",
            ));
        }
        if n > 0 {
            let mut buf = [0u8; 256];
            // SAFETY: read into a buffer of the length given.
            let got = unsafe { libc::read(libc::STDIN_FILENO, buf.as_mut_ptr().cast(), buf.len()) };
            if got > 0 {
                self.pending.extend_from_slice(&buf[..got as usize]);
            }
        }
        Ok(parse_keys(&mut self.pending))
    }

    /// The terminal size (columns, rows); 80×24 when unknown.
    pub fn size() -> (usize, usize) {
        match crossterm::terminal::size() {
            Ok((c, r)) if c > 0 && r > 0 => (usize::from(c), usize::from(r)),
            _ => (80, 24),
        }
    }

    /// Draws `lines` from the top, if they differ from the last frame.
    pub fn draw(&mut self, lines: &[String]) -> io::Result<()> {
        let (cols, rows) = Self::size();
        let mut frame = String::from("\x1b[H");
        let wrapped = wrap_lines(lines, cols);
        for (i, line) in wrapped.iter().take(rows).enumerate() {
            if i > 0 {
                frame.push_str("\r\n");
            }
            frame.push_str(&fit(line, cols));
            frame.push_str(RESET);
            frame.push_str("\x1b[K");
        }
        frame.push_str("\x1b[J");
        if frame == self.last_frame {
            return Ok(());
        }
        let mut out = io::stdout();
        out.write_all(frame.as_bytes())?;
        out.flush()?;
        self.last_frame = frame;
        Ok(())
    }

    /// Rings the bell.
    pub fn bell(&mut self) {
        let mut out = io::stdout();
        let _ = out.write_all(b"\x07");
        let _ = out.flush();
    }
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        restore();
    }
}

/// `lines` wrapped at word boundaries to `cols` visible columns (textwrap;
/// escape sequences do not count), so a narrow terminal shows every word
/// instead of cutting sentences off. Continuations keep the line's indent.
pub fn wrap_lines(lines: &[String], cols: usize) -> Vec<String> {
    let mut out = Vec::with_capacity(lines.len());
    for line in lines {
        if line.is_empty() {
            out.push(String::new());
            continue;
        }
        let indent: String = line.chars().take_while(|c| *c == ' ').collect();
        let options = textwrap::Options::new(cols.max(8)).subsequent_indent(&indent);
        out.extend(
            textwrap::wrap(line, options)
                .into_iter()
                .map(|l| l.into_owned()),
        );
    }
    out
}

/// Cuts `line` to `cols` visible characters (escape sequences do not count).
pub fn fit(line: &str, cols: usize) -> String {
    let mut out = String::with_capacity(line.len());
    let mut visible = 0;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '\x1b' {
            out.push(c);
            if chars.peek() == Some(&'[') {
                for d in chars.by_ref() {
                    out.push(d);
                    if d.is_ascii_alphabetic() {
                        break;
                    }
                }
            }
            continue;
        }
        if visible >= cols {
            continue;
        }
        out.push(c);
        visible += 1;
    }
    out
}

/// Visible width of `line` (escape sequences do not count).
#[cfg(test)]
pub fn width(line: &str) -> usize {
    let mut n = 0;
    let mut in_escape = false;
    for c in line.chars() {
        if in_escape {
            if c.is_ascii_alphabetic() {
                in_escape = false;
            }
        } else if c == '\x1b' {
            in_escape = true;
        } else {
            n += 1;
        }
    }
    n
}

/// Splits the bytes read so far into keys; an incomplete escape sequence
/// or UTF-8 character stays in `pending`.
fn parse_keys(pending: &mut Vec<u8>) -> Vec<Key> {
    let mut keys = Vec::new();
    let mut i = 0;
    while i < pending.len() {
        let b = pending[i];
        let (key, used) = match b {
            b'\r' | b'\n' => (Some(Key::Enter), 1),
            0x7f | 0x08 => (Some(Key::Backspace), 1),
            b'\t' => (Some(Key::Tab), 1),
            0x1b => match pending.get(i + 1) {
                Some(b'[') | Some(b'O') => match pending.get(i + 2) {
                    Some(b'A') => (Some(Key::Up), 3),
                    Some(b'B') => (Some(Key::Down), 3),
                    Some(b'C') => (Some(Key::Right), 3),
                    Some(b'D') => (Some(Key::Left), 3),
                    Some(_) => {
                        // Another sequence: skip to its final byte.
                        let end = pending[i + 2..]
                            .iter()
                            .position(|c| (0x40..=0x7e).contains(c))
                            .map_or(pending.len() - i, |p| p + 3);
                        (None, end)
                    }
                    None => break,
                },
                Some(_) => (Some(Key::Esc), 1),
                None => (Some(Key::Esc), 1),
            },
            0x00..=0x1f => (None, 1),
            _ => {
                let len = match b {
                    0xc0..=0xdf => 2,
                    0xe0..=0xef => 3,
                    0xf0..=0xf7 => 4,
                    _ => 1,
                };
                if i + len > pending.len() {
                    break;
                }
                let c = std::str::from_utf8(&pending[i..i + len])
                    .ok()
                    .and_then(|s| s.chars().next());
                (c.map(Key::Char), len)
            }
        };
        if let Some(k) = key {
            keys.push(k);
        }
        i += used;
    }
    pending.drain(..i.min(pending.len()));
    keys
}

/// Big digits for the countdown, five rows each.
const BIG: [[&str; 5]; 10] = [
    ["█████", "█   █", "█   █", "█   █", "█████"],
    ["  █  ", " ██  ", "  █  ", "  █  ", " ███ "],
    ["█████", "    █", "█████", "█    ", "█████"],
    ["█████", "    █", " ████", "    █", "█████"],
    ["█   █", "█   █", "█████", "    █", "    █"],
    ["█████", "█    ", "█████", "    █", "█████"],
    ["█████", "█    ", "█████", "█   █", "█████"],
    ["█████", "    █", "   █ ", "  █  ", "  █  "],
    ["█████", "█   █", "█████", "█   █", "█████"],
    ["█████", "█   █", "█████", "    █", "█████"],
];

/// `n` in big digits, five lines, each indented by `indent`.
pub fn big_number(n: u32, indent: usize) -> Vec<String> {
    let digits: Vec<usize> = n
        .to_string()
        .chars()
        .filter_map(|c| c.to_digit(10).map(|d| d as usize))
        .collect();
    (0..5)
        .map(|row| {
            let mut s = " ".repeat(indent);
            for (k, d) in digits.iter().enumerate() {
                if k > 0 {
                    s.push_str("  ");
                }
                s.push_str(BIG[*d][row]);
            }
            s
        })
        .collect()
}

/// A bar of `width` cells, `fraction` full.
pub fn bar(fraction: f64, width: usize) -> String {
    let full = ((fraction.clamp(0.0, 1.0) * width as f64).round() as usize).min(width);
    format!("{}{}", "█".repeat(full), "░".repeat(width - full))
}

#[cfg(test)]
mod tests {
    #[test]
    fn narrow_terminals_wrap_instead_of_cutting() {
        let lines = vec![
            "Hold the sensor still at the first point, and once it has settled press space."
                .to_owned(),
            String::new(),
            "  \x1b[1mindented\x1b[0m continuation of a line that is long".to_owned(),
        ];
        let w = wrap_lines(&lines, 24);
        assert!(w.len() > lines.len(), "{w:#?}");
        assert!(w.iter().all(|l| width(l) <= 24), "{w:#?}");
        let joined = w.join(" ");
        for word in ["once", "it", "has", "settled", "space.", "long"] {
            assert!(
                joined.split_whitespace().any(|x| x.contains(word)),
                "{word}: {w:#?}"
            );
        }
        assert!(w.iter().any(|l| l.is_empty()), "blank lines stay");
        let cont = w.iter().position(|l| l.contains("indented")).unwrap();
        assert!(w[cont + 1].starts_with("  "), "{w:#?}");
    }

    use super::*;

    #[test]
    fn keys_are_parsed_and_partial_sequences_wait() {
        let mut p = b" q\r\x1b[A\x1b[Dx\x7f".to_vec();
        assert_eq!(
            parse_keys(&mut p),
            [
                Key::Char(' '),
                Key::Char('q'),
                Key::Enter,
                Key::Up,
                Key::Left,
                Key::Char('x'),
                Key::Backspace
            ]
        );
        assert!(p.is_empty());
        let mut p = b"\x1b[".to_vec();
        assert!(parse_keys(&mut p).is_empty());
        assert_eq!(p, b"\x1b[");
        p.push(b'C');
        assert_eq!(parse_keys(&mut p), [Key::Right]);
        let mut p = "é".as_bytes().to_vec();
        assert_eq!(parse_keys(&mut p), [Key::Char('é')]);
    }

    #[test]
    fn fit_counts_only_visible_characters() {
        let s = format!("{GREEN}abcdef{RESET}");
        assert_eq!(width(&s), 6);
        let cut = fit(&s, 3);
        assert_eq!(width(&cut), 3);
        assert!(cut.starts_with(GREEN) && cut.ends_with(RESET));
    }

    #[test]
    fn big_digits_are_five_rows() {
        let rows = big_number(3, 2);
        assert_eq!(rows.len(), 5);
        assert!(rows.iter().all(|r| width(r) == 7));
        assert_eq!(big_number(10, 0)[0].chars().count(), 12);
    }
}
