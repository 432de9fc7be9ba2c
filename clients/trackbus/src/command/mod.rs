//! One module per subcommand.

pub mod latency;
pub mod register;
pub mod status;
pub mod up;
