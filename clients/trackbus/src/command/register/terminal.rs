//! The terminal for the wizard, through crossterm: raw mode (no echo, no
//! line buffering, keys read as they are pressed), key decoding, the window
//! size, the alternate screen, drawing, the bell. The terminal is restored
//! when the [`RawTerminal`] is dropped, and by a panic hook if the program
//! panics.
//!
//! crossterm's raw mode is the full one (`cfmakeraw`): output processing is
//! off, so every line break drawn is `\r\n`, and Ctrl-C no longer raises
//! SIGINT but arrives as a key, [`Key::Interrupt`], which the screens treat
//! as the signal was treated before: quit at once, nothing saved.

use std::io::{self, Write};
use std::sync::Once;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use crossterm::{cursor, queue, terminal};

/// Raw mode and the alternate screen are on.
static ACTIVE: AtomicBool = AtomicBool::new(false);
static HOOK: Once = Once::new();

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
    /// Ctrl-C (in raw mode a key, not SIGINT): quit now.
    Interrupt,
}

/// The wizard's key for a crossterm key event (releases and keys the
/// wizard has no use for are `None`).
fn key_of(k: KeyEvent) -> Option<Key> {
    if k.kind == KeyEventKind::Release {
        return None;
    }
    let ctrl = k.modifiers.contains(KeyModifiers::CONTROL);
    Some(match k.code {
        KeyCode::Char('c' | 'C') if ctrl => Key::Interrupt,
        // Ctrl-J is a line feed, Ctrl-H the old backspace.
        KeyCode::Char('j') if ctrl => Key::Enter,
        KeyCode::Char('h') if ctrl => Key::Backspace,
        KeyCode::Char(_) if ctrl || k.modifiers.contains(KeyModifiers::ALT) => return None,
        KeyCode::Char(c) => Key::Char(c),
        KeyCode::Enter => Key::Enter,
        KeyCode::Backspace | KeyCode::Delete => Key::Backspace,
        KeyCode::Esc => Key::Esc,
        KeyCode::Tab => Key::Tab,
        KeyCode::Up => Key::Up,
        KeyCode::Down => Key::Down,
        KeyCode::Left => Key::Left,
        KeyCode::Right => Key::Right,
        _ => return None,
    })
}

/// Leaves the alternate screen and raw mode (once).
fn restore() {
    if ACTIVE.swap(false, Ordering::SeqCst) {
        let mut out = io::stdout();
        let _ = crossterm::execute!(
            out,
            crossterm::style::ResetColor,
            cursor::Show,
            terminal::LeaveAlternateScreen
        );
        let _ = out.write_all(RESET.as_bytes());
        let _ = out.flush();
        let _ = terminal::disable_raw_mode();
    }
}

/// Raw mode on the terminal, alternate screen on stdout, until dropped.
#[derive(Debug)]
pub struct RawTerminal {
    last_frame: Vec<u8>,
}

impl RawTerminal {
    /// Switches the terminal to raw mode and the alternate screen.
    ///
    /// When the terminal hangs up, crossterm 0.29's event reader retries the
    /// read that returns nothing in a loop that never returns; SIGHUP sets
    /// `shutdown`, so a watchdog ends the process (exit 1, as the read error
    /// did before) if the screen is still up 2 s after a stop was asked for.
    pub fn enter(shutdown: &trackbus_support::Shutdown) -> io::Result<Self> {
        let t = Self::enter_screen()?;
        let shutdown = shutdown.clone();
        let _ = std::thread::Builder::new()
            .name("terminal-watchdog".into())
            .spawn(move || {
                while ACTIVE.load(Ordering::SeqCst) {
                    if shutdown.requested() {
                        let deadline = std::time::Instant::now() + Duration::from_secs(2);
                        while ACTIVE.load(Ordering::SeqCst) {
                            if std::time::Instant::now() > deadline {
                                restore();
                                std::process::exit(1);
                            }
                            std::thread::sleep(Duration::from_millis(50));
                        }
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            });
        Ok(t)
    }

    fn enter_screen() -> io::Result<Self> {
        HOOK.call_once(|| {
            let previous = std::panic::take_hook();
            std::panic::set_hook(Box::new(move |info| {
                restore();
                previous(info);
            }));
        });
        terminal::enable_raw_mode()?;
        ACTIVE.store(true, Ordering::SeqCst);
        let mut out = io::stdout();
        let entered = crossterm::execute!(
            out,
            terminal::EnterAlternateScreen,
            cursor::Hide,
            cursor::MoveTo(0, 0),
            terminal::Clear(terminal::ClearType::All)
        );
        if let Err(e) = entered {
            restore();
            return Err(e);
        }
        Ok(Self {
            last_frame: Vec::new(),
        })
    }

    /// Keys pressed, waiting up to `timeout` for the first.
    pub fn keys(&mut self, timeout: Duration) -> io::Result<Vec<Key>> {
        let mut keys = Vec::new();
        let mut wait = timeout;
        while event::poll(wait)? {
            match event::read()? {
                Event::Key(k) => keys.extend(key_of(k)),
                // Everything is drawn again at the new size.
                Event::Resize(..) => self.last_frame.clear(),
                _ => {}
            }
            wait = Duration::ZERO;
        }
        Ok(keys)
    }

    /// The terminal size (columns, rows); 80×24 when unknown.
    pub fn size() -> (usize, usize) {
        match terminal::size() {
            Ok((c, r)) if c > 0 && r > 0 => (usize::from(c), usize::from(r)),
            _ => (80, 24),
        }
    }

    /// Draws `lines` from the top, if they differ from the last frame.
    pub fn draw(&mut self, lines: &[String]) -> io::Result<()> {
        let (cols, rows) = Self::size();
        let frame = frame(lines, cols, rows)?;
        if frame == self.last_frame {
            return Ok(());
        }
        let mut out = io::stdout();
        out.write_all(&frame)?;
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

/// The bytes that draw `lines` wrapped to `cols` from the top left, each
/// line cleared to its end, at most `rows` lines, the rest of the screen
/// cleared. Lines are broken with `\r\n` (raw mode has no output processing).
fn frame(lines: &[String], cols: usize, rows: usize) -> io::Result<Vec<u8>> {
    let mut frame = Vec::new();
    queue!(frame, cursor::MoveTo(0, 0))?;
    for (i, line) in wrap_lines(lines, cols).iter().take(rows).enumerate() {
        if i > 0 {
            frame.extend_from_slice(b"\r\n");
        }
        frame.extend_from_slice(fit(line, cols).as_bytes());
        frame.extend_from_slice(RESET.as_bytes());
        queue!(frame, terminal::Clear(terminal::ClearType::UntilNewLine))?;
    }
    queue!(frame, terminal::Clear(terminal::ClearType::FromCursorDown))?;
    Ok(frame)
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
    fn keys_are_decoded_and_ctrl_c_interrupts() {
        let k = |code, modifiers| key_of(KeyEvent::new(code, modifiers));
        let none = KeyModifiers::NONE;
        assert_eq!(k(KeyCode::Char(' '), none), Some(Key::Char(' ')));
        assert_eq!(k(KeyCode::Char('é'), none), Some(Key::Char('é')));
        assert_eq!(
            k(KeyCode::Char('Q'), KeyModifiers::SHIFT),
            Some(Key::Char('Q'))
        );
        assert_eq!(k(KeyCode::Enter, none), Some(Key::Enter));
        assert_eq!(k(KeyCode::Backspace, none), Some(Key::Backspace));
        assert_eq!(k(KeyCode::Esc, none), Some(Key::Esc));
        assert_eq!(k(KeyCode::Up, none), Some(Key::Up));
        assert_eq!(k(KeyCode::Left, none), Some(Key::Left));
        let ctrl = KeyModifiers::CONTROL;
        assert_eq!(k(KeyCode::Char('c'), ctrl), Some(Key::Interrupt));
        assert_eq!(k(KeyCode::Char('j'), ctrl), Some(Key::Enter));
        assert_eq!(k(KeyCode::Char('h'), ctrl), Some(Key::Backspace));
        // Ctrl-Q is not q (quit), and a key release is no press.
        assert_eq!(k(KeyCode::Char('q'), ctrl), None);
        let mut release = KeyEvent::new(KeyCode::Char(' '), none);
        release.kind = KeyEventKind::Release;
        assert_eq!(key_of(release), None);
    }

    #[test]
    fn frames_break_lines_with_carriage_returns() {
        let lines = vec!["one".to_owned(), "two words here".to_owned()];
        let f = String::from_utf8(frame(&lines, 8, 24).unwrap()).unwrap();
        // No output processing in raw mode: a bare "\n" would not return
        // to the first column.
        assert!(!f.replace("\r\n", "").contains('\n'), "{f:?}");
        // "two words here" wraps to three lines at 8 columns.
        assert_eq!(f.matches("\r\n").count(), 3, "wrapped: {f:?}");
        assert!(f.starts_with("\x1b[1;1H"), "{f:?}");
        let f = String::from_utf8(frame(&lines, 80, 1).unwrap()).unwrap();
        assert!(!f.contains("two"), "cut to the rows: {f:?}");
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
