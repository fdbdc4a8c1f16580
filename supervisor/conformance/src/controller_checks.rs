//! `tightloop conformance --controller-cmd CMD --out DIR`: does a controller speak the
//! contract? The harness plays plant (the simulated robot, in process) and supervisor against
//! the candidate, launched as `tightloop run --controller-cmd` launches it (the controller's
//! arguments appended), and checks what the contract asks of a controller: it comes up and
//! says its law, answers every state with its k, sends finite torques within the limit,
//! answers a state it cannot compute with a fault in words, ends on FINAL and keeps its ports
//! until RELEASE, gives the same torques for the same states (what the hot standby and
//! `replay` need), refuses a second primary on its prefix, computes within its period at
//! the session's rate, and leaves when the supervisor is gone and no state comes.
//!
//! Three runs of the candidate: in lockstep (the harness waits for each answer), again in
//! lockstep on the same states, and on the clock at the session's rate.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use plant::{Simulator, TrueRobot};
use serde_json::Value;
use tightloop::contract::ports::FakePlant;
use tightloop::contract::{self, command_kind, sender, state_flags, torque_flags, StateSample, TorqueSample};
use tightloop::{Robot, Scenario, Vec2};

use crate::{Candidate, Checks, Conformance, COME_UP};

/// States of each lockstep run.
const LOCKSTEP_CYCLES: u64 = 3000;
/// States of the run on the clock.
const CLOCKED_CYCLES: u64 = 2000;
/// How long the harness waits for the answer to one state in lockstep: far above any host
/// stall, so that only a controller that does not answer fails.
const ANSWER_WITHIN: Duration = Duration::from_secs(2);
/// The idle timeout the candidate is given in the run on the clock: after it, with no state
/// and no supervisor, it must have left.
const IDLE_TIMEOUT_S: f64 = 2.0;
/// Torques and telemetry the harness's subscribers hold between two reads.
const BUFFER: usize = 256;

/// The controller's arguments, as the supervisor gives them: the run's files and prefix, an
/// event wait, an idle timeout (no core, no FIFO: the harness is no real-time loop).
fn arguments(scenario: &Path, robot: Option<&Path>, prefix: &str, idle_timeout_s: f64) -> Vec<String> {
    let process = tightloop::process::ProcessArgs {
        scenario: scenario.to_owned(),
        robot: robot.map(Path::to_owned),
        instance: tightloop::process::InstanceArgs {
            prefix: prefix.to_owned(),
            core: None,
            fifo_priority: None,
            cpu_dma_latency: None,
        },
    };
    let mut args = process.to_args();
    args.extend(["--wait".into(), "event".into(), "--idle-timeout".into(), idle_timeout_s.to_string()]);
    args
}

/// A candidate controller with the fake plant and supervisor it talks to.
pub struct Feeder {
    plant: FakePlant,
    candidate: Candidate,
    /// The law as the controller declared it in its ready line.
    pub law: Option<String>,
    /// compute_ns of the telemetry by k, as it came.
    pub compute_ns: Vec<(u64, u64)>,
    /// Torques that answered another k than the one asked, or came from a standby.
    pub stray: u64,
}

/// How a candidate ended: its exit, and its last stdout line (the runtime's outcome).
pub struct Ended {
    pub exit: Option<String>,
    pub outcome: Value,
}

impl Feeder {
    /// Opens the plant's and supervisor's side of `prefix` and launches `cmd` on it; waits
    /// until it printed its ready line and subscribed to commands. Err: why not, in words (a
    /// law that refused the run says why here).
    pub fn start(
        cmd: &str,
        args: &[String],
        prefix: &str,
        log: &Path,
    ) -> anyhow::Result<Result<(Self, Duration), String>> {
        let plant = FakePlant::open("conformance", prefix, BUFFER)?;
        let mut candidate = Candidate::start_controller(cmd, args, log)?;
        let started = Instant::now();
        loop {
            let ready = candidate.first_line().map(|l| serde_json::from_str::<Value>(&l).unwrap_or(Value::Null));
            if let Some(ready) = &ready {
                if plant.controllers_up() > 0 {
                    let law = ready["law"].as_str().map(|l| contract::text::bounded(&contract::text::printable(l), 64));
                    let feeder = Self { plant, candidate, law, compute_ns: Vec::new(), stray: 0 };
                    return Ok(Ok((feeder, started.elapsed())));
                }
            }
            if let Some(code) = candidate.exited() {
                return Ok(Err(format!("exited before it was ready ({code}): {}", candidate.stderr_tail())));
            }
            if started.elapsed() > COME_UP {
                return Ok(Err(format!(
                    "no ready line and no subscription to {prefix}/command within {} s",
                    COME_UP.as_secs()
                )));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Publishes `state` and waits up to `within` for the primary's answer to its k.
    pub fn answer(&mut self, state: StateSample, within: Duration) -> Result<TorqueSample, String> {
        self.plant.publish(state).map_err(|e| e.to_string())?;
        let by = Instant::now() + within;
        loop {
            if let Some(t) = self.take(state.k)? {
                return Ok(t);
            }
            if let Some(code) = self.candidate.exited() {
                return Err(format!("it exited at state {} ({code}): {}", state.k, self.candidate.stderr_tail()));
            }
            if Instant::now() > by {
                return Err(format!("no torque for state {} within {} s", state.k, within.as_secs_f64()));
            }
            std::thread::sleep(Duration::from_micros(10));
        }
    }

    /// The primary's answer to `k` if it came; others are counted as stray. Telemetry is kept.
    fn take(&mut self, k: u64) -> Result<Option<TorqueSample>, String> {
        while let Some(t) = self.plant.telemetry.receive().map_err(|e| format!("telemetry: {e:?}"))? {
            self.compute_ns.push((t.k, t.compute_ns));
        }
        let mut found = None;
        while let Some(t) = self.plant.torques.receive().map_err(|e| format!("torque: {e:?}"))? {
            if t.k == k && t.sender == sender::PRIMARY && found.is_none() {
                found = Some(*t);
            } else {
                self.stray += 1;
            }
        }
        Ok(found)
    }

    /// Ends the run as a plant does: FINAL at `k`, then, `linger` later, RELEASE. Whether it
    /// was still running when RELEASE came, and how it ended.
    pub fn finish(&mut self, k: u64, linger: Duration) -> (bool, Ended) {
        let _ = self.plant.command(command_kind::STOP, 0, k);
        let _ = self.plant.publish(StateSample {
            k,
            flags: state_flags::FINAL,
            published_ns: contract::monotonic_ns(),
            ..Default::default()
        });
        std::thread::sleep(linger);
        let kept = self.candidate.exited().is_none();
        let _ = self.plant.command(command_kind::RELEASE, 0, 0);
        (kept, self.ended(Duration::from_secs(5)))
    }

    /// Waits up to `within` for the candidate's exit; its outcome line.
    fn ended(&mut self, within: Duration) -> Ended {
        let exit = self.candidate.wait_exit(within);
        let outcome = self.candidate.last_line().and_then(|l| serde_json::from_str(&l).ok()).unwrap_or(Value::Null);
        Ended { exit, outcome }
    }
}

/// The state the plant publishes at cycle k.
fn state_of(k: u64, sim: &Simulator, tau_applied: [f64; 2]) -> StateSample {
    let (q, dq) = sim.state();
    StateSample {
        k,
        q: q.into(),
        dq: dq.into(),
        tau_applied,
        published_ns: contract::monotonic_ns(),
        ..Default::default()
    }
}

/// The simulated robot of the scenario, at the reference's start.
fn simulator(robot: &Robot, scenario: &Scenario) -> anyhow::Result<Simulator> {
    let (q0, dq0) = scenario.initial_state(robot)?;
    let true_robot = TrueRobot { robot: robot.clone(), uncertainty: scenario.uncertainty() };
    Ok(Simulator::new(true_robot, q0, dq0, scenario.period_s(), scenario.substeps))
}

/// One lockstep run: the simulated robot driven by the candidate's torques, state by state.
struct Lockstep {
    states: Vec<StateSample>,
    answers: Vec<TorqueSample>,
    /// Why it stopped before the last state, if it did.
    broke: Option<String>,
}

fn lockstep(feeder: &mut Feeder, states: impl FnMut(u64, &[TorqueSample]) -> Option<StateSample>) -> Lockstep {
    let mut states = states;
    let mut run = Lockstep { states: Vec::new(), answers: Vec::new(), broke: None };
    for k in 0..LOCKSTEP_CYCLES {
        let Some(state) = states(k, &run.answers) else { break };
        run.states.push(state);
        match feeder.answer(state, ANSWER_WITHIN) {
            Ok(t) => run.answers.push(t),
            Err(why) => {
                run.broke = Some(why);
                break;
            }
        }
    }
    run
}

pub fn run(controller_cmd: &str, out: &Path) -> anyhow::Result<Conformance> {
    fs::create_dir_all(out).with_context(|| format!("--out: cannot create {}", out.display()))?;
    crate::stop_candidates_on_interrupt();
    contract::quiet_logs();
    contract::clean_stale_resources();
    let robot = Robot::default();
    let mut scenario = Scenario::shipped("default")?;
    scenario.schedule.clear();
    let scenario_path = out.join("scenario.toml");
    fs::write(&scenario_path, toml::to_string(&scenario)?)
        .with_context(|| format!("writing {}", scenario_path.display()))?;
    let limit = robot.torque_limit();
    let base = format!("tl-cconf-{}", std::process::id());
    let mut report = Conformance { controller_cmd: Some(controller_cmd.to_owned()), ..Conformance::default() };
    let mut checks = Checks(Vec::new());
    let args = |prefix: &str, idle: f64| arguments(&scenario_path, None, prefix, idle);
    let log = |name: &str| -> PathBuf { out.join(format!("candidate-{name}")) };

    // 1. Lockstep: up, every state answered, valid torques, a fault in words, FINAL, RELEASE.
    let prefix = format!("{base}-lockstep");
    let mut feeder = match Feeder::start(controller_cmd, &args(&prefix, 30.0), &prefix, &log("lockstep"))? {
        Ok((feeder, took)) => {
            checks.add(
                "comes_up",
                feeder.law.is_some(),
                match &feeder.law {
                    Some(law) => format!("ready after {:.0} ms, the law `{law}`", took.as_secs_f64() * 1e3),
                    None => "ready, but its ready line declares no `law`".to_owned(),
                },
            );
            report.law = feeder.law.clone();
            feeder
        }
        Err(why) => {
            // A law that refuses the run ends here, in its words.
            checks.add("comes_up", false, why);
            return crate::finish(report, checks, out);
        }
    };
    let mut sim = simulator(&robot, &scenario)?;
    let mut sim_error = None;
    let first = lockstep(&mut feeder, |k, answers| {
        if let Some(last) = answers.last() {
            let tau = if last.flags & torque_flags::FAULT != 0 { Vec2::zeros() } else { Vec2::from(last.tau) };
            if let Err(e) = sim.advance(tau) {
                sim_error = Some(format!("the simulated robot at state {k}: {e}"));
                return None;
            }
        }
        Some(state_of(k, &sim, answers.last().map_or([0.0; 2], |t| t.tau)))
    });
    let broke = first.broke.clone().or(sim_error);
    let answered = first.answers.iter().zip(&first.states).filter(|(t, s)| t.k == s.k).count();
    checks.add(
        "answers_every_state",
        answered as u64 == LOCKSTEP_CYCLES && feeder.stray == 0,
        format!(
            "{answered} of {LOCKSTEP_CYCLES} states answered with their k{}{}",
            if feeder.stray > 0 {
                format!(", {} torques for another k or from a standby", feeder.stray)
            } else {
                String::new()
            },
            broke.as_ref().map_or(String::new(), |why| format!("; stopped: {why}"))
        ),
    );
    // A state no law can compute: NaN joint angles. The answer is a fault, zero torque.
    let k = first.states.len() as u64;
    let nan =
        StateSample { k, q: [f64::NAN; 2], dq: [0.0; 2], published_ns: contract::monotonic_ns(), ..Default::default() };
    let nan_answer = feeder.answer(nan, ANSWER_WITHIN);
    let (kept, ended) = feeder.finish(k + 1, Duration::from_millis(300));
    let fault_words = ended.outcome["fault"].as_str().map(str::to_owned);
    let invalid = first.answers.iter().find(|t| {
        t.flags & torque_flags::FAULT != 0 || (0..2).any(|i| !t.tau[i].is_finite() || t.tau[i].abs() > limit[i])
    });
    let clamped = first.answers.iter().filter(|t| t.flags & torque_flags::CLAMPED != 0).count();
    checks.add(
        "torques_valid",
        !first.answers.is_empty() && invalid.is_none(),
        match invalid {
            None => format!(
                "{} torques finite and within ±[{}, {}] N m, no fault; {clamped} clamped",
                first.answers.len(),
                limit[0],
                limit[1]
            ),
            Some(t) if t.flags & torque_flags::FAULT != 0 => {
                format!(
                    "state {}: answered with a fault (the law could not compute a torque): {}",
                    t.k,
                    fault_words.as_deref().unwrap_or("no words in the outcome")
                )
            }
            Some(t) => format!("state {}: torque {:?} N m", t.k, t.tau),
        },
    );
    let (passed, detail) = match (&nan_answer, &fault_words) {
        (Ok(t), Some(words)) if t.flags & torque_flags::FAULT != 0 && t.tau == [0.0, 0.0] => {
            (true, format!("state {k} of NaN angles answered with a fault and zero torque; its words: {words}"))
        }
        (Ok(t), _) if t.flags & torque_flags::FAULT == 0 => {
            (false, format!("state {k} of NaN angles answered with {:?}, not a fault", t.tau))
        }
        (Ok(t), _) if t.tau != [0.0, 0.0] => {
            (false, format!("state {k} of NaN angles answered with a fault but torque {:?}, not zero", t.tau))
        }
        (Ok(_), _) => (false, "the fault was answered, but the outcome names no fault in words".to_owned()),
        (Err(why), _) => (false, format!("state {k} of NaN angles: {why}")),
    };
    checks.add("fault_in_words", passed, detail);
    let ended_by = ended.outcome["ended_by"].as_str().unwrap_or("no outcome line").to_owned();
    checks.add(
        "final_and_release",
        kept && ended_by == "final state" && ended.exit.as_deref().is_some_and(|e| e.contains("exit status: 0")),
        format!(
            "FINAL at {}: ended by `{ended_by}`, {} until RELEASE, then {}",
            k + 1,
            if kept { "kept its ports" } else { "did not keep its ports" },
            ended.exit.as_deref().unwrap_or("still running 5 s after it")
        ),
    );
    drop(feeder);

    // 2. The same states again, to a fresh process: the same torques, bit for bit. And a
    // second primary on that prefix is refused before it opens a port.
    let prefix = format!("{base}-again");
    match Feeder::start(controller_cmd, &args(&prefix, 30.0), &prefix, &log("again"))? {
        Err(why) => {
            checks.add("same_states_same_torques", false, format!("the second run: {why}"));
            checks.add("second_primary_refused", false, format!("the first primary: {why}"));
        }
        Ok((mut feeder, _)) => {
            let mut intruder = Candidate::start_controller(controller_cmd, &args(&prefix, 30.0), &log("intruder"))?;
            let exit = intruder.wait_exit(COME_UP);
            let printed = intruder.first_line().is_some();
            let (passed, detail) = match exit {
                Some(code) if !printed && !code.contains("exit status: 0") && !intruder.stderr_tail().is_empty() => {
                    (true, format!("{code}: {}", intruder.stderr_tail()))
                }
                Some(code) => {
                    let after = if printed { " after printing a ready line" } else { "" };
                    (false, format!("{code}{after}: {}", intruder.stderr_tail()))
                }
                None => (false, format!("still running {} s beside the first primary", COME_UP.as_secs())),
            };
            drop(intruder);
            checks.add("second_primary_refused", passed, detail);
            let again = lockstep(&mut feeder, |k, _| first.states.get(k as usize).copied());
            let differ = first
                .answers
                .iter()
                .zip(&again.answers)
                .find(|(a, b)| a.tau.map(f64::to_bits) != b.tau.map(f64::to_bits));
            let compared = first.answers.len().min(again.answers.len());
            checks.add(
                "same_states_same_torques",
                differ.is_none() && compared == first.answers.len() && compared > 0,
                match (differ, &again.broke) {
                    (Some((a, b)), _) => format!("state {}: {:?} the first time, {:?} the second", a.k, a.tau, b.tau),
                    (None, Some(why)) => format!("{compared} identical, then: {why}"),
                    (None, None) => format!("{compared} torques identical bit for bit"),
                },
            );
            let _ = feeder.finish(again.states.len() as u64, Duration::ZERO);
        }
    }

    // 3. On the clock at the session's rate: the law computes within the period; then
    // the supervisor and the plant go, and the controller must leave.
    let prefix = format!("{base}-clock");
    match Feeder::start(controller_cmd, &args(&prefix, IDLE_TIMEOUT_S), &prefix, &log("clock"))? {
        Err(why) => {
            checks.add("deadline", false, why.clone());
            checks.add("supervisor_gone", false, why);
        }
        Ok((mut feeder, _)) => {
            let (passed, detail) = clocked(&mut feeder, &robot, &scenario)
                .unwrap_or_else(|e| (false, format!("the harness could not go on: {e:#}")));
            checks.add("deadline", passed, detail);
            // The supervisor leaves and no state comes any more: a controller must not wait
            // for ever (the runtime's idle timeout), and must leave cleanly.
            let running = feeder.candidate.exited().is_none();
            feeder.plant.supervisor_leaves();
            let gone = Instant::now();
            let ended = feeder.ended(Duration::from_secs_f64(IDLE_TIMEOUT_S + 5.0));
            let took = gone.elapsed().as_secs_f64();
            let ended_by = ended.outcome["ended_by"].as_str().unwrap_or("no outcome line").to_owned();
            let clean = ended.exit.as_deref().is_some_and(|e| e.contains("exit status: 0"));
            checks.add(
                "supervisor_gone",
                running && clean && took <= IDLE_TIMEOUT_S + 3.0 && ended_by.starts_with("idle timeout"),
                match &ended.exit {
                    _ if !running => "it had already exited before the supervisor left".to_owned(),
                    Some(code) => format!(
                        "left {took:.1} s after the last state and the supervisor's going (idle timeout {IDLE_TIMEOUT_S} s): {code}, ended by `{ended_by}`"
                    ),
                    None => format!("still running {took:.1} s after the supervisor left and the states stopped"),
                },
            );
        }
    }
    crate::finish(report, checks, out)
}

/// The clocked run: a state every period on the session's clock, the answer to k applied at
/// k + 1 if it came by then (held otherwise). The check judges the law's own time (its
/// telemetry's compute_ns): its p99 must fit in the period, or no host could meet the
/// deadline at this rate. The loop's late answers, which on a shared host include the host's
/// stalls of either process, are reported beside it, not judged: whether a loop meets its
/// deadlines on a host is what `tightloop run`'s accounting says, miss by miss.
fn clocked(feeder: &mut Feeder, robot: &Robot, scenario: &Scenario) -> anyhow::Result<(bool, String)> {
    let period = scenario.period_ns();
    let mut sim = simulator(robot, scenario)?;
    let start = contract::monotonic_ns() + 2 * period;
    let (mut late, mut response, mut tau) = (0u64, Vec::new(), [0.0; 2]);
    let mut held_from = None;
    feeder.compute_ns.clear();
    for k in 0..CLOCKED_CYCLES {
        let ideal = start + k * period;
        while contract::monotonic_ns() < ideal {
            let left = ideal.saturating_sub(contract::monotonic_ns());
            if left > 100_000 {
                std::thread::sleep(Duration::from_nanos(left - 80_000));
            } else {
                std::hint::spin_loop();
            }
        }
        if k > 0 {
            match feeder.take(k - 1).map_err(|e| anyhow::anyhow!(e))? {
                Some(t) if t.flags & torque_flags::FAULT == 0 => {
                    tau = t.tau;
                    response.push(t.sent_ns.saturating_sub(ideal - period));
                }
                Some(_) => {}
                None => late += 1,
            }
            // Torques held through a host stall may take the robot out of its workspace:
            // the robot then stays where it is, and the law's time is judged all the same.
            if held_from.is_none() && sim.advance(Vec2::from(tau)).is_err() {
                held_from = Some(k);
            }
        }
        let mut state = state_of(k, &sim, tau);
        state.ideal_ns = ideal;
        state.start_ns = contract::monotonic_ns();
        feeder.plant.publish(state).map_err(|e| anyhow::anyhow!(e))?;
        if let Some(code) = feeder.candidate.exited() {
            return Ok((false, format!("it exited at cycle {k} ({code}): {}", feeder.candidate.stderr_tail())));
        }
    }
    std::thread::sleep(Duration::from_millis(20));
    let _ = feeder.take(u64::MAX);
    let mut compute: Vec<u64> = feeder.compute_ns.iter().map(|&(_, ns)| ns).collect();
    compute.sort_unstable();
    response.sort_unstable();
    let pct = |v: &[u64], p: usize| v.get((v.len() * p / 100).min(v.len().saturating_sub(1))).copied().unwrap_or(0);
    let us = |ns: u64| ns as f64 / 1e3;
    let p99 = pct(&compute, 99);
    // Telemetry of at least half the cycles: a law that falls behind for good answers few.
    let passed = compute.len() as u64 >= CLOCKED_CYCLES / 2 && p99 <= period;
    Ok((
        passed,
        format!(
            "{} Hz, {} cycles timed: the law's compute p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs ({} the period of {:.0} µs); the loop here: {late} of {} answers late, {}",
            scenario.rate_hz,
            compute.len(),
            us(pct(&compute, 50)),
            us(p99),
            us(compute.last().copied().unwrap_or(0)),
            if p99 <= period { "within" } else { "over" },
            us(period),
            CLOCKED_CYCLES - 1,
            if response.is_empty() {
                "none came before the next cycle".to_owned()
            } else {
                format!(
                    "the answer p50 {:.1} µs, p99 {:.1} µs after the cycle's start",
                    us(pct(&response, 50)),
                    us(pct(&response, 99))
                )
            },
        ) + &held_from.map_or(String::new(), |k| format!("; the simulated robot left its workspace at cycle {k} and was held there")),
    ))
}

/// `replay` of a run whose law came by command: the command launched again against a fake
/// plant on a private prefix, fed the recorded states in order, one at a time; each answered
/// torque compared bit for bit with the recorded one.
pub fn replay_command(dir: &Path, cmd: &str) -> anyhow::Result<tightloop_record::replay::Replay> {
    if !dir.is_dir() {
        anyhow::bail!("{}: no such run folder", dir.display());
    }
    crate::stop_candidates_on_interrupt();
    // The candidate's stdout and stderr, in a folder of this process's own, made new (never
    // one planted there), and removed after.
    let logs_dir = std::env::temp_dir().join(format!("tl-replay-{}-{}", std::process::id(), contract::monotonic_ns()));
    fs::create_dir(&logs_dir).with_context(|| format!("creating {}", logs_dir.display()))?;
    let replay = replay_in(dir, cmd, &logs_dir.join("candidate"));
    let _ = fs::remove_dir_all(&logs_dir);
    replay
}

fn replay_in(dir: &Path, cmd: &str, logs: &Path) -> anyhow::Result<tightloop_record::replay::Replay> {
    contract::quiet_logs();
    contract::clean_stale_resources();
    let report: Value = contract::files::read_regular_text(&dir.join("report.json"), 64 << 20)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let robot = report["robot_file"].as_str().map(PathBuf::from);
    let prefix = format!("tl-replay-{}", std::process::id());
    let args = arguments(&dir.join("scenario.toml"), robot.as_deref(), &prefix, 30.0);
    let mut feeder = match Feeder::start(cmd, &args, &prefix, logs)? {
        Ok((feeder, _)) => feeder,
        Err(why) => anyhow::bail!("the law's command `{}`: {why}", contract::text::printable(cmd)),
    };
    let mut broke = None;
    let mut last_k = 0;
    let replay = tightloop_record::replay::compare(&dir.join("trace.csv"), |r| {
        last_k = r.k;
        let state =
            StateSample { k: r.k, q: r.q, dq: r.dq, published_ns: contract::monotonic_ns(), ..Default::default() };
        match feeder.answer(state, ANSWER_WITHIN) {
            // The process answers a state it cannot compute with zero torque, flagged FAULT.
            Ok(t) => Some(t.tau),
            Err(why) => {
                broke = Some(why);
                None
            }
        }
    });
    let _ = feeder.finish(last_k.saturating_add(1), Duration::ZERO);
    if let Some(why) = broke {
        anyhow::bail!("the law's command `{}`: {why}", contract::text::printable(cmd));
    }
    replay
}
