//! One module per subcommand.

pub mod bridge;
pub mod calibrate;
pub mod eval;
pub mod filter;
pub mod latency;
pub mod record;
pub mod register;
pub mod replay;
pub mod status;
pub mod udp_out;
pub mod up;
pub mod vrpn_serve;
