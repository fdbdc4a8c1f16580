//! Failed logins, as far as Zenoh says them.
//!
//! Zenoh 1.10 gives the session no callback for a peer that fails authentication. The
//! listener's handshake (`zenoh-transport`, `unicast/establishment/accept.rs`, the `step!`
//! macro) drops the link and logs the error at DEBUG under the target
//! [`LOGIN_FAILURE_TARGET`]; the error itself comes from `ext/auth/usrpwd.rs`
//! (`Invalid user.`, `Invalid password.`, `Expected extension.`). It names neither the user
//! nor the peer's address. [`LoginFailureLayer`], added to the process's `tracing`
//! subscriber with [`LoginFailureLayer::filter`], counts those lines; [`login_failures`]
//! says how many so far.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};

use tracing::field::{Field, Visit};
use tracing::{Event, Subscriber};
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::{Context, Layer};

/// Where Zenoh logs a failed handshake, a failed login among them (at DEBUG).
pub const LOGIN_FAILURE_TARGET: &str = "zenoh_transport::unicast::establishment::accept";

static UNKNOWN_USER: AtomicU64 = AtomicU64::new(0);
static WRONG_PASSWORD: AtomicU64 = AtomicU64::new(0);
static NO_CREDENTIALS: AtomicU64 = AtomicU64::new(0);

/// Peers this process's Zenoh refused at login, so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LoginFailures {
    /// A user name the credentials do not have.
    pub unknown_user: u64,
    /// A known user with the wrong password.
    pub wrong_password: u64,
    /// A peer that sent no credentials, or ones that could not be read.
    pub no_credentials: u64,
}

impl LoginFailures {
    pub fn total(&self) -> u64 {
        self.unknown_user + self.wrong_password + self.no_credentials
    }
}

/// The failed logins counted so far (all zero unless [`LoginFailureLayer`] is installed).
pub fn login_failures() -> LoginFailures {
    LoginFailures {
        unknown_user: UNKNOWN_USER.load(Ordering::Relaxed),
        wrong_password: WRONG_PASSWORD.load(Ordering::Relaxed),
        no_credentials: NO_CREDENTIALS.load(Ordering::Relaxed),
    }
}

/// A `tracing` layer that counts Zenoh's failed logins. Give it [`LoginFailureLayer::filter`]
/// as its own filter: it needs DEBUG of one target, which the terminal's filter leaves out.
#[derive(Debug, Clone, Copy, Default)]
pub struct LoginFailureLayer;

impl LoginFailureLayer {
    /// DEBUG and above of [`LOGIN_FAILURE_TARGET`] only.
    pub fn filter() -> Targets {
        Targets::new().with_target(LOGIN_FAILURE_TARGET, tracing::Level::DEBUG)
    }
}

#[derive(Default)]
struct Message(String);

impl Visit for Message {
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            value.clone_into(&mut self.0);
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

/// The count a line of Zenoh's adds to, if it is a failed login.
fn counter_of(message: &str) -> Option<&'static AtomicU64> {
    if !message.contains("UsrPwd extension") {
        return None;
    }
    Some(if message.contains("Invalid user") {
        &UNKNOWN_USER
    } else if message.contains("Invalid password") {
        &WRONG_PASSWORD
    } else {
        &NO_CREDENTIALS
    })
}

impl<S: Subscriber> Layer<S> for LoginFailureLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        if !event.metadata().target().starts_with(LOGIN_FAILURE_TARGET) {
            return;
        }
        let mut message = Message::default();
        event.record(&mut message);
        if let Some(counter) = counter_of(&message.0) {
            counter.fetch_add(1, Ordering::Relaxed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::layer::SubscriberExt as _;

    #[test]
    fn zenohs_own_lines_of_a_failed_login_are_counted_by_kind() {
        let subscriber =
            tracing_subscriber::registry().with(LoginFailureLayer.with_filter(LoginFailureLayer::filter()));
        let before = login_failures();
        tracing::subscriber::with_default(subscriber, || {
            tracing::debug!(target: "zenoh_transport::unicast::establishment::accept", "{}", "UsrPwd extension - Recv OpenSyn. Invalid password. at /x/usrpwd.rs:424.");
            tracing::debug!(target: "zenoh_transport::unicast::establishment::accept", "{}", "UsrPwd extension - Recv OpenSyn. Invalid user. at /x/usrpwd.rs:418.");
            tracing::debug!(target: "zenoh_transport::unicast::establishment::accept", "{}", "UsrPwd extension - Recv InitSyn. Expected extension.");
            // Another target, or another failure, is not a login.
            tracing::debug!(target: "zenoh_transport::other", "UsrPwd extension - Recv OpenSyn. Invalid password.");
            tracing::debug!(target: "zenoh_transport::unicast::establishment::accept", "Received invalid message");
        });
        let after = login_failures();
        // Counters are global: other tests may add to them at the same time, never take away.
        assert!(after.wrong_password > before.wrong_password, "{after:?}");
        assert!(after.unknown_user > before.unknown_user, "{after:?}");
        assert!(after.no_credentials > before.no_credentials, "{after:?}");
        assert!(counter_of("Received invalid message instead of an OpenSyn").is_none());
    }

    #[test]
    fn a_wrong_password_and_an_unknown_user_are_counted_from_zenohs_own_log() {
        use tracing_subscriber::Layer as _;
        static INSTALLED: std::sync::OnceLock<()> = std::sync::OnceLock::new();
        INSTALLED.get_or_init(|| {
            let subscriber =
                tracing_subscriber::registry().with(LoginFailureLayer.with_filter(LoginFailureLayer::filter()));
            tracing::subscriber::set_global_default(subscriber).expect("the only global subscriber of this binary");
        });
        let dir = std::env::temp_dir().join(format!("tightloop-fleet-{}-logins", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let credentials = dir.join("credentials.txt");
        std::fs::write(&credentials, "robot:secret\noperator:right\n").unwrap();
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let write = |name: &str, text: String| {
            let path = dir.join(name);
            std::fs::write(&path, text).unwrap();
            crate::ZenohArgs { config: Some(path), ..Default::default() }
        };
        let run = write(
            "run.json5",
            format!(
                r#"{{ listen: {{ endpoints: ["{endpoint}"] }}, scouting: {{ multicast: {{ enabled: false }} }},
                transport: {{ auth: {{ usrpwd: {{ user: "robot", password: "secret", dictionary_file: "{}" }} }} }} }}"#,
                credentials.display()
            ),
        );
        let caller = |user: &str, password: &str| {
            write(
                &format!("{user}.json5"),
                format!(
                    r#"{{ connect: {{ endpoints: ["{endpoint}"] }}, listen: {{ endpoints: [] }}, scouting: {{ multicast: {{ enabled: false }} }},
                    transport: {{ auth: {{ usrpwd: {{ user: "{user}", password: "{password}" }} }} }} }}"#
                ),
            )
        };
        let before = login_failures();
        let run = run.open().unwrap();
        // Each session is opened (Zenoh tries again in the background), and never let in.
        let wrong = caller("operator", "wrong").open();
        let unknown = caller("mallory", "guess").open();
        let until = std::time::Instant::now() + std::time::Duration::from_secs(8);
        let counted = || {
            let now = login_failures();
            now.wrong_password > before.wrong_password && now.unknown_user > before.unknown_user
        };
        while !counted() && std::time::Instant::now() < until {
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        assert!(counted(), "before {before:?}, after {:?}", login_failures());
        for s in [wrong, unknown].into_iter().flatten() {
            let _ = zenoh::Wait::wait(s.close());
        }
        let _ = zenoh::Wait::wait(run.close());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
