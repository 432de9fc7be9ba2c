//! Tracing setup for trackbus binaries. Libraries only use `tracing`.

use std::io::{IsTerminal, Write};
use std::sync::Mutex;

use tracing::Span;
use tracing_subscriber::EnvFilter;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

/// The newest warning or error this process logged.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// 1 warning, 2 error.
    pub level: u32,
    /// The message and its fields (`message key=value ...`).
    pub text: String,
    /// Monotonic clock when it was logged.
    pub t_nanos: u64,
    /// Warnings and errors so far.
    pub count: u64,
}

static LAST_PROBLEM: Mutex<Option<Problem>> = Mutex::new(None);

/// The newest warning or error logged through [`init`]'s subscriber (the
/// driver report on the bus carries it to `trackbus status`).
pub fn last_problem() -> Option<Problem> {
    LAST_PROBLEM.lock().ok().and_then(|p| p.clone())
}

/// Keeps the newest WARN or ERROR event in [`LAST_PROBLEM`].
struct ProblemLayer;

#[derive(Default)]
struct ProblemText {
    message: String,
    fields: String,
}

impl tracing::field::Visit for ProblemText {
    fn record_str(&mut self, field: &tracing::field::Field, value: &str) {
        if field.name() == "message" {
            self.message.push_str(value);
        } else {
            self.fields.push_str(&format!(" {}={value}", field.name()));
        }
    }

    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.message.push_str(&format!("{value:?}"));
        } else {
            self.fields
                .push_str(&format!(" {}={value:?}", field.name()));
        }
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for ProblemLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        let level = match *event.metadata().level() {
            tracing::Level::ERROR => 2,
            tracing::Level::WARN => 1,
            _ => return,
        };
        let mut t = ProblemText::default();
        event.record(&mut t);
        if let Ok(mut p) = LAST_PROBLEM.lock() {
            let count = p.as_ref().map_or(0, |p| p.count) + 1;
            *p = Some(Problem {
                level,
                text: format!("{}{}", t.message, t.fields),
                t_nanos: trackbus_schema::now_nanos(),
                count,
            });
        }
    }
}

/// Environment variable selecting the log format (`text` or `json`); the
/// launcher sets `json` for the processes it runs.
pub const LOG_FORMAT_ENV: &str = "TRACKBUS_LOG_FORMAT";
/// Environment variable with a tracing filter (`info`, `debug`,
/// `trackbus_fusion=debug`, ...); `RUST_LOG` is read when it is not set.
pub const LOG_FILTER_ENV: &str = "TRACKBUS_LOG";

/// How log lines look.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines on stderr.
    #[default]
    Text,
    /// One JSON object per line on stderr.
    Json,
}

impl LogFormat {
    /// The format named by [`LOG_FORMAT_ENV`], or text.
    pub fn from_env() -> Self {
        match std::env::var(LOG_FORMAT_ENV).as_deref() {
            Ok("json") => Self::Json,
            _ => Self::Text,
        }
    }
}

/// Installs the tracing subscriber on stderr, routes iceoryx2's own log into
/// it (warnings and worse only) and returns the process's root span, to be
/// entered by `main`.
pub fn init(service: &'static str, device_id: Option<&str>, format: LogFormat) -> Span {
    let filter = std::env::var(LOG_FILTER_ENV)
        .ok()
        .or_else(|| std::env::var("RUST_LOG").ok())
        .unwrap_or_else(|| "info".to_owned());
    let filter = EnvFilter::try_new(format!("{filter},iceoryx2_bb_loggers=warn"))
        .unwrap_or_else(|_| EnvFilter::new("info,iceoryx2_bb_loggers=warn"));
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Warn);
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(|| QuietStderr)
        // Its own report of a failed write goes to stderr with `eprintln!`,
        // which panics when stderr is a closed pipe.
        .log_internal_errors(false)
        .with_target(false);
    let _ = match format {
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .finish()
            .with(ProblemLayer)
            .try_init(),
        LogFormat::Text => builder
            .with_ansi(std::io::stderr().is_terminal())
            .compact()
            .finish()
            .with(ProblemLayer)
            .try_init(),
    };
    let pid = std::process::id();
    match device_id {
        Some(d) => tracing::info_span!("trackbus", service, device_id = d, pid),
        None => tracing::info_span!("trackbus", service, pid),
    }
}

/// Stderr for log lines, ignoring every write error. A process must never
/// die of its log: when the launcher that read our stderr is gone (the pipe
/// is closed: EPIPE, since Rust ignores SIGPIPE) or the disk is full, the
/// line is lost and the process goes on. (`eprintln!` panics instead.)
#[derive(Debug, Clone, Copy, Default)]
pub struct QuietStderr;

impl Write for QuietStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let _ = std::io::stderr().write_all(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let _ = std::io::stderr().flush();
        Ok(())
    }
}

/// Prints a line on stdout like `println!`, but never panics: a closed
/// stdout (EPIPE) or any other write error loses the line and nothing else.
/// For processes that print in a loop (the `trackbus up` screen).
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use ::std::io::Write as _;
        let _ = ::std::writeln!(::std::io::stdout(), $($arg)*);
    }};
}

/// Prints a line on stderr like `eprintln!`, but never panics (a closed
/// stderr loses the line): for the last words of a process that exits with
/// an error, and progress lines.
#[macro_export]
macro_rules! errln {
    ($($arg:tt)*) => {{
        use ::std::io::Write as _;
        let _ = ::std::writeln!(::std::io::stderr(), $($arg)*);
    }};
}

/// Like [`outln!`] without the newline (`print!`).
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => {{
        use ::std::io::Write as _;
        let _ = ::std::write!(::std::io::stdout(), $($arg)*);
    }};
}
