//! The terminal while a run goes: one status block redrawn in place (10 times a second), or,
//! without a terminal or with `--quiet`, one plain line every [`LINE_EVERY`]. The events still
//! go to events.jsonl and run.mcap in full; while the block is drawn, warnings reach the
//! terminal only through it, and errors are printed above it.

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The run at a glance: what the block shows.
#[derive(Debug, Clone, Default)]
pub struct Glance {
    /// What runs: law, rate, prefix.
    pub title: String,
    pub k: u64,
    pub cycles: u64,
    pub elapsed_s: f64,
    pub on_time: u64,
    pub misses: u64,
    pub skipped: u64,
    pub lost: u64,
    pub unexplained: u64,
    pub longest_misses_in_a_row: u64,
    pub longest_skipped_in_a_row: u64,
    /// The newest episode of misses or skips: its cause, first cycle and length.
    pub latest_episode: Option<(String, u64, u64)>,
    /// Whether the newest accounted cycle was on time.
    pub on_time_now: bool,
    /// The largest steal of the loop's cores so far, % of the time.
    pub steal_pct: Option<f64>,
    pub jitter_p99_ns: u64,
    pub latency_p99_ns: u64,
    pub case: u32,
    /// The case switches so far: (cycle, from, to).
    pub switches: Vec<(u64, u32, u32)>,
    /// Clients of the live Foxglove server, where it serves.
    pub live_clients: Option<usize>,
    /// Lockstep runs go as fast as they can: cycles per second.
    pub cycles_per_s: Option<f64>,
}

/// How the terminal shows a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    /// A block redrawn in place (stderr is a terminal).
    Block,
    /// A plain line at a low rate.
    Lines,
}

/// Plain lines go out this often.
pub const LINE_EVERY: Duration = Duration::from_secs(10);
/// The block is redrawn this often.
const BLOCK_EVERY: Duration = Duration::from_millis(100);

static BLOCK_DRAWN: AtomicBool = AtomicBool::new(false);
static ABOVE: Mutex<Vec<String>> = Mutex::new(Vec::new());
/// Lines held for the block's next redraw, at most; more are counted and said as a number.
const ABOVE_MAX: usize = 256;
static ABOVE_DROPPED: AtomicU64 = AtomicU64::new(0);

/// Whether a status block owns the terminal now (warnings then go only to the logs).
pub fn block_drawn() -> bool {
    BLOCK_DRAWN.load(Ordering::Relaxed)
}

/// A line for the terminal: printed above the block at its next redraw while one is drawn,
/// at once otherwise.
pub fn say(line: String) {
    if block_drawn() {
        if let Ok(mut above) = ABOVE.lock() {
            if above.len() < ABOVE_MAX {
                above.push(line);
            } else {
                ABOVE_DROPPED.fetch_add(1, Ordering::Relaxed);
            }
            return;
        }
    }
    let _ = writeln!(std::io::stderr().lock(), "{line}");
}

pub struct Terminal {
    view: View,
    /// Lines of the block on screen now.
    drawn: usize,
    last: Option<Instant>,
}

impl Terminal {
    pub fn new(view: View) -> Self {
        BLOCK_DRAWN.store(view == View::Block, Ordering::Relaxed);
        Self { view, drawn: 0, last: None }
    }

    pub fn view(&self) -> View {
        self.view
    }

    /// Whether the view is due to be drawn again (10 times a second for the block, every
    /// [`LINE_EVERY`] for lines).
    pub fn due(&self) -> bool {
        let every = match self.view {
            View::Block => BLOCK_EVERY,
            View::Lines => LINE_EVERY,
        };
        self.last.is_none_or(|at| at.elapsed() >= every)
    }

    /// Shows the run now.
    pub fn show(&mut self, g: &Glance) {
        self.last = Some(Instant::now());
        self.draw(g);
    }

    fn draw(&mut self, g: &Glance) {
        let mut err = std::io::stderr().lock();
        match self.view {
            View::Lines => {
                let _ = writeln!(err, "{}", line(g));
            }
            View::Block => {
                // Auto-wrap off while drawing: a line wider than the terminal is cut at its
                // edge instead of taking a second row, so the count of rows to go back up is
                // the count of lines.
                let mut out = String::from("\x1b[?7l");
                // Back to the block's first line, and clear from there down.
                if self.drawn > 0 {
                    out += &format!("\x1b[{}F\x1b[J", self.drawn);
                }
                flush_log_counts();
                for l in take_above() {
                    out += &l;
                    out.push('\n');
                }
                let lines = block(g);
                for l in &lines {
                    out += l;
                    out += "\x1b[K\n";
                }
                self.drawn = lines.len();
                out += "\x1b[?7h";
                let _ = err.write_all(out.as_bytes());
                let _ = err.flush();
            }
        }
    }

    /// The last drawing, as the run ended; the block stays on screen, and the terminal is
    /// the logs' again.
    pub fn finish(&mut self, g: &Glance) {
        self.draw(g);
        self.drawn = 0;
        BLOCK_DRAWN.store(false, Ordering::Relaxed);
        flush_log_counts();
        for l in take_above() {
            let _ = writeln!(std::io::stderr().lock(), "{l}");
        }
    }
}

impl Drop for Terminal {
    fn drop(&mut self) {
        // A run that ended on an error: what was held for the block is printed, not lost.
        BLOCK_DRAWN.store(false, Ordering::Relaxed);
        flush_log_counts();
        for l in take_above() {
            let _ = writeln!(std::io::stderr().lock(), "{l}");
        }
    }
}

/// The lines held for the block, and one that says how many did not fit.
fn take_above() -> Vec<String> {
    let mut lines = ABOVE.lock().map(|mut a| std::mem::take(&mut *a)).unwrap_or_default();
    let dropped = ABOVE_DROPPED.swap(0, Ordering::Relaxed);
    if dropped > 0 {
        lines.push(format!("({dropped} more lines since the last redraw not shown; events.jsonl has the events)"));
    }
    lines
}

/// Where the process's own log lines (`tracing`) go: through [`say`], so that a library's
/// warning is printed above the block instead of into it, and at most one line of a kind per
/// [`LOG_EVERY`]: a library that logs each fault of each peer (the Foxglove SDK's
/// `Dropping client …: handshake failed`, Zenoh's) cannot flood the terminal. The lines of a
/// kind held back are said as a count once the second is over.
#[derive(Default)]
pub struct LogWriter {
    buffer: Vec<u8>,
}

impl Write for LogWriter {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.buffer.extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        let text = String::from_utf8_lossy(&self.buffer);
        let text = text.trim_end_matches('\n');
        if !text.is_empty() {
            log_line(text.to_owned());
        }
    }
}

/// A kind of log line is said at most this often.
pub const LOG_EVERY: Duration = Duration::from_secs(1);
/// Kinds of log line followed at once, at most (the least recent makes room).
const KINDS_MAX: usize = 64;

/// One kind of log line: the line with its numbers, addresses and times taken out.
struct Kind {
    key: String,
    /// When a line of it was last said.
    said: Instant,
    /// The last line held back, and how many since the last said.
    sample: String,
    held: u64,
}

static KINDS: Mutex<Vec<Kind>> = Mutex::new(Vec::new());
static FLUSHER: AtomicBool = AtomicBool::new(false);

/// A log line's kind: ANSI colours out, and every word with a digit in it (a time, an
/// address, a port, an id) one `#`.
fn kind_of(line: &str) -> String {
    let plain = strip_ansi(line);
    let mut key = String::with_capacity(plain.len().min(200));
    let mut word = String::new();
    let end_word = |word: &mut String, key: &mut String| {
        if word.bytes().any(|b| b.is_ascii_digit()) {
            key.push('#');
        } else {
            key.push_str(word);
        }
        word.clear();
    };
    for c in plain.chars() {
        if c.is_alphanumeric() {
            word.push(c);
        } else {
            end_word(&mut word, &mut key);
            key.push(c);
        }
        if key.len() > 200 {
            break;
        }
    }
    end_word(&mut word, &mut key);
    key
}

/// `s` without its CSI sequences (colours).
fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars().peekable();
    while let Some(c) = chars.next() {
        if c == '\x1b' && chars.peek() == Some(&'[') {
            chars.next();
            for c in chars.by_ref() {
                if ('@'..='~').contains(&c) {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// A log line: said now if no line of its kind was in the last [`LOG_EVERY`], else counted.
fn log_line(text: String) {
    let now = Instant::now();
    let mut out = Vec::new();
    let mut held = false;
    if let Ok(mut kinds) = KINDS.lock() {
        counts_due(&mut kinds, now, &mut out);
        let key = kind_of(&text);
        match kinds.iter_mut().find(|k| k.key == key) {
            Some(k) if now.duration_since(k.said) < LOG_EVERY => {
                k.held += 1;
                k.sample = text;
                held = true;
            }
            Some(k) => {
                k.said = now;
                out.push(text);
            }
            None => {
                if kinds.len() >= KINDS_MAX {
                    let oldest = kinds.iter().enumerate().min_by_key(|(_, k)| k.said).map(|(i, _)| i).unwrap_or(0);
                    let k = kinds.swap_remove(oldest);
                    if k.held > 0 {
                        out.push(held_line(&k, now));
                    }
                }
                kinds.push(Kind { key, said: now, sample: String::new(), held: 0 });
                out.push(text);
            }
        }
    } else {
        out.push(text);
    }
    for l in out {
        say(l);
    }
    if held && !FLUSHER.swap(true, Ordering::AcqRel) {
        // The counts are said once their second is over, even if no other line comes.
        let spawned = std::thread::Builder::new().name("tightloop-log".into()).spawn(|| loop {
            std::thread::sleep(LOG_EVERY / 4);
            flush_log_counts();
            if !any_held() {
                FLUSHER.store(false, Ordering::Release);
                // A line held between the look and the store, with no flusher for it: go on.
                if !any_held() || FLUSHER.swap(true, Ordering::AcqRel) {
                    return;
                }
            }
        });
        if spawned.is_err() {
            FLUSHER.store(false, Ordering::Release);
        }
    }
}

fn any_held() -> bool {
    KINDS.lock().is_ok_and(|k| k.iter().any(|k| k.held > 0))
}

fn held_line(k: &Kind, now: Instant) -> String {
    format!(
        "({} more log lines like this in the last {:.1} s; the last: {})",
        k.held,
        now.duration_since(k.said).as_secs_f64(),
        strip_ansi(&k.sample)
    )
}

/// The counts of the kinds whose second is over, as lines to say.
fn counts_due(kinds: &mut [Kind], now: Instant, out: &mut Vec<String>) {
    for k in kinds.iter_mut() {
        if k.held > 0 && now.duration_since(k.said) >= LOG_EVERY {
            out.push(held_line(k, now));
            k.held = 0;
            k.sample.clear();
            k.said = now;
        }
    }
}

/// Says the counts of the log lines held back whose second is over (the block's redraw and
/// a thread of the logger's own call it).
pub fn flush_log_counts() {
    let mut out = Vec::new();
    if let Ok(mut kinds) = KINDS.lock() {
        counts_due(&mut kinds, Instant::now(), &mut out);
    }
    for l in out {
        say(l);
    }
}

fn us(ns: u64) -> String {
    format!("{:.1} µs", ns as f64 / 1e3)
}

fn cause(g: &Glance) -> String {
    match (&g.latest_episode, g.on_time_now) {
        (None, _) => "none so far".into(),
        (Some((cause, first_k, cycles)), now) => {
            let state = if now { "on time since" } else { "now" };
            format!("{cause} at k {first_k} ({cycles} cycles), {state}")
        }
    }
}

/// The block: a few lines, each a fixed set of fields.
pub fn block(g: &Glance) -> Vec<String> {
    let pct = if g.cycles > 0 { g.k as f64 / g.cycles as f64 * 100.0 } else { 0.0 };
    let width = 30usize;
    let filled = ((pct / 100.0) * width as f64).round().clamp(0.0, width as f64) as usize;
    let bar = format!("[{}{}]", "#".repeat(filled), ".".repeat(width - filled));
    let mut lines = vec![
        format!("tightloop  {}", g.title),
        format!(
            "  cycle {} of {}  {bar} {pct:.0} %  {:.1} s{}  case {}",
            g.k,
            g.cycles,
            g.elapsed_s,
            g.cycles_per_s.map_or(String::new(), |r| format!(" ({r:.0} cycles/s)")),
            g.case
        ),
        format!(
            "  on time {}  misses {}  skipped {}  lost {}  unexplained {}",
            g.on_time, g.misses, g.skipped, g.lost, g.unexplained
        ),
        format!(
            "  longest: {} misses in a row, {} skipped in a row   latest episode: {}",
            g.longest_misses_in_a_row,
            g.longest_skipped_in_a_row,
            cause(g)
        ),
        format!(
            "  steal {}  jitter p99 {}  latency p99 {}{}",
            g.steal_pct.map_or("-".into(), |s| format!("{s:.2} %")),
            us(g.jitter_p99_ns),
            us(g.latency_p99_ns),
            g.live_clients.map_or(String::new(), |c| format!("  foxglove clients {c}"))
        ),
    ];
    if !g.switches.is_empty() {
        let shown: Vec<String> =
            g.switches.iter().rev().take(6).rev().map(|(k, a, b)| format!("{a}→{b} at k {k}")).collect();
        let more = g.switches.len().saturating_sub(6);
        lines.push(format!(
            "  case switches: {}{}",
            shown.join(", "),
            if more > 0 { format!(" (+{more} before)") } else { String::new() }
        ));
    }
    lines
}

/// The plain line.
pub fn line(g: &Glance) -> String {
    format!(
        "run: cycle {} of {} ({:.1} s), case {}: on time {}, misses {}, skipped {}, lost {}, unexplained {}; latest episode: {}; jitter p99 {}",
        g.k,
        g.cycles,
        g.elapsed_s,
        g.case,
        g.on_time,
        g.misses,
        g.skipped,
        g.lost,
        g.unexplained,
        cause(g),
        us(g.jitter_p99_ns)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_block_says_the_counts_the_cause_and_each_switch() {
        let g = Glance {
            title: "anftsmc at 1000 Hz".into(),
            k: 500,
            cycles: 1000,
            misses: 7,
            skipped: 2,
            latest_episode: Some(("plant_stall".into(), 321, 4)),
            on_time_now: true,
            switches: vec![(333, 1, 2), (666, 2, 3)],
            ..Glance::default()
        };
        let text = block(&g).join("\n");
        for want in [
            "cycle 500 of 1000",
            "50 %",
            "misses 7",
            "skipped 2",
            "plant_stall at k 321 (4 cycles), on time since",
            "1→2 at k 333",
            "2→3 at k 666",
        ] {
            assert!(text.contains(want), "{want} in\n{text}");
        }
        assert!(line(&g).contains("misses 7") && !line(&g).contains('\n'));
    }

    #[test]
    fn log_lines_of_one_kind_are_one_a_second_and_the_rest_a_count() {
        let a = "2026-12-18T10:00:00.123456Z \x1b[31mERROR\x1b[0m Dropping client 127.0.0.1:51234: handshake failed";
        let b = "2026-12-18T10:00:00.523456Z \x1b[31mERROR\x1b[0m Dropping client 10.1.2.3:4000: handshake failed";
        assert_eq!(kind_of(a), kind_of(b));
        assert_ne!(kind_of(a), kind_of("2026-12-18T10:00:00Z WARN Invalid message from 127.0.0.1:1: x"));
        assert_eq!(strip_ansi("\x1b[2mt\x1b[0m \x1b[31mERROR\x1b[0m x"), "t ERROR x");
        let t0 = Instant::now();
        let mut kinds = vec![Kind { key: kind_of(a), said: t0, sample: String::new(), held: 0 }];
        let mut out = Vec::new();
        // 5000 more of the kind within its second are held, then said as one count.
        kinds[0].held = 5000;
        kinds[0].sample = b.to_owned();
        counts_due(&mut kinds, t0 + Duration::from_millis(500), &mut out);
        assert!(out.is_empty());
        counts_due(&mut kinds, t0 + LOG_EVERY, &mut out);
        assert_eq!(out.len(), 1);
        assert!(
            out[0].starts_with("(5000 more log lines like this in the last 1.0 s") && out[0].contains("10.1.2.3:4000")
        );
        assert!(!out[0].contains('\x1b'), "{}", out[0]);
        assert_eq!(kinds[0].held, 0);
    }

    #[test]
    fn a_flood_of_one_log_line_reaches_the_terminal_once_a_second() {
        // Through the real path: the first of a new kind is said, the rest of its second held.
        let marker = "flood-test-marker";
        let line = |i: u32| format!("ERROR {marker} client 127.0.0.1:{i}: handshake failed");
        for i in 0..5000 {
            log_line(line(i));
        }
        let kinds = KINDS.lock().unwrap();
        let k = kinds.iter().find(|k| k.key.contains(marker)).expect("followed");
        assert!(k.held >= 4990, "{} held of 5000", k.held);
    }
}
