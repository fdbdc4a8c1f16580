//! The operator's side: `tightloop watch` and `tightloop command`.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use tightloop::scenario::Drill;
use zenoh::Wait;

use crate::keys::{Loop, ROOT};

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

/// What `watch` does.
#[derive(Debug, Clone)]
pub struct WatchOptions {
    /// One JSON line per loop per second instead of the table.
    pub json: bool,
    /// End after this long; None: until interrupted.
    pub seconds: Option<f64>,
}

/// What the watcher knows of one loop.
struct Seen {
    status: Value,
    at: Instant,
    /// CLOCK_MONOTONIC when the status came (on one host, less its `t_ns`: its latency).
    received_ns: u64,
    ended: bool,
    /// The status was stale at the last look and has come back since.
    was_stale: bool,
}

/// Shows every loop it can see, refreshed each second, until `seconds` have passed or the
/// process is interrupted. Returns how many loops it saw.
pub fn watch(args: &ZenohArgs, options: &WatchOptions, stop: &dyn Fn() -> bool) -> anyhow::Result<usize> {
    let session = args.open()?;
    let subscriber = session
        .declare_subscriber(format!("{ROOT}/*/*/**"))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribing to {ROOT}/**: {e}"))?;
    let started = Instant::now();
    let until =
        options.seconds.and_then(|s| Duration::try_from_secs_f64(s.max(0.0)).ok()).and_then(|d| started.checked_add(d));
    let mut loops: BTreeMap<Loop, Seen> = BTreeMap::new();
    let mut next_tick = started + Duration::from_secs(1);
    let mut out = std::io::stdout().lock();
    loop {
        let now = Instant::now();
        if until.is_some_and(|u| now >= u) || stop() {
            break;
        }
        let wait = next_tick.saturating_duration_since(now).min(Duration::from_millis(100));
        if let Ok(Some(sample)) = subscriber.recv_timeout(wait) {
            let Some((name, topic)) = Loop::of_key(sample.key_expr().as_str()) else { continue };
            // A loop is what publishes a run, a status or a report (commands and their
            // announcements name one, but are not one).
            if !matches!(topic, "run" | "status" | "report") {
                continue;
            }
            let body: Value = serde_json::from_slice(&sample.payload().to_bytes()).unwrap_or(Value::Null);
            let seen = loops.entry(name).or_insert_with(|| Seen {
                status: Value::Null,
                at: Instant::now(),
                received_ns: 0,
                ended: false,
                was_stale: false,
            });
            match topic {
                "status" => {
                    seen.status = body;
                    seen.at = Instant::now();
                    seen.received_ns = monotonic_ns();
                }
                "report" => {
                    // The run's last word: its counts as the report has them.
                    seen.ended = true;
                    seen.at = Instant::now();
                    if !seen.status.is_object() {
                        seen.status = json!({});
                    }
                    for (mine, theirs) in [
                        ("k", "last_k"),
                        ("on_time", "answered_on_time"),
                        ("misses", "deadline_misses"),
                        ("skipped", "skipped_cycles"),
                        ("unexplained", "unexplained_misses"),
                        ("phase", "phase"),
                        ("verdict", "verdict"),
                    ] {
                        seen.status[mine] = body[theirs].clone();
                    }
                }
                "run" => seen.ended = false,
                _ => {}
            }
        }
        if Instant::now() < next_tick {
            continue;
        }
        next_tick += Duration::from_secs(1);
        let elapsed = started.elapsed().as_secs_f64();
        let rows: Vec<Value> = loops.iter_mut().map(|(name, seen)| row(name, seen, elapsed)).collect();
        if options.json {
            for r in &rows {
                writeln!(out, "{r}")?;
            }
        } else {
            // The table in place: home, clear, then the rows.
            write!(out, "\x1b[H\x1b[2J{}", table(&rows))?;
        }
        out.flush()?;
    }
    let _ = session.close().wait();
    Ok(loops.len())
}

fn row(name: &Loop, seen: &mut Seen, elapsed: f64) -> Value {
    let age = seen.at.elapsed();
    let stale = !seen.ended && age > STALE_AFTER;
    let back = !stale && seen.was_stale;
    seen.was_stale = stale;
    let s = &seen.status;
    json!({
        "t_s": (elapsed * 10.0).round() / 10.0,
        "loop": name.name(),
        "host": name.host,
        "prefix": name.prefix,
        "state": if seen.ended { "ended" } else if stale { "stale" } else { "live" },
        "back": back,
        "age_s": (age.as_secs_f64() * 10.0).round() / 10.0,
        "phase": s["phase"],
        "k": s["k"],
        "cycles": s["cycles"],
        "on_time": s["on_time"],
        "misses": s["misses"],
        "skipped": s["skipped"],
        "unexplained": s["unexplained"],
        "jitter_p99_ns": s["jitter_p99_ns"],
        "latency_p99_ns": s["latency_p99_ns"],
        "steal_pct": s["steal_pct"],
        "verdict": s["verdict"],
        "status_t_ns": s["t_ns"],
        "received_ns": seen.received_ns,
    })
}

fn table(rows: &[Value]) -> String {
    let mut t = format!(
        "{:<32} {:>6} {:>9} {:>9} {:>7} {:>7} {:>8} {:>9}\n",
        "loop", "state", "k", "on time", "misses", "skipped", "lat p99", "verdict"
    );
    for r in rows {
        let us = |v: &Value| v.as_f64().map_or("-".to_owned(), |ns| format!("{:.0}µs", ns / 1e3));
        let n = |v: &Value| v.as_u64().map_or("-".to_owned(), |n| n.to_string());
        t += &format!(
            "{:<32} {:>6} {:>9} {:>9} {:>7} {:>7} {:>8} {:>9}\n",
            r["loop"].as_str().unwrap_or(""),
            r["state"].as_str().unwrap_or(""),
            n(&r["k"]),
            n(&r["on_time"]),
            n(&r["misses"]),
            n(&r["skipped"]),
            us(&r["latency_p99_ns"]),
            r["verdict"].as_str().unwrap_or("-"),
        );
    }
    if rows.is_empty() {
        t += "(no loop seen yet)\n";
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

/// Sends `kind` to the loop `to` as `user`, and waits up to `timeout` for its answer. First an
/// `attempt` goes out (open to all), so that the run logs a command the access control
/// refuses; then the command itself, on the caller's own key. Returns the run's answer.
pub fn command(args: &ZenohArgs, to: &Loop, user: &str, kind: CommandKind, timeout: Duration) -> anyhow::Result<Value> {
    if user.is_empty() || user.contains(['/', '*', '$', '?', '#']) {
        anyhow::bail!("--as {user:?}: a user name is one key chunk (no `/`, `*`, `$`, `?`, `#`)");
    }
    let session = args.open()?;
    // A session just opened may not have met its peers yet: the command is asked again,
    // every half second, until it is answered or `timeout` has passed.
    let by = Instant::now() + timeout;
    // One nonce for every retry: the run takes the command once however often it is asked.
    let nonce = u64::from(std::process::id()) << 32 | u64::from(monotonic_ns() as u32) | 1;
    let mut body = kind.to_json();
    body["nonce"] = json!(nonce);
    let answer = loop {
        // Announced each round: the first one may go before the session has met its peer.
        let _ = session.put(to.key(&format!("attempt/{user}")), body.to_string()).wait();
        let asked = Instant::now();
        let replies = session
            .get(to.key(&format!("command/{user}")))
            .payload(body.to_string())
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Ok(reply) = replies.recv() {
            match reply.into_result() {
                Ok(sample) => {
                    let mut answer = serde_json::from_slice::<Value>(&sample.payload().to_bytes())?;
                    if let Some(map) = answer.as_object_mut() {
                        map.insert("round_trip_ns".into(), json!(asked.elapsed().as_nanos() as u64));
                    }
                    break Some(answer);
                }
                Err(e) => anyhow::bail!("{}: {}", to.name(), String::from_utf8_lossy(&e.payload().to_bytes())),
            }
        }
        if Instant::now() >= by {
            break None;
        }
    };
    let _ = session.close().wait();
    answer.ok_or_else(|| {
        anyhow::anyhow!(
            "{}: no answer within {} s: the loop's access control refused `{user}` this command, or no such loop is up",
            to.name(),
            timeout.as_secs_f64()
        )
    })
}
