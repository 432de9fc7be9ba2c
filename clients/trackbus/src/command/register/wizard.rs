//! The interactive wizard: plain-words steps, a live readout of the
//! tracker's alignment to the display, one key for everything (space) or
//! hands-free captures, a visual countdown with bell ticks, no time limit;
//! every step can be redone; nothing is saved before the review says so.

use std::time::Duration;

use anyhow::Context;
use nalgebra::Isometry3;
use trackbus_client::Bus;
use trackbus_registration::file::{DEFAULT_INTEROCULAR_M, backup_path};
use trackbus_registration::solve::Capture;
use trackbus_support::Shutdown;

use super::RegisterArgs;
use super::batch::{MATCH_M, join};
use super::capture::{Capturer, Event, Phase, RawTap, Source, now_s};
use super::readout::{self, alignment, describe_capture, describe_move, describe_turn, fmt_cm};
use super::session::{self, FusionOutcome, FusionWatch, MultiResult, Pending, Saved};
use super::setup::{Setup, Subject};
use super::terminal::{self, BOLD, DIM, GREEN, Key, RED, RESET, RawTerminal, YELLOW};
use super::verify::{Check, verify_lines};

/// The wizard's steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StepId {
    Basic,
    Glasses,
    Interocular,
    MultiPoint,
}

const STEPS: [StepId; 4] = [
    StepId::Basic,
    StepId::Glasses,
    StepId::Interocular,
    StepId::MultiPoint,
];

impl StepId {
    fn index(self) -> usize {
        STEPS.iter().position(|s| *s == self).unwrap_or(0)
    }

    fn title(self) -> &'static str {
        match self {
            Self::Basic => "basic registration",
            Self::Glasses => "glasses registration",
            Self::Interocular => "interocular distance",
            Self::MultiPoint => "multi-point (optional)",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum View {
    Welcome,
    Step(StepId),
    Review,
    Saved,
    Verify,
}

/// The multi-point step's progress.
#[derive(Debug, Clone, Default)]
struct Multi {
    active: bool,
    got: Vec<Option<Capture>>,
    fit: Option<MultiResult>,
}

struct Wizard {
    setup: Setup,
    bus: Bus,
    tap: Option<RawTap>,
    view: View,
    pending: Pending,
    capturer: Capturer,
    basic: Option<Subject>,
    /// The step's capture is being redone (its old result is not shown).
    redo: bool,
    iod_edit: Option<String>,
    multi: Multi,
    message: Option<(String, &'static str)>,
    saved: Option<Saved>,
    fusion: Option<FusionWatch>,
    fusion_outcome: Option<FusionOutcome>,
    fusion_deadline_s: f64,
    check: Option<Check>,
    confirm_quit: bool,
    quit: bool,
    beep: bool,
}

/// Runs the wizard on the terminal.
pub fn run(setup: Setup, args: &RegisterArgs) -> anyhow::Result<()> {
    let shutdown = Shutdown::install().context("cannot install the signal handler")?;
    let bus = join(&setup)?;
    let mut w = Wizard::new(setup, bus);
    let result = {
        let mut term =
            RawTerminal::enter(&shutdown).context("cannot put the terminal in raw mode")?;
        w.run(&mut term, &shutdown, args)
    };
    result?;
    match &w.saved {
        Some(s) => {
            println!(
                "saved {} at {}{}",
                s.path.display(),
                s.at,
                s.backup
                    .as_ref()
                    .map(|b| format!("; the previous file is kept as {}", b.display()))
                    .unwrap_or_default()
            );
            if let Some(o) = &w.fusion_outcome {
                println!("{}", o.describe(&w.setup));
            }
        }
        None if w.pending.any() => println!("not saved: {} is unchanged", w.setup.path.display()),
        None => println!("nothing done; {} is unchanged", w.setup.path.display()),
    }
    Ok(())
}

impl Wizard {
    fn new(setup: Setup, bus: Bus) -> Self {
        let capturer = Capturer::new(setup.timing, setup.limits);
        let got = vec![None; setup.points.len()];
        Self {
            basic: setup.basic.clone(),
            beep: setup.beep,
            setup,
            bus,
            tap: None,
            view: View::Welcome,
            pending: Pending::default(),
            capturer,
            redo: false,
            iod_edit: None,
            multi: Multi {
                got,
                ..Multi::default()
            },
            message: None,
            saved: None,
            fusion: None,
            fusion_outcome: None,
            fusion_deadline_s: 0.0,
            check: None,
            confirm_quit: false,
            quit: false,
        }
    }

    fn run(
        &mut self,
        term: &mut RawTerminal,
        shutdown: &Shutdown,
        args: &RegisterArgs,
    ) -> anyhow::Result<()> {
        while !self.quit && !shutdown.requested() {
            let keys = term.keys(Duration::from_millis(40))?;
            for k in keys {
                self.key(k, args);
                if self.quit {
                    return Ok(());
                }
            }
            self.tick(term)?;
            let lines = self.lines();
            term.draw(&lines)?;
        }
        Ok(())
    }

    // ---- what is held in each step -------------------------------------

    fn step_source(&self, step: StepId) -> Option<Source> {
        match step {
            StepId::Basic | StepId::MultiPoint => self.basic.as_ref().map(|s| s.source),
            StepId::Glasses => self.setup.glasses.as_ref().map(|g| g.subject.source),
            StepId::Interocular => None,
        }
    }

    fn has_result(&self, step: StepId) -> bool {
        match step {
            StepId::Basic => self.pending.basic.is_some(),
            StepId::Glasses => self.pending.glasses.is_some(),
            StepId::Interocular => self.pending.interocular_m.is_some(),
            StepId::MultiPoint => self.pending.multi.is_some(),
        }
    }

    fn glasses_m(&self) -> Option<Isometry3<f64>> {
        let g = self.setup.glasses.as_ref()?;
        self.pending.m_in_force(&self.setup, &g.subject.system)
    }

    fn basic_m(&self) -> Option<Isometry3<f64>> {
        let b = self.basic.as_ref()?;
        self.pending.m_in_force(&self.setup, &b.system)
    }

    fn interocular_m(&self) -> (f64, &'static str) {
        if let Some(d) = self.pending.interocular_m {
            return (d, "set now");
        }
        if let Some(d) = self.setup.interocular_m {
            return (d, "from --interocular");
        }
        match &self.setup.current {
            Some(r) => (r.interocular_m, "from the current file"),
            None => (DEFAULT_INTEROCULAR_M, "default: the adult mean"),
        }
    }

    // ---- moving between views ------------------------------------------

    fn go(&mut self, view: View) {
        self.view = view;
        self.redo = false;
        self.iod_edit = None;
        self.confirm_quit = false;
        self.message = None;
        self.capturer.reset();
        if let View::Step(step) = view
            && let (Some(src), Some(tap)) = (self.step_source(step), self.tap.as_mut())
        {
            tap.select(src);
        }
        if view == View::Verify
            && let Some(check) = &self.check
            && let Some(tap) = self.tap.as_mut()
        {
            tap.select(check.subject.source);
        }
    }

    fn next(&mut self, from: StepId) {
        match STEPS.get(from.index() + 1) {
            Some(s) => self.go(View::Step(*s)),
            None => self.go(View::Review),
        }
    }

    fn say(&mut self, text: impl Into<String>, colour: &'static str) {
        self.message = Some((text.into(), colour));
    }

    // ---- keys ------------------------------------------------------------

    fn key(&mut self, k: Key, args: &RegisterArgs) {
        // Ctrl-C quits at once, without asking, nothing saved (as SIGINT
        // did before raw mode made it a key).
        if k == Key::Interrupt {
            self.quit = true;
            return;
        }
        if self.confirm_quit {
            self.confirm_quit = false;
            if matches!(k, Key::Char('y') | Key::Char('Y') | Key::Char(' ')) {
                self.quit = true;
            } else {
                self.say("not quitting", DIM);
            }
            return;
        }
        // Typing an interocular distance takes the digit keys.
        if self.view == View::Step(StepId::Interocular) && self.iod_key(k) {
            return;
        }
        match k {
            Key::Char('q') | Key::Esc => {
                if self.pending.any() && self.saved.is_none() {
                    self.confirm_quit = true;
                } else {
                    self.quit = true;
                }
            }
            Key::Char(' ') | Key::Enter => self.space(),
            Key::Char(c @ '1'..='4') => {
                let i = c as usize - '1' as usize;
                self.go(View::Step(STEPS[i]));
            }
            Key::Char('b') | Key::Left => match self.view {
                View::Step(s) if s.index() > 0 => self.go(View::Step(STEPS[s.index() - 1])),
                View::Review => self.go(View::Step(StepId::MultiPoint)),
                View::Step(_) => self.go(View::Welcome),
                View::Verify => self.go(if self.saved.is_some() {
                    View::Saved
                } else {
                    View::Welcome
                }),
                _ => {}
            },
            Key::Char('n') | Key::Right => match self.view {
                View::Welcome => self.go(View::Step(StepId::Basic)),
                View::Step(s) => self.next(s),
                _ => {}
            },
            Key::Char('r') => {
                if let View::Step(s) = self.view {
                    self.redo_step(s);
                }
            }
            Key::Char('m') if self.view == View::Step(StepId::MultiPoint) && !self.multi.active => {
                self.start_multi();
            }
            Key::Char('d') if self.view == View::Step(StepId::MultiPoint) => {
                self.pending.multi = None;
                self.multi = Multi {
                    got: vec![None; self.setup.points.len()],
                    ..Multi::default()
                };
                self.say(
                    "multi-point result discarded; the basic registration stays",
                    DIM,
                );
            }
            Key::Tab if matches!(self.view, View::Step(StepId::Basic)) => self.cycle_basic(),
            Key::Char('v') if matches!(self.view, View::Saved | View::Review | View::Welcome) => {
                self.start_verify(args);
            }
            _ => {}
        }
    }

    fn iod_key(&mut self, k: Key) -> bool {
        match (k, &mut self.iod_edit) {
            (Key::Char(c), edit) if c.is_ascii_digit() || c == '.' => {
                edit.get_or_insert_with(String::new).push(c);
                true
            }
            (Key::Backspace, Some(e)) => {
                e.pop();
                true
            }
            (Key::Enter, Some(e)) | (Key::Char(' '), Some(e)) => {
                let text = e.clone();
                self.iod_edit = None;
                match text.parse::<f64>() {
                    Ok(mm) if mm > 0.0 && mm < 200.0 => {
                        self.pending.interocular_m = Some(mm / 1e3);
                        self.say(format!("interocular distance set to {mm:.1} mm"), GREEN);
                    }
                    _ => self.say(
                        format!("{text:?} is not a distance in millimetres (e.g. 63 or 64.5)"),
                        RED,
                    ),
                }
                true
            }
            (Key::Esc, Some(_)) => {
                self.iod_edit = None;
                true
            }
            (Key::Char('+'), None) | (Key::Char('-'), None) => {
                let (d, _) = self.interocular_m();
                let step = if k == Key::Char('+') { 0.0005 } else { -0.0005 };
                let v = (d + step).clamp(0.04, 0.09);
                self.pending.interocular_m = Some(v);
                true
            }
            _ => false,
        }
    }

    fn space(&mut self) {
        match self.view {
            View::Welcome => self.go(View::Step(StepId::Basic)),
            View::Step(StepId::Interocular) => self.next(StepId::Interocular),
            View::Step(StepId::MultiPoint) => {
                if let Some(fit) = self.multi.fit.clone() {
                    self.pending.multi = Some(fit);
                    self.multi.fit = None;
                    self.multi.active = false;
                    self.go(View::Review);
                } else if self.multi.active {
                    self.arm();
                } else {
                    self.go(View::Review);
                }
            }
            View::Step(step @ (StepId::Basic | StepId::Glasses)) => {
                if self.has_result(step) && !self.redo {
                    self.next(step);
                    return;
                }
                if step == StepId::Glasses {
                    if self.setup.glasses.is_none() {
                        self.next(step);
                        return;
                    }
                    if self.glasses_m().is_none() {
                        self.go(View::Step(StepId::Basic));
                        return;
                    }
                }
                self.arm();
            }
            View::Review => {
                if self.pending.any() {
                    self.save();
                }
            }
            View::Saved => self.quit = true,
            View::Verify => {}
        }
    }

    fn arm(&mut self) {
        if self.tap.is_none() {
            return;
        }
        if !self.capturer.armed() {
            self.capturer.arm();
            self.say(
                format!(
                    "armed: the capture starts when the sensor has been still for {:.1} s",
                    self.setup.timing.still_for.as_secs_f64()
                ),
                DIM,
            );
        }
    }

    fn redo_step(&mut self, s: StepId) {
        match s {
            StepId::Basic | StepId::Glasses => {
                self.redo = true;
                let last = match s {
                    StepId::Basic => self.pending.basic.as_ref().map(|b| b.capture.pose),
                    _ => self.pending.glasses.as_ref().map(|g| g.capture.pose),
                };
                match last {
                    Some(p) => self.capturer.reset_from(p),
                    None => self.capturer.reset(),
                }
                self.say("capture again: pose it, then space (or hands-free)", DIM);
            }
            StepId::Interocular => {
                self.pending.interocular_m = None;
                self.iod_edit = None;
            }
            StepId::MultiPoint => self.start_multi(),
        }
    }

    fn start_multi(&mut self) {
        if self.basic_m().is_none() {
            self.say(
                "the multi-point mode needs a registration of the system first (step 1): it tells which point each capture is at",
                YELLOW,
            );
            return;
        }
        self.multi = Multi {
            active: true,
            got: vec![None; self.setup.points.len()],
            fit: None,
        };
        self.capturer.reset();
        if let (Some(src), Some(tap)) = (self.step_source(StepId::MultiPoint), self.tap.as_mut()) {
            tap.select(src);
        }
    }

    fn cycle_basic(&mut self) {
        let now = now_s();
        let Some(tap) = &self.tap else { return };
        let mut live = tap.live_sources(now);
        if live.is_empty() {
            return;
        }
        live.sort();
        let cur = self.basic.as_ref().map(|b| b.source);
        let next = match cur.and_then(|c| live.iter().position(|s| *s == c)) {
            Some(i) => live[(i + 1) % live.len()],
            None => live[0],
        };
        let system = self
            .setup
            .lab
            .as_ref()
            .and_then(|l| l.device(next.device.as_str()))
            .map(|d| d.config.system_or(next.device.as_str()).to_owned())
            .unwrap_or_else(|| next.device.to_string());
        self.basic = Some(Subject {
            source: next,
            system,
        });
        self.go(View::Step(StepId::Basic));
        self.say(format!("now using sensor {next}"), DIM);
    }

    fn start_verify(&mut self, args: &RegisterArgs) {
        // Verify reads the file as it is on disk now.
        let mut setup = self.setup.clone();
        if setup.path.exists() {
            match trackbus_registration::Registration::load(&setup.path) {
                Ok(r) => setup.current = Some(r),
                Err(e) => {
                    let source = std::error::Error::source(&e)
                        .map(|s| format!(": {s}"))
                        .unwrap_or_default();
                    self.say(format!("cannot verify: {e}{source}"), RED);
                    return;
                }
            }
        }
        if let Some(b) = &self.basic {
            setup.basic = Some(b.clone());
        }
        match Check::from_setup(&setup, args) {
            Ok(c) => {
                self.check = Some(c);
                self.go(View::Verify);
            }
            Err(e) => self.say(format!("cannot verify: {e:#}"), RED),
        }
    }

    fn save(&mut self) {
        let reg = match session::build(&self.setup, &self.pending) {
            Ok(r) => r,
            Err(e) => {
                self.say(format!("{e:#}"), RED);
                return;
            }
        };
        let watch = FusionWatch::before_save(&self.bus);
        match session::save(&self.setup, &reg) {
            Ok(s) => {
                self.saved = Some(s);
                self.setup.current = Some(reg);
                self.setup.current_problem = None;
                self.fusion = Some(watch);
                self.fusion_outcome = None;
                self.fusion_deadline_s = now_s() + 3.0;
                self.go(View::Saved);
            }
            Err(e) => self.say(format!("{e:#}"), RED),
        }
    }

    // ---- time passing --------------------------------------------------

    fn tick(&mut self, term: &mut RawTerminal) -> anyhow::Result<()> {
        if self.tap.is_none() {
            let src = match self.view {
                View::Step(s) => self.step_source(s),
                _ => None,
            }
            .or(self.basic.as_ref().map(|b| b.source))
            .or(self.setup.glasses.as_ref().map(|g| g.subject.source));
            if let Some(src) = src {
                self.tap = RawTap::try_open(&self.bus, src)?;
            }
        }
        if let (Some(w), None) = (self.fusion.as_mut(), &self.fusion_outcome) {
            if let Some(o) = w.poll() {
                self.fusion_outcome = Some(o);
            } else if now_s() > self.fusion_deadline_s || !w.watching() {
                self.fusion_outcome = Some(FusionOutcome::Unknown);
            }
        }
        let capturing = match self.view {
            View::Step(s @ (StepId::Basic | StepId::Glasses)) => {
                (!self.has_result(s) || self.redo)
                    && (s != StepId::Glasses
                        || (self.setup.glasses.is_some() && self.glasses_m().is_some()))
            }
            View::Step(StepId::MultiPoint) => self.multi.active && self.multi.fit.is_none(),
            _ => false,
        };
        let Some(tap) = self.tap.as_mut() else {
            return Ok(());
        };
        tap.poll();
        if !capturing {
            return Ok(());
        }
        let events = self.capturer.update(tap.track(), now_s());
        for e in events {
            match e {
                Event::Tick(_) => {
                    if self.beep {
                        term.bell();
                    }
                }
                Event::Captured => {
                    if self.beep {
                        term.bell();
                    }
                    if let Some(c) = self.capturer.captured().copied() {
                        self.captured(c);
                    }
                }
                Event::Refused(e) => self.say(format!("{e}"), YELLOW),
                Event::CountdownCancelled => self.say(
                    "you moved during the countdown: it starts again once you hold still",
                    YELLOW,
                ),
                Event::ArmedByMotion => self.message = None,
                Event::CaptureStarted => {}
            }
        }
        Ok(())
    }

    fn captured(&mut self, c: Capture) {
        let View::Step(step) = self.view else { return };
        match step {
            StepId::Basic => {
                let Some(subject) = self.basic.clone() else {
                    return;
                };
                match session::solve_basic(&self.setup, &subject, c) {
                    Ok(r) => {
                        self.pending.basic = Some(r);
                        self.redo = false;
                        self.message = None;
                    }
                    Err(e) => {
                        self.say(format!("{e:#}"), RED);
                        self.capturer.reset_from(c.pose);
                    }
                }
            }
            StepId::Glasses => {
                let (Some(g), Some(m)) = (self.setup.glasses.clone(), self.glasses_m()) else {
                    return;
                };
                match session::solve_glasses(&self.setup, &g, &m, c) {
                    Ok(r) => {
                        self.pending.glasses = Some(r);
                        self.redo = false;
                        self.message = None;
                    }
                    Err(e) => {
                        self.say(format!("{e:#}"), RED);
                        self.capturer.reset_from(c.pose);
                    }
                }
            }
            StepId::MultiPoint => {
                self.capturer.reset_from(c.pose);
                let Some(m) = self.basic_m() else { return };
                let at = (m * c.pose).translation.vector;
                let (i, d) = (0..self.setup.points.len())
                    .map(|i| (i, (self.setup.k_point(i).translation.vector - at).norm()))
                    .fold((0, f64::INFINITY), |b, x| if x.1 < b.1 { x } else { b });
                if d > MATCH_M {
                    self.say(
                        format!(
                            "that capture is {:.1} cm from the nearest point ({}); hold the sensor at one of the points",
                            d * 100.0,
                            i + 1
                        ),
                        YELLOW,
                    );
                    return;
                }
                self.multi.got[i] = Some(c);
                self.say(
                    format!(
                        "point {} captured ({})",
                        i + 1,
                        describe_capture(&c, &self.setup.limits)
                    ),
                    GREEN,
                );
                if self.multi.got.iter().all(Option::is_some) {
                    let captures: Vec<(usize, Capture)> = self
                        .multi
                        .got
                        .iter()
                        .enumerate()
                        .filter_map(|(i, c)| c.map(|c| (i, c)))
                        .collect();
                    let Some(subject) = self.basic.clone() else {
                        return;
                    };
                    match session::solve_multi(&self.setup, &subject, &captures) {
                        Ok(r) => {
                            self.multi.fit = Some(r);
                            self.message = None;
                        }
                        Err(e) => {
                            self.say(format!("{e:#}; press r to capture the points again"), RED)
                        }
                    }
                }
            }
            StepId::Interocular => {}
        }
    }

    // ---- drawing -------------------------------------------------------

    fn lines(&self) -> Vec<String> {
        let mut l = vec![
            format!(
                "{BOLD}trackbus register{RESET} — {} — bus {} — {}",
                self.setup.lab_label(),
                self.setup.bus,
                self.setup.path.display()
            ),
            self.steps_bar(),
            String::new(),
        ];
        match self.view {
            View::Welcome => self.welcome(&mut l),
            View::Step(StepId::Basic) => self.basic_step(&mut l),
            View::Step(StepId::Glasses) => self.glasses_step(&mut l),
            View::Step(StepId::Interocular) => self.interocular_step(&mut l),
            View::Step(StepId::MultiPoint) => self.multi_step(&mut l),
            View::Review => self.review(&mut l),
            View::Saved => self.saved_view(&mut l),
            View::Verify => {
                if let (Some(check), Some(tap)) = (&self.check, &self.tap) {
                    l = verify_lines(&self.setup, check, tap, &[]);
                    l.push(format!("{BOLD}b{RESET}: back"));
                }
            }
        }
        l.push(String::new());
        if self.confirm_quit {
            l.push(format!(
                "{BOLD}{YELLOW}Quit without saving what you captured? y or space: quit · any other key: stay{RESET}"
            ));
        } else if let Some((m, colour)) = &self.message {
            l.push(format!("{colour}{m}{RESET}"));
        }
        l
    }

    fn steps_bar(&self) -> String {
        let mut s = String::new();
        for (i, step) in STEPS.iter().enumerate() {
            let current = self.view == View::Step(*step);
            let done = self.has_result(*step);
            let mark = if done {
                "✓"
            } else if current {
                "▸"
            } else {
                " "
            };
            let text = format!("[{mark}{} {}]", i + 1, step.title());
            if current {
                s.push_str(&format!("{BOLD}{text}{RESET} "));
            } else {
                s.push_str(&format!("{DIM}{text}{RESET} "));
            }
        }
        s
    }

    fn keys_line(&self, extra: &str) -> String {
        format!("{BOLD}space{RESET}: {extra} · r: redo · b/n: back/next · 1-4: step · q: quit")
    }

    fn welcome(&self, l: &mut Vec<String>) {
        let point = Setup::describe_point(&self.setup.known.point_in_display_m);
        l.push(format!("{BOLD}Registration by example{RESET}: you show the tracking system where the screen is by holding"));
        l.push("its sensor at one known point, lined up with the screen; then the glasses the same way.".into());
        l.push(String::new());
        l.push(format!("The known point: {point}."));
        l.push(
            "  A ruler held square to the screen, its end touching the screen's centre, marks it."
                .into(),
        );
        l.push(
            "  The screen's axes: x to the right, y up, z out of the screen towards you.".into(),
        );
        l.push(String::new());
        match &self.basic {
            Some(b) => l.push(format!(
                "Step 1 uses sensor {} (tracking system {}){}.",
                b.source,
                b.system,
                if self.setup.lab.is_some() {
                    "; Tab in step 1 picks another"
                } else {
                    ""
                }
            )),
            None => l.push("Step 1: no sensor chosen; give --device and --sensor.".into()),
        }
        match &self.setup.glasses {
            Some(g) => l.push(format!(
                "Step 2 registers the glasses {} (sensor {}).",
                g.target, g.subject.source
            )),
            None => {
                l.push("Step 2 is skipped: the lab has no glasses target (glasses = true).".into())
            }
        }
        l.push(String::new());
        l.push(if self.setup.timing.hands_free {
            format!(
                "Take your time: there is no time limit. Hands-free: pick the sensor up, hold it at the point, and once it \
                 has been still for {:.1} s",
                self.setup.timing.still_for.as_secs_f64()
            )
        } else {
            format!(
                "Take your time: there is no time limit. Press space when you are ready, and once the sensor has been \
                 still for {:.1} s",
                self.setup.timing.still_for.as_secs_f64()
            )
        });
        l.push(format!(
            "a {:.0} s countdown{} leads to the capture: {:.1} s of samples, averaged. Space captures at any time too.",
            self.setup.timing.countdown.as_secs_f64(),
            if self.beep { " with a beep per second" } else { "" },
            self.setup.limits.window_s
        ));
        l.push("Nothing is saved before the last step asks you.".into());
        for n in &self.setup.notes {
            l.push(format!("{YELLOW}note: {n}{RESET}"));
        }
        if let Some(p) = &self.setup.current_problem {
            l.push(format!(
                "{YELLOW}The current registration file cannot be used ({p}); it will be kept as {} when you save.{RESET}",
                backup_path(&self.setup.path).display()
            ));
        }
        l.push(String::new());
        l.push(format!(
            "{BOLD}space{RESET}: begin · v: verify the registration in force · q: quit"
        ));
    }

    /// The live readout of the held sensor against `known`, with the
    /// registration `m` (and offset `o`) when there is one.
    fn readout(
        &self,
        l: &mut Vec<String>,
        known: &Isometry3<f64>,
        m: Option<Isometry3<f64>>,
        o: Option<Isometry3<f64>>,
        system: &str,
    ) {
        let Some(tap) = &self.tap else {
            l.push(format!(
                "{YELLOW}Waiting for the fusion service on bus {}: start the lab with `trackbus up LAB.TOML`.{RESET}",
                self.setup.bus
            ));
            return;
        };
        let now = now_s();
        let src = tap.source();
        let Some(latest) = tap.track().latest() else {
            let live = tap.live_sources(now);
            l.push(format!(
                "{YELLOW}No samples of {src} yet: is its driver running?{RESET} Live on the bus: {}{}",
                if live.is_empty() {
                    "nothing".to_owned()
                } else {
                    live.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")
                },
                tap.last_refusal
                    .as_ref()
                    .map(|r| format!(" ({} samples refused: {r})", tap.refused))
                    .unwrap_or_default()
            ));
            return;
        };
        let recent = tap.track().since(now - 1.0);
        let rate = if recent.len() > 1 {
            (recent.len() - 1) as f64 / (recent[recent.len() - 1].t_s - recent[0].t_s).max(1e-3)
        } else {
            0.0
        };
        let motion = Capturer::motion(tap.track(), now, 0.25)
            .map(|m| {
                format!(
                    "steadiness {:.1} mm / {:.2}° over 0.25 s",
                    m.motion_m * 1e3,
                    m.motion_deg
                )
            })
            .unwrap_or_else(|| "-".into());
        l.push(format!("Live: {src} at {rate:.0} Hz, {motion}"));
        if now - latest.t_s > 0.5 {
            l.push(format!(
                "{RED}  no samples for {:.1} s: is the driver still running?{RESET}",
                now - latest.t_s
            ));
            return;
        }
        match m {
            Some(m) => {
                let x = m * latest.pose;
                let x = match o {
                    Some(o) => x * o,
                    None => x,
                };
                let a = alignment(&x, known);
                let colour = if a.good() { GREEN } else { YELLOW };
                l.push(format!(
                    "  position: {colour}{:.1} mm{RESET} from the known point — {}",
                    a.distance_m() * 1e3,
                    describe_move(&a.offset_m)
                ));
                l.push(format!(
                    "  axes off by: x {:.1}°  y {:.1}°  z {:.1}° — {}",
                    a.axis_deg[0],
                    a.axis_deg[1],
                    a.axis_deg[2],
                    describe_turn(&a.turn_deg)
                ));
                l.push(if a.good() {
                    format!("  {GREEN}{BOLD}✓ the pose is right: hold it still{RESET}")
                } else {
                    format!(
                        "  {DIM}not there yet (within {:.0} mm and {:.0}° is right){RESET}",
                        readout::GOOD_M * 1e3,
                        readout::GOOD_DEG
                    )
                });
            }
            None => {
                l.push(format!(
                    "  {DIM}System {system} has no registration yet, so the alignment to the screen cannot be shown:{RESET}"
                ));
                l.push(format!(
                    "  {DIM}line the sensor up by eye (its manual or marks show its axes). In the tracker's frame it is at {}.{RESET}",
                    fmt_cm(&latest.pose.translation.vector)
                ));
            }
        }
    }

    /// The capture's progress: waiting, still bar, big countdown, window.
    fn capture_status(&self, l: &mut Vec<String>) {
        let now = now_s();
        let c = &self.capturer;
        l.push(String::new());
        match c.phase() {
            Phase::NoSamples => {}
            Phase::Idle => l.push(if c.timing().hands_free {
                format!("{BOLD}Pick the sensor up and hold it at the point{RESET} — the capture starts by itself once it is still; or press space.")
            } else {
                format!("{BOLD}Press space{RESET} when you like: the capture starts once the sensor is still.")
            }),
            Phase::Settling { still_s } => l.push(format!(
                "Hold still: {} {:.1} of {:.1} s",
                terminal::bar(c.progress(now), 20),
                still_s.min(c.timing().still_for.as_secs_f64()),
                c.timing().still_for.as_secs_f64()
            )),
            Phase::Countdown { .. } => {
                let left = c.countdown_left(now).unwrap_or(0.0).ceil().max(1.0) as u32;
                l.push(format!("{BOLD}Hold still — capture in {left}{RESET}"));
                for row in terminal::big_number(left, 4) {
                    l.push(format!("{BOLD}{row}{RESET}"));
                }
            }
            Phase::Capturing { .. } => l.push(format!(
                "{BOLD}Capturing — hold still{RESET} {}",
                terminal::bar(c.progress(now), 20)
            )),
            Phase::Captured(_) => l.push(format!("{GREEN}Captured.{RESET}")),
        }
        if let Some(p) = &c.last_problem
            && self.message.is_none()
        {
            l.push(format!("{YELLOW}{p}{RESET}"));
        }
    }

    fn basic_step(&self, l: &mut Vec<String>) {
        let Some(b) = &self.basic else {
            l.push("No sensor chosen for the basic registration: run again with --device ID --sensor N.".into());
            return;
        };
        l.push(format!(
            "{BOLD}Step 1 of 4 — basic registration{RESET} of tracking system {} with sensor {}",
            b.system, b.source
        ));
        l.push(String::new());
        if let (Some(r), false) = (&self.pending.basic, self.redo) {
            l.push(format!(
                "{GREEN}Captured:{RESET} {}",
                describe_capture(&r.capture, &self.setup.limits)
            ));
            l.push(format!("Result: {}.", readout::describe_system(&r.m)));
            if let Some(old) = self.setup.current_m(&b.system) {
                let (d, rot) =
                    readout::difference(&old, &r.m, &self.setup.k_sensor().translation.vector);
                l.push(format!(
                    "Against the current file: the known point moves by {:.1} mm, the rotation by {:.2}°.",
                    d * 1e3,
                    rot
                ));
            }
            l.push(String::new());
            l.push(self.keys_line("accept, next step"));
            return;
        }
        l.push(format!(
            "Hold sensor {} at the known point, {}:",
            b.source.sensor,
            Setup::describe_point(&self.setup.known.point_in_display_m)
        ));
        l.push("  • its origin at the end of the ruler (the ruler square to the screen, its other end on the centre);".into());
        if self.setup.known.edge_to_origin_m.norm() > 0.0 {
            l.push(format!(
                "    the housing's edge touches the ruler's end; the origin lies {:.1} mm further along the sensor's z;",
                self.setup.known.edge_to_origin_m.norm() * 1e3
            ));
        }
        l.push("  • its axes along the screen's: x to the right, y up, z towards you (out of the screen).".into());
        l.push(String::new());
        let m = self.basic_m();
        self.readout(l, &self.setup.k_sensor(), m, None, &b.system);
        self.capture_status(l);
        l.push(String::new());
        l.push(format!(
            "{BOLD}space{RESET}: capture now · Tab: another sensor · n: skip · 1-4: step · q: quit"
        ));
    }

    fn glasses_step(&self, l: &mut Vec<String>) {
        let Some(g) = &self.setup.glasses else {
            l.push(format!("{BOLD}Step 2 of 4 — glasses registration{RESET}"));
            l.push(String::new());
            l.push("The lab has no glasses target (a target with `glasses = true`), so there is nothing to register here.".into());
            l.push(String::new());
            l.push(format!("{BOLD}space{RESET}: next step · q: quit"));
            return;
        };
        l.push(format!(
            "{BOLD}Step 2 of 4 — glasses registration{RESET} of target {} (sensor {})",
            g.target, g.subject.source
        ));
        l.push(String::new());
        let Some(m) = self.glasses_m() else {
            l.push(format!(
                "{YELLOW}Tracking system {} has no registration yet: the glasses are registered through it.{RESET}",
                g.subject.system
            ));
            l.push("Do the basic registration first.".into());
            l.push(String::new());
            l.push(format!(
                "{BOLD}space{RESET}: go to step 1 · n: skip · q: quit"
            ));
            return;
        };
        let d = self.interocular_m().0;
        if let (Some(r), false) = (&self.pending.glasses, self.redo) {
            let o = r.o.translation.vector;
            l.push(format!(
                "{GREEN}Captured:{RESET} {}",
                describe_capture(&r.capture, &self.setup.limits)
            ));
            l.push(format!(
                "Result: the mid-eye point is {:.1} cm from the sensor, at {} in the sensor's axes.",
                o.norm() * 100.0,
                fmt_cm(&o)
            ));
            if let Some(e) = session::eyes_at_capture(r, &m, d) {
                l.push(format!(
                    "Eyes at the capture ({:.1} mm apart): left {}, right {}.",
                    d * 1e3,
                    fmt_cm(&e.left_in_display_m.coords),
                    fmt_cm(&e.right_in_display_m.coords)
                ));
            }
            l.push(String::new());
            l.push(self.keys_line("accept, next step"));
            return;
        }
        l.push(
            "Hold the glasses as if someone wearing them looked straight at the screen's centre:"
                .into(),
        );
        l.push(format!(
            "  • the point between the eyes (where the bridge of the nose goes) at the known point, {};",
            Setup::describe_point(&self.setup.known_eyes.point_in_display_m)
        ));
        l.push("  • the lenses parallel to the screen and level (not tilted or turned).".into());
        l.push(String::new());
        let prior_o = self.setup.current_o(&g.target);
        if prior_o.is_none() {
            l.push(format!(
                "{DIM}(No earlier glasses registration: the readout shows the sensor on the glasses, not the point between the eyes.){RESET}"
            ));
        }
        self.readout(l, &self.setup.k_eyes(), Some(m), prior_o, &g.subject.system);
        self.capture_status(l);
        l.push(String::new());
        l.push(format!(
            "{BOLD}space{RESET}: capture now · n: skip · b: back · q: quit"
        ));
    }

    fn interocular_step(&self, l: &mut Vec<String>) {
        let (d, from) = self.interocular_m();
        l.push(format!("{BOLD}Step 3 of 4 — interocular distance{RESET}"));
        l.push(String::new());
        l.push(
            "The distance between the centres of the pupils of the person wearing the glasses."
                .into(),
        );
        l.push(format!("Now: {BOLD}{:.1} mm{RESET} ({from}).", d * 1e3));
        l.push(String::new());
        match &self.iod_edit {
            Some(e) => l.push(format!("New value: {BOLD}{e}_{RESET} mm — Enter to set, Esc to cancel")),
            None => l.push("Type a new value in millimetres and press Enter (e.g. 64.5); + / - change it by 0.5 mm.".into()),
        }
        l.push(String::new());
        l.push(format!(
            "{BOLD}space{RESET}: keep it, next step · b: back · q: quit"
        ));
    }

    fn multi_step(&self, l: &mut Vec<String>) {
        l.push(format!(
            "{BOLD}Step 4 of 4 — multi-point registration (optional){RESET}"
        ));
        l.push(String::new());
        if let Some(r) = &self.multi.fit {
            l.push(format!(
                "{GREEN}All {} points captured.{RESET} Least-squares fit:",
                r.residuals.len()
            ));
            for (i, m, deg) in &r.residuals {
                l.push(format!(
                    "  point {}: residual {:.2} mm{}",
                    i + 1,
                    m * 1e3,
                    deg.map(|d| format!(", {d:.2}°")).unwrap_or_default()
                ));
            }
            l.push(format!(
                "RMS {:.2} mm, largest {:.2} mm. {}.",
                r.quality.residual_rms_m.unwrap_or(0.0) * 1e3,
                r.quality.residual_max_m.unwrap_or(0.0) * 1e3,
                readout::describe_system(&r.m)
            ));
            if let Some(b) = &self.pending.basic {
                let (d, rot) =
                    readout::difference(&b.m, &r.m, &self.setup.k_sensor().translation.vector);
                l.push(format!(
                    "Against the basic registration: {:.1} mm at the known point, {:.2}°.",
                    d * 1e3,
                    rot
                ));
            }
            for w in &r.warnings {
                l.push(format!("{YELLOW}warning: {w}{RESET}"));
            }
            l.push(String::new());
            l.push(format!(
                "{BOLD}space{RESET}: use it (replaces the basic registration) · r: capture the points again · d: discard · q: quit"
            ));
            return;
        }
        if !self.multi.active {
            if let Some(r) = &self.pending.multi {
                l.push(format!(
                    "{GREEN}A multi-point fit of {} points is ready to save{RESET} (RMS {:.2} mm).",
                    r.residuals.len(),
                    r.quality.residual_rms_m.unwrap_or(0.0) * 1e3
                ));
                l.push(String::new());
            }
            l.push("Holding the sensor at several known points and fitting them by least squares is about".into());
            l.push("three times more accurate than one point held by hand (see the accuracy tables in docs/registration.md).".into());
            l.push(format!(
                "The {} points, each held like in step 1 (axes along the screen's):",
                self.setup.points.len()
            ));
            for (i, p) in self.setup.points.iter().enumerate() {
                l.push(format!("  {}. {}", i + 1, Setup::describe_point(p)));
            }
            l.push(String::new());
            l.push(format!(
                "{BOLD}space{RESET}: skip, go to saving · m: capture the points · d: discard a fit · b: back · q: quit"
            ));
            return;
        }
        let next = self.multi.got.iter().position(Option::is_none).unwrap_or(0);
        for (i, p) in self.setup.points.iter().enumerate() {
            let mark = match (&self.multi.got[i], i == next) {
                (Some(_), _) => format!("{GREEN}✓{RESET}"),
                (None, true) => format!("{BOLD}▸{RESET}"),
                (None, false) => " ".into(),
            };
            l.push(format!("  {mark} {}. {}", i + 1, Setup::describe_point(p)));
        }
        l.push(String::new());
        l.push(format!(
            "Hold sensor {} at point {} (any order works: each capture goes to the nearest point).",
            self.basic
                .as_ref()
                .map(|b| b.source.to_string())
                .unwrap_or_default(),
            next + 1
        ));
        let system = self
            .basic
            .as_ref()
            .map(|b| b.system.clone())
            .unwrap_or_default();
        self.readout(l, &self.setup.k_point(next), self.basic_m(), None, &system);
        self.capture_status(l);
        l.push(String::new());
        l.push(format!(
            "{BOLD}space{RESET}: capture now · r: start over · d: discard · q: quit"
        ));
    }

    fn review(&self, l: &mut Vec<String>) {
        l.push(format!("{BOLD}Review and save{RESET}"));
        l.push(String::new());
        if !self.pending.any() {
            l.push("Nothing captured yet. 1-4: go to a step · v: verify the registration in force · q: quit".into());
            return;
        }
        l.push(format!(
            "Ready to save to {}{}:",
            self.setup.path.display(),
            if self.setup.path.exists() {
                format!(
                    " (the current file is kept as {})",
                    backup_path(&self.setup.path).display()
                )
            } else {
                String::new()
            }
        ));
        for line in session::describe_changes(&self.setup, &self.pending) {
            if line.starts_with("note:") {
                l.push(format!("{YELLOW}  {line}{RESET}"));
            } else {
                l.push(format!("  • {line}"));
            }
        }
        l.push(String::new());
        l.push(format!(
            "{BOLD}space{RESET}: save · 1-4: redo a step · q: quit without saving"
        ));
    }

    fn saved_view(&self, l: &mut Vec<String>) {
        let Some(s) = &self.saved else { return };
        l.push(format!(
            "{GREEN}{BOLD}Saved{RESET} {} at {}.",
            s.path.display(),
            s.at
        ));
        if let Some(b) = &s.backup {
            l.push(format!("The previous file is kept as {}.", b.display()));
        }
        l.push(match &self.fusion_outcome {
            None => "Waiting for the fusion service to load it …".into(),
            Some(FusionOutcome::Loaded(g)) => {
                format!("{GREEN}The fusion service loaded it (registration generation {g}).{RESET}")
            }
            Some(o) => format!("{YELLOW}{}{RESET}", o.describe(&self.setup)),
        });
        l.push(String::new());
        l.push("Check it now — or any morning — with `trackbus register --verify`.".into());
        l.push(String::new());
        l.push(format!(
            "{BOLD}space{RESET}: done · v: verify now · 1-4: redo a step"
        ));
    }
}
