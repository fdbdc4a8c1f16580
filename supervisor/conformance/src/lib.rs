//! `tightloop conformance --plant-cmd CMD --out DIR`: does a plant speak the contract? (For a
//! controller, `--controller-cmd`: the [`controller_checks`] module.) The
//! harness plays supervisor and controller (the real control law, in process) against the
//! candidate, started through the shell with `{prefix}` replaced, and checks what the
//! contract promises: the session, the period, k, the torque applied the cycle after, hold,
//! trip, rejection, STOP, RELEASE, a restart after kill -9, and libfranka's communication
//! figure.

use std::fs;
use std::path::Path;
use std::process::{Child, Command as Process, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use controller::{Controller, Law, Preset};
use serde::Serialize;
use tightloop::contract::ports::FakePeers;
use tightloop::contract::session::{Session, SessionReply};
use tightloop::contract::{self, command_kind, state_flags, StateSample};
use tightloop::{Robot, Scenario, Vec2};

pub mod controller_checks;

#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: String,
    pub passed: bool,
    pub detail: String,
}

#[derive(Debug, Clone, Serialize, Default)]
pub struct Conformance {
    /// The plant's command (`--plant-cmd`), or
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plant_cmd: Option<String>,
    /// the controller's (`--controller-cmd`),
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controller_cmd: Option<String>,
    /// and the law it declared in its ready line.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub law: Option<String>,
    pub checks: Vec<Check>,
    pub passed: bool,
}

impl Conformance {
    fn of_plant(cmd: &str) -> Self {
        Self { plant_cmd: Some(cmd.to_owned()), ..Self::default() }
    }

    /// The command under test.
    pub fn command(&self) -> &str {
        self.plant_cmd.as_deref().or(self.controller_cmd.as_deref()).unwrap_or_default()
    }
}

/// Trip rule of the harness's sessions: above the host's stalls of the harness itself (gaps
/// of up to about 25 ms on a shared machine), which would otherwise trip a good plant.
const TRIP_AFTER: u32 = 50;
/// The cycles answered with NaN (and inf, over the limit at the next two), and those withheld
/// once. Each invalid kind five times, 30 cycles apart, so that host stalls of the harness or
/// the plant (a late answer cannot be rejected, only held; a skipped cycle shows no hold)
/// cannot take them all: with three, 40 apart, two stalls in 80 ms once left one kind at 0/3
/// in CI. Each withheld torque three times, 40 cycles apart.
const REJECT_AT: [u64; 5] = [300, 330, 360, 390, 420];
const WITHHOLD_AT: [u64; 3] = [440, 480, 520];
/// The longest line of a candidate's stdout the harness reads.
const LINE_MAX: usize = 64 << 10;
/// How long a candidate may take to come up (subscribe to commands).
const COME_UP: Duration = Duration::from_secs(20);

/// The supervisor's and the controller's ports under one prefix: the contract's fake peers.
struct Harness(FakePeers);

impl std::ops::Deref for Harness {
    type Target = FakePeers;
    fn deref(&self) -> &FakePeers {
        &self.0
    }
}

impl Harness {
    fn new(prefix: &str) -> anyhow::Result<Self> {
        Ok(Self(FakePeers::open("conformance", prefix, contract::MAX_BUFFER)?))
    }

    fn command(&self, kind: u32) {
        let _ = self.0.command(kind, 0, 0);
    }

    /// Waits until the candidate subscribed to commands (it is up), or says why not.
    fn wait_up(&self, candidate: &mut Candidate) -> Result<Duration, String> {
        let started = Instant::now();
        while !self.plant_up() {
            if let Some(code) = candidate.exited() {
                return Err(format!("the plant exited at once ({code}): {}", candidate.stderr_tail()));
            }
            if started.elapsed() > COME_UP {
                return Err(format!(
                    "the plant did not subscribe to {}/command within {} s",
                    self.prefix,
                    COME_UP.as_secs()
                ));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(started.elapsed())
    }

    fn offer(&self, session: Session) -> Result<SessionReply, String> {
        self.0.offer(session, Duration::from_secs(5))
    }
}

/// What the harness does with the state of cycle k.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Answer {
    Law,
    Withhold,
    Torque([f64; 2]),
    Stop,
}

/// A run of the candidate: every state it published and every torque the harness sent.
struct Exchange {
    states: Vec<StateSample>,
    sent: std::collections::BTreeMap<u64, [f64; 2]>,
    timed_out: bool,
}

fn drive(h: &Harness, controller: &mut Controller, script: &dyn Fn(u64) -> Answer, limit: Duration) -> Exchange {
    let mut ex = Exchange { states: Vec::new(), sent: Default::default(), timed_out: false };
    let by = Instant::now() + limit;
    let mut stopped = false;
    loop {
        if Instant::now() > by {
            ex.timed_out = true;
            return ex;
        }
        let Ok(Some(s)) = h.states.receive().map(|s| s.map(|s| *s)) else {
            std::hint::spin_loop();
            continue;
        };
        ex.states.push(s);
        if s.flags & state_flags::FINAL != 0 {
            return ex;
        }
        let tau = match script(s.k) {
            Answer::Stop if !stopped => {
                stopped = true;
                h.command(command_kind::STOP);
                None
            }
            Answer::Law | Answer::Stop => {
                controller.step(s.k, Vec2::from(s.q), Vec2::from(s.dq)).ok().map(|step| [step.tau[0], step.tau[1]])
            }
            Answer::Withhold => None,
            Answer::Torque(t) => Some(t),
        };
        if let Some(tau) = tau {
            let _ = h.answer(s.k, tau);
            ex.sent.insert(s.k, tau);
        }
    }
}

/// The process groups of the candidates now running: an interrupt kills them all before the
/// harness exits, so that Ctrl-C leaves no candidate behind.
static RUNNING: std::sync::Mutex<Vec<i32>> = std::sync::Mutex::new(Vec::new());

/// From now on SIGINT and SIGTERM end the harness at once, and every candidate with it.
fn stop_candidates_on_interrupt() {
    contract::signals::catch();
    std::thread::spawn(|| loop {
        if contract::signals::requested() {
            for group in RUNNING.lock().map(|g| g.clone()).unwrap_or_default() {
                // SAFETY: signalling a process group this harness created.
                unsafe { libc::kill(-group, libc::SIGKILL) };
            }
            eprintln!("interrupted: the candidate was stopped; no conformance table");
            std::process::exit(130);
        }
        std::thread::sleep(Duration::from_millis(20));
    });
}

/// The candidate process, through the shell, in its own process group.
struct Candidate {
    child: Child,
    stderr: std::path::PathBuf,
    /// Where its stdout goes (a controller's ready and outcome lines); None: discarded.
    stdout: Option<std::path::PathBuf>,
}

/// The last 64 KiB of a file, lossily decoded: what a candidate printed last, however much
/// it printed before.
fn tail_of(path: &Path) -> Option<String> {
    use std::io::{Read, Seek, SeekFrom};
    let mut file = fs::File::open(path).ok()?;
    let len = file.metadata().ok()?.len();
    file.seek(SeekFrom::Start(len.saturating_sub(LINE_MAX as u64))).ok()?;
    let mut tail = Vec::new();
    file.take(LINE_MAX as u64).read_to_end(&mut tail).ok()?;
    Some(String::from_utf8_lossy(&tail).into_owned())
}

impl Candidate {
    /// A plant: `cmd` with `{prefix}` replaced, run by the shell.
    fn start(cmd: &str, prefix: &str, stderr: &Path) -> anyhow::Result<Self> {
        let line = cmd.replace("{prefix}", prefix);
        let mut p = Process::new("sh");
        p.args(["-c", &line]);
        Self::spawn(p, &line, stderr, None)
    }

    /// A controller: `cmd` with the controller's arguments appended, as `tightloop run
    /// --controller-cmd` launches it; its stdout and stderr go to `log`.stdout and .stderr.
    fn start_controller(cmd: &str, args: &[String], log: &Path) -> anyhow::Result<Self> {
        let p = tightloop::process::user_command(cmd, "tightloop-controller-cmd", args);
        Self::spawn(p, cmd, &log.with_extension("stderr"), Some(log.with_extension("stdout")))
    }

    fn spawn(mut p: Process, line: &str, stderr: &Path, stdout: Option<std::path::PathBuf>) -> anyhow::Result<Self> {
        let err = fs::File::create(stderr).with_context(|| format!("creating {}", stderr.display()))?;
        let out = match &stdout {
            Some(path) => Stdio::from(fs::File::create(path).with_context(|| format!("creating {}", path.display()))?),
            None => Stdio::null(),
        };
        p.stdin(Stdio::null()).stdout(out).stderr(err);
        std::os::unix::process::CommandExt::process_group(&mut p, 0);
        let child = p.spawn().with_context(|| format!("starting `{line}`"))?;
        if let Ok(mut running) = RUNNING.lock() {
            running.push(child.id() as i32);
        }
        Ok(Self { child, stderr: stderr.to_owned(), stdout })
    }

    /// The first line it printed on stdout (a controller's ready line), 64 KiB at most.
    fn first_line(&self) -> Option<String> {
        let file = fs::File::open(self.stdout.as_ref()?).ok()?;
        let mut first = None;
        contract::text::for_each_line(std::io::BufReader::new(file), LINE_MAX, |line| {
            first = Some(line);
            false
        });
        first
    }

    /// The last line it printed on stdout after its first (a controller's outcome), read off
    /// the file's last 64 KiB whatever the candidate printed before.
    fn last_line(&self) -> Option<String> {
        let text = tail_of(self.stdout.as_ref()?)?;
        let last = text.lines().rev().find(|l| !l.trim().is_empty())?.to_owned();
        (Some(&last) != self.first_line().as_ref()).then_some(last)
    }

    fn exited(&mut self) -> Option<String> {
        match self.child.try_wait() {
            Ok(Some(s)) => Some(s.to_string()),
            _ => None,
        }
    }

    /// Its last words: the last lines of its stderr, a JSON log line by its message.
    fn stderr_tail(&self) -> String {
        let text = tail_of(&self.stderr).unwrap_or_default();
        let said = |line: &str| -> String {
            let json: serde_json::Value = serde_json::from_str(line).unwrap_or_default();
            let words = json["error"].as_str().or(json["message"].as_str()).unwrap_or(line);
            contract::text::bounded(&contract::text::printable(words), 400)
        };
        let tail: Vec<String> = text.lines().filter(|l| !l.trim().is_empty()).rev().take(2).map(said).collect();
        tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
    }

    /// Waits up to `within` for the exit.
    fn wait_exit(&mut self, within: Duration) -> Option<String> {
        let by = Instant::now() + within;
        while Instant::now() < by {
            if let Some(code) = self.exited() {
                return Some(code);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    /// SIGKILL to the whole group (the shell and what it started).
    fn kill9(&mut self) {
        // SAFETY: signalling the process group we created for the candidate.
        unsafe { libc::kill(-(self.child.id() as i32), libc::SIGKILL) };
        let _ = self.child.wait();
    }
}

impl Drop for Candidate {
    fn drop(&mut self) {
        if self.exited().is_none() {
            self.kill9();
        }
        let group = self.child.id() as i32;
        if let Ok(mut running) = RUNNING.lock() {
            running.retain(|&g| g != group);
        }
    }
}

struct Checks(Vec<Check>);

impl Checks {
    fn add(&mut self, name: &str, passed: bool, detail: impl Into<String>) {
        self.0.push(Check { name: name.to_owned(), passed, detail: detail.into() });
    }
}

/// The session the harness offers: the default scenario's reference at 1 kHz.
fn session(robot: &Robot, scenario: &Scenario, cycles: u64) -> anyhow::Result<Session> {
    let mut s = tightloop::session::session_of(scenario, robot, 0).map_err(|e| anyhow::anyhow!("the session: {e}"))?;
    s.cycles = cycles;
    s.trip_after_misses = TRIP_AFTER;
    s.schedule_len = 0;
    Ok(s)
}

pub fn run(plant_cmd: &str, out: &Path) -> anyhow::Result<Conformance> {
    fs::create_dir_all(out).with_context(|| format!("--out: cannot create {}", out.display()))?;
    stop_candidates_on_interrupt();
    contract::quiet_logs();
    contract::clean_stale_resources();
    let robot = Robot::default();
    let mut scenario = Scenario::shipped("default")?;
    scenario.schedule.clear();
    let preset = Preset::load(&scenario.controller.preset, scenario.rate_hz)?;
    let law = || Law::from_preset(scenario.controller.law, &preset);
    let base = format!("tl-conf-{}", std::process::id());
    let mut checks = Checks(Vec::new());
    let period = scenario.period_ns();

    // 1. The main run: session, period, k, apply, reject, hold, trip, RELEASE.
    let h = Harness::new(&format!("{base}-main"))?;
    let mut plant = Candidate::start(plant_cmd, &h.prefix, &out.join("candidate-main.stderr"))?;
    match h.wait_up(&mut plant) {
        Err(why) => {
            checks.add("comes_up", false, why);
            return finish(Conformance::of_plant(plant_cmd), checks, out);
        }
        Ok(took) => {
            checks.add("comes_up", true, format!("subscribed to commands after {:.0} ms", took.as_secs_f64() * 1e3))
        }
    }
    let s = session(&robot, &scenario, 3000)?;
    match h.offer(s) {
        Ok(r) if r.accepted == 1 => {
            checks.add("session_accepted", true, format!("accepted; the robot is at {:?}", r.q))
        }
        Ok(r) => checks.add("session_accepted", false, format!("refused: {}", r.reason_text())),
        Err(e) => checks.add("session_accepted", false, e),
    }
    h.command(command_kind::START);
    let mut controller = Controller::new(robot.clone(), scenario.clone(), law());
    let limit = robot.torque_limit();
    let over = [limit[0] * 1.5, 0.0];
    // REJECT_AT: invalid torques; WITHHOLD_AT: one withheld; from 600: withheld until the trip.
    let script = move |k: u64| match k {
        k if REJECT_AT.contains(&k) => Answer::Torque([f64::NAN, 0.0]),
        k if REJECT_AT.iter().any(|&r| k == r + 1) => Answer::Torque([f64::INFINITY, 0.0]),
        k if REJECT_AT.iter().any(|&r| k == r + 2) => Answer::Torque(over),
        k if WITHHOLD_AT.contains(&k) => Answer::Withhold,
        k if k >= 600 => Answer::Withhold,
        _ => Answer::Law,
    };
    let ex = drive(&h, &mut controller, &script, Duration::from_secs(20));
    main_run_checks(&mut checks, &ex, period, [limit[0], limit[1]]);
    // RELEASE: the ports stay open until it comes, then the plant exits.
    std::thread::sleep(Duration::from_millis(300));
    let open_until_release = plant.exited().is_none();
    h.command(command_kind::RELEASE);
    let exit = plant.wait_exit(Duration::from_secs(5));
    checks.add(
        "release_honoured",
        open_until_release && exit.is_some(),
        match (&exit, open_until_release) {
            (Some(code), true) => format!("kept its ports 300 ms after FINAL, exited on RELEASE ({code})"),
            (_, false) => "exited before RELEASE: the last samples may be lost".into(),
            (None, true) => "still running 5 s after RELEASE".into(),
        },
    );
    drop(plant);
    drop(h);

    // 2. A session it must refuse: another contract version.
    let h = Harness::new(&format!("{base}-refuse"))?;
    let mut plant = Candidate::start(plant_cmd, &h.prefix, &out.join("candidate-refuse.stderr"))?;
    if let Err(why) = h.wait_up(&mut plant) {
        checks.add("session_mismatch_refused", false, why);
    } else {
        let mut bad = session(&robot, &scenario, 3000)?;
        bad.contract_version += 1;
        let r = h.offer(bad);
        let (passed, detail) = match &r {
            Ok(r) if r.accepted == 0 && !r.reason_text().is_empty() => (true, format!("refused: {}", r.reason_text())),
            Ok(r) if r.accepted == 0 => (false, "refused without a reason".into()),
            Ok(_) => (false, "accepted a session of another contract version".into()),
            Err(e) => (false, e.clone()),
        };
        checks.add("session_mismatch_refused", passed, detail);
        h.command(command_kind::RELEASE);
        let _ = plant.wait_exit(Duration::from_secs(5));
    }
    drop(plant);
    drop(h);

    // 3. STOP mid-run: a safe stop and a FINAL sample.
    let h = Harness::new(&format!("{base}-stop"))?;
    let mut plant = Candidate::start(plant_cmd, &h.prefix, &out.join("candidate-stop.stderr"))?;
    if let Err(why) = h.wait_up(&mut plant) {
        checks.add("stop_gives_final", false, why);
    } else if h.offer(session(&robot, &scenario, 3000)?).is_ok_and(|r| r.accepted == 1) {
        h.command(command_kind::START);
        let mut controller = Controller::new(robot.clone(), scenario.clone(), law());
        let ex =
            drive(&h, &mut controller, &|k| if k >= 200 { Answer::Stop } else { Answer::Law }, Duration::from_secs(10));
        let last = ex.states.last().copied();
        let (passed, detail) = match last {
            // Within 50 cycles: a stall of the plant's host skips cycles, the k moves on.
            Some(f) if f.flags & state_flags::FINAL != 0 && f.flags & state_flags::TRIPPED == 0 && f.k <= 250 => {
                (true, format!("FINAL at cycle {} after STOP at 200, not tripped", f.k))
            }
            Some(f) => (false, format!("last state k {} flags {:#x} (timed out: {})", f.k, f.flags, ex.timed_out)),
            None => (false, "no state".into()),
        };
        checks.add("stop_gives_final", passed, detail);
        h.command(command_kind::RELEASE);
        let _ = plant.wait_exit(Duration::from_secs(5));
    } else {
        checks.add("stop_gives_final", false, "the session was not accepted");
    }
    drop(plant);
    drop(h);

    // 4. kill -9 mid-run, then a restart under the same prefix starts clean.
    let prefix = format!("{base}-restart");
    let (passed, detail) = restart_after_kill9(plant_cmd, &prefix, out, &robot, &scenario, &law)?;
    checks.add("restart_after_kill9", passed, detail);
    finish(Conformance::of_plant(plant_cmd), checks, out)
}

fn restart_after_kill9(
    plant_cmd: &str,
    prefix: &str,
    out: &Path,
    robot: &Robot,
    scenario: &Scenario,
    law: &dyn Fn() -> Law,
) -> anyhow::Result<(bool, String)> {
    {
        let h = Harness::new(prefix)?;
        let mut plant = Candidate::start(plant_cmd, prefix, &out.join("candidate-kill9.stderr"))?;
        if let Err(why) = h.wait_up(&mut plant) {
            return Ok((false, why));
        }
        if !h.offer(session(robot, scenario, 3000)?).is_ok_and(|r| r.accepted == 1) {
            return Ok((false, "the first session was not accepted".into()));
        }
        h.command(command_kind::START);
        let mut controller = Controller::new(robot.clone(), scenario.clone(), law());
        drive(&h, &mut controller, &|_| Answer::Law, Duration::from_millis(300));
        plant.kill9();
    }
    let cleaned = contract::clean_stale_resources();
    let h = Harness::new(prefix)?;
    let mut plant = Candidate::start(plant_cmd, prefix, &out.join("candidate-restart.stderr"))?;
    if let Err(why) = h.wait_up(&mut plant) {
        return Ok((false, format!("after kill -9: {why}")));
    }
    if !h.offer(session(robot, scenario, 200)?).is_ok_and(|r| r.accepted == 1) {
        return Ok((false, "after kill -9 the session was not accepted".into()));
    }
    h.command(command_kind::START);
    let mut controller = Controller::new(robot.clone(), scenario.clone(), law());
    let ex = drive(&h, &mut controller, &|_| Answer::Law, Duration::from_secs(10));
    h.command(command_kind::RELEASE);
    let _ = plant.wait_exit(Duration::from_secs(5));
    let ks: Vec<u64> = ex.states.iter().map(|s| s.k).collect();
    let clean =
        ks.first() == Some(&0) && ex.states.last().is_some_and(|s| s.k == 200 && s.flags & state_flags::FINAL != 0);
    Ok((
        clean,
        format!(
            "{cleaned} stale node(s) cleaned; the second run published k {}..={} {}",
            ks.first().copied().unwrap_or(0),
            ks.last().copied().unwrap_or(0),
            if clean { "and ended FINAL at 200" } else { "and did not end cleanly" }
        ),
    ))
}

fn main_run_checks(checks: &mut Checks, ex: &Exchange, period_ns: u64, limit: [f64; 2]) {
    let s = &ex.states;
    if s.is_empty() {
        for name in [
            "period_held",
            "k_contiguous",
            "applied_next_cycle",
            "rejects_invalid",
            "holds_when_withheld",
            "trips_after_n",
            "communication",
        ] {
            checks.add(name, false, "no state sample came");
        }
        return;
    }
    // The period: the plant's ideal starts step by T; its publications follow them.
    let clocked: Vec<&StateSample> = s.iter().filter(|x| x.ideal_ns > 0 && x.skipped_before == 0).collect();
    let mut steps: Vec<f64> =
        clocked.windows(2).filter(|w| w[1].k == w[0].k + 1).map(|w| (w[1].ideal_ns - w[0].ideal_ns) as f64).collect();
    steps.sort_by(f64::total_cmp);
    let median = steps.get(steps.len() / 2).copied().unwrap_or(0.0);
    let mut lateness: Vec<u64> = clocked.iter().map(|x| x.published_ns.saturating_sub(x.ideal_ns)).collect();
    lateness.sort_unstable();
    let p99 = lateness.get(lateness.len() * 99 / 100).copied().unwrap_or(0);
    // On the wall clock: over the run, k advanced as time did (a stalled plant skips cycles to
    // keep pace; one at another rate drifts).
    // From the first clocked state: state 0 goes out before the clock starts.
    let (first, last) = (clocked.first().map_or(s[0], |x| **x), s[s.len() - 1]);
    let span_ns = last.published_ns.saturating_sub(first.published_ns) as f64;
    let expected_ns = (last.k - first.k) as f64 * period_ns as f64;
    let drift_ns = (span_ns - expected_ns).abs();
    let drift_ok = drift_ns <= (2.0 * period_ns as f64).max(0.01 * expected_ns);
    checks.add(
        "period_held",
        (median - period_ns as f64).abs() <= 0.001 * period_ns as f64 && drift_ok,
        format!(
            "ideal step median {median:.0} ns (session {period_ns} ns); {} cycles took {:.1} ms of wall time ({:.2} ms off); publication p99 {:.1} µs after the ideal start",
            last.k - first.k,
            span_ns / 1e6,
            drift_ns / 1e6,
            p99 as f64 / 1e3
        ),
    );
    // k from 0 without gaps, but for announced skips.
    let gaps: Vec<String> = s
        .windows(2)
        .filter(|w| w[1].k != w[0].k + 1 + u64::from(w[1].skipped_before))
        .map(|w| format!("{} -> {}", w[0].k, w[1].k))
        .take(5)
        .collect();
    checks.add(
        "k_contiguous",
        s[0].k == 0 && gaps.is_empty(),
        if gaps.is_empty() {
            format!("k 0..={} with announced skips only", s.last().map_or(0, |x| x.k))
        } else {
            format!("unannounced gaps: {}", gaps.join(", "))
        },
    );
    let by_k: std::collections::BTreeMap<u64, &StateSample> = s.iter().map(|x| (x.k, x)).collect();
    // The torque for k is what state k+1 reports as applied, whenever it was not missed.
    let mut wrong = Vec::new();
    let mut compared = 0;
    for (&k, tau) in &ex.sent {
        if let Some(next) = by_k.get(&(k + 1)) {
            if next.flags & state_flags::MISSED == 0
                && next.skipped_before == 0
                && !REJECT_AT.iter().any(|&r| (r..=r + 2).contains(&k))
            {
                compared += 1;
                if next.tau_applied != *tau {
                    wrong.push(k);
                }
            }
        }
    }
    checks.add(
        "applied_next_cycle",
        compared > 100 && wrong.is_empty(),
        format!(
            "{compared} cycles compared bit for bit, {} differ{}",
            wrong.len(),
            if wrong.is_empty() { String::new() } else { format!(" (first at k {})", wrong[0]) }
        ),
    );
    // NaN, inf and over the limit, each at five cycles: never applied anywhere, and each kind
    // rejected (REJECTED|MISSED, the torque held) at least once.
    let applied_invalid =
        s.iter().find(|x| (0..2).any(|i| !x.tau_applied[i].is_finite() || x.tau_applied[i].abs() > limit[i]));
    let rejected = |k: u64| match (by_k.get(&k), by_k.get(&(k + 1))) {
        (Some(a), Some(b)) => {
            b.flags & state_flags::REJECTED != 0 && b.flags & state_flags::MISSED != 0 && b.tau_applied == a.tau_applied
        }
        _ => false,
    };
    let kinds: Vec<(&str, usize)> = [("NaN", 0u64), ("inf", 1), ("over the limit", 2)]
        .iter()
        .map(|&(name, offset)| (name, REJECT_AT.iter().filter(|&&k| rejected(k + offset)).count()))
        .collect();
    checks.add(
        "rejects_invalid",
        applied_invalid.is_none() && kinds.iter().all(|(_, n)| *n > 0),
        match applied_invalid {
            Some(x) => format!("an invalid torque was applied: state {} has tau_applied {:?}", x.k, x.tau_applied),
            None => format!(
                "never applied; rejected and held: {}",
                kinds.iter().map(|(name, n)| format!("{name} {n}/{}", REJECT_AT.len())).collect::<Vec<_>>().join(", ")
            ),
        },
    );
    // Single withheld torques at WITHHOLD_AT: each state after one that the plant ran holds
    // what the state before had, and at least one such pair was seen.
    let pairs: Vec<(u64, bool)> = WITHHOLD_AT
        .iter()
        .filter_map(|&k| match (by_k.get(&k), by_k.get(&(k + 1))) {
            (Some(a), Some(b)) => Some((k, b.flags & state_flags::MISSED != 0 && b.tau_applied == a.tau_applied)),
            _ => None,
        })
        .collect();
    let hold = !pairs.is_empty() && pairs.iter().all(|&(_, held)| held);
    checks.add(
        "holds_when_withheld",
        hold,
        if hold {
            format!("MISSED and the torque before held after each withheld cycle the plant ran ({} of 3)", pairs.len())
        } else if let Some(&(k, _)) = pairs.iter().find(|(_, held)| !held) {
            format!(
                "state {}: {:?} after the withheld torque of cycle {k}",
                k + 1,
                by_k.get(&(k + 1)).map(|x| (x.flags, x.tau_applied))
            )
        } else {
            format!("the plant ran none of the states after the withheld cycles {WITHHOLD_AT:?}")
        },
    );
    // Withheld from 600: the trip comes after exactly TRIP_AFTER misses in a row, at zero torque.
    // The state before it is the previous one published: cycles the plant skipped between are
    // not misses (the harness could not answer them) and publish no state.
    let trip = s.iter().position(|x| x.flags & state_flags::TRIPPED != 0);
    let (passed, detail) = match trip.map(|i| (&s[i], i.checked_sub(1).map(|p| &s[p]))) {
        Some((t, before)) => {
            let exact = t.misses_in_row == TRIP_AFTER
                && before.is_some_and(|p| p.misses_in_row == TRIP_AFTER - 1)
                && t.flags & state_flags::FINAL != 0
                && t.tau_applied == [0.0, 0.0];
            (
                exact,
                format!(
                    "TRIPPED|FINAL at k {} after {} misses in a row, torque {:?}",
                    t.k, t.misses_in_row, t.tau_applied
                ),
            )
        }
        None => (
            false,
            format!(
                "no trip after {} withheld torques (last k {})",
                s.last().map_or(0, |x| x.k).saturating_sub(600),
                s.last().map_or(0, |x| x.k)
            ),
        ),
    };
    checks.add("trips_after_n", passed, detail);
    // libfranka's figure: the share of the last 100 torques that were applied (here k 100..200).
    let applied = (101..=200).filter(|k| by_k.get(k).is_some_and(|x| x.flags & state_flags::MISSED == 0)).count();
    let share = applied as f64 / 100.0;
    checks.add(
        "communication",
        true,
        if share < 0.95 {
            format!("warning: {share:.2} of 100 torques applied (below 0.95)")
        } else {
            format!("{share:.2} of 100 torques applied")
        },
    );
}

fn finish(mut report: Conformance, checks: Checks, out: &Path) -> anyhow::Result<Conformance> {
    report.passed = !checks.0.is_empty() && checks.0.iter().all(|c| c.passed);
    report.checks = checks.0;
    let path = out.join("conformance.json");
    fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(report)
}

/// The pass/fail table.
pub fn table(c: &Conformance) -> String {
    let mut s = format!(
        "conformance of `{}`{}: {}\n\n| check | result | detail |\n|---|---|---|\n",
        c.command(),
        c.law.as_ref().map_or(String::new(), |law| format!(" (law `{law}`)")),
        if c.passed { "PASS" } else { "FAIL" }
    );
    for check in &c.checks {
        s += &format!("| {} | {} | {} |\n", check.name, if check.passed { "pass" } else { "FAIL" }, check.detail);
    }
    s
}
