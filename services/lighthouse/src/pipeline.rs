//! Frames in, poses out: the one path every source goes through (the
//! serial board, the simulated station, the offline solver).

use trackbus_support::lab::lighthouse::LighthouseOptions;

use crate::angles::SweepConvention;
use crate::solve::{Layout, Solution, SolveError, Solver};
use crate::sweep::{Angles, Assembler, BoardClock, Sweep};
use crate::wire::Frame;

/// Counters of the solving stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SolveCounters {
    /// Solves attempted.
    pub attempted: u64,
    /// Poses solved.
    pub solved: u64,
    /// Too few photodiodes with both angles.
    pub too_few: u64,
    /// Angles outside the field of view.
    pub out_of_view: u64,
    /// No solution of the law-of-cosines system.
    pub no_solution: u64,
    /// Best solution's residual too high.
    pub residual: u64,
    /// Solved, but the pick among solutions was a guess.
    pub ambiguous: u64,
    /// INFO frames whose counter frequency differs from the one in use.
    pub tick_changes: u64,
}

/// What one finished sweep gave.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepReport {
    /// The sweep.
    pub sweep: Sweep,
    /// Host time of its sync pulse, once the board clock is known.
    pub t_sync_host: Option<u64>,
    /// Board time of its sync pulse, ns.
    pub t_sync_board_nanos: u64,
    /// The solve it made due, if any: the pose with its sample time (host
    /// clock, and board clock in ns), or why there is none.
    pub solve: Option<Result<Solved, SolveError>>,
    /// Photodiodes seen by either sweep of the solve.
    pub seen: usize,
}

/// A solved pose and when it was measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solved {
    /// The pose.
    pub solution: Solution,
    /// Host time (mean time of the hits used), once the board clock is known.
    pub t_host: Option<u64>,
    /// Board time of the same instant, ns.
    pub t_board_nanos: u64,
}

/// The pipeline of one device.
#[derive(Debug, Clone)]
pub struct Pipeline {
    conv: SweepConvention,
    asm: Assembler,
    angles: Angles,
    solver: Solver,
    clock: BoardClock,
    counters: SolveCounters,
}

impl Pipeline {
    /// The pipeline for `options` and `layout`.
    pub fn new(options: &LighthouseOptions, layout: Layout) -> Self {
        let conv = SweepConvention::of(options);
        let mut solver = Solver::new(layout, options.angle_model);
        solver.min_photodiodes = options.min_photodiodes;
        solver.max_residual_rad = options.max_residual_deg.to_radians();
        solver.memory_s = options.memory_ms as f64 * 1e-3;
        Self {
            conv,
            asm: Assembler::new(options.tick_hz, &conv),
            angles: Angles::new(conv, options.update, options.station),
            solver,
            clock: BoardClock::new(2_000_000_000),
            counters: SolveCounters::default(),
        }
    }

    /// The sweep convention.
    pub fn convention(&self) -> &SweepConvention {
        &self.conv
    }

    /// The solver.
    pub fn solver(&self) -> &Solver {
        &self.solver
    }

    /// Solve counters so far.
    pub fn counters(&self) -> SolveCounters {
        self.counters
    }

    /// Assembly counters so far.
    pub fn assembly(&self) -> crate::sweep::AssemblyCounters {
        self.asm.counters()
    }

    /// Sweeps of other stations ignored so far.
    pub fn other_station(&self) -> u64 {
        self.angles.other_station
    }

    /// The counter frequency in use.
    pub fn tick_hz(&self) -> f64 {
        self.asm.tick_hz()
    }

    /// Forgets partial sweeps, angles, the previous pose and the clock
    /// mapping (after a reconnect: the board may have restarted).
    pub fn reset(&mut self) {
        self.asm.reset();
        self.angles.reset();
        self.solver.forget();
        self.clock.reset();
    }

    fn board_nanos(&self, ticks: f64) -> f64 {
        ticks * 1e9 / self.asm.tick_hz()
    }

    /// Takes one frame that arrived at host time `t_read_nanos`.
    pub fn push(&mut self, frame: &Frame, t_read_nanos: u64) -> Option<SweepReport> {
        let stamp = match *frame {
            Frame::Info { tick_hz, .. } => {
                let t = f64::from(tick_hz);
                if tick_hz > 1000 && (t - self.asm.tick_hz()).abs() > 0.5 {
                    tracing::warn!(
                        board_tick_hz = tick_hz,
                        configured = self.asm.tick_hz(),
                        "the timing board counts at another frequency than configured (tick_hz); using the board's"
                    );
                    self.counters.tick_changes += 1;
                    self.asm.set_tick_hz(t, &self.conv);
                    self.clock.reset();
                }
                None
            }
            Frame::Sync { t_sync: t, .. }
            | Frame::Hit { t_rise: t, .. }
            | Frame::End { t_end: t, .. } => Some(t),
        };
        // Frames are stamped by the board; the smallest arrival delay maps
        // board time to host time.
        let sweep = self.asm.push(frame);
        if let Some(t) = stamp {
            let ticks = self.asm.unwrap(t);
            let b = self.board_nanos(ticks as f64);
            self.clock.observe(b as u64, t_read_nanos);
        }
        let sweep = sweep?;
        Some(self.on_sweep(sweep))
    }

    /// Takes a finished sweep directly (the offline solver's timings).
    pub fn on_sweep(&mut self, sweep: Sweep) -> SweepReport {
        let tick_hz = self.asm.tick_hz();
        let t_sync_board = self.board_nanos(sweep.t_sync_ticks as f64);
        let due = self.angles.push(&sweep, tick_hz);
        let mut seen = 0;
        let solve = due.map(|d| {
            seen = d.observations.len();
            self.counters.attempted += 1;
            let t_board = self.board_nanos(d.t_ticks);
            let r = self.solver.solve(t_board * 1e-9, &d.observations);
            match &r {
                Ok(s) => {
                    self.counters.solved += 1;
                    if s.ambiguous {
                        self.counters.ambiguous += 1;
                    }
                }
                Err(SolveError::TooFew { .. }) => self.counters.too_few += 1,
                Err(SolveError::OutOfView { .. }) => self.counters.out_of_view += 1,
                Err(SolveError::NoSolution) => self.counters.no_solution += 1,
                Err(SolveError::Residual { .. }) => self.counters.residual += 1,
            }
            r.map(|solution| Solved {
                solution,
                t_host: self.clock.host(t_board),
                t_board_nanos: t_board.max(0.0) as u64,
            })
        });
        SweepReport {
            t_sync_host: self.clock.host(t_sync_board),
            t_sync_board_nanos: t_sync_board.max(0.0) as u64,
            sweep,
            solve,
            seen,
        }
    }
}
