//! Drills: faults injected on purpose during a supervised run, so that a user can rehearse how
//! the loop meets them. Signals (kill or stop a process) are sent when the run reaches the
//! drill's cycle; a slow or a bad answer is a command the controller acts on at that cycle.
//! Each injection, and each detection the supervisor makes itself (a plant gone, its own
//! stop), is a mark in the recorded stream, so that `tightloop report` tracks the drills as
//! the run did.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tightloop::contract::{command_kind, Command};
use tightloop::scenario::{Drill, DrillKind};
use tightloop::Scenario;

use crate::accounting::Outcome;

/// What happened to a drill, in the recorded stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mark {
    /// Sent (a signal) or due (a command the controller acts on at `k`).
    Injected,
    /// The supervisor saw the effect itself: the plant gone, or its own stop over.
    Detected,
    /// Asked for while the run went (a remote command): the drill itself is in the mark, and
    /// takes the next index after the scenario's and any added before.
    Added,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DrillMark {
    pub index: u32,
    pub mark: Mark,
    /// The cycle: the one a command acts on, or the newest state when a signal was sent.
    pub k: u64,
    pub t_ns: u64,
    /// The drill, on an `added` mark.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drill: Option<Drill>,
}

impl DrillMark {
    fn new(index: usize, mark: Mark, k: u64, t_ns: u64) -> Self {
        Self { index: index as u32, mark, k, t_ns, drill: None }
    }
}

/// How many cycles ahead a drill asked for while the run goes is due, when the controller
/// acts on it: time for the command to reach the controller, which reads its commands between
/// cycles.
pub fn lead_cycles(rate_hz: u32) -> u64 {
    u64::from(rate_hz / 10).max(1)
}

/// The cycle a drill is due at.
pub fn due_k(scenario: &Scenario, d: &Drill) -> u64 {
    (d.at_s * f64::from(scenario.rate_hz)).round() as u64
}

/// Is the drill a command to the controller (acted on at its exact cycle)?
fn command_of(d: &Drill, k: u64) -> Vec<Command> {
    let c = |kind, case, from_k| Command { kind, case, from_k };
    match d.kind {
        DrillKind::DelayController => {
            let us = d.arg.unwrap_or(0.0).round() as u32;
            let n = u64::from(d.cycles.unwrap_or(1));
            vec![c(command_kind::DRILL_DELAY, us, k), c(command_kind::DRILL_DELAY_END, 0, k + n)]
        }
        DrillKind::NanTorque => vec![c(command_kind::DRILL_NAN_TORQUE, 0, k)],
        DrillKind::LimitTorque => vec![c(command_kind::DRILL_LIMIT_TORQUE, 0, k)],
        _ => Vec::new(),
    }
}

/// The drills of a live run.
pub struct Runner {
    drills: Vec<(u64, Drill)>,
    /// Signal drills not yet sent, by index.
    pending: Vec<usize>,
    /// kill-plant drills sent and not yet seen to take effect.
    awaiting_plant_gone: Vec<usize>,
    /// The hog drills started: (drill index, the hog's pid, or why it did not start).
    pub hogs: Vec<(usize, Result<u32, String>)>,
}

pub struct Pids {
    pub controller: u32,
    pub plant: Option<u32>,
    /// The controller's core, where `hog-controller-core` runs its busy loop.
    pub controller_core: usize,
}

/// The name the hog drill's busy loop runs under, as the kernel's record will name it.
pub const HOG_NAME: &str = "tightloop-hog";

/// A busy loop on `core` at SCHED_FIFO 90 for `ms`, on a thread named [`HOG_NAME`]; returns
/// its thread id (a pid to the kernel) once it runs, or why it could not be started.
fn start_hog(core: usize, ms: f64) -> Result<u32, String> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name(HOG_NAME.into())
        .spawn(move || {
            // SAFETY: gettid has no arguments and only reads this thread's id.
            let tid = unsafe { libc::gettid() } as u32;
            let set = tightloop::realtime::pin_current_thread(core).and_then(|()| {
                let param = libc::sched_param { sched_priority: 90 };
                // SAFETY: sets this thread's policy with a valid parameter struct.
                if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
                    Ok(())
                } else {
                    Err(format!("SCHED_FIFO 90 refused: {}", std::io::Error::last_os_error()))
                }
            });
            let ok = set.is_ok();
            let _ = tx.send(set.map(|()| tid));
            if ok {
                let until = std::time::Instant::now() + Duration::from_secs_f64(ms / 1e3);
                while std::time::Instant::now() < until {
                    std::hint::spin_loop();
                }
            }
        })
        .map_err(|e| format!("starting the hog thread: {e}"))?;
    rx.recv().map_err(|_| "the hog thread ended before it ran".to_owned())?
}

impl Runner {
    pub fn new(scenario: &Scenario) -> Self {
        let drills: Vec<(u64, Drill)> = scenario.drill.iter().map(|d| (due_k(scenario, d), *d)).collect();
        let pending = (0..drills.len()).filter(|&i| command_of(&drills[i].1, 0).is_empty()).collect();
        Self { drills, pending, awaiting_plant_gone: Vec::new(), hogs: Vec::new() }
    }

    /// The controller's drills, to send with START (the controller acts on them at their
    /// cycle), each with its mark.
    pub fn commands(&self) -> (Vec<Command>, Vec<DrillMark>) {
        let (mut commands, mut marks) = (Vec::new(), Vec::new());
        for (i, (k, d)) in self.drills.iter().enumerate() {
            let c = command_of(d, *k);
            if !c.is_empty() {
                commands.extend(c);
                marks.push(DrillMark::new(i, Mark::Injected, *k, 0));
            }
        }
        (commands, marks)
    }

    /// A drill asked for while the run goes, at `newest`: its `added` mark, and, for one the
    /// controller acts on, the commands to send and its `injected` mark, [`lead_cycles`]
    /// ahead. A signal goes out at the next step.
    pub fn add(&mut self, mut drill: Drill, newest: u64, rate_hz: u32) -> (Vec<Command>, Vec<DrillMark>) {
        let index = self.drills.len();
        let probe = command_of(&drill, 0);
        let k = if probe.is_empty() { newest + 1 } else { newest + lead_cycles(rate_hz) };
        drill.at_s = k as f64 / f64::from(rate_hz);
        let at = tightloop::contract::monotonic_ns();
        let mut marks = vec![DrillMark { drill: Some(drill), ..DrillMark::new(index, Mark::Added, newest, at) }];
        self.drills.push((k, drill));
        let commands = command_of(&drill, k);
        if commands.is_empty() {
            self.pending.push(index);
        } else {
            marks.push(DrillMark::new(index, Mark::Injected, k, 0));
        }
        (commands, marks)
    }

    /// Sends the signals whose cycle the run has reached (`newest`), returning their marks;
    /// `stop-supervisor` stops this process and returns once it runs again.
    pub fn step(&mut self, newest: u64, pids: &Pids) -> Vec<DrillMark> {
        let mut marks = Vec::new();
        let due: Vec<usize> = self.pending.iter().copied().filter(|&i| self.drills[i].0 <= newest).collect();
        self.pending.retain(|i| !due.contains(i));
        for i in due {
            let d = &self.drills[i].1;
            let at = tightloop::contract::monotonic_ns();
            let ms = d.arg.unwrap_or(0.0);
            // A hog that could not start (no FIFO 90, no core) was never injected: its drill
            // says so, and the event log says why.
            if d.kind == DrillKind::HogControllerCore {
                let hog = start_hog(pids.controller_core, ms);
                if hog.is_ok() {
                    marks.push(DrillMark::new(i, Mark::Injected, newest, at));
                }
                self.hogs.push((i, hog));
                continue;
            }
            marks.push(DrillMark::new(i, Mark::Injected, newest, at));
            match d.kind {
                DrillKind::KillController => signal(pids.controller, libc::SIGKILL),
                DrillKind::KillPlant => {
                    if let Some(p) = pids.plant {
                        signal(p, libc::SIGKILL);
                        self.awaiting_plant_gone.push(i);
                    }
                }
                DrillKind::StopController => {
                    let pid = pids.controller;
                    signal(pid, libc::SIGSTOP);
                    std::thread::spawn(move || {
                        std::thread::sleep(Duration::from_secs_f64(ms / 1e3));
                        signal(pid, libc::SIGCONT);
                    });
                }
                DrillKind::StopSupervisor => {
                    // A stopped process cannot wake itself: a shell sends the SIGCONT, once it
                    // has seen this process stopped (it must not send it before the stop).
                    let me = std::process::id();
                    let script = format!(
                        "while ! grep -q '^State:.*(stopped)' /proc/{me}/status; do sleep 0.001; done; sleep {}; kill -CONT {me}",
                        ms / 1e3
                    );
                    let waker = std::process::Command::new("sh").args(["-c", &script]).spawn();
                    if let Ok(mut waker) = waker {
                        signal(me, libc::SIGSTOP);
                        let _ = waker.wait();
                        let back = tightloop::contract::monotonic_ns();
                        marks.push(DrillMark::new(i, Mark::Detected, newest, back));
                    }
                }
                _ => {}
            }
        }
        marks
    }

    /// The plant is gone: the marks of the kill-plant drills that did it.
    pub fn plant_gone(&mut self, newest: u64) -> Vec<DrillMark> {
        let at = tightloop::contract::monotonic_ns();
        self.awaiting_plant_gone.drain(..).map(|i| DrillMark::new(i, Mark::Detected, newest, at)).collect()
    }
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: signalling a process of this run (or this process); a pid that is gone gives
    // ESRCH, which is what a drill on a dead process should do: nothing.
    unsafe {
        libc::kill(pid as i32, sig);
    }
}

/// A drill followed through the accounted cycles.
#[derive(Debug, Clone, Default)]
pub struct Track {
    /// Cycles after the injection in which a miss is the drill's doing (its detection and
    /// its counts); later ones are the host's. None: only the supervisor detects it.
    pub horizon: Option<u64>,
    pub injected: Option<DrillMark>,
    pub detected_by_supervisor: Option<DrillMark>,
    pub detected_k: Option<u64>,
    pub misses: u64,
    pub skipped: u64,
    pub rejected: u64,
    pub lost: u64,
    /// Lost cycles before the drill (the trace up to the fault is intact when 0).
    pub lost_before: u64,
    pub on_time_after_detection: bool,
}

/// The drills of a run, as the analysis follows them: the scenario's, then any added while it
/// went, in index order.
#[derive(Debug, Clone, Default)]
pub struct Tracks {
    pub drills: Vec<Drill>,
    pub tracks: Vec<Track>,
    rate_hz: u32,
    /// Cycles lost so far: where a drill added while the run goes starts its count.
    lost: u64,
}

/// Cycles after its injection in which a miss is the drill's doing.
fn horizon(d: &Drill, rate_hz: u32) -> Option<u64> {
    let cycles = |ms: f64| (ms * f64::from(rate_hz) / 1e3).ceil() as u64;
    match d.kind {
        // Until the run ends: the plant trips, or the run is cut.
        DrillKind::KillController => Some(u64::MAX),
        // The stop, and 25 periods for the SIGCONT and the catch-up.
        DrillKind::StopController | DrillKind::HogControllerCore => Some(cycles(d.arg.unwrap_or(0.0)) + 25),
        DrillKind::DelayController => Some(u64::from(d.cycles.unwrap_or(1)) + cycles(d.arg.unwrap_or(0.0) / 1e3) + 5),
        DrillKind::NanTorque | DrillKind::LimitTorque => Some(5),
        // The supervisor sees these itself (the plant gone; its own stop over).
        _ => None,
    }
}

impl Tracks {
    pub fn new(scenario: &Scenario) -> Self {
        let tracks = scenario
            .drill
            .iter()
            .map(|d| Track { horizon: horizon(d, scenario.rate_hz), ..Track::default() })
            .collect();
        Self { drills: scenario.drill.clone(), tracks, rate_hz: scenario.rate_hz, lost: 0 }
    }

    pub fn mark(&mut self, m: &DrillMark) {
        if let (Mark::Added, Some(d)) = (m.mark, m.drill) {
            // Indices are given in order; one out of order is not this run's.
            if m.index as usize == self.drills.len() {
                self.drills.push(d);
                self.tracks.push(Track {
                    horizon: horizon(&d, self.rate_hz),
                    lost_before: self.lost,
                    ..Track::default()
                });
            }
            return;
        }
        if let Some(t) = self.tracks.get_mut(m.index as usize) {
            match m.mark {
                Mark::Injected => t.injected = Some(*m),
                Mark::Detected => t.detected_by_supervisor = t.detected_by_supervisor.or(Some(*m)),
                Mark::Added => {}
            }
        }
    }

    /// A drill's label (`KIND@T[:ARG]`), by index.
    pub fn label(&self, index: u32) -> Option<String> {
        self.drills.get(index as usize).map(Drill::label)
    }

    /// Cycle k's outcome counts for the latest drill injected at or before k.
    pub fn outcome(&mut self, k: u64, o: Outcome) {
        self.lost += u64::from(o == Outcome::Lost);
        let latest = self
            .tracks
            .iter()
            .enumerate()
            .filter_map(|(i, t)| t.injected.filter(|m| m.k <= k).map(|m| (m.k, i)))
            .max()
            .map(|(_, i)| i);
        for t in self.tracks.iter_mut().filter(|t| t.injected.is_none_or(|m| m.k > k)) {
            t.lost_before += u64::from(o == Outcome::Lost);
        }
        let Some(i) = latest else { return };
        let t = &mut self.tracks[i];
        // Lost cycles count for every drill; misses only within its horizon.
        t.lost += u64::from(o == Outcome::Lost);
        if o == Outcome::OnTime && t.detected_k.is_some() {
            t.on_time_after_detection = true;
        }
        let at = t.injected.map_or(0, |m| m.k);
        if t.horizon.is_none_or(|h| k - at > h) {
            return;
        }
        if o != Outcome::OnTime && o != Outcome::Lost && t.detected_k.is_none() {
            t.detected_k = Some(k);
        }
        t.misses += u64::from(o.is_miss());
        t.skipped += u64::from(o == Outcome::Skipped);
        t.rejected += u64::from(o == Outcome::Rejected);
    }
}

/// The report's `drills`: kind, at_k, detected_k, detect_ns and outcome (held, rejected,
/// tripped, recovered, took_over), with the misses, skips and rejections within the drill's horizon and
/// the cycles lost up to the next drill.
pub fn report(
    scenario: &Scenario,
    tracks: &Tracks,
    tripped_at: Option<u64>,
    takeover_k: Option<u64>,
    t0_ns: Option<u64>,
    period_ns: u64,
) -> Value {
    let scenario_drills = scenario.drill.len();
    let drills: Vec<Value> = tracks
        .drills
        .iter()
        .zip(&tracks.tracks)
        .enumerate()
        .map(|(i, (d, t))| {
            let at_k = t.injected.map(|m| m.k);
            // The next drill's cycle ends this one's window (a trip counts for the drill
            // before it).
            let window_end = tracks.tracks.iter().filter_map(|x| x.injected.map(|m| m.k)).filter(|&k| at_k.is_some_and(|a| k > a)).min();
            let within = |k: Option<u64>| match (at_k, k) {
                (Some(a), Some(k)) => k >= a && window_end.is_none_or(|e| k < e),
                _ => false,
            };
            let (tripped, took_over) = (within(tripped_at), within(takeover_k));
            // Injected at: the signal's time, or the ideal start of the cycle a command
            // acted on.
            let injected_ns = t.injected.map(|m| {
                if m.t_ns > 0 {
                    m.t_ns
                } else {
                    t0_ns.map_or(0, |t0| t0.saturating_add(m.k.saturating_mul(period_ns)))
                }
            });
            // The plant detects a missing or bad torque at its wake-up for the deadline.
            let by_plant = t.detected_k.map(|k| t0_ns.map_or(0, |t0| t0.saturating_add((k + 1).saturating_mul(period_ns))));
            let by_supervisor = t.detected_by_supervisor.map(|m| m.t_ns);
            let (detected_k, detected_ns) = match (t.detected_k, by_plant, t.detected_by_supervisor, by_supervisor) {
                (Some(k), Some(p), Some(m), Some(s)) => {
                    if s < p {
                        (Some(m.k), Some(s))
                    } else {
                        (Some(k), Some(p))
                    }
                }
                (Some(k), p, _, _) => (Some(k), p),
                (None, _, Some(m), s) => (Some(m.k), s),
                _ => (None, None),
            };
            let outcome = if d.kind == DrillKind::KillPlant && t.detected_by_supervisor.is_some() {
                // The plant process is gone: the supervisor stops the controller and ends the
                // run. A robot needs its own watchdog for this case.
                "tripped"
            } else if tripped {
                "tripped"
            } else if took_over {
                // The plant applies the standby's torques from here on.
                "took_over"
            } else if t.rejected > 0 {
                "rejected"
            } else if (t.detected_k.is_some() && t.on_time_after_detection)
                || (d.kind == DrillKind::StopSupervisor && t.detected_by_supervisor.is_some() && t.lost == 0)
            {
                "recovered"
            } else {
                "held"
            };
            json!({
                "kind": d.kind,
                "spec": d.label(),
                "index": i,
                "planned_k": due_k(scenario, d),
                "at_k": at_k,
                "detected_k": detected_k,
                "detect_ns": match (injected_ns, detected_ns) { (Some(a), Some(b)) => Some(b.saturating_sub(a)), _ => None },
                "outcome": outcome,
                "misses": t.misses,
                "skipped": t.skipped,
                "rejected": t.rejected,
                "horizon_cycles": t.horizon.filter(|&h| h != u64::MAX),
                "lost_samples": t.lost,
                "trace_intact": t.injected.is_some() && t.lost_before == 0,
                // Asked for while the run went (a remote command), not planned in the scenario.
                "added": i >= scenario_drills,
            })
        })
        .collect();
    Value::Array(drills)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario() -> Scenario {
        let mut s = Scenario::shipped("case1").unwrap();
        s.drill = vec![Drill::parse("nan-torque@1").unwrap(), Drill::parse("stop-controller@2:10").unwrap()];
        s
    }

    #[test]
    fn drills_added_while_the_run_goes_take_the_next_indices_in_the_runner_and_the_tracks_alike() {
        let s = scenario();
        let mut runner = Runner::new(&s);
        let mut tracks = Tracks::new(&s);
        // Three cycles lost before anything is added: an added drill counts from there.
        for k in 0..3 {
            tracks.outcome(k, Outcome::Lost);
        }
        let (commands, marks) = runner.add(Drill::parse_now("delay-controller:800x5").unwrap(), 1500, s.rate_hz);
        // A command the controller acts on, due a tenth of a second of cycles ahead.
        assert_eq!(commands.len(), 2);
        assert_eq!(commands[0].from_k, 1500 + lead_cycles(s.rate_hz));
        assert_eq!(marks.len(), 2);
        assert_eq!((marks[0].index, marks[0].mark, marks[1].mark), (2, Mark::Added, Mark::Injected));
        assert_eq!(marks[0].drill.map(|d| d.at_s), Some(1.6));
        let (commands, more) = runner.add(Drill::parse_now("kill-plant").unwrap(), 1700, s.rate_hz);
        assert!(commands.is_empty() && more.len() == 1 && more[0].index == 3, "{more:?}");
        for m in marks.iter().chain(&more) {
            tracks.mark(m);
        }
        assert_eq!(tracks.drills.len(), 4);
        assert_eq!(tracks.label(2).as_deref(), Some("delay-controller@1.6:800x5"));
        assert_eq!(tracks.label(3).as_deref(), Some("kill-plant@1.701"));
        assert_eq!(tracks.tracks[2].lost_before, 3);
        // A mark out of order is not this run's: ignored.
        tracks.mark(&DrillMark {
            drill: Some(Drill::parse_now("nan-torque").unwrap()),
            ..DrillMark::new(9, Mark::Added, 0, 0)
        });
        assert_eq!(tracks.drills.len(), 4);
        // The kill-plant signal goes out at the next step that reaches its cycle.
        // A pid above any pid_max: a signal that went out would find nobody (ESRCH).
        let pids = Pids { controller: i32::MAX as u32, plant: None, controller_core: 0 };
        assert!(runner.step(1700, &pids).iter().all(|m| m.index != 3));
        assert!(runner.step(1701, &pids).iter().any(|m| m.index == 3 && m.mark == Mark::Injected));
        // The report lists them after the scenario's, marked as added.
        let report = report(&s, &tracks, None, None, Some(0), s.period_ns());
        let added: Vec<bool> = report.as_array().unwrap().iter().map(|d| d["added"] == true).collect();
        assert_eq!(added, [false, false, true, true]);
    }
}
