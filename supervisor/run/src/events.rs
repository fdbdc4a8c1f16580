//! The run's event log: the supervisor's own events, the loop processes' (JSON lines they
//! write to stderr with `tracing`, gathered as they come), and the episodes of misses from the
//! accounting, written to DIR/events.jsonl as they come (in time order within each batch).
//! Warnings and errors also reach the terminal as they happen; while the status block owns it,
//! only errors and the warnings an operator must see do (`RUST_LOG` filters what the
//! processes log).

use std::io::{BufReader, Write};
use std::sync::mpsc::{channel, Receiver, Sender};

use serde_json::{json, Value};
use tightloop::contract::monotonic_ns;

use crate::accounting::Accounting;

/// Warnings an operator must see as they happen although the status block owns the
/// terminal: commands from afar, drills, an interruption, the fleet unreachable.
const TOLD_ABOVE_THE_BLOCK: [&str; 5] = ["remote_command", "drill", "interrupted", "zenoh", "hog"];

pub struct Events {
    list: Vec<Value>,
    tx: Sender<Value>,
    rx: Receiver<Value>,
}

impl Default for Events {
    fn default() -> Self {
        let (tx, rx) = channel();
        Self { list: Vec::new(), tx, rx }
    }
}

impl Events {
    /// The supervisor's own event; warnings and errors also go to the terminal.
    pub fn push(&mut self, level: &str, event: &str, fields: Value) {
        let mut e = json!({"t_ns": monotonic_ns(), "process": "supervisor", "level": level, "event": event});
        if let (Some(map), Value::Object(extra)) = (e.as_object_mut(), fields) {
            map.extend(extra);
        }
        // While the status block owns the terminal it shows the warnings' counts; errors are
        // printed above it. Everything stays in the log.
        match (level, tightloop_live::terminal::block_drawn()) {
            ("ERROR", true) => tightloop_live::terminal::say(format!("error: {event}: {e}")),
            // What someone did to the run, or what it did about it, is said above the block.
            ("WARN", true) if TOLD_ABOVE_THE_BLOCK.contains(&event) => {
                tightloop_live::terminal::say(format!("{event}: {e}"))
            }
            (_, true) => {}
            ("ERROR", false) => tracing::error!("{event}: {e}"),
            ("WARN", false) => tracing::warn!("{event}: {e}"),
            _ => tracing::info!("{event}: {e}"),
        }
        self.list.push(e);
    }

    /// Gathers a child's stderr on a thread: JSON event lines into the log (warnings and
    /// errors shown at once), anything else passed through to the terminal. The last lines
    /// are kept in the returned tail, for a report of why the child ended.
    pub fn gather(&self, role: &'static str, stderr: std::process::ChildStderr) -> StderrTail {
        let tx = self.tx.clone();
        let tail = StderrTail::default();
        let kept = tail.clone();
        std::thread::spawn(move || {
            tightloop::contract::text::for_each_line(BufReader::new(stderr), 64 << 10, |line| {
                kept.keep(&line);
                match serde_json::from_str::<Value>(&line) {
                    Ok(Value::Object(mut map)) => {
                        map.insert("t_ns".into(), json!(monotonic_ns()));
                        map.insert("process".into(), json!(role));
                        map.remove("timestamp");
                        let level = map.get("level").and_then(Value::as_str).unwrap_or("");
                        let block = tightloop_live::terminal::block_drawn();
                        // The standby's takeover is the plant's warning an operator must see.
                        let told = map.get("event").and_then(Value::as_str) == Some("takeover");
                        if level == "ERROR" || (level == "WARN" && (!block || told)) {
                            tightloop_live::terminal::say(format!("{role}: {}", Value::Object(map.clone())));
                        }
                        tx.send(Value::Object(map)).is_ok()
                    }
                    // A line of a program's own (a user's law may print anything): escaped.
                    _ => {
                        let words = tightloop::contract::text::bounded(&line, 2048);
                        tightloop_live::terminal::say(format!("{role}: {words}"));
                        true
                    }
                }
            });
        });
        tail
    }

    /// The first and last cycle of every episode of misses or skips the accounting kept, as
    /// events, and how many more there were.
    pub fn add_episodes(&mut self, acc: &Accounting) {
        let more = acc.episodes_total().saturating_sub(acc.episodes.len() as u64);
        if more > 0 {
            self.push("WARN", "more_episodes", json!({"kept": acc.episodes.len(), "not_listed": more}));
        }
        for e in &acc.episodes {
            let fields = json!({
                "cause": e.cause.name(), "skipped": e.skipped, "first_k": e.first_k,
                "last_k": e.first_k + e.cycles - 1, "cycles": e.cycles, "explanation": e.explanation,
            });
            for (at, event) in [(e.start_ns, "episode_begins"), (e.end_ns, "episode_ends")] {
                let mut v = json!({"t_ns": at, "process": "supervisor", "level": "WARN", "event": event});
                if let (Some(map), Value::Object(extra)) = (v.as_object_mut(), fields.clone()) {
                    map.extend(extra);
                }
                self.list.push(v);
            }
        }
    }

    /// The events since the last call (the supervisor's and what the children sent), in time
    /// order; the run writes them out as it goes, so that the log never grows in memory.
    pub fn take(&mut self) -> Vec<Value> {
        self.list.extend(self.rx.try_iter());
        self.list.sort_by_key(|e| e["t_ns"].as_u64().unwrap_or(0));
        std::mem::take(&mut self.list)
    }
}

/// The last lines a child wrote to stderr (its error, where it failed), each cut to a
/// bounded length: what a report quotes of a child that ended early.
#[derive(Clone, Default)]
pub struct StderrTail(std::sync::Arc<std::sync::Mutex<std::collections::VecDeque<String>>>);

impl StderrTail {
    const LINES: usize = 4;
    const CHARS: usize = 300;

    fn keep(&self, line: &str) {
        // A JSON event line says its words in `error` or `message`.
        let words = match serde_json::from_str::<Value>(line) {
            Ok(v) => ["error", "message", "fields"]
                .iter()
                .find_map(|f| v[f].as_str().map(str::to_owned))
                .unwrap_or_else(|| v.to_string()),
            Err(_) => line.to_owned(),
        };
        let words: String = words.chars().take(Self::CHARS).collect();
        if let Ok(mut lines) = self.0.lock() {
            if lines.len() == Self::LINES {
                lines.pop_front();
            }
            lines.push_back(words);
        }
    }

    /// The lines kept, joined, or None if the child said nothing.
    pub fn text(&self) -> Option<String> {
        let lines = self.0.lock().ok()?;
        (!lines.is_empty()).then(|| lines.iter().cloned().collect::<Vec<_>>().join(" | "))
    }
}

/// DIR/events.jsonl, one JSON object per line, written as events come.
pub struct EventLog {
    w: std::io::BufWriter<std::fs::File>,
    path: std::path::PathBuf,
}

impl EventLog {
    pub fn create(path: &std::path::Path) -> anyhow::Result<Self> {
        use anyhow::Context;
        let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        Ok(Self { w: std::io::BufWriter::new(file), path: path.to_owned() })
    }

    pub fn write(&mut self, e: &Value) -> anyhow::Result<()> {
        use anyhow::Context;
        writeln!(self.w, "{e}").with_context(|| format!("writing {}", self.path.display()))
    }

    pub fn finish(mut self) -> anyhow::Result<()> {
        use anyhow::Context;
        self.w.flush().with_context(|| format!("writing {}", self.path.display()))?;
        Ok(())
    }
}
