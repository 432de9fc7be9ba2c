//! The VRPN tracker input driver: a VRPN client that connects to any VRPN
//! tracker server (`Tracker0@host[:port]`, UDP lob mode or `tcp://`) and
//! hands every sensor's pose to a [`connection::Sink`]; the `trackbus-vrpn`
//! binary's sink publishes them on the bus.
//!
//! - [`codec`]: the wire format, pure (cookie, framing, system messages,
//!   tracker reports, the server's id → name map);
//! - [`timing`]: server clock → host clock, start-up ordering, per-sensor order;
//! - [`connection`]: sockets, handshake, receive loop, pings, reconnects;
//!   [`Remote`], the same client read once per frame (`mainloop()`, never
//!   waits) for a renderer.

pub mod codec;
pub mod connection;
pub mod timing;

pub use connection::{Client, ClientConfig, Link, PoseSample, Remote, SessionError, Sink, Stats};
