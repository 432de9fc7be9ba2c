//! What every trackbus driver and service shares.
//!
//! - [`lab`]: `lab.toml`, typed and validated (unknown keys are errors with
//!   their line);
//! - [`publish`]: joining the bus and the raw-sample publisher that numbers,
//!   stamps and sends every sample;
//! - [`cli`]: the standard options (`--bus`, `--device-id`, `--rate`, `--config`);
//! - [`logging`]: tracing on stderr, text or JSON, iceoryx2's log routed in;
//! - [`motion`]: trajectories and CSV scripts of simulated bodies, one
//!   time base for every simulated device;
//! - [`shutdown`]: clean stop on Ctrl-C and SIGTERM;
//! - [`pace`]: a drift-free publish schedule and a rate limiter;
//! - [`summary`]: the one line per second a process logs;
//! - [`stats`]: nearest-rank percentiles.

pub mod cli;
pub mod lab;
pub mod logging;
pub mod motion;
pub mod pace;
pub mod port;
pub mod publish;
pub mod report;
pub mod shutdown;
pub mod stats;
pub mod summary;

pub use cli::{BusArgs, DriverArgs, DriverSetup, SetupError};
pub use lab::{DriverKind, Lab, LabError, WaitStrategy};
pub use logging::LogFormat;
pub use pace::{Backoff, Pacer, RateLimit};
pub use publish::{RawPublisher, Stamps, driver_node_name, join};
pub use shutdown::Shutdown;
pub use summary::Summary;
