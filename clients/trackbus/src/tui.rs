//! The live screen of `trackbus up` on a terminal: a ratatui TUI of the
//! devices, the targets, a latency sparkline per target and the last
//! problems. [`draw`] draws into any ratatui frame, so a test draws it
//! into a `TestBackend` and reads the buffer; [`Screen`] owns the real
//! terminal and gives it back (raw mode off, main screen, cursor shown) when
//! dropped and on panic.

use std::collections::BTreeMap;
use std::time::Duration;

use ratatui::Frame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Sparkline, Table, Wrap};
use trackbus_schema::BusStatus;

use crate::monitor::TargetWindow;
use crate::screen::{ProcRow, devices_table, status_notes, targets_table};
use crate::stats::fmt_nanos;

/// Everything one frame of the `up` screen shows.
#[derive(Debug)]
pub struct UpView<'a> {
    /// Lab name.
    pub lab: &'a str,
    /// Bus name.
    pub bus: &'a str,
    /// Time since `up` started.
    pub uptime: Duration,
    /// Newest status snapshot of the fusion service.
    pub status: Option<&'a BusStatus>,
    /// The supervised processes.
    pub procs: &'a [ProcRow],
    /// Latency per target (with the sparkline history).
    pub windows: Option<&'a BTreeMap<String, TargetWindow>>,
    /// The launcher's last events (restarts, lab file changes).
    pub events: &'a [String],
    /// Where the logs are.
    pub log_dir: &'a str,
}

/// Colour of a state word.
fn state_style(state: &str) -> Style {
    match state {
        "ok" | "streaming" | "running" => Style::default().fg(Color::Green),
        "disabled" => Style::default().fg(Color::DarkGray),
        "starting" => Style::default().fg(Color::Yellow),
        s if s.starts_with("stale") => Style::default().fg(Color::Yellow),
        _ => Style::default().fg(Color::Red),
    }
}

/// A text table of [`crate::screen`] as a ratatui table: same columns (the
/// ones that are dashes only left out), the STATE column coloured.
fn table_widget<'a>(t: &crate::screen::Table, title: &'a str) -> (Table<'a>, u16) {
    let v = t.visible();
    let state_col = v.columns.iter().position(|c| c.0 == "STATE");
    let unregistered_col = v.columns.iter().position(|c| c.0 == "SYSTEM");
    let align = |text: String, right: bool, width: usize| {
        if right {
            format!("{text:>width$}")
        } else {
            text
        }
    };
    let header = Row::new(
        v.columns
            .iter()
            .map(|(h, right, w)| Cell::from(align((*h).to_owned(), *right, *w))),
    )
    .style(Style::default().add_modifier(Modifier::BOLD));
    let rows: Vec<Row> = v
        .rows
        .iter()
        .map(|r| {
            Row::new(r.iter().enumerate().map(|(c, cell)| {
                let (_, right, w) = v.columns[c];
                let mut style = Style::default();
                if Some(c) == state_col {
                    style = state_style(cell);
                }
                if Some(c) == unregistered_col && cell.contains("UNREGISTERED") {
                    style = Style::default().fg(Color::Yellow);
                }
                Cell::from(align(cell.clone(), right, w)).style(style)
            }))
        })
        .collect();
    let height = rows.len() as u16 + 3;
    let widths: Vec<Constraint> = v
        .columns
        .iter()
        .map(|c| Constraint::Length(c.2 as u16))
        .collect();
    (
        Table::new(rows, widths)
            .header(header)
            .column_spacing(2)
            .block(Block::default().borders(Borders::TOP).title(title)),
        height,
    )
}

/// The lines of the problems pane: each process's last warning, what the
/// fusion service refused or could not place, the launcher's events.
fn problem_lines(v: &UpView) -> Vec<Line<'static>> {
    let mut out = Vec::new();
    for p in v.procs {
        let noteworthy = p.pid.is_none() || p.restarts > 0;
        let how = if noteworthy {
            format!("{}, {} restarts", p.state, p.restarts)
        } else {
            String::new()
        };
        if let Some(problem) = &p.problem {
            out.push(Line::from(vec![
                Span::styled(
                    format!("{} {how} ", p.key),
                    Style::default().add_modifier(Modifier::BOLD),
                ),
                Span::styled(format!("last: {problem}"), Style::default().fg(Color::Red)),
            ]));
        } else if noteworthy {
            out.push(Line::from(format!("{} {how}", p.key)));
        }
    }
    if let Some(s) = v.status {
        for n in status_notes(s) {
            out.push(Line::styled(
                format!("! {n}"),
                Style::default().fg(Color::Yellow),
            ));
        }
    }
    for e in v.events {
        out.push(Line::from(format!("event: {e}")));
    }
    out
}

/// Draws one frame of the `up` screen.
pub fn draw(frame: &mut Frame, v: &UpView) {
    let area = frame.area();
    let title = Line::from(vec![
        Span::styled("trackbus up", Style::default().add_modifier(Modifier::BOLD)),
        Span::raw(format!(
            " — lab {} on bus {}   up {}s   (q or Ctrl-C stops everything)",
            v.lab,
            v.bus,
            v.uptime.as_secs()
        )),
    ]);
    let Some(s) = v.status else {
        let [head, body, foot] = Layout::vertical([
            Constraint::Length(2),
            Constraint::Min(1),
            Constraint::Length(1),
        ])
        .areas(area);
        frame.render_widget(Paragraph::new(title), head);
        let mut lines = vec![Line::from("no status from the fusion service yet")];
        lines.extend(problem_lines(v));
        frame.render_widget(Paragraph::new(lines).wrap(Wrap { trim: false }), body);
        frame.render_widget(Paragraph::new(format!("logs: {}", v.log_dir)), foot);
        return;
    };
    let (devices, dev_h) = table_widget(&devices_table(s, v.procs), " devices ");
    let (targets, tgt_h) = table_widget(&targets_table(s, v.windows), " targets ");
    let names: Vec<String> = s.targets().iter().map(|t| t.target.to_string()).collect();
    let spark_h = names.len() as u16 + 1;
    let [head, dev, tgt, spark, problems, foot] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(dev_h),
        Constraint::Length(tgt_h),
        Constraint::Length(spark_h),
        Constraint::Min(3),
        Constraint::Length(1),
    ])
    .areas(area);
    frame.render_widget(Paragraph::new(title), head);
    frame.render_widget(devices, dev);
    frame.render_widget(targets, tgt);
    draw_sparklines(frame, spark, &names, v.windows);
    frame.render_widget(
        Paragraph::new(problem_lines(v))
            .wrap(Wrap { trim: false })
            .block(
                Block::default()
                    .borders(Borders::TOP)
                    .title(" last problems "),
            ),
        problems,
    );
    frame.render_widget(Paragraph::new(format!("logs: {}", v.log_dir)), foot);
}

/// One line per target: its name, the newest slice's p50 and the
/// sparkline of the slices' p50 (newest right), scaled to the largest shown.
fn draw_sparklines(
    frame: &mut Frame,
    area: Rect,
    names: &[String],
    windows: Option<&BTreeMap<String, TargetWindow>>,
) {
    let [title, rest] = Layout::vertical([Constraint::Length(1), Constraint::Min(0)]).areas(area);
    frame.render_widget(
        Block::default()
            .borders(Borders::TOP)
            .title(" latency p50 per 0.5 s, sample → screen (newest right) "),
        title,
    );
    let label_w = names.iter().map(|n| n.chars().count()).max().unwrap_or(0) + 12;
    for (i, name) in names.iter().enumerate() {
        let y = rest.y + i as u16;
        if y >= rest.y + rest.height {
            break;
        }
        let line = Rect::new(rest.x, y, rest.width, 1);
        let [label, bars] =
            Layout::horizontal([Constraint::Length(label_w as u16), Constraint::Min(0)])
                .areas(line);
        let history: Vec<u64> = windows
            .and_then(|w| w.get(name))
            .map(|w| w.history.iter().copied().collect())
            .unwrap_or_default();
        let newest = history
            .last()
            .map(|&p| fmt_nanos(p))
            .unwrap_or_else(|| "-".into());
        frame.render_widget(Paragraph::new(format!("{name} {newest:>9}")), label);
        // The newest slices that fit, newest at the right edge.
        let fit = bars.width as usize;
        let shown = &history[history.len().saturating_sub(fit)..];
        frame.render_widget(
            Sparkline::default()
                .data(shown)
                .style(Style::default().fg(Color::Cyan)),
            bars,
        );
    }
}

/// The real terminal: raw mode, the alternate screen, a panic hook that
/// gives the terminal back before the panic message is printed.
#[derive(Debug)]
pub struct Screen {
    terminal: ratatui::DefaultTerminal,
}

impl Screen {
    /// Takes over the terminal.
    pub fn enter() -> std::io::Result<Self> {
        Ok(Self {
            terminal: ratatui::try_init()?,
        })
    }

    /// Draws a frame.
    pub fn draw(&mut self, v: &UpView) -> std::io::Result<()> {
        self.terminal.draw(|f| draw(f, v)).map(|_| ())
    }

    /// Whether the user asked to stop (q, Esc or Ctrl-C: in raw mode Ctrl-C
    /// is a key, not SIGINT). Reads the keys that are waiting, never blocks.
    pub fn quit_requested(&mut self) -> bool {
        use crossterm::event::{Event, KeyCode, KeyEventKind, KeyModifiers, poll, read};
        let mut quit = false;
        while poll(Duration::ZERO).unwrap_or(false) {
            match read() {
                Ok(Event::Key(k)) if k.kind == KeyEventKind::Press => {
                    let ctrl_c =
                        k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL);
                    if ctrl_c || matches!(k.code, KeyCode::Char('q') | KeyCode::Esc) {
                        quit = true;
                    }
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
        quit
    }
}

impl Drop for Screen {
    fn drop(&mut self) {
        ratatui::restore();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;
    use trackbus_schema::{
        DeviceState, DeviceStatus, Name, PoseState, TARGET_UNREGISTERED, TargetStatus, now_nanos,
    };

    /// A lab of a streaming Fastrak, a disabled spare and an optical
    /// system: one target ok, one stale and unregistered, one lost.
    fn snapshot() -> BusStatus {
        let mut s = BusStatus::empty();
        s.t_nanos = now_nanos();
        s.device_count = 2;
        s.devices[0] = DeviceStatus {
            device: Name::new("fastrak").unwrap(),
            state: DeviceState::Streaming as u32,
            rate_hz: 240.0,
            expected_rate_hz: 120.0,
            sensors: 0b11,
            configured: 1,
            ..DeviceStatus::default()
        };
        s.devices[1] = DeviceStatus {
            device: Name::new("spare").unwrap(),
            state: DeviceState::Disabled as u32,
            expected_rate_hz: 10.0,
            configured: 1,
            ..DeviceStatus::default()
        };
        s.target_count = 3;
        for (i, (name, state, sys, flags)) in [
            ("head", PoseState::Ok, "optical", 0),
            ("hand", PoseState::Stale, "magnetic", TARGET_UNREGISTERED),
            ("wand", PoseState::Lost, "optical", 0),
        ]
        .into_iter()
        .enumerate()
        {
            s.targets[i] = TargetStatus {
                target: Name::new(name).unwrap(),
                state: state as u32,
                system: Name::new(sys).unwrap(),
                flags,
                ..TargetStatus::default()
            };
        }
        s
    }

    fn render(v: &UpView, w: u16, h: u16) -> Vec<String> {
        let mut t = Terminal::new(TestBackend::new(w, h)).unwrap();
        t.draw(|f| draw(f, v)).unwrap();
        let buf = t.backend().buffer().clone();
        (0..h)
            .map(|y| (0..w).map(|x| buf[(x, y)].symbol().to_owned()).collect())
            .collect()
    }

    fn line<'a>(screen: &'a [String], first: &str) -> &'a str {
        screen
            .iter()
            .find(|l| l.split_whitespace().next() == Some(first))
            .unwrap_or_else(|| panic!("no line {first} in\n{}", screen.join("\n")))
    }

    #[test]
    fn the_up_screen_shows_devices_targets_sparklines_and_problems() {
        let s = snapshot();
        let procs = [ProcRow {
            key: "fastrak".into(),
            kind: "fastrak".into(),
            state: "running".into(),
            pid: Some(42),
            restarts: 1,
            problem: Some("WARN serial port /dev/ttyUSB0 timed out".into()),
        }];
        let mut windows = BTreeMap::new();
        let mut head = TargetWindow::default();
        // A history that rises: 1 ms … 8 ms, so the bars differ.
        head.history = (1..=8).map(|i| i * 1_000_000).collect();
        head.poses = 8;
        windows.insert("head".to_owned(), head);
        let events = ["restarted fastrak".to_owned()];
        let v = UpView {
            lab: "demo",
            bus: "tb-test",
            uptime: Duration::from_secs(12),
            status: Some(&s),
            procs: &procs,
            windows: Some(&windows),
            events: &events,
            log_dir: "/tmp/logs",
        };
        let screen = render(&v, 140, 40);
        let all = screen.join("\n");
        assert!(screen[0].contains("lab demo on bus tb-test") && screen[0].contains("up 12s"));
        // Device rows: the driver kind, the per-sensor rate, disabled.
        let fastrak = line(&screen, "fastrak");
        assert!(
            fastrak.contains("streaming") && fastrak.contains("120/120 ×2"),
            "{all}"
        );
        assert!(line(&screen, "spare").contains("disabled"), "{all}");
        // Target rows: their states, the unregistered system.
        assert!(line(&screen, "head").contains("ok"), "{all}");
        let hand = line(&screen, "hand");
        assert!(
            hand.contains("stale") && hand.contains("magnetic UNREGISTERED"),
            "{all}"
        );
        assert!(line(&screen, "wand").contains("lost"), "{all}");
        // The sparkline: head's line ends in bars that rise, the newest
        // (8 ms) a full block; a target with no history has none.
        let spark = screen
            .iter()
            .find(|l| l.starts_with("head ") && l.contains("8.00 ms"))
            .unwrap_or_else(|| panic!("no sparkline line for head in\n{all}"));
        let bars: String = spark.chars().filter(|c| ('▁'..='█').contains(c)).collect();
        assert_eq!(bars.chars().count(), 8, "{spark}");
        assert_eq!(bars.chars().last(), Some('█'), "{spark}");
        assert!(bars.chars().next() < bars.chars().last(), "{spark}");
        let wand_spark = screen
            .iter()
            .filter(|l| l.starts_with("wand "))
            .find(|l| !l.contains("lost"))
            .unwrap_or_else(|| panic!("no sparkline line for wand in\n{all}"));
        assert!(
            !wand_spark.chars().any(|c| ('▁'..='█').contains(&c)),
            "{wand_spark}"
        );
        // The last problems: the driver's warning, the unregistered note, the event.
        assert!(
            all.contains("last: WARN serial port /dev/ttyUSB0 timed out"),
            "{all}"
        );
        assert!(all.contains("! system magnetic is UNREGISTERED"), "{all}");
        assert!(all.contains("event: restarted fastrak"), "{all}");
        assert!(screen[39].starts_with("logs: /tmp/logs"), "{all}");
    }

    #[test]
    fn without_a_status_the_screen_says_so_and_still_shows_problems() {
        let procs = [ProcRow {
            key: "fusion".into(),
            kind: "fusion".into(),
            state: "restarting in 400 ms".into(),
            pid: None,
            restarts: 2,
            problem: Some(format!(
                "WARN cannot connect: {} END",
                "the tracker name is wrong ".repeat(10)
            )),
        }];
        let v = UpView {
            lab: "demo",
            bus: "b",
            uptime: Duration::ZERO,
            status: None,
            procs: &procs,
            windows: None,
            events: &[],
            log_dir: "/l",
        };
        let all = render(&v, 60, 12).join("\n");
        assert!(
            all.contains("no status from the fusion service yet"),
            "{all}"
        );
        // A long warning is wrapped at the screen's width, not cut.
        assert!(
            all.contains("fusion restarting in 400 ms, 2 restarts"),
            "{all}"
        );
        assert!(all.contains("last: WARN cannot"), "{all}");
        assert!(all.contains("END"), "{all}");
    }
}
