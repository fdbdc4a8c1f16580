//! The operator's side: `tightloop watch` and `tightloop command`.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use tightloop::scenario::Drill;
use zenoh::Wait;

use crate::keys::{Loop, ROOT};
use crate::text::{bounded, printable, zenoh_error};

/// CLOCK_MONOTONIC, ns: the clock of the status's `t_ns`.
fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}
use crate::ZenohArgs;

/// A loop is stale when its status, due every second, has not come for this long.
pub const STALE_AFTER: Duration = Duration::from_millis(1500);
/// Loops the watcher keeps, at most; more are counted and not shown.
pub const LOOPS_MAX: usize = 256;
/// A loop silent this long makes room for a new one when [`LOOPS_MAX`] are kept.
const EVICT_AFTER: Duration = Duration::from_secs(30);
/// A message larger than this is not read (a report is some kilobytes).
const PAYLOAD_MAX: usize = 1 << 20;
/// A host or a prefix longer than this (bytes of its key chunk) is not a loop of ours.
const CHUNK_MAX: usize = 255;
/// What is shown of a loop's name, and of a word a loop sends (phase, verdict).
const NAME_SHOWN: usize = 128;
const WORD_SHOWN: usize = 32;
/// Distinct loops not kept are counted up to this many.
const UNKEPT_COUNTED: usize = 4096;

/// What `watch` does.
#[derive(Debug, Clone)]
pub struct WatchOptions {
    /// One JSON line per loop per second instead of the table.
    pub json: bool,
    /// End after this long; None: until interrupted.
    pub seconds: Option<f64>,
}

/// A loop's status, as far as it can be read: numbers only where numbers are due, words cut
/// and escaped.
#[derive(Debug, Clone, Default, PartialEq)]
struct Status {
    t_ns: Option<u64>,
    k: Option<u64>,
    cycles: Option<u64>,
    on_time: Option<u64>,
    misses: Option<u64>,
    skipped: Option<u64>,
    unexplained: Option<u64>,
    jitter_p99_ns: Option<u64>,
    latency_p99_ns: Option<u64>,
    steal_pct: Option<f64>,
    phase: Option<String>,
}

impl Status {
    fn of(v: &Value) -> Self {
        Self {
            t_ns: v["t_ns"].as_u64(),
            k: v["k"].as_u64(),
            cycles: v["cycles"].as_u64(),
            on_time: v["on_time"].as_u64(),
            misses: v["misses"].as_u64(),
            skipped: v["skipped"].as_u64(),
            unexplained: v["unexplained"].as_u64(),
            jitter_p99_ns: v["jitter_p99_ns"].as_u64(),
            latency_p99_ns: v["latency_p99_ns"].as_u64(),
            steal_pct: v["steal_pct"].as_f64().filter(|s| s.is_finite()),
            phase: word(&v["phase"]),
        }
    }
}

/// A loop's report, as far as it can be read.
#[derive(Debug, Clone, Default, PartialEq)]
struct Reported {
    k: Option<u64>,
    on_time: Option<u64>,
    misses: Option<u64>,
    skipped: Option<u64>,
    unexplained: Option<u64>,
    phase: Option<String>,
    verdict: Option<String>,
}

impl Reported {
    fn of(v: &Value) -> Self {
        Self {
            k: v["last_k"].as_u64(),
            on_time: v["answered_on_time"].as_u64(),
            misses: v["deadline_misses"].as_u64(),
            skipped: v["skipped_cycles"].as_u64(),
            unexplained: v["unexplained_misses"].as_u64(),
            phase: word(&v["phase"]),
            verdict: word(&v["verdict"]),
        }
    }
}

/// A string a peer sent, escaped and cut to [`WORD_SHOWN`]; None for anything else.
fn word(v: &Value) -> Option<String> {
    v.as_str().map(|s| bounded(s, WORD_SHOWN))
}

/// What the watcher knows of one loop.
struct Seen {
    status: Status,
    /// When the last status came (None: none yet).
    status_at: Option<Instant>,
    /// When the loop was first heard of, and last.
    first_at: Instant,
    heard_at: Instant,
    /// CLOCK_MONOTONIC when the status came (on one host, less its `t_ns`: its latency).
    received_ns: u64,
    /// The run's report, if one came since its `run`.
    report: Option<Reported>,
    /// A status came after the report: the report and the status cannot both be the run's,
    /// and the report no longer ends the loop.
    contested: bool,
    /// The status was stale at the last look and has come back since.
    was_stale: bool,
}

impl Seen {
    fn new(now: Instant) -> Self {
        Self {
            status: Status::default(),
            status_at: None,
            first_at: now,
            heard_at: now,
            received_ns: 0,
            report: None,
            contested: false,
            was_stale: false,
        }
    }

    /// Ended: a report came, and no status after it.
    fn ended(&self) -> bool {
        self.report.is_some() && !self.contested
    }
}

/// Every loop the watcher has heard of, bounded, and the count of what it did not keep.
#[derive(Default)]
struct Watcher {
    loops: BTreeMap<Loop, Seen>,
    /// Hashes of the loops not kept (to count them), up to [`UNKEPT_COUNTED`].
    unkept: std::collections::HashSet<u64>,
    /// Messages from loops not kept, too large, or not ours to read.
    unkept_messages: u64,
    oversized: u64,
}

impl Watcher {
    /// One message on `key`.
    fn on_sample(&mut self, key: &str, payload: &[u8], now: Instant, received_ns: u64) {
        let Some((name, topic)) = Loop::of_key(key) else { return };
        // A loop is what publishes a run, a status or a report (commands and their
        // announcements name one, but are not one).
        if !matches!(topic, "run" | "status" | "report") {
            return;
        }
        if name.host.len() > CHUNK_MAX || name.prefix.len() > CHUNK_MAX {
            self.unkept_messages += 1;
            return;
        }
        if payload.len() > PAYLOAD_MAX {
            self.oversized += 1;
            return;
        }
        if !self.loops.contains_key(&name) && !self.make_room(now) {
            self.unkept_messages += 1;
            if self.unkept.len() < UNKEPT_COUNTED {
                use std::hash::BuildHasher as _;
                // One hasher state for the process: a name hashes the same each time.
                static STATE: std::sync::OnceLock<std::collections::hash_map::RandomState> = std::sync::OnceLock::new();
                self.unkept.insert(STATE.get_or_init(Default::default).hash_one(&name));
            }
            return;
        }
        let body: Value = serde_json::from_slice(payload).unwrap_or(Value::Null);
        let seen = self.loops.entry(name).or_insert_with(|| Seen::new(now));
        seen.heard_at = now;
        match topic {
            "status" => {
                seen.status = Status::of(&body);
                seen.status_at = Some(now);
                seen.received_ns = received_ns;
                // A report ends a loop only if no status follows it.
                if seen.report.is_some() {
                    seen.contested = true;
                }
            }
            "report" => {
                seen.report = Some(Reported::of(&body));
                seen.contested = false;
            }
            // A new run on the prefix: what was reported before is of the last one.
            "run" => {
                seen.report = None;
                seen.contested = false;
            }
            _ => {}
        }
    }

    /// Room for one more loop: true if there is, or once the loop silent the longest (over
    /// [`EVICT_AFTER`]) has made room.
    fn make_room(&mut self, now: Instant) -> bool {
        if self.loops.len() < LOOPS_MAX {
            return true;
        }
        let oldest = self.loops.iter().min_by_key(|(_, s)| s.heard_at).map(|(l, s)| (l.clone(), s.heard_at));
        match oldest {
            Some((name, heard)) if now.duration_since(heard) > EVICT_AFTER => {
                self.loops.remove(&name);
                true
            }
            _ => false,
        }
    }

    /// One row per loop kept.
    fn rows(&mut self, now: Instant, elapsed: f64) -> Vec<Value> {
        self.loops.iter_mut().map(|(name, seen)| row(name, seen, now, elapsed)).collect()
    }

    /// What was not kept, where anything was not.
    fn notice(&self, elapsed: f64) -> Option<Value> {
        (self.unkept_messages + self.oversized > 0).then(|| {
            json!({
                "t_s": (elapsed * 10.0).round() / 10.0,
                "notice": format!("the watch keeps {LOOPS_MAX} loops and reads messages up to {} KiB", PAYLOAD_MAX / 1024),
                "loops_not_kept": self.unkept.len(),
                "loops_not_kept_capped": self.unkept.len() >= UNKEPT_COUNTED,
                "messages_not_kept": self.unkept_messages,
                "messages_too_large": self.oversized,
            })
        })
    }
}

/// Shows every loop it can see, refreshed each second, until `seconds` have passed or the
/// process is interrupted. Returns how many loops it saw.
pub fn watch(args: &ZenohArgs, options: &WatchOptions, stop: &dyn Fn() -> bool) -> anyhow::Result<usize> {
    let session = args.open()?;
    let subscriber = session
        .declare_subscriber(format!("{ROOT}/*/*/**"))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {ROOT}/**: {}", zenoh_error(e)))?;
    let started = Instant::now();
    let until =
        options.seconds.and_then(|s| Duration::try_from_secs_f64(s.max(0.0)).ok()).and_then(|d| started.checked_add(d));
    let mut watcher = Watcher::default();
    let mut next_tick = started + Duration::from_secs(1);
    let mut out = std::io::stdout().lock();
    loop {
        let now = Instant::now();
        if until.is_some_and(|u| now >= u) || stop() {
            break;
        }
        let wait = next_tick.saturating_duration_since(now).min(Duration::from_millis(100));
        if let Ok(Some(sample)) = subscriber.recv_timeout(wait) {
            let payload = sample.payload();
            // Not copied to be read when it is too large to be read.
            if payload.len() > PAYLOAD_MAX {
                watcher.oversized += 1;
            } else {
                watcher.on_sample(sample.key_expr().as_str(), &payload.to_bytes(), Instant::now(), monotonic_ns());
            }
        }
        if Instant::now() < next_tick {
            continue;
        }
        next_tick += Duration::from_secs(1);
        let elapsed = started.elapsed().as_secs_f64();
        let rows = watcher.rows(Instant::now(), elapsed);
        let notice = watcher.notice(elapsed);
        if options.json {
            for r in rows.iter().chain(&notice) {
                writeln!(out, "{r}")?;
            }
        } else {
            // The table in place: home, clear, then the rows.
            write!(out, "\x1b[H\x1b[2J{}", table(&rows, notice.as_ref()))?;
        }
        out.flush()?;
    }
    let _ = session.close().wait();
    Ok(watcher.loops.len())
}

fn row(name: &Loop, seen: &mut Seen, now: Instant, elapsed: f64) -> Value {
    let age = now.saturating_duration_since(seen.heard_at);
    let status_age = now.saturating_duration_since(seen.status_at.unwrap_or(seen.first_at));
    let ended = seen.ended();
    let stale = !ended && status_age > STALE_AFTER;
    let back = !stale && seen.was_stale;
    seen.was_stale = stale;
    let s = &seen.status;
    // Ended: the counts as the report has them. Otherwise the status's, and no verdict.
    let r = seen.report.as_ref().filter(|_| ended);
    let pick = |reported: Option<u64>, status: Option<u64>| if r.is_some() { reported } else { status };
    json!({
        "t_s": (elapsed * 10.0).round() / 10.0,
        "loop": bounded(&name.name(), NAME_SHOWN),
        "host": bounded(&name.host, NAME_SHOWN),
        "prefix": bounded(&name.prefix, NAME_SHOWN),
        "state": if ended { "ended" } else if stale { "stale" } else { "live" },
        "back": back,
        // A report came and the status still comes: the report is not taken.
        "contested": seen.contested,
        "age_s": (age.as_secs_f64() * 10.0).round() / 10.0,
        "phase": if let Some(r) = r { r.phase.clone() } else { s.phase.clone() },
        "k": pick(r.and_then(|r| r.k), s.k),
        "cycles": s.cycles,
        "on_time": pick(r.and_then(|r| r.on_time), s.on_time),
        "misses": pick(r.and_then(|r| r.misses), s.misses),
        "skipped": pick(r.and_then(|r| r.skipped), s.skipped),
        "unexplained": pick(r.and_then(|r| r.unexplained), s.unexplained),
        "jitter_p99_ns": s.jitter_p99_ns,
        "latency_p99_ns": s.latency_p99_ns,
        "steal_pct": s.steal_pct,
        // The loop's own word: the watcher cannot check it.
        "verdict": r.and_then(|r| r.verdict.clone()),
        "verdict_by": if r.is_some() { Value::from("the loop's report") } else { Value::Null },
        "status_t_ns": s.t_ns,
        "received_ns": seen.received_ns,
    })
}

fn table(rows: &[Value], notice: Option<&Value>) -> String {
    let mut t = format!(
        "{:<32} {:>7} {:>9} {:>9} {:>7} {:>7} {:>8} {:>9}\n",
        "loop", "state", "k", "on time", "misses", "skipped", "lat p99", "verdict*"
    );
    // Every string in a row is escaped already (printable): a peer's name cannot reach the
    // terminal raw.
    let text = |v: &Value| v.as_str().map_or_else(|| "-".to_owned(), |s| printable(s).into_owned());
    let mut contested = false;
    for r in rows {
        let us = |v: &Value| v.as_f64().map_or("-".to_owned(), |ns| format!("{:.0}µs", ns / 1e3));
        let n = |v: &Value| v.as_u64().map_or("-".to_owned(), |n| n.to_string());
        let mut state = text(&r["state"]);
        if r["contested"] == true {
            state.push('!');
            contested = true;
        }
        t += &format!(
            "{:<32} {:>7} {:>9} {:>9} {:>7} {:>7} {:>8} {:>9}\n",
            text(&r["loop"]),
            state,
            n(&r["k"]),
            n(&r["on_time"]),
            n(&r["misses"]),
            n(&r["skipped"]),
            us(&r["latency_p99_ns"]),
            text(&r["verdict"]),
        );
    }
    if rows.is_empty() {
        t += "(no loop seen yet)\n";
    }
    t += "* as the loop's own report says: the watch cannot check it\n";
    if contested {
        t += "! a report said this loop ended, and its status still comes: one of the two is not the run's\n";
    }
    if let Some(n) = notice {
        t += &format!(
            "{} more loops not shown{} ({} messages): {}; {} messages too large to read\n",
            n["loops_not_kept"],
            if n["loops_not_kept_capped"] == true { " or more" } else { "" },
            n["messages_not_kept"],
            text(&n["notice"]),
            n["messages_too_large"],
        );
    }
    t
}

/// A command a caller may send a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CommandKind {
    /// Stop now: the plant stops safely, and the report says who stopped it.
    Stop,
    /// Switch the disturbance case from the next cycle on.
    SetCase(u32),
    /// Start a drill now (`KIND[:ARG]`): the run sets its time to the cycle it is injected at.
    Drill(Drill),
}

impl CommandKind {
    pub fn to_json(self) -> Value {
        match self {
            CommandKind::Stop => json!({"command": "stop"}),
            CommandKind::SetCase(case) => json!({"command": "set-case", "case": case}),
            CommandKind::Drill(d) => json!({"command": "drill", "drill": d.action()}),
        }
    }

    pub fn from_json(v: &Value) -> Result<Self, String> {
        match v["command"].as_str() {
            Some("stop") => Ok(CommandKind::Stop),
            Some("set-case") => match v["case"].as_u64() {
                Some(case @ 1..=3) => Ok(CommandKind::SetCase(case as u32)),
                _ => Err(format!("set-case needs a case of 1, 2 or 3, not {}", v["case"])),
            },
            Some("drill") => match v["drill"].as_str() {
                Some(spec) => Drill::parse_now(spec).map(CommandKind::Drill),
                None => Err(format!("drill needs a drill as KIND[:ARG], not {}", v["drill"])),
            },
            _ => Err(format!("no such command: {v} (stop, set-case, drill)")),
        }
    }
}

/// A command is asked again this often until answered (a session just opened may not have
/// met its peers yet), and never more often: an access control that refuses answers nothing
/// within a millisecond, and a peer that is not there at once.
pub const RETRY_EVERY: Duration = Duration::from_millis(500);
/// An answer larger than this is not read.
const ANSWER_MAX: usize = 64 * 1024;

/// Sends `kind` to the loop `to` as `user`, and waits up to `timeout` for its answer. First an
/// `attempt` goes out (open to all), so that the run logs a command the access control
/// refuses; then the command itself, on the caller's own key. It asks at most every
/// [`RETRY_EVERY`], and for at most `timeout` in all. Returns the run's answer, every string
/// in it [`printable`] and cut.
pub fn command(args: &ZenohArgs, to: &Loop, user: &str, kind: CommandKind, timeout: Duration) -> anyhow::Result<Value> {
    if user.is_empty() || user.contains(['/', '*', '$', '?', '#']) || user.chars().any(char::is_control) {
        anyhow::bail!(
            "--as {}: a user name is one key chunk (no `/`, `*`, `$`, `?`, `#`, no control characters)",
            printable(user)
        );
    }
    // The timeout counts from here: opening the session is part of it.
    let by = Instant::now() + timeout;
    let session = args.open()?;
    // One nonce for every retry: the run takes the command once however often it is asked.
    let nonce = u64::from(std::process::id()) << 32 | u64::from(monotonic_ns() as u32) | 1;
    let mut body = kind.to_json();
    body["nonce"] = json!(nonce);
    let mut tries = 0u32;
    let answer = loop {
        let round = Instant::now();
        let left = by.saturating_duration_since(round);
        if left.is_zero() {
            break Ok(None);
        }
        tries += 1;
        // Announced each round: the first one may go before the session has met its peer.
        let _ = session.put(to.key(&format!("attempt/{user}")), body.to_string()).wait();
        let asked = Instant::now();
        let replies = match session
            .get(to.key(&format!("command/{user}")))
            .payload(body.to_string())
            .timeout(left.min(RETRY_EVERY))
            .wait()
        {
            Ok(replies) => replies,
            Err(e) => break Err(anyhow::anyhow!("asking {}: {}", printable(&to.name()), zenoh_error(e))),
        };
        if let Ok(reply) = replies.recv() {
            let round_trip = asked.elapsed();
            break match reply.into_result() {
                Ok(sample) => answer_of(&sample.payload().to_bytes(), round_trip).map(Some),
                Err(e) => Err(anyhow::anyhow!(
                    "{}: the loop answered an error: {}",
                    printable(&to.name()),
                    bounded(&String::from_utf8_lossy(&e.payload().to_bytes()), 200)
                )),
            };
        }
        // No answer (none yet, or none coming): the next round is due a half second after
        // this one began, and not after `timeout`.
        std::thread::sleep((round + RETRY_EVERY).min(by).saturating_duration_since(Instant::now()));
    };
    let _ = session.close().wait();
    answer?.ok_or_else(|| {
        anyhow::anyhow!(
            "{}: no answer within {} s ({tries} tries, one each {} s): the loop's access control refused `{}` this command, or no such loop is up",
            printable(&to.name()),
            timeout.as_secs_f64(),
            RETRY_EVERY.as_secs_f64(),
            printable(user)
        )
    })
}

/// The run's answer, as the caller prints it: JSON, at most [`ANSWER_MAX`], every string in
/// it escaped and cut, with the round trip added.
fn answer_of(bytes: &[u8], round_trip: Duration) -> anyhow::Result<Value> {
    if bytes.len() > ANSWER_MAX {
        anyhow::bail!("the answer has {} bytes, more than an answer has ({} KiB)", bytes.len(), ANSWER_MAX / 1024);
    }
    let answer = serde_json::from_slice::<Value>(bytes)
        .map_err(|e| anyhow::anyhow!("the answer is not JSON: {}", printable(&e.to_string())))?;
    let mut answer = tame(answer, 0);
    if let Some(map) = answer.as_object_mut() {
        map.insert("round_trip_ns".into(), json!(round_trip.as_nanos() as u64));
    }
    Ok(answer)
}

/// `v` with every string (keys too) escaped and cut to 200 characters, at most 64 entries
/// per array or object, and nothing deeper than 8 levels.
fn tame(v: Value, depth: usize) -> Value {
    match v {
        Value::String(s) => Value::String(bounded(&s, 200)),
        Value::Array(a) if depth < 8 => Value::Array(a.into_iter().take(64).map(|v| tame(v, depth + 1)).collect()),
        Value::Object(o) if depth < 8 => {
            Value::Object(o.into_iter().take(64).map(|(k, v)| (bounded(&k, 64), tame(v, depth + 1))).collect())
        }
        Value::Array(_) | Value::Object(_) => Value::String("…".into()),
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(k: u64) -> Vec<u8> {
        json!({"t_ns": 1, "phase": "loop", "k": k, "cycles": 1000, "on_time": k, "misses": 0, "skipped": 0})
            .to_string()
            .into_bytes()
    }

    fn report(verdict: &str) -> Vec<u8> {
        json!({"last_k": 999, "answered_on_time": 1000, "deadline_misses": 0, "skipped_cycles": 0,
            "unexplained_misses": 0, "phase": "done", "verdict": verdict})
        .to_string()
        .into_bytes()
    }

    fn is_raw(c: char) -> bool {
        c.is_control() && c != '\n'
    }

    #[test]
    fn a_peers_escape_sequences_never_reach_the_terminal_raw() {
        let mut w = Watcher::default();
        let t0 = Instant::now();
        // A key chunk with an OSC window title and a screen clear, a C1 CSI in the phase.
        let key = "tightloop/evil\x1b]0;owned\x07/p\x1b[2J/status";
        let body = json!({"k": 1, "phase": "loop\u{9b}2J\x1b[31m", "verdict": "x"}).to_string();
        w.on_sample(key, body.as_bytes(), t0, 0);
        let rows = w.rows(t0, 1.0);
        assert_eq!(rows.len(), 1);
        let line = rows[0].to_string();
        let text = table(&rows, None);
        for shown in [&line, &text] {
            assert!(!shown.chars().any(is_raw), "{shown:?}");
        }
        assert!(text.contains("evil\\x1b]0;owned\\x07/p\\x1b[2J"), "{text}");
        assert_eq!(rows[0]["phase"], "loop\\u{9b}2J\\x1b[31m");
    }

    #[test]
    fn what_a_peer_sends_is_kept_bounded_numbers_as_numbers() {
        let mut w = Watcher::default();
        let t0 = Instant::now();
        let body = json!({"k": {"nested": vec![1; 1000]}, "phase": "p".repeat(10_000), "misses": "many"}).to_string();
        w.on_sample("tightloop/h/p/status", body.as_bytes(), t0, 0);
        let r = &w.rows(t0, 1.0)[0];
        assert!(r["k"].is_null() && r["misses"].is_null(), "{r}");
        assert_eq!(r["phase"].as_str().unwrap().chars().count(), WORD_SHOWN + 1, "cut, with an ellipsis");
        // Too large to read, or a name too long to be one of ours: counted, not kept.
        w.on_sample("tightloop/h/q/status", &vec![b' '; PAYLOAD_MAX + 1], t0, 0);
        w.on_sample(&format!("tightloop/{}/p/status", "h".repeat(CHUNK_MAX + 1)), &status(1), t0, 0);
        assert_eq!(w.loops.len(), 1);
        let n = w.notice(1.0).unwrap();
        assert_eq!((n["messages_too_large"].as_u64(), n["messages_not_kept"].as_u64()), (Some(1), Some(1)), "{n}");
    }

    #[test]
    fn the_watch_keeps_a_bounded_number_of_loops_and_counts_the_rest() {
        let mut w = Watcher::default();
        let t0 = Instant::now();
        for i in 0..2000 {
            w.on_sample(&format!("tightloop/fake/{i}/status"), &status(1), t0, 0);
        }
        // Twice from the same loop not kept: one loop, two messages.
        w.on_sample("tightloop/fake/1999/status", &status(2), t0, 0);
        assert_eq!(w.loops.len(), LOOPS_MAX);
        let n = w.notice(1.0).unwrap();
        assert_eq!(n["loops_not_kept"], 2000 - LOOPS_MAX);
        assert_eq!(n["messages_not_kept"], 2000 - LOOPS_MAX + 1);
        assert!(table(&w.rows(t0, 1.0), Some(&n)).contains("1744 more loops not shown"));
        // A loop silent for long makes room for a new one; one heard lately does not.
        let later = t0 + EVICT_AFTER + Duration::from_secs(1);
        w.on_sample("tightloop/fake/0/status", &status(3), later, 0);
        w.on_sample("tightloop/real/arm/status", &status(1), later, 0);
        assert!(w.loops.contains_key(&Loop::new("real", "arm")));
        assert!(w.loops.contains_key(&Loop::new("fake", "0")));
        assert_eq!(w.loops.len(), LOOPS_MAX);
    }

    #[test]
    fn a_report_ends_a_loop_only_if_no_status_follows_it() {
        let mut w = Watcher::default();
        let t0 = Instant::now();
        let at = |ms| t0 + Duration::from_millis(ms);
        let name = Loop::new("h", "p");
        w.on_sample("tightloop/h/p/status", &status(100), at(0), 0);
        // A fake report, while the run is live.
        w.on_sample("tightloop/h/p/report", &report("pass"), at(100), 0);
        let r = w.rows(at(200), 1.0).remove(0);
        assert_eq!((r["state"].as_str(), r["verdict"].as_str()), (Some("ended"), Some("pass")), "{r}");
        assert_eq!(r["verdict_by"], "the loop's report");
        // The run's next status: the report is not taken.
        w.on_sample("tightloop/h/p/status", &status(1100), at(1000), 0);
        let r = w.rows(at(1100), 2.0).remove(0);
        assert_eq!(r["state"], "live", "{r}");
        assert_eq!(r["contested"], true);
        assert!(r["verdict"].is_null(), "{r}");
        assert_eq!(r["k"], 1100);
        assert!(table(&[r], None).contains("live!"));
        // A new run on the prefix, then its real end: ended, and never stale afterwards.
        w.on_sample("tightloop/h/p/run", b"{}", at(2000), 0);
        w.on_sample("tightloop/h/p/status", &status(10), at(2100), 0);
        w.on_sample("tightloop/h/p/report", &report("fail"), at(2200), 0);
        let r = w.rows(at(60_000), 3.0).remove(0);
        assert_eq!((r["state"].as_str(), r["verdict"].as_str()), (Some("ended"), Some("fail")), "{r}");
        assert_eq!((r["contested"].as_bool(), r["k"].as_u64()), (Some(false), Some(999)));
        assert!(w.loops.contains_key(&name));
    }

    #[test]
    fn an_answer_is_escaped_and_bounded() {
        let raw = json!({"accepted": false, "why": "no\x1b]0;t\x07", "loop": "h/p", "x": vec!["a"; 1000]}).to_string();
        let a = answer_of(raw.as_bytes(), Duration::from_micros(700)).unwrap();
        assert!(!a.to_string().chars().any(is_raw));
        assert_eq!(a["why"], "no\\x1b]0;t\\x07");
        assert_eq!(a["x"].as_array().unwrap().len(), 64);
        assert_eq!(a["round_trip_ns"], 700_000);
        assert!(answer_of(&vec![b' '; ANSWER_MAX + 1], Duration::ZERO).is_err());
    }

    /// A free TCP port on 127.0.0.1 (free when looked at).
    fn free_port() -> u16 {
        std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
    }

    #[test]
    fn command_asks_at_most_every_half_second_when_nothing_answers() {
        use std::sync::atomic::{AtomicU64, Ordering};
        use std::sync::Arc;
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let run = ZenohArgs { listen: vec![endpoint.clone()], ..Default::default() }.open().unwrap();
        // A run whose access control lets nothing through answers at once with nothing: a
        // queryable that drops every query unanswered does the same.
        let (queries, attempts) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
        let q = queries.clone();
        let _queryable = run
            .declare_queryable("tightloop/h/p/command/*")
            .callback(move |_query| {
                q.fetch_add(1, Ordering::Relaxed);
            })
            .wait()
            .unwrap();
        let a = attempts.clone();
        let _subscriber = run
            .declare_subscriber("tightloop/h/p/attempt/*")
            .callback(move |_| {
                a.fetch_add(1, Ordering::Relaxed);
            })
            .wait()
            .unwrap();
        let caller = ZenohArgs { connect: vec![endpoint], ..Default::default() };
        let started = Instant::now();
        let e = command(&caller, &Loop::new("h", "p"), "mallory", CommandKind::Stop, Duration::from_millis(1600))
            .unwrap_err()
            .to_string();
        let took = started.elapsed();
        std::thread::sleep(Duration::from_millis(200));
        let (queries, attempts) = (queries.load(Ordering::Relaxed), attempts.load(Ordering::Relaxed));
        assert!(took >= Duration::from_millis(1500) && took < Duration::from_millis(2600), "{took:?}");
        assert!(queries <= 4 && attempts <= 4, "{queries} queries, {attempts} announcements in 1.6 s");
        assert!(queries >= 2, "it did ask again: {queries}");
        assert!(e.contains("no answer within 1.6 s") && e.contains("tries"), "{e}");
        let _ = run.close().wait();
    }

    #[test]
    fn command_against_nothing_listening_asks_at_most_every_half_second_and_stops_at_its_timeout() {
        let caller = ZenohArgs { connect: vec![format!("tcp/127.0.0.1:{}", free_port())], ..Default::default() };
        let started = Instant::now();
        let e = command(&caller, &Loop::new("h", "p"), "u", CommandKind::Stop, Duration::from_millis(1200))
            .unwrap_err()
            .to_string();
        let took = started.elapsed();
        assert!(took >= Duration::from_millis(1100) && took < Duration::from_millis(2200), "{took:?}");
        let tries: u32 = e.split(" tries").next().and_then(|s| s.rsplit('(').next()).unwrap().parse().unwrap();
        assert!((2..=3).contains(&tries), "{tries} tries in 1.2 s: {e}");
    }
}
