//! One module per subcommand.

pub mod latency;
pub mod status;
pub mod up;
