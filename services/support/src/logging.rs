//! Tracing setup for trackbus binaries. Libraries only use `tracing`.

use std::io::{IsTerminal, Write};
use std::sync::Mutex;

use tracing::Span;
use tracing_subscriber::EnvFilter;
use tracing_subscriber::fmt::format::{JsonFields, Writer};
use tracing_subscriber::fmt::time::FormatTime;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields, FormattedFields};
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::registry::LookupSpan;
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
            .fmt_fields(JsonFields::new())
            .event_format(JsonLines)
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

/// The JSON log line of an event: `timestamp`, `level`, `message`, then the
/// event's fields flattened, then `span` (the innermost span's fields and
/// `name`) and `spans` (every span from the root), as tracing-subscriber's
/// own JSON format with `flatten_event` — except that fields keep their
/// types (tracing has no list type, so that format writes every `?value` as
/// a string):
///
/// - numbers and booleans recorded as values (`rate_hz = rate`) are JSON
///   numbers and booleans (a non-finite float is the string `"NaN"`,
///   `"inf"`, `"-inf"`);
/// - a field recorded with `?` whose `Debug` text is a JSON array is that
///   array: `?names` of a `Vec<String>`, `?[1.5, 2.0]`, or [`list`] for items
///   that are not strings or numbers;
/// - everything else recorded with `%` or `?` is a string, so a number must
///   be recorded as a number, not with `%` or `format!`;
/// - an event field named like one of the line's own keys (`timestamp`,
///   `level`, `span`, `spans`) is written as `field.<name>`.
#[derive(Debug, Clone, Copy, Default)]
pub struct JsonLines;

/// Keys of the line itself, that an event field may not take.
const RESERVED_KEYS: [&str; 4] = ["timestamp", "level", "span", "spans"];

/// An event's fields as typed JSON values, in the order recorded.
#[derive(Default)]
struct JsonVisitor(Vec<(String, serde_json::Value)>);

impl JsonVisitor {
    fn put(&mut self, field: &tracing::field::Field, value: serde_json::Value) {
        let name = field.name();
        let key = if RESERVED_KEYS.contains(&name) {
            format!("field.{name}")
        } else {
            name.to_owned()
        };
        self.0.push((key, value));
    }
}

impl tracing::field::Visit for JsonVisitor {
    fn record_f64(&mut self, field: &tracing::field::Field, value: f64) {
        let v = serde_json::Number::from_f64(value)
            .map_or_else(|| value.to_string().into(), serde_json::Value::Number);
        self.put(field, v);
    }

    fn record_i64(&mut self, field: &tracing::field::Field, value: i64) {
        self.put(field, value.into());
    }

    fn record_u64(&mut self, field: &tracing::field::Field, value: u64) {
        self.put(field, value.into());
    }

    fn record_i128(&mut self, field: &tracing::field::Field, value: i128) {
        let v = i64::try_from(value).map_or_else(|_| value.to_string().into(), Into::into);
        self.put(field, v);
    }

    fn record_u128(&mut self, field: &tracing::field::Field, value: u128) {
        let v = u64::try_from(value).map_or_else(|_| value.to_string().into(), Into::into);
        self.put(field, v);
    }

    fn record_bool(&mut self, field: &tracing::field::Field, value: bool) {
        self.put(field, value.into());
    }

    fn record_str(&mut self, field: &tracing::field::Field, value: &str) {
        self.put(field, value.into());
    }

    fn record_error(
        &mut self,
        field: &tracing::field::Field,
        value: &(dyn std::error::Error + 'static),
    ) {
        self.put(field, value.to_string().into());
    }

    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        let text = format!("{value:?}");
        if field.name() != "message"
            && text.starts_with('[')
            && let Ok(list @ serde_json::Value::Array(_)) = serde_json::from_str(&text)
        {
            self.put(field, list);
            return;
        }
        self.put(field, text.into());
    }
}

/// A list for a log field: `names = ?logging::list(&targets)` is a JSON array
/// of the items' `Display` texts in JSON lines (see [`JsonLines`]), and
/// `["a", "b"]` in text lines.
pub fn list<I>(items: I) -> List
where
    I: IntoIterator,
    I::Item: std::fmt::Display,
{
    List(items.into_iter().map(|i| i.to_string()).collect())
}

/// What [`list`] makes: its `Debug` text is a JSON array of strings.
#[derive(Clone, PartialEq, Eq)]
pub struct List(Vec<String>);

impl std::fmt::Debug for List {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let text = serde_json::to_string(&self.0).map_err(|_| std::fmt::Error)?;
        f.write_str(&text)
    }
}

impl<S, N> FormatEvent<S, N> for JsonLines
where
    S: tracing::Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &tracing::Event<'_>,
    ) -> std::fmt::Result {
        let mut timestamp = String::new();
        tracing_subscriber::fmt::time::SystemTime.format_time(&mut Writer::new(&mut timestamp))?;
        let mut entries: Vec<(String, serde_json::Value)> = vec![
            ("timestamp".into(), timestamp.into()),
            ("level".into(), event.metadata().level().as_str().into()),
        ];
        let mut fields = JsonVisitor::default();
        event.record(&mut fields);
        entries.extend(fields.0);
        // The spans' fields, as the span's JSON fields formatter wrote them
        // (JsonFields: an object), with the span's name.
        let spans: Vec<serde_json::Value> = ctx
            .event_scope()
            .map(|scope| {
                scope
                    .from_root()
                    .map(|span| {
                        let ext = span.extensions();
                        let mut object = ext
                            .get::<FormattedFields<N>>()
                            .and_then(|f| {
                                serde_json::from_str::<serde_json::Map<String, serde_json::Value>>(
                                    f,
                                )
                                .ok()
                            })
                            .unwrap_or_default();
                        object.insert("name".into(), span.name().into());
                        serde_json::Value::Object(object)
                    })
                    .collect()
            })
            .unwrap_or_default();
        if let Some(current) = spans.last() {
            entries.push(("span".into(), current.clone()));
            entries.push(("spans".into(), spans.into()));
        }
        let mut line = String::from("{");
        for (i, (key, value)) in entries.iter().enumerate() {
            if i > 0 {
                line.push(',');
            }
            let key = serde_json::to_string(key).map_err(|_| std::fmt::Error)?;
            let value = serde_json::to_string(value).map_err(|_| std::fmt::Error)?;
            line.push_str(&key);
            line.push(':');
            line.push_str(&value);
        }
        line.push('}');
        writeln!(writer, "{line}")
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

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::*;

    /// A writer into a shared buffer.
    #[derive(Clone, Default)]
    struct Buffer(Arc<Mutex<Vec<u8>>>);

    impl Write for Buffer {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }

        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn json_lines_keep_numbers_numbers_and_lists_lists() {
        let buffer = Buffer::default();
        let b = buffer.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || b.clone())
            .fmt_fields(JsonFields::new())
            .event_format(JsonLines)
            .finish();
        tracing::subscriber::with_default(subscriber, || {
            let span = tracing::info_span!("trackbus", service = "sim", pid = 42u32);
            let _entered = span.enter();
            let names = vec!["head".to_owned(), "wand \"2\"".to_owned()];
            let hz = [100.0, 240.5];
            tracing::info!(
                rate_hz = 449.9,
                published = 454u64,
                late = -1i64,
                ok = true,
                targets = ?names,
                rates = ?hz,
                devices = ?list(["a", "b"]),
                path = %"/tmp/x",
                odd = ?"[not json",
                level = 2,
                "summary of {}",
                "a second"
            );
        });
        let text = String::from_utf8(buffer.0.lock().unwrap().clone()).unwrap();
        let line: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
        assert_eq!(line["level"], "INFO", "{line}");
        assert_eq!(line["message"], "summary of a second", "{line}");
        assert!(line["timestamp"].is_string(), "{line}");
        assert!(line["rate_hz"].is_f64(), "{line}");
        assert_eq!(line["rate_hz"].as_f64(), Some(449.9));
        assert_eq!(line["published"].as_u64(), Some(454), "{line}");
        assert_eq!(line["late"].as_i64(), Some(-1), "{line}");
        assert_eq!(line["ok"], true, "{line}");
        assert_eq!(
            line["targets"],
            serde_json::json!(["head", "wand \"2\""]),
            "{line}"
        );
        assert_eq!(line["rates"], serde_json::json!([100.0, 240.5]), "{line}");
        assert_eq!(line["devices"], serde_json::json!(["a", "b"]), "{line}");
        assert_eq!(line["path"], "/tmp/x", "{line}");
        assert_eq!(line["odd"], "\"[not json\"", "{line}");
        // The event's own `level` does not overwrite the line's.
        assert_eq!(line["field.level"].as_i64(), Some(2), "{line}");
        assert_eq!(line["span"]["service"], "sim", "{line}");
        assert_eq!(line["span"]["pid"].as_u64(), Some(42), "{line}");
        assert_eq!(line["span"]["name"], "trackbus", "{line}");
        assert_eq!(line["spans"].as_array().map(Vec::len), Some(1), "{line}");
    }

    #[test]
    fn a_list_reads_as_a_list_in_text_lines_too() {
        assert_eq!(format!("{:?}", list([1, 2])), r#"["1","2"]"#);
    }
}
