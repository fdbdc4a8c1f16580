//! A supervised run's side of the fleet: it publishes and answers on a thread of its own.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use zenoh::Wait;

use crate::keys::{host_name, Loop};
use crate::watch::CommandKind;
use crate::ZenohArgs;

/// Messages the queue holds: a status a second and a burst of events fit; a network that
/// takes none drops the rest, counted, and the loop never waits for it.
const QUEUE: usize = 256;
/// An attempt whose command does not arrive within this long was refused on the way.
const REFUSED_AFTER: Duration = Duration::from_secs(2);
/// A refusal is told once per caller in this long: announcements are open to every peer,
/// and a flood of them must not become a flood of log lines.
const REFUSALS_EVERY: Duration = Duration::from_secs(10);

enum Out {
    Put(&'static str, String),
    Finish,
}

/// What the fleet asks of the run, or says about an attempt to.
#[derive(Debug, Clone, PartialEq)]
pub enum RemoteCommand {
    /// A command the access control let through, from the user whose key it came on.
    Accepted { kind: CommandKind, by: String },
    /// A caller said it would send a command (`attempt`), and the command never came: Zenoh's
    /// access control refused it. `by` is what the caller claims to be.
    Refused { command: String, by: String },
    /// The session could not be opened: nothing of this run reaches the fleet.
    Unreachable(String),
}

/// The run's publisher and command queryable, off the loop's path.
pub struct Beacon {
    tx: SyncSender<Out>,
    commands: Receiver<RemoteCommand>,
    dropped: Arc<AtomicU64>,
    thread: Option<JoinHandle<Result<u64, String>>>,
    pub name: Loop,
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
}

impl Beacon {
    /// Starts the beacon of `prefix` on this host. The session opens on the beacon's thread:
    /// the run does not wait for the network.
    pub fn start(args: &ZenohArgs, prefix: &str) -> anyhow::Result<Self> {
        // Checked here, so that a bad flag is one error before the run.
        let config = args.config()?;
        let name = Loop::new(&host_name(), prefix);
        let (tx, rx) = sync_channel(QUEUE);
        let (commands_tx, commands) = sync_channel(64);
        let dropped = Arc::new(AtomicU64::new(0));
        let loop_name = name.clone();
        let thread = std::thread::Builder::new()
            .name("tightloop-zenoh".into())
            .spawn(move || serve(config, &loop_name, &rx, &commands_tx))?;
        Ok(Self { tx, commands, dropped, thread: Some(thread), name })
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

    /// Commands and refusals that came since the last look.
    pub fn commands(&self) -> Vec<RemoteCommand> {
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
        report
    }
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

/// Commands announced (`attempt`) and not yet come, and those that came: who and when.
#[derive(Default)]
struct Attempts {
    pending: Vec<(Instant, String, String)>,
    /// Commands taken: when, from whom, and their nonce (a retry is not taken twice).
    accepted: Vec<(Instant, String, u64)>,
    /// Refusals told, per caller.
    told: Vec<(Instant, String)>,
}

/// The beacon's thread: the session, the puts, the command queryable and the attempts.
fn serve(
    config: zenoh::Config,
    name: &Loop,
    rx: &Receiver<Out>,
    commands: &SyncSender<RemoteCommand>,
) -> Result<u64, String> {
    let session = match zenoh::open(config).wait() {
        Ok(session) => session,
        Err(e) => {
            // Nothing will go out: the run is told once, and the queue is emptied until it ends.
            let why = format!("opening the Zenoh session: {e}");
            let _ = commands.try_send(RemoteCommand::Unreachable(why.clone()));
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
            let Some(by) = key.strip_prefix(&command_root).filter(|u| is_literal_chunk(u)).map(str::to_owned) else {
                return;
            };
            let body: Value =
                query.payload().and_then(|p| serde_json::from_slice(&p.to_bytes()).ok()).unwrap_or_default();
            let nonce = body["nonce"].as_u64().unwrap_or(0);
            let answer = match CommandKind::from_json(&body) {
                Ok(kind) => {
                    let mut seen = false;
                    if let Ok(mut p) = p.lock() {
                        p.pending.retain(|(_, who, _)| who != &by);
                        seen = nonce != 0 && p.accepted.iter().any(|(_, who, n)| who == &by && *n == nonce);
                        p.accepted.push((Instant::now(), by.clone(), nonce));
                    }
                    // A retry of a command already taken is answered, not taken twice.
                    if seen || commands_q.try_send(RemoteCommand::Accepted { kind, by: by.clone() }).is_ok() {
                        json!({"accepted": true, "by": by, "loop": loop_name})
                    } else {
                        json!({"accepted": false, "why": "the run's command queue is full", "loop": loop_name})
                    }
                }
                Err(why) => json!({"accepted": false, "why": why, "loop": loop_name}),
            };
            let _ = query.reply(query.key_expr().clone(), answer.to_string()).wait();
        })
        .wait()
        .map_err(|e| e.to_string())?;
    let p = pending.clone();
    let _attempts = session
        .declare_subscriber(name.key("attempt/*"))
        .callback(move |sample| {
            let by = user_of(sample.key_expr().as_str());
            let body: Value = serde_json::from_slice(&sample.payload().to_bytes()).unwrap_or_default();
            if let Ok(mut p) = p.lock() {
                // The command may have overtaken its own announcement.
                if !p.accepted.iter().any(|(_, who, _)| who == &by) {
                    p.pending.push((Instant::now(), by, body["command"].as_str().unwrap_or("?").to_owned()));
                }
            }
        })
        .wait()
        .map_err(|e| e.to_string())?;
    let mut published = 0u64;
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
        // An attempt whose command has not come: the access control refused it.
        if let Ok(mut p) = pending.lock() {
            let now = Instant::now();
            let Attempts { pending, accepted, told } = &mut *p;
            for (_, by, command) in pending.iter().filter(|(at, ..)| now.duration_since(*at) > REFUSED_AFTER) {
                if !told.iter().any(|(_, who)| who == by) {
                    told.push((now, by.clone()));
                    let _ = commands.try_send(RemoteCommand::Refused { command: command.clone(), by: by.clone() });
                }
            }
            pending.retain(|(at, ..)| now.duration_since(*at) <= REFUSED_AFTER);
            accepted.retain(|(at, ..)| now.duration_since(*at) <= REFUSALS_EVERY);
            told.retain(|(at, _)| now.duration_since(*at) <= REFUSALS_EVERY);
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
