//! Launching the loop's processes: the binaries beside the supervisor's own, each in its own
//! process group, with its stdout read on a thread (the start-up report and the outcome).

use std::io::BufReader;
use std::process::{Child, Command as Process, Stdio};
use std::time::Duration;

use anyhow::{bail, Context};
use serde_json::Value;

pub use tightloop::process::stop_child;

/// Where the loop's programs are, where it is not the supervisor's own folder.
static PROGRAMS: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();

/// Launches the plant and controller from `dir` instead of the supervisor's own folder: the
/// Python package's `tightloop` runs inside the interpreter, and its `tightloop-plant` and
/// `tightloop-controller` are the scripts beside it. Set once, before a run.
pub fn launch_from(dir: std::path::PathBuf) {
    let _ = PROGRAMS.set(dir);
}

/// What a role runs: one of the workspace's binaries, or the user's command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Program {
    /// A binary beside the supervisor's own (or [`launch_from`]'s folder).
    Beside(&'static str),
    /// A command line of the user's, run by `/bin/sh`: the program and its own arguments,
    /// to which the role's arguments are appended (`--controller-cmd`).
    Command(String),
}

impl Program {
    /// The user's command, if it is one.
    pub fn command(&self) -> Option<&str> {
        match self {
            Program::Beside(_) => None,
            Program::Command(cmd) => Some(cmd),
        }
    }
}

impl std::fmt::Display for Program {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Program::Beside(bin) => f.write_str(bin),
            Program::Command(cmd) => write!(f, "`{}`", tightloop::contract::text::printable(cmd)),
        }
    }
}

/// Starts `program` with `args`.
pub fn spawn(program: &Program, args: &[String]) -> anyhow::Result<Child> {
    let mut cmd = match program {
        Program::Beside(bin) => {
            let path = match PROGRAMS.get() {
                Some(dir) => dir.join(bin),
                None => std::env::current_exe()?.parent().context("the executable has a folder")?.join(bin),
            };
            if !path.exists() {
                bail!("{} is missing: build the workspace with `cargo build --release`", path.display());
            }
            let mut cmd = Process::new(&path);
            cmd.args(args);
            cmd
        }
        // The pid the supervisor pins, observes, signals and kills in a drill is the law's.
        Program::Command(line) => tightloop::process::user_command(line, "tightloop-controller-cmd", args),
    };
    cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).stdin(Stdio::null());
    // Own process group: a Ctrl-C reaches the supervisor only, which then stops the plant
    // safely by command.
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    cmd.spawn().with_context(|| format!("launching {program}"))
}

/// A launched child and the JSON lines it prints.
pub struct Launched {
    pub child: Child,
    pub lines: std::sync::mpsc::Receiver<String>,
    /// Its first line: what it obtained (pinning, SCHED_FIFO, mlockall).
    pub report: Value,
    /// The last lines of its stderr.
    pub stderr: crate::events::StderrTail,
    role: &'static str,
}

impl Launched {
    /// Spawns `bin` and waits up to `timeout` for its start-up line; its event log goes to
    /// `events`.
    pub fn start(
        role: &'static str,
        bin: &Program,
        args: &[String],
        timeout: Duration,
        events: &crate::events::Events,
    ) -> anyhow::Result<Self> {
        let mut child = spawn(bin, args)?;
        let stderr = child.stderr.take().map(|e| events.gather(role, e)).unwrap_or_default();
        let lines = read_lines(&mut child);
        let first = match lines.recv_timeout(timeout) {
            Ok(line) if !line.is_empty() => line,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) | Ok(_) => {
                // Its output closed: it exited. Its stderr closes with it; give the reader
                // a moment to keep the last lines.
                let status = wait_status(&mut child, Duration::from_millis(500));
                std::thread::sleep(Duration::from_millis(50));
                bail!("{bin} exited before it was ready ({}){}", status, said(&stderr));
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                stop_child(&mut child, Duration::ZERO);
                bail!("{bin} did not start within {} s{}", timeout.as_secs(), said(&stderr));
            }
        };
        Ok(Self { child, lines, report: parse(&first), stderr, role })
    }

    /// If it has exited: which role, how (exit code or signal) and its last words, in one
    /// sentence for a report.
    pub fn exited(&mut self) -> Option<String> {
        let status = self.child.try_wait().ok()??;
        // Its stderr closes with it: a moment for the reader to keep the last lines.
        std::thread::sleep(Duration::from_millis(50));
        Some(format!("the {} exited ({}){}", self.role, describe(status), said(&self.stderr)))
    }

    /// How it ended, once it has (exit code or signal), for the report.
    pub fn ended(&mut self) -> Option<String> {
        self.child.try_wait().ok().flatten().map(describe)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The law a controller declared in its ready line: escaped and bounded, since a program
    /// of the user's may print anything there; None where it declared none.
    pub fn law(&self) -> Option<String> {
        use tightloop::contract::text::{bounded, printable};
        self.report["law"].as_str().map(|name| bounded(&printable(name), 64))
    }

    /// Stops it (after `grace`) and returns its exit code and last line (its outcome).
    pub fn finish(&mut self, grace: Duration) -> (Option<i32>, Value) {
        let code = stop_child(&mut self.child, grace);
        // The reader thread may not have passed on the last line when the exit is seen: read
        // until its end of file (the pipe closes with the process), a second at most.
        let mut last = None;
        let until = std::time::Instant::now() + Duration::from_secs(1);
        loop {
            let left = until.saturating_duration_since(std::time::Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(line) => last = Some(line),
                Err(_) => break,
            }
        }
        (code, last.map_or(Value::Null, |l| parse(&l)))
    }
}

/// How a child ended, in words: its exit code, or the signal that killed it.
pub fn describe(status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(signal)) => format!("killed by signal {signal}"),
        _ => "ended".to_owned(),
    }
}

/// Waits up to `grace` for a child that closed its output, then stops it: how it ended.
fn wait_status(child: &mut Child, grace: Duration) -> String {
    let until = std::time::Instant::now() + grace;
    while std::time::Instant::now() < until {
        if let Ok(Some(status)) = child.try_wait() {
            return describe(status);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    match stop_child(child, Duration::ZERO) {
        Some(code) => format!("exit code {code}"),
        None => "it closed its output and was stopped".to_owned(),
    }
}

/// "; it said: ..." with a child's last stderr lines, or nothing.
fn said(tail: &crate::events::StderrTail) -> String {
    tail.text().map_or(String::new(), |t| format!("; it said: {t}"))
}

/// The longest line of a child's output the supervisor keeps (a ready or outcome line is a
/// few hundred bytes).
const LINE_MAX: usize = 64 << 10;

/// Reads a child's stdout on a thread: its first line (the start-up report) as it comes, and
/// its last (the outcome) when its output closes. Lines between are read and dropped: a
/// program of the user's that prints every cycle neither fills the supervisor's memory nor
/// blocks on a full pipe.
fn read_lines(child: &mut Child) -> std::sync::mpsc::Receiver<String> {
    let (tx, rx) = std::sync::mpsc::channel();
    if let Some(out) = child.stdout.take() {
        std::thread::spawn(move || {
            let (mut first, mut last) = (true, None);
            tightloop::contract::text::for_each_line(BufReader::new(out), LINE_MAX, |line| {
                if std::mem::take(&mut first) {
                    return tx.send(line).is_ok();
                }
                last = Some(line);
                true
            });
            if let Some(line) = last {
                let _ = tx.send(line);
            }
        });
    }
    rx
}

fn parse(line: &str) -> Value {
    serde_json::from_str(line).unwrap_or(Value::Null)
}
