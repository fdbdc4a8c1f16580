//! A supervised run's side of the fleet: it publishes and answers on a thread of its own.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use zenoh::Wait;

use crate::keys::{host_name, Loop};
use crate::logins::{login_failures, LoginFailures};
use crate::text::{bounded, zenoh_error};
use crate::watch::CommandKind;
use crate::ZenohArgs;

/// Messages the queue holds: a status a second and a burst of events fit; a network that
/// takes none drops the rest, counted, and the loop never waits for it.
const QUEUE: usize = 256;
/// An attempt whose command does not arrive within this long was refused on the way.
const REFUSED_AFTER: Duration = Duration::from_secs(2);
/// At most one line of refusals (or of failed logins) this often, with the count since the
/// last one: announcements are open to every peer, and a flood of them, under one name or
/// twenty thousand, must not become a flood of log lines.
pub const REFUSALS_EVERY: Duration = Duration::from_secs(1);
/// How long a command taken is remembered, so that its retries are answered and not taken
/// twice, and its own announcement is not counted a refusal.
const ACCEPTED_FOR: Duration = Duration::from_secs(10);
/// Announcements waiting for their command, at most; more are counted, not followed.
const PENDING_MAX: usize = 1024;
/// Commands remembered, at most.
const ACCEPTED_MAX: usize = 1024;
/// What is kept of the name a caller gives, and of the command it announces.
const NAME_MAX: usize = 64;
const COMMAND_MAX: usize = 32;

/// What the fleet asks of the run, or says about an attempt to.
#[derive(Debug, Clone, PartialEq)]
pub enum RemoteCommand {
    /// A command the access control let through, from the user whose key it came on.
    Accepted { kind: CommandKind, by: String },
    /// A caller said it would send a command (`attempt`), and the command never came: Zenoh's
    /// access control refused it. `by` is what the caller claims to be. [`Beacon::commands`]
    /// gives at most one a second ([`REFUSALS_EVERY`]), the first of its second; [`Told`]
    /// has the count.
    Refused { command: String, by: String },
    /// The session could not be opened: nothing of this run reaches the fleet.
    Unreachable(String),
}

/// What the beacon tells the run, with the counts: [`Beacon::told`].
#[derive(Debug, Clone, PartialEq)]
pub enum Told {
    /// A command taken, or the session unreachable (never [`RemoteCommand::Refused`]).
    Command(RemoteCommand),
    /// Commands announced and never come since the last such line, at most one a second:
    /// what the first asked and who it claimed to be, how many were refused in all, and how
    /// many announcements were not followed at all (more than 1024 at once were pending).
    Refused { command: String, by: String, refused: u64, untracked: u64 },
    /// Peers that Zenoh refused at login since the last such line (at most one a second),
    /// and all of them so far. Counted only where [`crate::LoginFailureLayer`] is installed.
    LoginsFailed { since: LoginFailures, total: LoginFailures },
    /// Told once, first, by a beacon whose configuration has no access control: the
    /// [`Beacon::open_warning`], for the terminal and the events.
    Open { warning: String },
}

enum Out {
    Put(&'static str, String),
    Finish,
}

/// The run's publisher and command queryable, off the loop's path.
pub struct Beacon {
    tx: SyncSender<Out>,
    commands: Receiver<Told>,
    dropped: Arc<AtomicU64>,
    untracked: Arc<AtomicU64>,
    thread: Option<JoinHandle<Result<u64, String>>>,
    pub name: Loop,
    /// Whether the configuration turns Zenoh's access control on. Without it anyone who
    /// reaches the run may command it: [`Beacon::open_warning`].
    pub access_control: bool,
    /// Whether peers must log in (`transport/auth/usrpwd`).
    pub authentication: bool,
    warning: Option<String>,
}

/// What the beacon did over the run.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct BeaconReport {
    pub key: String,
    pub published: u64,
    /// Messages the queue could not take (the network slower than the run).
    pub dropped: u64,
    /// Why Zenoh was not reachable, where it was not.
    pub error: Option<String>,
    /// Announcements of commands that were not followed (too many pending at once).
    pub untracked_attempts: u64,
    /// Failed logins Zenoh logged over the run (zero unless the layer is installed).
    pub login_failures: LoginFailures,
}

impl Beacon {
    /// Starts the beacon of `prefix` on this host. The session opens on the beacon's thread:
    /// the run does not wait for the network.
    pub fn start(args: &ZenohArgs, prefix: &str) -> anyhow::Result<Self> {
        // Checked here, so that a bad flag is one error before the run.
        let config = args.config()?;
        let access_control = crate::access_control(&config);
        let authentication = crate::authentication(&config);
        let name = Loop::new(&host_name(), prefix);
        let (tx, rx) = sync_channel(QUEUE);
        let (commands_tx, commands) = sync_channel(64);
        let dropped = Arc::new(AtomicU64::new(0));
        let untracked = Arc::new(AtomicU64::new(0));
        // Zenoh's own default for a peer listens on every address (tcp/[::]:0) besides.
        let open_to = match (&args.listen[..], &args.connect[..]) {
            ([], []) => "through the endpoints of its --zenoh-config".to_owned(),
            ([], connect) => format!("through the peers it connects to ({})", crate::printable(&connect.join(", "))),
            (listen, _) => format!("on {}", crate::printable(&listen.join(", "))),
        };
        let warning = open_warning(access_control, authentication, &open_to);
        if let Some(warning) = &warning {
            // The first thing the run hears from its beacon.
            let _ = commands_tx.try_send(Told::Open { warning: warning.clone() });
        }
        let (loop_name, u) = (name.clone(), untracked.clone());
        let thread = std::thread::Builder::new()
            .name("tightloop-zenoh".into())
            .spawn(move || serve(config, &loop_name, &rx, &commands_tx, &u))?;
        Ok(Self {
            tx,
            commands,
            dropped,
            untracked,
            thread: Some(thread),
            name,
            access_control,
            authentication,
            warning,
        })
    }

    /// The warning a run without access control says once at its start (on the terminal and
    /// in its events): who may command it. None where access control is on. [`Beacon::told`]
    /// gives it first, as [`Told::Open`].
    pub fn open_warning(&self) -> Option<String> {
        self.warning.clone()
    }

    fn put(&self, topic: &'static str, payload: String) {
        if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) = self.tx.try_send(Out::Put(topic, payload)) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// What the run is (the recording's `/run`).
    pub fn run_header(&self, header: &Value) {
        self.put("run", header.to_string());
    }

    /// The status of the run so far.
    pub fn status(&self, status: &Value) {
        self.put("status", status.to_string());
    }

    /// One event of the run's log.
    pub fn event(&self, event: &Value) {
        self.put("event", event.to_string());
    }

    /// The final report.
    pub fn report(&self, report: &Value) {
        self.put("report", report.to_string());
    }

    /// Messages the queue could not take so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Commands and refusals that came since the last look, without the counts (a refusal
    /// is at most one a second, the first of its second): [`Beacon::told`] has them.
    pub fn commands(&self) -> Vec<RemoteCommand> {
        self.told()
            .into_iter()
            .filter_map(|t| match t {
                Told::Command(c) => Some(c),
                Told::Refused { command, by, .. } => Some(RemoteCommand::Refused { command, by }),
                Told::LoginsFailed { .. } | Told::Open { .. } => None,
            })
            .collect()
    }

    /// Everything the beacon has told since the last look: commands, refusals with their
    /// count, failed logins.
    pub fn told(&self) -> Vec<Told> {
        self.commands.try_iter().collect()
    }

    /// Sends what is queued (within `grace`), closes the session and says what it did. A
    /// beacon dropped does this with a grace of [`DROP_GRACE`], so that the report goes out.
    pub fn finish(mut self, grace: Duration) -> BeaconReport {
        self.close(grace)
    }

    fn close(&mut self, grace: Duration) -> BeaconReport {
        // Never blocks: a queue that is full is closed by the sender's drop instead.
        let _ = self.tx.try_send(Out::Finish);
        let mut report = BeaconReport {
            key: self.name.key("*"),
            dropped: self.dropped.load(Ordering::Relaxed),
            ..Default::default()
        };
        let by = Instant::now() + grace;
        if let Some(thread) = self.thread.take() {
            while !thread.is_finished() && Instant::now() < by {
                std::thread::sleep(Duration::from_millis(5));
            }
            if thread.is_finished() {
                match thread.join() {
                    Ok(Ok(published)) => report.published = published,
                    Ok(Err(e)) => report.error = Some(e),
                    Err(_) => report.error = Some("the Zenoh thread panicked".into()),
                }
            } else {
                report.error =
                    Some(format!("the network took more than {} s to take the last messages", grace.as_secs_f64()));
            }
        }
        report.untracked_attempts = self.untracked.load(Ordering::Relaxed);
        report.login_failures = login_failures();
        report
    }
}

fn open_warning(access_control: bool, authentication: bool, open_to: &str) -> Option<String> {
    (!access_control).then(|| {
        format!(
            "zenoh: no access control: whoever reaches this run {open_to} can stop it, switch its case or start a drill{}; give it a --zenoh-config with access_control enabled (docs/fleet.md)",
            if authentication { " once logged in" } else { " (no login either)" }
        )
    })
}

/// How long a dropped beacon waits for its last messages to go out.
pub const DROP_GRACE: Duration = Duration::from_secs(1);

impl Drop for Beacon {
    fn drop(&mut self) {
        if self.thread.is_some() {
            self.close(DROP_GRACE);
        }
    }
}

/// Refusals counted toward the next line.
#[derive(Debug, Default)]
struct Window {
    /// The first refusal since the last line: its command and the name it claimed.
    first: Option<(String, String)>,
    refused: u64,
    untracked: u64,
}

/// Commands announced (`attempt`) and not yet come, and those that came: who and when. Every
/// list is bounded, and the refusals are told at most once per [`REFUSALS_EVERY`], counted.
#[derive(Default)]
struct Attempts {
    /// Announced, waiting for their command: when, the caller's name, the command. One per
    /// caller at a time.
    pending: VecDeque<(Instant, String, String)>,
    /// Commands taken: when, from whom, and their nonce (a retry is not taken twice).
    accepted: VecDeque<(Instant, String, u64)>,
    window: Window,
    last_line: Option<Instant>,
    /// Announcements not followed (over [`PENDING_MAX`]), in all.
    untracked: u64,
}

impl Attempts {
    /// A caller announced `command` under the name `by`.
    fn announce(&mut self, now: Instant, by: &str, command: &str) {
        // The command may have overtaken its own announcement, and a caller that asks again
        // (every half second) is waited for once.
        if self.accepted.iter().any(|(_, who, _)| who == by) || self.pending.iter().any(|(_, who, _)| who == by) {
            return;
        }
        if self.pending.len() >= PENDING_MAX {
            self.untracked += 1;
            self.window.untracked += 1;
            self.window.first.get_or_insert_with(|| (command.to_owned(), by.to_owned()));
            return;
        }
        self.pending.push_back((now, by.to_owned(), command.to_owned()));
    }

    /// A command came from `by` with `nonce`: whether it was taken already (a retry).
    fn took(&mut self, now: Instant, by: &str, nonce: u64) -> bool {
        self.pending.retain(|(_, who, _)| who != by);
        let seen = nonce != 0 && self.accepted.iter().any(|(_, who, n)| who == by && *n == nonce);
        if !seen {
            if self.accepted.len() >= ACCEPTED_MAX {
                self.accepted.pop_front();
            }
            self.accepted.push_back((now, by.to_owned(), nonce));
        }
        seen
    }

    /// The attempts whose command has not come in time are refusals; the line of them, if
    /// one is due (at most one per [`REFUSALS_EVERY`]).
    fn due(&mut self, now: Instant) -> Option<Told> {
        while let Some((at, ..)) = self.pending.front() {
            if now.duration_since(*at) <= REFUSED_AFTER {
                break;
            }
            let (_, by, command) = self.pending.pop_front().expect("front exists");
            self.window.refused += 1;
            self.window.first.get_or_insert((command, by));
        }
        while self.accepted.front().is_some_and(|(at, ..)| now.duration_since(*at) > ACCEPTED_FOR) {
            self.accepted.pop_front();
        }
        let w = &self.window;
        if w.refused + w.untracked == 0 || self.last_line.is_some_and(|at| now.duration_since(at) < REFUSALS_EVERY) {
            return None;
        }
        let (command, by) = w.first.clone().unwrap_or_else(|| ("?".into(), "?".into()));
        Some(Told::Refused { command, by, refused: w.refused, untracked: w.untracked })
    }

    /// The line [`Attempts::due`] gave was told: the next counts from here.
    fn told(&mut self, now: Instant) {
        self.window = Window::default();
        self.last_line = Some(now);
    }
}

/// Failed logins told at most once per [`REFUSALS_EVERY`], with the count since the last line.
#[derive(Default)]
struct Logins {
    told: LoginFailures,
    last_line: Option<Instant>,
}

impl Logins {
    fn due(&self, now: Instant, total: LoginFailures) -> Option<Told> {
        if total.total() == self.told.total()
            || self.last_line.is_some_and(|at| now.duration_since(at) < REFUSALS_EVERY)
        {
            return None;
        }
        let since = LoginFailures {
            unknown_user: total.unknown_user - self.told.unknown_user,
            wrong_password: total.wrong_password - self.told.wrong_password,
            no_credentials: total.no_credentials - self.told.no_credentials,
        };
        Some(Told::LoginsFailed { since, total })
    }

    fn told(&mut self, now: Instant, total: LoginFailures) {
        self.told = total;
        self.last_line = Some(now);
    }
}

/// The beacon's thread: the session, the puts, the command queryable and the attempts.
fn serve(
    config: zenoh::Config,
    name: &Loop,
    rx: &Receiver<Out>,
    commands: &SyncSender<Told>,
    untracked: &AtomicU64,
) -> Result<u64, String> {
    let session = match zenoh::open(config).wait() {
        Ok(session) => session,
        Err(e) => {
            // Nothing will go out: the run is told once, and the queue is emptied until it ends.
            let why = format!("opening the Zenoh session: {}", zenoh_error(e));
            let _ = commands.try_send(Told::Command(RemoteCommand::Unreachable(why.clone())));
            while let Ok(Out::Put(..)) = rx.recv() {}
            return Err(why);
        }
    };
    // Commands are answered on Zenoh's own thread as they come (no polling delay); the run
    // takes them from the channel at its next turn.
    let pending: Arc<std::sync::Mutex<Attempts>> = Arc::default();
    let (p, commands_q, loop_name) = (pending.clone(), commands.clone(), name.name());
    let command_root = name.key("command/");
    let _queryable = session
        .declare_queryable(name.key("command/*"))
        .callback(move |query| {
            // Only a query on one caller's own key is a command: a wild one (`…/*/viewer`,
            // `tightloop/**`) would pass a deny rule it is not wholly inside.
            let key = query.key_expr().as_str().to_owned();
            let Some(by) =
                key.strip_prefix(&command_root).filter(|u| is_literal_chunk(u)).map(|u| bounded(u, NAME_MAX))
            else {
                return;
            };
            let body: Value =
                query.payload().and_then(|p| serde_json::from_slice(&p.to_bytes()).ok()).unwrap_or_default();
            let nonce = body["nonce"].as_u64().unwrap_or(0);
            let answer = match CommandKind::from_json(&body) {
                Ok(kind) => {
                    let seen = p.lock().is_ok_and(|mut p| p.took(Instant::now(), &by, nonce));
                    // A retry of a command already taken is answered, not taken twice.
                    if seen
                        || commands_q.try_send(Told::Command(RemoteCommand::Accepted { kind, by: by.clone() })).is_ok()
                    {
                        json!({"accepted": true, "by": by, "loop": loop_name})
                    } else {
                        json!({"accepted": false, "why": "the run's command queue is full", "loop": loop_name})
                    }
                }
                Err(why) => json!({"accepted": false, "why": bounded(&why, 200), "loop": loop_name}),
            };
            let _ = query.reply(query.key_expr().clone(), answer.to_string()).wait();
        })
        .wait()
        .map_err(zenoh_error)?;
    let p = pending.clone();
    let _attempts = session
        .declare_subscriber(name.key("attempt/*"))
        .callback(move |sample| {
            let by = bounded(&user_of(sample.key_expr().as_str()), NAME_MAX);
            let body: Value = serde_json::from_slice(&sample.payload().to_bytes()).unwrap_or_default();
            let command = bounded(body["command"].as_str().unwrap_or("?"), COMMAND_MAX);
            if let Ok(mut p) = p.lock() {
                p.announce(Instant::now(), &by, &command);
            }
        })
        .wait()
        .map_err(zenoh_error)?;
    let mut published = 0u64;
    let mut logins = Logins::default();
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(Out::Put(topic, payload)) => {
                if session.put(name.key(topic), payload).wait().is_ok() {
                    published += 1;
                }
            }
            Ok(Out::Finish) | Err(RecvTimeoutError::Disconnected) => break,
            Err(RecvTimeoutError::Timeout) => {}
        }
        let now = Instant::now();
        // An attempt whose command has not come: the access control refused it.
        if let Ok(mut p) = pending.lock() {
            untracked.store(p.untracked, Ordering::Relaxed);
            if let Some(line) = p.due(now) {
                // A full channel keeps the count for the next try.
                if commands.try_send(line).is_ok() {
                    p.told(now);
                }
            }
        }
        let total = login_failures();
        if let Some(line) = logins.due(now, total) {
            if commands.try_send(line).is_ok() {
                logins.told(now, total);
            }
        }
    }
    // The last messages (the report) go out before the session closes.
    while let Ok(Out::Put(topic, payload)) = rx.try_recv() {
        if session.put(name.key(topic), payload).wait().is_ok() {
            published += 1;
        }
    }
    let _ = session.close().wait();
    Ok(published)
}

/// The user a command or attempt key names: its last chunk.
fn user_of(key: &str) -> String {
    key.rsplit('/').next().unwrap_or("").to_owned()
}

/// One chunk with no wildcard or special character in it.
fn is_literal_chunk(chunk: &str) -> bool {
    !chunk.is_empty() && !chunk.contains(['/', '*', '$', '?', '#'])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_of_refusals_under_distinct_names_is_one_line_a_second_with_its_count() {
        let t0 = Instant::now();
        let mut a = Attempts::default();
        let mut lines = Vec::new();
        // 20 000 announcements under distinct names within 1 s, none followed by its command;
        // the beacon's thread looks every 100 ms for 4 s.
        let mut next = 0u32;
        for tick in 0..40u64 {
            let now = t0 + Duration::from_millis(tick * 100);
            while next < 20_000 && t0 + Duration::from_micros(u64::from(next) * 50) <= now {
                a.announce(now, &format!("caller-{next}"), "stop");
                next += 1;
            }
            if let Some(line) = a.due(now) {
                lines.push((now, line));
                a.told(now);
            }
        }
        // Lines are at least a second apart, and together count every announcement once.
        assert!(lines.len() <= 4, "{} lines", lines.len());
        assert!(lines.windows(2).all(|w| w[1].0.duration_since(w[0].0) >= REFUSALS_EVERY));
        let (mut refused, mut untracked) = (0, 0);
        for (_, line) in &lines {
            let Told::Refused { refused: r, untracked: u, .. } = line else { panic!("{line:?}") };
            refused += r;
            untracked += u;
        }
        assert_eq!(refused, PENDING_MAX as u64, "each pending announcement refused once");
        assert_eq!(untracked, 20_000 - PENDING_MAX as u64, "the rest counted, not followed");
        assert!(a.pending.len() <= PENDING_MAX);
        let Told::Refused { by, command, .. } = &lines[0].1 else { unreachable!() };
        assert!(by.starts_with("caller-") && command == "stop", "{by} {command}");
    }

    #[test]
    fn a_caller_that_asks_again_is_one_refusal_and_a_command_that_comes_is_none() {
        let t0 = Instant::now();
        let mut a = Attempts::default();
        for i in 0..4u64 {
            a.announce(t0 + Duration::from_millis(i * 500), "viewer", "stop");
        }
        a.announce(t0, "operator", "stop");
        assert!(!a.took(t0 + Duration::from_millis(1), "operator", 7));
        assert!(a.took(t0 + Duration::from_millis(2), "operator", 7), "a retry is answered, not taken twice");
        a.announce(t0 + Duration::from_millis(3), "operator", "stop");
        let line = a.due(t0 + Duration::from_millis(2100)).expect("the viewer's refusal is due");
        assert_eq!(line, Told::Refused { command: "stop".into(), by: "viewer".into(), refused: 1, untracked: 0 });
        a.told(t0 + Duration::from_millis(2100));
        assert_eq!(a.due(t0 + Duration::from_millis(5000)), None);
    }

    #[test]
    fn failed_logins_are_one_line_a_second_with_the_count_since_the_last() {
        let t0 = Instant::now();
        let mut l = Logins::default();
        let total = |n| LoginFailures { wrong_password: n, ..Default::default() };
        assert_eq!(l.due(t0, total(0)), None);
        let Some(Told::LoginsFailed { since, .. }) = l.due(t0, total(3)) else { panic!() };
        assert_eq!(since.wrong_password, 3);
        l.told(t0, total(3));
        assert_eq!(l.due(t0 + Duration::from_millis(500), total(50)), None);
        let Some(Told::LoginsFailed { since, total: all }) = l.due(t0 + REFUSALS_EVERY, total(50)) else { panic!() };
        assert_eq!((since.wrong_password, all.wrong_password), (47, 50));
    }
}
