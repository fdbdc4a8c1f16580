//! The driver lifecycle through the real runtime and real iceoryx2 services: this test
//! plays supervisor and controller, a recording driver plays the robot. On every way out
//! (end, STOP, trip, an error, a panic, a signal, a supervisor gone, a refused session) the
//! driver is stopped safely exactly once.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tightloop_contract::ports::FakePeers;
use tightloop_contract::session::{ScheduledCase, Session, SessionReply, CONTRACT_VERSION, MAX_SCHEDULE};
use tightloop_contract::{self as contract, command_kind, state_flags, StateSample};
use tightloop_driver::{Driver, DriverError, JointState, Mode, Pacing, RunConfig, RunError, RunOutcome, Wait};

/// The runtime's stop request is process-wide: these tests run one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

#[derive(Clone, Default)]
struct Calls(Arc<Mutex<Vec<String>>>);

impl Calls {
    fn push(&self, call: &str) {
        self.0.lock().unwrap().push(call.to_owned());
    }
    fn list(&self) -> Vec<String> {
        self.0.lock().unwrap().clone()
    }
    fn count(&self, call: &str) -> usize {
        self.list().iter().filter(|c| *c == call).count()
    }
}

#[derive(Default)]
struct Recording {
    calls: Calls,
    reads: u64,
    writes: u64,
    fail_read_at: Option<u64>,
    panic_write_at: Option<u64>,
    refuse: bool,
}

impl Driver for Recording {
    fn configure(&mut self, session: &Session) -> Result<(), DriverError> {
        self.calls.push("configure");
        if self.refuse {
            return Err(DriverError::Refused(format!("this robot does not run at {:.0} Hz", session.period_hz())));
        }
        Ok(())
    }
    fn position(&mut self) -> Result<JointState, DriverError> {
        self.calls.push("position");
        Ok(JointState { q: [0.1, 0.2], dq: [0.0; 2] })
    }
    fn activate(&mut self) -> Result<(), DriverError> {
        self.calls.push("activate");
        Ok(())
    }
    fn read(&mut self) -> Result<JointState, DriverError> {
        self.reads += 1;
        if self.fail_read_at == Some(self.reads) {
            self.calls.push("read failed");
            return Err(DriverError::Io("encoder bus down".into()));
        }
        Ok(JointState { q: [0.1, 0.2], dq: [0.0; 2] })
    }
    fn write(&mut self, _tau: [f64; 2]) -> Result<(), DriverError> {
        self.writes += 1;
        if self.panic_write_at == Some(self.writes) {
            panic!("the driver panicked on purpose");
        }
        Ok(())
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.calls.push("deactivate");
        Ok(())
    }
    fn safe_stop(&mut self) {
        self.calls.push("safe_stop");
    }
}

type Peers = FakePeers;

fn peers(prefix: &str) -> Peers {
    FakePeers::open("lifecycle-test", prefix, 256).unwrap()
}

fn session(cycles: u64) -> Session {
    Session {
        session_id: 42,
        contract_version: CONTRACT_VERSION,
        initial_case: 1,
        period_ns: 1_000_000,
        cycles,
        trip_after_misses: 3,
        schedule_len: 0,
        scenario_hash: 0,
        torque_limit: [10.0; 2],
        q0: [0.1, 0.2],
        dq0: [0.0; 2],
        q0_tolerance: 0.05,
        schedule: [ScheduledCase::default(); MAX_SCHEDULE],
        takeover_after_misses: 0,
        reserved: 0,
    }
}

fn command(p: &Peers, kind: u32) {
    p.command(kind, 0, 0).unwrap();
}

type PlantThread = std::thread::JoinHandle<std::thread::Result<Result<RunOutcome, RunError>>>;

/// Starts the runtime on a thread with `driver`, does the session, and (if accepted) START.
fn start(prefix: &str, driver: Recording, mode: Mode, cycles: u64) -> (Peers, SessionReply, PlantThread) {
    start_with(prefix, driver, mode, session(cycles))
}

fn start_with(prefix: &str, mut driver: Recording, mode: Mode, session: Session) -> (Peers, SessionReply, PlantThread) {
    let p = peers(prefix);
    let mut config = RunConfig::new(prefix, mode);
    config.start_timeout = Duration::from_secs(10);
    let plant =
        std::thread::spawn(move || catch_unwind(AssertUnwindSafe(|| tightloop_driver::serve(&mut driver, &config))));
    let by = Instant::now() + Duration::from_secs(10);
    while !p.plant_up() {
        assert!(Instant::now() < by, "the plant never subscribed");
        std::thread::sleep(Duration::from_millis(1));
    }
    let reply = p.offer(session, Duration::from_secs(10)).expect("a session reply");
    if reply.accepted == 1 {
        command(&p, command_kind::START);
    }
    (p, reply, plant)
}

/// Plays the controller: answers each state (while `answer(k)`), runs `at(k)` after each, and
/// returns the states up to FINAL. After FINAL, releases the plant.
fn drive(p: &mut Peers, answer: impl Fn(u64) -> bool, mut at: impl FnMut(&mut Peers, u64)) -> Vec<StateSample> {
    let mut seen = Vec::new();
    let by = Instant::now() + Duration::from_secs(20);
    loop {
        assert!(Instant::now() < by, "no FINAL state: {:?}", seen.last());
        let Some(s) = p.states.receive().unwrap().map(|s| *s) else {
            std::thread::yield_now();
            continue;
        };
        seen.push(s);
        if s.flags & state_flags::FINAL != 0 {
            command(p, command_kind::RELEASE);
            return seen;
        }
        if answer(s.k) {
            p.answer(s.k, [0.1; 2]).unwrap();
        }
        at(p, s.k);
    }
}

fn outcome(plant: PlantThread) -> RunOutcome {
    plant.join().unwrap().expect("no panic").expect("the run ends without an error")
}

fn prefix(name: &str) -> String {
    format!("tl-lifecycle-{}-{name}", std::process::id())
}

const LOCKSTEP: Mode = Mode::Lockstep(Wait::Event);

#[test]
fn the_end_of_a_run_deactivates_then_stops_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rec = Recording::default();
    let calls = rec.calls.clone();
    let (mut p, reply, plant) = start(&prefix("end"), rec, LOCKSTEP, 5);
    assert_eq!(reply.accepted, 1);
    assert_eq!(reply.q, [0.1, 0.2], "the plant reports where the robot is");
    let states = drive(&mut p, |_| true, |_, _| {});
    let o = outcome(plant);
    assert_eq!(states.last().unwrap().k, 5);
    assert_eq!((o.safe_stops, o.tripped, o.stopped_by_command), (1, false, false));
    assert_eq!(calls.list(), ["configure", "position", "activate", "deactivate", "safe_stop"]);
}

#[test]
fn stop_by_command_stops_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rec = Recording::default();
    let calls = rec.calls.clone();
    let (mut p, _, plant) = start(&prefix("stop"), rec, LOCKSTEP, 1000);
    let states = drive(
        &mut p,
        |_| true,
        |p, k| {
            if k == 3 {
                command(p, command_kind::STOP)
            }
        },
    );
    let o = outcome(plant);
    assert!(o.stopped_by_command && states.last().unwrap().k < 1000, "{o:?}");
    assert_eq!(calls.count("safe_stop"), 1, "{:?}", calls.list());
}

#[test]
fn a_trip_stops_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rec = Recording::default();
    let calls = rec.calls.clone();
    let (mut p, _, plant) = start(&prefix("trip"), rec, Mode::Realtime(Pacing::Sleep), 5000);
    // Answer the first cycles, then fall silent: three misses in a row trip the plant.
    let states = drive(&mut p, |k| k < 5, |_, _| {});
    let o = outcome(plant);
    assert!(o.tripped, "{o:?}");
    assert_ne!(states.last().unwrap().flags & state_flags::TRIPPED, 0);
    assert_eq!(calls.count("safe_stop"), 1, "{:?}", calls.list());
    assert_eq!(calls.count("deactivate"), 0, "a trip is not a normal end");
}

#[test]
fn a_driver_error_stops_once_and_flags_the_last_sample() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rec = Recording { fail_read_at: Some(4), ..Default::default() };
    let calls = rec.calls.clone();
    let (mut p, _, plant) = start(&prefix("error"), rec, LOCKSTEP, 1000);
    let states = drive(&mut p, |_| true, |_, _| {});
    let o = outcome(plant);
    assert!(o.fault.as_deref().is_some_and(|f| f.contains("encoder bus down")), "{o:?}");
    assert_ne!(states.last().unwrap().flags & state_flags::FAULT, 0);
    assert_eq!(calls.count("safe_stop"), 1, "{:?}", calls.list());
}

#[test]
fn a_panicking_driver_is_still_stopped_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rec = Recording { panic_write_at: Some(3), ..Default::default() };
    let calls = rec.calls.clone();
    let (p, _, plant) = start(&prefix("panic"), rec, LOCKSTEP, 1000);
    // The plant panics after the third torque: no FINAL comes; answer until it is gone.
    let by = Instant::now() + Duration::from_secs(5);
    while !plant.is_finished() && Instant::now() < by {
        while let Some(s) = p.states.receive().unwrap().map(|s| *s) {
            p.send_torque(s.k, 0, [0.1; 2], 0, contract::sender::PRIMARY).unwrap();
            p.wake_plant().unwrap();
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(plant.join().unwrap().is_err(), "the panic reaches the caller");
    assert_eq!(calls.count("safe_stop"), 1, "{:?}", calls.list());
}

#[test]
fn a_termination_signal_stops_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rec = Recording::default();
    let calls = rec.calls.clone();
    let (mut p, _, plant) = start(&prefix("signal"), rec, LOCKSTEP, 1000);
    let states = drive(
        &mut p,
        |_| true,
        |_, k| {
            if k == 3 {
                tightloop_driver::request_stop()
            }
        },
    );
    let o = outcome(plant);
    assert!(o.stopped_by_signal && states.last().unwrap().k < 1000, "{o:?}");
    assert_eq!(calls.count("safe_stop"), 1, "{:?}", calls.list());
}

#[test]
fn a_supervisor_that_is_gone_stops_the_plant_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rec = Recording::default();
    let calls = rec.calls.clone();
    let (mut p, _, plant) = start(&prefix("gone"), rec, LOCKSTEP, 1000);
    // The supervisor's command publisher goes at cycle 10; the plant checks every 64 cycles.
    let states = drive(
        &mut p,
        |_| true,
        |p, k| {
            if k == 10 {
                p.supervisor_leaves()
            }
        },
    );
    let o = outcome(plant);
    assert!(o.supervisor_gone, "{o:?}");
    assert!(states.last().unwrap().k <= 64, "stopped at the first check: {}", states.last().unwrap().k);
    assert_eq!(calls.count("safe_stop"), 1, "{:?}", calls.list());
}

#[test]
fn a_refused_session_is_answered_with_its_reason_and_stops_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let rec = Recording { refuse: true, ..Default::default() };
    let calls = rec.calls.clone();
    let (p, reply, plant) = start(&prefix("refused"), rec, LOCKSTEP, 1000);
    assert_eq!(reply.accepted, 0);
    assert_eq!(reply.reason_text(), "this robot does not run at 1000 Hz");
    command(&p, command_kind::RELEASE);
    let result = plant.join().unwrap().expect("no panic");
    assert!(matches!(result, Err(RunError::Refused(ref r)) if r.contains("1000 Hz")), "{result:?}");
    assert_eq!(calls.list(), ["configure", "safe_stop"]);
}

#[test]
fn the_plant_applies_the_active_controllers_torques_and_takes_the_standby_over_after_m_misses() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // The mechanism, not the timing: a 10 ms period and M = 6 need a 60 ms stall of this
    // test's own thread to take over early (this host's CPU gaps reach about 21 ms), and a
    // trip rule far above M.
    let (m, silent_from) = (6, 50);
    let mut s = session(120);
    (s.period_ns, s.trip_after_misses, s.takeover_after_misses) = (10_000_000, 100, m);
    let (p, reply, plant) = start_with(&prefix("standby"), Recording::default(), Mode::Realtime(Pacing::Sleep), s);
    assert_eq!(reply.accepted, 1);
    // Both controllers answer every state, with torques that tell them apart; the primary
    // falls silent from cycle `silent_from` on.
    let (primary, standby) = ([0.1; 2], [0.2; 2]);
    let mut states = Vec::new();
    let by = Instant::now() + Duration::from_secs(20);
    loop {
        assert!(Instant::now() < by, "no FINAL state: {:?}", states.last());
        let Some(st) = p.states.receive().unwrap().map(|s| *s) else {
            std::thread::yield_now();
            continue;
        };
        states.push(st);
        if st.flags & state_flags::FINAL != 0 {
            command(&p, command_kind::RELEASE);
            break;
        }
        for (from, tau) in [(contract::sender::PRIMARY, primary), (contract::sender::STANDBY, standby)] {
            if from == contract::sender::STANDBY || st.k < silent_from {
                p.send_torque(st.k, contract::monotonic_ns(), tau, 0, from).unwrap();
            }
        }
        p.wake_plant().unwrap();
    }
    let o = outcome(plant);
    assert!(!o.tripped, "{o:?}");
    let took = o.took_over_at.expect("the standby took over");
    let first_flagged = states.iter().find(|s| s.flags & state_flags::STANDBY_ACTIVE != 0).expect("a flagged state");
    assert_eq!(first_flagged.k, took);
    // M misses in a row from `silent_from` on, then the takeover (later if this thread was slow).
    assert!(took > silent_from + u64::from(m) - 1, "took over at {took}");
    assert!(first_flagged.misses_in_row >= m, "{first_flagged:?}");
    for st in &states {
        if st.k <= took {
            // Before the takeover a standby's torque is never applied.
            assert_ne!(st.tau_applied, standby, "k {}: the standby's torque before the takeover", st.k);
        } else {
            // Once it is active, every state says so.
            assert_ne!(st.flags & state_flags::STANDBY_ACTIVE, 0, "k {}", st.k);
        }
    }
    // After the takeover the standby's torques are applied.
    assert!(states.iter().any(|s| s.tau_applied == standby), "the standby's torque was never applied");
}
