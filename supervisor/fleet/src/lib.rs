//! Supervision beyond one machine, on Zenoh. The real-time loop never crosses the network: its
//! samples stay on iceoryx2, and only supervision goes on Zenoh.
//!
//! - [`Beacon`]: a supervised run's side. What the run is, a status each second, its events
//!   and its final report go out on a thread of their own through a bounded queue, so that
//!   a slow or absent subscriber costs the loop nothing (a full queue drops, and counts).
//!   It also answers remote commands.
//! - [`watch`]: every live loop it can see, a table refreshed in place or JSON lines; a
//!   loop whose status stops arriving is marked stale.
//! - [`command`]: a remote command (stop, switch case), which Zenoh's access control lets
//!   through only for a caller who is allowed.
//!
//! Key expressions: `tightloop/<host>/<prefix>/{run,status,event,report}`, and
//! `tightloop/<host>/<prefix>/command/<user>` for commands (docs/fleet.md).

mod beacon;
mod keys;
mod watch;

pub use beacon::{Beacon, RemoteCommand};
pub use keys::{host_name, Loop};
pub use watch::{command, watch, CommandKind, WatchOptions};

use std::path::PathBuf;

use zenoh::Wait;

/// The Zenoh flags, the same on `run`, `watch` and `command`. None of them: Zenoh stays off.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// Listen for Zenoh peers on ENDPOINT, e.g. tcp/10.77.0.1:7447 (repeatable).
    #[arg(long = "zenoh-listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Connect to a Zenoh router or peer at ENDPOINT (repeatable).
    #[arg(long = "zenoh-connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh's own JSON5 configuration: mode, authentication, access control, TLS
    /// (docs/fleet.md). The listen and connect flags are added to it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub config: Option<PathBuf>,
}

impl ZenohArgs {
    /// Whether any Zenoh flag was given.
    pub fn enabled(&self) -> bool {
        !self.listen.is_empty() || !self.connect.is_empty() || self.config.is_some()
    }

    /// The session's configuration, checked: one error naming the file or the endpoint.
    pub fn config(&self) -> anyhow::Result<zenoh::Config> {
        let mut config = match &self.config {
            Some(path) => {
                zenoh::Config::from_file(path).map_err(|e| anyhow::anyhow!("--zenoh-config {}: {e}", path.display()))?
            }
            None => zenoh::Config::default(),
        };
        for (flag, key, endpoints) in [
            ("--zenoh-listen", "listen/endpoints", &self.listen),
            ("--zenoh-connect", "connect/endpoints", &self.connect),
        ] {
            if endpoints.is_empty() {
                continue;
            }
            for e in endpoints {
                e.parse::<zenoh::config::EndPoint>().map_err(|why| {
                    anyhow::anyhow!("{flag} {e}: not a Zenoh endpoint (like tcp/10.77.0.1:7447): {why}")
                })?;
            }
            config.insert_json5(key, &serde_json::to_string(endpoints)?).map_err(|e| anyhow::anyhow!("{flag}: {e}"))?;
        }
        if self.config.is_none() {
            // Configured, not discovered: the endpoints say who talks to whom.
            let _ = config.insert_json5("scouting/multicast/enabled", "false");
        }
        // Never wait for a peer at start: one that is not up yet is tried again in the
        // background (Zenoh does that for a peer whose connect may fail), and the run goes on.
        let _ = config.insert_json5("connect/exit_on_failure", "false");
        Ok(config)
    }

    /// Opens the session.
    pub fn open(&self) -> anyhow::Result<zenoh::Session> {
        let config = self.config()?;
        zenoh::open(config).wait().map_err(|e| anyhow::anyhow!("opening the Zenoh session: {e}"))
    }
}
