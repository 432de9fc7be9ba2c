//! The cross-host bridge over zenoh (`trackbus bridge`, docs/bridge.md).
//!
//! One bridge per host carries a bus across machines while every other
//! process keeps using its local shared memory unchanged:
//! - **poses out / in**: the tracking host's bridge sends every pose of its
//!   pose stream (and its bus status) to `<prefix>/pose/<target>`; a render
//!   node's bridge republishes them on its own bus under the same service
//!   names and types — the pose service, its event and the latest-value slot
//!   a renderer reads — with every stamp converted into the local clock, the
//!   origin's clock domain in `clock` and the hop as its own stage
//!   (`t_bridge_out_nanos`, `t_bridge_in_nanos`);
//! - **raw in**: a render node's bridge sends its local drivers' samples to
//!   `<prefix>/raw/<device>`; the tracking host's bridge checks them as the
//!   fusion service does and puts them into its raw queue (device and
//!   session kept, stamps converted);
//! - **clocks**: every bridge answers `<prefix>/clock/<host>` and asks every
//!   peer ten times a second (NTP's four stamps, minimum-delay filter,
//!   [`clock`]); offsets and their uncertainty are on `<bus>/v1/bridge/<host>`.
//!
//! Everything that arrives is untrusted: a message that is not exactly one
//! well-formed message is counted as malformed and dropped, one with
//! implausible contents is counted as refused and dropped ([`wire`]).
//! What a bridge keeps per peer or per name is bounded (docs/bridge.md,
//! Security): at most [`run::MAX_PEERS`] peers, each only after a clock
//! exchange this bridge started (replies are matched to its requests by
//! nonce, [`clock::Pending`]), and at most [`run::MAX_IMPORTED_TARGETS`]
//! imported target names.

pub mod clock;
pub mod run;
pub mod wire;

pub use run::{BridgeConfig, BridgeError, Role, run};

pub mod testing {
    //! For tests only: put arbitrary bytes on a bridge's key space, as a
    //! foreign or broken peer would.

    use zenoh::Wait;

    /// Connects to `endpoint` as a zenoh peer, puts `bytes` on `key` once
    /// the link is up, and closes.
    pub fn put_bytes(endpoint: &str, key: &str, bytes: &[u8]) -> Result<(), crate::BridgeError> {
        let cfg = crate::run::zenoh_config(None, &[], &[endpoint.to_owned()])?;
        let session = zenoh::open(cfg)
            .wait()
            .map_err(|e| crate::BridgeError::Zenoh(e.to_string()))?;
        let publisher = session
            .declare_publisher(key.to_owned())
            .wait()
            .map_err(|e| crate::BridgeError::Zenoh(e.to_string()))?;
        // Declarations travel asynchronously: wait until the peer's
        // subscriber is known before putting (up to 10 s).
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while std::time::Instant::now() < deadline {
            if publisher
                .matching_status()
                .wait()
                .is_ok_and(|m| m.matching())
            {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        publisher
            .put(bytes.to_vec())
            .wait()
            .map_err(|e| crate::BridgeError::Zenoh(e.to_string()))?;
        // Let it leave before the session closes.
        std::thread::sleep(std::time::Duration::from_millis(200));
        let _ = session.close().wait();
        Ok(())
    }
}
