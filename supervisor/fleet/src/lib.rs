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
//!
//! Everything a peer or a file says reaches the terminal through [`printable`].

mod beacon;
mod keys;
mod logins;
mod text;
mod watch;

pub use beacon::{Beacon, BeaconReport, RemoteCommand, Told};
pub use keys::{host_name, Loop};
pub use logins::{login_failures, LoginFailureLayer, LoginFailures, LOGIN_FAILURE_TARGET};
pub use text::{bounded, printable, zenoh_error};
pub use watch::{command, watch, CommandKind, WatchOptions};

use std::path::{Path, PathBuf};

use serde_json::Value;
use zenoh::Wait;

/// A file Zenoh's configuration is read from, or names (credentials, keys, certificates), is
/// refused above this size.
pub const FILE_MAX: u64 = 1 << 20;

/// The links this build of Zenoh has (the workspace's `zenoh` features: `transport_tcp`).
const LINKS: &[&str] = &["tcp"];

/// The files a Zenoh configuration may name, which Zenoh reads itself when the session opens:
/// each is checked to be a regular file of at most [`FILE_MAX`] first.
const NAMED_FILES: &[&str] = &[
    "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
];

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
            Some(path) => config_file(path)?,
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
                check_endpoint(e, key.starts_with("listen"))
                    .map_err(|why| anyhow::anyhow!("{flag} {}: {why}", printable(e)))?;
            }
            config
                .insert_json5(key, &serde_json::to_string(endpoints)?)
                .map_err(|e| anyhow::anyhow!("{flag}: {}", zenoh_error(e)))?;
        }
        if self.config.is_none() {
            // Configured, not discovered: the endpoints say who talks to whom.
            let _ = config.insert_json5("scouting/multicast/enabled", "false");
            if self.listen.is_empty() {
                // Zenoh's own default for a peer listens on every address at a free port
                // (tcp/[::]:0), where anyone who finds it could connect: given only
                // --zenoh-connect, a run, a watch or a command listens nowhere.
                config
                    .insert_json5("listen/endpoints", "[]")
                    .map_err(|e| anyhow::anyhow!("--zenoh-connect: {}", zenoh_error(e)))?;
            }
        }
        // Never wait for a peer at start: one that is not up yet is tried again in the
        // background (Zenoh does that for a peer whose connect may fail), and the run goes on.
        let _ = config.insert_json5("connect/exit_on_failure", "false");
        Ok(config)
    }

    /// Opens the session.
    pub fn open(&self) -> anyhow::Result<zenoh::Session> {
        let config = self.config()?;
        zenoh::open(config).wait().map_err(|e| anyhow::anyhow!("opening the Zenoh session: {}", zenoh_error(e)))
    }

    /// Whether the session's configuration turns Zenoh's access control on
    /// (`access_control.enabled`): without it, whoever reaches the run's endpoints may send it
    /// any command.
    pub fn access_control(&self) -> anyhow::Result<bool> {
        Ok(access_control(&self.config()?))
    }
}

/// Whether `config` turns Zenoh's access control on (`access_control: { enabled: true }`).
pub fn access_control(config: &zenoh::Config) -> bool {
    config.get_json("access_control/enabled").is_ok_and(|v| v.trim() == "true")
}

/// Whether `config` asks peers for a user and password (`transport/auth/usrpwd`).
pub fn authentication(config: &zenoh::Config) -> bool {
    ["transport/auth/usrpwd/dictionary_file", "transport/auth/usrpwd/user"]
        .iter()
        .any(|k| config.get_json(k).is_ok_and(|v| v.trim() != "null"))
}

/// `--zenoh-config FILE`: a regular file of at most [`FILE_MAX`], JSON5, with its endpoints and
/// the files it names checked.
fn config_file(path: &Path) -> anyhow::Result<zenoh::Config> {
    let shown = printable(&path.to_string_lossy()).into_owned();
    if matches!(path.extension().and_then(|e| e.to_str()), Some("yaml" | "yml")) {
        anyhow::bail!(
            "--zenoh-config {shown}: YAML is not read here; write the configuration as JSON5 (docs/fleet.md)"
        );
    }
    let text = read_regular(path, FILE_MAX).map_err(|why| anyhow::anyhow!("--zenoh-config {shown}: {why}"))?;
    if text.trim().is_empty() {
        anyhow::bail!("--zenoh-config {shown}: the file is empty");
    }
    let config = zenoh::Config::from_json5(&text)
        .map_err(|e| anyhow::anyhow!("--zenoh-config {shown}: not a Zenoh configuration: {}", zenoh_error(e)))?;
    for key in ["listen/endpoints", "connect/endpoints"] {
        let Ok(json) = config.get_json(key) else { continue };
        let mut found = Vec::new();
        strings_in(&serde_json::from_str(&json).unwrap_or(Value::Null), &mut found);
        for e in found {
            check_endpoint(&e, key.starts_with("listen"))
                .map_err(|why| anyhow::anyhow!("--zenoh-config {shown}: {key}: {}: {why}", printable(&e)))?;
        }
    }
    for key in NAMED_FILES {
        let Ok(json) = config.get_json(key) else { continue };
        if let Ok(Value::String(named)) = serde_json::from_str::<Value>(&json) {
            check_regular(Path::new(&named), FILE_MAX)
                .map_err(|why| anyhow::anyhow!("--zenoh-config {shown}: {key} {}: {why}", printable(&named)))?;
        }
    }
    Ok(config)
}

fn strings_in(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::String(s) => out.push(s.clone()),
        Value::Array(a) => a.iter().for_each(|v| strings_in(v, out)),
        Value::Object(o) => o.values().for_each(|v| strings_in(v, out)),
        _ => {}
    }
}

/// That `path` is a regular file (after its links) of at most `max` bytes (the contract's
/// check, in this crate's words).
fn check_regular(path: &Path, max: u64) -> Result<std::fs::Metadata, String> {
    tightloop::contract::files::check_regular(path, max).map_err(|e| e.to_string())
}

/// The text of the regular file `path`, of at most `max` bytes: opened without blocking (a
/// FIFO swapped in cannot hang the read), checked once open, read up to `max`.
pub(crate) fn read_regular(path: &Path, max: u64) -> Result<String, String> {
    tightloop::contract::files::read_regular_text(path, max).map_err(|e| e.to_string())
}

/// That `endpoint` is one this build can use: `tcp/HOST:PORT`, the host an IPv4 address, an
/// IPv6 one in brackets or a name, the port 1 to 65535 (or 0 to listen on: any free port, as
/// Zenoh's own default `tcp/[::]:0` does). The error says what is wrong.
pub fn check_endpoint(endpoint: &str, listening: bool) -> Result<(), String> {
    let parsed: zenoh::config::EndPoint =
        endpoint.parse().map_err(|e| format!("not a Zenoh endpoint (like tcp/10.77.0.1:7447): {}", zenoh_error(e)))?;
    let protocol = parsed.protocol();
    let protocol = protocol.as_str();
    if !LINKS.contains(&protocol) {
        return Err(format!(
            "`{}` is not a link this build of Zenoh has (it has {})",
            printable(protocol),
            LINKS.iter().map(|l| format!("{l}/HOST:PORT")).collect::<Vec<_>>().join(", ")
        ));
    }
    let address = parsed.address();
    let address = address.as_str();
    let Some((host, port)) = address.rsplit_once(':') else {
        return Err(format!("`{}` has no port: {protocol}/HOST:PORT", printable(address)));
    };
    match port.parse::<u32>() {
        Ok(1..=65535) => {}
        Ok(0) if listening => {}
        _ => {
            return Err(format!(
                "port `{}`: a port is a number from 1 to 65535{}",
                printable(port),
                if listening { " (or 0: any free one)" } else { "" }
            ))
        }
    }
    let host_ok = if let Some(inner) = host.strip_prefix('[') {
        inner.strip_suffix(']').is_some_and(|ip| ip.parse::<std::net::Ipv6Addr>().is_ok())
    } else {
        !host.is_empty()
            && host.len() <= 253
            && host.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'.' || b == b'-' || b == b'_')
    };
    if !host_ok {
        return Err(format!(
            "host `{}`: an IPv4 address, an IPv6 address in brackets ([::1]) or a host name",
            printable(host)
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(config: Option<&Path>, connect: &[&str]) -> ZenohArgs {
        ZenohArgs {
            listen: Vec::new(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            config: config.map(Path::to_path_buf),
        }
    }

    fn temp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("tightloop-fleet-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn endpoints_are_checked_port_and_host_and_link() {
        for good in ["tcp/10.77.0.1:7447", "tcp/[::1]:7447", "tcp/robot-1.lan:1", "tcp/h:65535"] {
            assert_eq!(check_endpoint(good, false), Ok(()), "{good}");
        }
        for (bad, says) in [
            ("tcp/1.2.3.4:99999", "port `99999`"),
            ("tcp/1.2.3.4:0", "port `0`"),
            ("tcp/1.2.3.4", "no port"),
            ("tcp/:7447", "host ``"),
            ("tcp/[::1:7447", "host `[::1`"),
            ("tcp/a b:7447", "host `a b`"),
            ("udp/1.2.3.4:7447", "`udp` is not a link"),
            ("nonsense", "not a Zenoh endpoint"),
        ] {
            let why = check_endpoint(bad, false).unwrap_err();
            assert!(why.contains(says), "{bad}: {why}");
            assert!(!why.contains(".rs:"), "{bad}: {why}");
        }
        assert_eq!(check_endpoint("tcp/[::]:0", true), Ok(()), "listening on any free port");
        // Given only --zenoh-connect, the session listens nowhere (not Zenoh's tcp/[::]:0).
        let config = args(None, &["tcp/127.0.0.1:7447"]).config().unwrap();
        assert_eq!(config.get_json("listen/endpoints").unwrap().replace(' ', ""), "[]");
        assert!(check_endpoint("tcp/[::]:65536", true).is_err());
        let e = args(None, &["tcp/1.2.3.4:99999"]).config().unwrap_err().to_string();
        assert!(e.starts_with("--zenoh-connect tcp/1.2.3.4:99999: port"), "{e}");
    }

    #[test]
    fn a_config_that_is_not_a_regular_file_is_refused_by_name_without_reading_it() {
        // /dev/zero would read until memory ran out; a FIFO would block the read forever.
        let e = args(Some(Path::new("/dev/zero")), &[]).config().unwrap_err().to_string();
        assert!(e.contains("/dev/zero") && e.contains("a device"), "{e}");
        let dir = temp("fifo");
        let fifo = dir.join("zenoh.json5");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo reads the NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let started = std::time::Instant::now();
        let e = args(Some(&fifo), &[]).config().unwrap_err().to_string();
        assert!(e.contains("a FIFO"), "{e}");
        assert!(started.elapsed() < std::time::Duration::from_secs(1));
        let e = args(Some(&dir), &[]).config().unwrap_err().to_string();
        assert!(e.contains("a folder"), "{e}");
        // Opened without blocking: a FIFO that passes the name check still cannot hang the read.
        let opened =
            std::os::unix::fs::OpenOptionsExt::custom_flags(std::fs::OpenOptions::new().read(true), libc::O_NONBLOCK)
                .open(&fifo);
        assert!(opened.is_ok());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_config_is_bounded_in_size_and_its_named_files_and_endpoints_are_checked() {
        let dir = temp("config");
        let big = dir.join("big.json5");
        std::fs::write(&big, vec![b' '; FILE_MAX as usize + 1]).unwrap();
        let e = args(Some(&big), &[]).config().unwrap_err().to_string();
        assert!(e.contains("more than 1048576 bytes"), "{e}");
        let named = dir.join("named.json5");
        std::fs::write(&named, r#"{ transport: { auth: { usrpwd: { dictionary_file: "/dev/zero" } } } }"#).unwrap();
        let e = args(Some(&named), &[]).config().unwrap_err().to_string();
        assert!(e.contains("dictionary_file /dev/zero: it is a device"), "{e}");
        let endpoints = dir.join("endpoints.json5");
        std::fs::write(&endpoints, r#"{ connect: { endpoints: ["tcp/1.2.3.4:99999"] } }"#).unwrap();
        let e = args(Some(&endpoints), &[]).config().unwrap_err().to_string();
        assert!(e.contains("connect/endpoints: tcp/1.2.3.4:99999: port"), "{e}");
        let bad = dir.join("bad.json5");
        std::fs::write(&bad, "{ mode: 12 }").unwrap();
        let e = args(Some(&bad), &[]).config().unwrap_err().to_string();
        assert!(e.contains("not a Zenoh configuration") && !e.contains(".rs:"), "{e}");
        let empty = dir.join("empty.json5");
        std::fs::write(&empty, "").unwrap();
        assert!(args(Some(&empty), &[]).config().unwrap_err().to_string().contains("empty"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn access_control_is_told_from_the_config() {
        let dir = temp("acl");
        let acl = dir.join("acl.json5");
        std::fs::write(&acl, r#"{ access_control: { enabled: true, default_permission: "allow" } }"#).unwrap();
        assert!(args(Some(&acl), &[]).access_control().unwrap());
        let plain = dir.join("plain.json5");
        std::fs::write(&plain, r#"{ mode: "peer" }"#).unwrap();
        assert!(!args(Some(&plain), &[]).access_control().unwrap());
        assert!(!args(None, &["tcp/127.0.0.1:7447"]).access_control().unwrap());
        assert!(!authentication(&args(Some(&plain), &[]).config().unwrap()));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
