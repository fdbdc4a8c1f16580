use super::accountant::*;
use super::*;
use tightloop::contract::{state_flags, torque_flags, StateSample, Telemetry};
use tightloop::scenario::DeadlineBudget;
use tightloop_host::host::{HostSample, Role};
use tightloop_kernel::KernelSample;

const T: u64 = 1_000_000; // 1 kHz
const T0: u64 = 1_000_000_000;

/// A synthetic timeline: the plant publishes each cycle 5 µs after its ideal start, the
/// controller takes it 20 µs later, computes 2 µs, and the plant takes the torque at the
/// next wake-up. Each test then breaks one thing.
struct Synth {
    states: Vec<Option<StateSample>>,
    telemetry: Vec<Option<Telemetry>>,
    host: Vec<HostSample>,
}

fn state(k: u64) -> StateSample {
    let ideal = if k == 0 { 0 } else { T0 + k * T };
    StateSample {
        k,
        published_ns: T0 + k * T + 5_000,
        ideal_ns: ideal,
        start_ns: if k == 0 { 0 } else { ideal + 3_000 },
        q: [0.0; 2],
        dq: [0.0; 2],
        tau_applied: [0.0; 2],
        uncertainty: [0.0; 2],
        misses: 0,
        skipped: 0,
        torque_sent_ns: if k == 0 { 0 } else { T0 + (k - 1) * T + 27_000 },
        torque_taken_ns: if k == 0 { 0 } else { T0 + (k - 1) * T + 32_000 },
        wait_gap_ns: 0,
        misses_in_row: 0,
        flags: 0,
        case: 1,
        skipped_before: 0,
        callback_ns: 0,
    }
}

fn telemetry(k: u64) -> Telemetry {
    let published = T0 + k * T + 5_000;
    Telemetry {
        k,
        state_ns: published,
        received_ns: published + 20_000,
        sent_ns: published + 22_000,
        compute_ns: 2_000,
        tau: [0.0; 2],
        q_a: [0.0; 2],
        dq_a: [0.0; 2],
        s: [0.0; 2],
        adaptive_bound: [0.0; 2],
        kp_hat: [0.0; 2],
        kd_hat: [0.0; 2],
        wait_gap_ns: 0,
        flags: 0,
        sender: tightloop::contract::sender::PRIMARY,
    }
}

impl Synth {
    fn new(cycles: u64) -> Self {
        let mut states: Vec<_> = (0..=cycles).map(|k| Some(state(k))).collect();
        if let Some(Some(last)) = states.last_mut() {
            last.flags |= state_flags::FINAL;
        }
        let telemetry = (0..=cycles).map(|k| (k < cycles).then(|| telemetry(k))).collect();
        // A quiet host: samples every 2 ms, no steal, no waits.
        let host = (0..=(cycles + 2) / 2).map(|i| HostSample { t_ns: T0 + i * 2 * T, ..Default::default() }).collect();
        Self { states, telemetry, host }
    }

    /// The torque answering `k` was not applied: state k+1 says MISSED.
    fn missed(&mut self, k: u64) {
        let s = self.states[k as usize + 1].as_mut().unwrap();
        s.flags |= state_flags::MISSED;
        s.torque_sent_ns = 0;
        s.torque_taken_ns = 0;
    }

    /// The plant slept through `n` periods from cycle `from`: it woke for `from` n
    /// periods late, skipped `from .. from+n`, and published `from + n`.
    fn plant_stall(&mut self, from: u64, n: u64) {
        for k in from..from + n {
            self.states[k as usize] = None;
            self.telemetry[k as usize] = None;
        }
        let s = self.states[(from + n) as usize].as_mut().unwrap();
        s.ideal_ns = T0 + from * T;
        s.start_ns = T0 + (from + n) * T + 1_000;
        s.skipped_before = n as u32;
        // At that late wake-up it took the answer to cycle from - 1, sent in time.
        s.torque_sent_ns = T0 + (from - 1) * T + 27_000;
        s.torque_taken_ns = s.start_ns + 1_000;
    }

    /// Pushed as the supervisor would see them: the host first (the order of host
    /// readings against samples does not matter), then each cycle's state and telemetry.
    fn account(&self) -> Batch {
        let mut a = Accountant::new(T);
        let mut outcomes = Vec::new();
        for h in &self.host {
            a.push_host(*h);
        }
        for (s, t) in self.states.iter().zip(&self.telemetry) {
            if let Some(s) = s {
                a.push_state(*s);
            }
            if let Some(t) = t {
                a.push_telemetry(*t);
            }
            outcomes.extend(std::iter::from_fn(|| a.pop()).map(|r| r.outcome));
        }
        outcomes.extend(a.finish().map(|r| r.outcome));
        assert_eq!(outcomes.len() as u64, a.accounting().cycles, "one outcome per cycle, in order");
        Batch { acc: a.into_accounting(), outcomes }
    }

    fn steal_on(&mut self, role: Role, at_ns: u64, ns: u64) {
        for h in self.host.iter_mut().filter(|h| h.t_ns >= at_ns) {
            h.steal_ns[role as usize] += ns;
        }
    }
}

/// The accounting and every cycle's outcome, in k order.
struct Batch {
    acc: Accounting,
    outcomes: Vec<Outcome>,
}

impl std::ops::Deref for Batch {
    type Target = Accounting;
    fn deref(&self) -> &Accounting {
        &self.acc
    }
}

fn reasons(acc: &Accounting) -> Vec<String> {
    let facts = RunFacts { planned_cycles: acc.cycles(), completed: true, ..Default::default() };
    verdict(acc, &facts, &DeadlineBudget::default())
}

fn cause(acc: &Accounting, c: Cause) -> CauseCount {
    acc.by_cause().into_iter().find(|(x, _)| *x == c).unwrap().1
}

#[test]
fn each_cycle_is_accounted_with_the_answer_of_the_controller_the_plant_applied() {
    use tightloop::contract::sender;
    // The primary answers cycles 0..=99 and goes silent; the standby answers every cycle
    // (late for cycles before 150, on time after), and the plant flags states 103 on.
    let mut t = Synth::new(300);
    for k in 100..300 {
        t.telemetry[k] = None;
    }
    for k in [100, 101, 102, 140] {
        t.missed(k);
    }
    for k in 103..=300 {
        t.states[k as usize].as_mut().unwrap().flags |= state_flags::STANDBY_ACTIVE;
    }
    let mut a = Accountant::new(T);
    let mut outcomes = Vec::new();
    for h in &t.host {
        a.push_host(*h);
    }
    for k in 0..=300usize {
        a.push_state(t.states[k].unwrap());
        if let Some(p) = t.telemetry[k] {
            a.push_telemetry(p);
        }
        if k < 300 {
            // The standby's answer: the same timings, or sent after the deadline up to 150.
            let mut s = telemetry(k as u64);
            s.sender = sender::STANDBY;
            if k < 150 {
                s.sent_ns += 2 * T;
            }
            a.push_telemetry(s);
        }
        outcomes.extend(std::iter::from_fn(|| a.pop()).map(|r| r.outcome));
    }
    outcomes.extend(a.finish().map(|r| r.outcome));
    // Before the takeover the standby's late answers are not the plant's business: the
    // primary's silence is. After it, the standby's answers are the ones accounted.
    assert_eq!(outcomes[100], Outcome::Unanswered, "{:?}", &outcomes[98..106]);
    assert_eq!(outcomes[102], Outcome::Unanswered);
    assert_eq!(outcomes[120], Outcome::OnTime);
    assert!(matches!(outcomes[140], Outcome::Late { .. }), "the standby answered 140 late: {:?}", outcomes[140]);
    assert_eq!(outcomes[200], Outcome::OnTime);
    // A shadow's answer that comes after its cycle was accounted is no fault; the active
    // controller's is.
    a.push_telemetry(Telemetry { k: 5, sender: sender::STANDBY, ..telemetry(5) });
    assert_eq!(a.accounting().after_resolution, 0);
    a.push_telemetry(telemetry(5));
    assert_eq!(a.accounting().after_resolution, 1);
}

#[test]
fn a_clean_timeline_passes_with_every_cycle_on_time() {
    let acc = Synth::new(1000).account();
    assert_eq!(acc.cycles(), 1000);
    assert_eq!(acc.on_time, 1000);
    assert!(acc.episodes.is_empty());
    assert!((3_000..=3_003).contains(&acc.jitter.max()), "{}", acc.jitter.max());
    // published at +5 µs, taken by the plant 27 µs later
    assert!((27_000..=27_030).contains(&acc.latency.max()), "{}", acc.latency.max());
    assert!(reasons(&acc).is_empty(), "{:?}", reasons(&acc));
}

#[test]
fn a_plant_stall_of_30_periods_is_30_skipped_cycles_with_30_ms_of_jitter() {
    let mut t = Synth::new(1000);
    t.plant_stall(400, 30);
    let acc = t.account();
    assert_eq!(acc.cycles(), 1000, "every cycle has an outcome");
    assert_eq!(acc.skipped, 30);
    assert_eq!(acc.deadline_misses(), 0);
    assert_eq!(acc.max_skipped_in_a_row, 30);
    assert!(acc.jitter.max() >= 30 * T, "uncapped: {}", acc.jitter.max());
    let c = cause(&acc, Cause::PlantStall);
    assert_eq!((c.count, c.episodes, c.longest_ns), (30, 1, 30 * T));
    assert!(acc.outcomes[400..430].iter().all(|o| *o == Outcome::Skipped));
    assert_eq!(acc.outcomes[399], Outcome::OnTime);
    assert_eq!(acc.outcomes[430], Outcome::OnTime);
    let r = reasons(&acc);
    assert_eq!(r.len(), 2, "{r:?}");
    assert!(r[0].contains("30 skipped cycles") && r[0].contains("plant_stall, longest 30.0 ms"), "{r:?}");
    assert!(r[1].contains("30 skipped in a row > 3"), "{r:?}");
    // Nothing in the host's record explains it.
    assert_eq!(acc.unexplained(), 30);
}

#[test]
fn a_silent_controller_is_unanswered_cycles() {
    let mut t = Synth::new(1000);
    for k in 200..210 {
        t.telemetry[k] = None;
        t.missed(k as u64);
    }
    let acc = t.account();
    assert_eq!(acc.unanswered, 10);
    assert_eq!(acc.max_misses_in_a_row, 10);
    let c = cause(&acc, Cause::ControllerSilent);
    assert_eq!((c.count, c.longest_ns), (10, 10 * T));
    let r = reasons(&acc);
    assert!(
        r.iter().any(|l| l.contains("miss ratio 1.00e-2") && l.contains("controller_silent 10 (longest 10.0 ms)")),
        "{r:?}"
    );
    assert!(r.iter().any(|l| l.contains("10 misses in a row > 3")), "{r:?}");
}

#[test]
fn a_late_wake_of_the_controller_is_controller_wake() {
    let mut t = Synth::new(1000);
    let tel = t.telemetry[300].as_mut().unwrap();
    tel.received_ns = T0 + 301 * T + 200_000;
    tel.sent_ns = tel.received_ns + 2_000;
    t.missed(300);
    let acc = t.account();
    assert_eq!(acc.late, 1);
    assert_eq!(acc.outcomes[300], Outcome::Late { cause: Cause::ControllerWake, lateness_ns: 202_000 });
}

#[test]
fn a_compute_overrun_is_told_from_a_late_wake() {
    let mut t = Synth::new(1000);
    let tel = t.telemetry[300].as_mut().unwrap();
    tel.compute_ns = 1_500_000;
    tel.sent_ns = tel.received_ns + 1_500_000;
    t.missed(300);
    let acc = t.account();
    assert!(matches!(acc.outcomes[300], Outcome::Late { cause: Cause::ComputeOverrun, .. }), "{:?}", acc.outcomes[300]);
    assert_eq!(cause(&acc, Cause::ComputeOverrun).count, 1);
}

#[test]
fn a_torque_sent_in_time_but_not_taken_is_transport() {
    let mut t = Synth::new(1000);
    t.missed(500);
    let acc = t.account();
    assert_eq!(acc.outcomes[500], Outcome::Late { cause: Cause::Transport, lateness_ns: 0 });
}

#[test]
fn a_rejected_torque_is_a_controller_fault_in_the_verdict() {
    let mut t = Synth::new(1000);
    t.missed(10);
    t.states[11].as_mut().unwrap().flags |= state_flags::REJECTED;
    t.telemetry[10].as_mut().unwrap().flags |= torque_flags::FAULT;
    let acc = t.account();
    assert_eq!(acc.rejected, 1);
    assert_eq!(acc.controller_faults, 1);
    let r = reasons(&acc);
    assert!(r.iter().any(|l| l.contains("1 torques rejected by the plant (controller_fault)")), "{r:?}");
    assert!(r.iter().any(|l| l.contains("1 controller faults")), "{r:?}");
}

#[test]
fn a_mix_is_told_apart_and_steal_explains_only_its_own_episode() {
    let mut t = Synth::new(2000);
    t.plant_stall(100, 5); // plant: 5 skipped
    for k in 700..703 {
        t.telemetry[k] = None; // controller silent for 3 cycles
        t.missed(k as u64);
    }
    t.missed(1500); // transport
                    // The host stole a 10 ms tick of the plant's core during the stall, and nothing else.
    t.steal_on(Role::Plant, T0 + 102 * T, 10_000_000);
    let acc = t.account();
    assert_eq!(acc.cycles(), 2000);
    assert_eq!((acc.skipped, acc.unanswered, acc.late, acc.on_time), (5, 3, 1, 1991));
    assert_eq!(acc.episodes.len(), 3);
    assert_eq!(acc.episodes[0].explanation, Explanation::HostSteal);
    assert_eq!(
        acc.episodes[1].explanation,
        Explanation::None,
        "steal on the plant's core does not explain the controller"
    );
    assert_eq!(acc.unexplained(), 4);
    assert_eq!(acc.max_misses_in_a_row, 3);
    let r = reasons(&acc);
    assert!(r.iter().any(|l| l.contains("controller_silent 3") && l.contains("transport 1")), "{r:?}");
    assert!(r.iter().any(|l| l.contains("5 skipped cycles")), "{r:?}");
}

#[test]
fn a_spin_gap_without_a_run_queue_wait_is_the_host_and_with_one_is_preemption() {
    let mut t = Synth::new(1000);
    for k in [300, 600] {
        t.telemetry[k] = None;
        t.missed(k as u64);
        t.telemetry[k + 1].as_mut().unwrap().wait_gap_ns = 900_000;
    }
    // Another task held the controller's core around cycle 600.
    for h in t.host.iter_mut().filter(|h| h.t_ns >= T0 + 600 * T) {
        h.runq_wait_ns[Role::Controller as usize] += 850_000;
    }
    let acc = t.account();
    assert_eq!(acc.episodes[0].explanation, Explanation::HostGap);
    assert_eq!(acc.episodes[1].explanation, Explanation::Preempted);
    assert_eq!(acc.not_by_host(), 1, "preemption by a local task is not the host's doing");
    assert_eq!(acc.unexplained(), 0, "but it is evidence: the cycle is explained");
}

fn hog() -> tightloop_kernel::Task {
    use tightloop_kernel::{Comm, Policy, Task};
    Task { comm: Comm::new("tightloop-hog"), pid: 4242, policy: Policy::Fifo, priority: 90 }
}

/// Cycle 400 missed: the controller was woken at its ideal start and a FIFO 90 hog held
/// its core for 3 ms.
fn hogged(cycles: u64) -> (Synth, Vec<KernelSample>) {
    let mut t = Synth::new(cycles);
    t.telemetry[400] = None;
    t.missed(400);
    let woken = T0 + 400 * T + 6_000;
    let samples = vec![
        KernelSample::Waited {
            role: tightloop_kernel::Role::Controller,
            pid: 0,
            cpu: 0,
            woken: true,
            since_ns: woken,
            until_ns: woken + 3_000_000,
            culprit: hog(),
            culprit_ns: 3_000_000,
            idle_ns: 0,
            irq_ns: 0,
        },
        // A late timer of the plant elsewhere in the run explains nothing here.
        KernelSample::TimerLate {
            role: tightloop_kernel::Role::Plant,
            pid: 0,
            cpu: 1,
            expiry_ns: T0 + 800 * T,
            fired_ns: T0 + 800 * T + 400_000,
        },
    ];
    (t, samples)
}

/// Host readings, then the kernel's record up to `covered` (a Progress at the end), then
/// the cycles: the episode's explanation depends on what covered its window.
fn account_with_kernel(t: &Synth, samples: &[KernelSample], covered: u64) -> Accounting {
    let mut a = Accountant::new(T);
    a.expect_kernel_record([0, 1]);
    for h in &t.host {
        a.push_host(*h);
    }
    for s in samples {
        a.push_kernel(*s);
    }
    a.push_kernel(KernelSample::Progress { t_ns: covered, events: 99, lost: 1, holes: 0 });
    for (s, tel) in t.states.iter().zip(&t.telemetry) {
        if let Some(tel) = tel {
            a.push_telemetry(*tel);
        }
        if let Some(s) = s {
            a.push_state(*s);
        }
        while a.pop().is_some() {}
    }
    a.finish().for_each(drop);
    a.into_accounting()
}

#[test]
fn a_miss_while_another_task_held_the_core_names_that_task_from_the_kernels_record() {
    let (t, samples) = hogged(1000);
    let acc = account_with_kernel(&t, &samples, T0 + 1_100 * T);
    let e = acc.episodes[0];
    assert_eq!((e.first_k, e.explanation), (400, Explanation::Preempted));
    let k = e.kernel.expect("the kernel's evidence");
    assert_eq!((k.culprit, k.culprit_ns, k.timer_late_ns), (Some(hog()), 3_000_000, 0));
    assert_eq!(acc.tally.culprits.get("tightloop-hog (pid 4242, fifo 90)"), Some(&1));
    assert_eq!((acc.unexplained(), acc.not_by_host()), (0, 1));
    assert_eq!((acc.kernel_events, acc.kernel_lost, acc.kernel_gave_up), (99, 1, 0));
    // The same cycles without the kernel's record: nothing explains the miss.
    assert_eq!(t.account().episodes[0].explanation, Explanation::None);
}

#[test]
fn after_a_takeover_a_controller_miss_is_explained_by_the_standbys_record_not_the_primarys() {
    let (mut t, samples) = hogged(1000);
    // The standby is the active controller from cycle 300 on; the hog held the core
    // while the primary, not the standby, waited.
    for k in 300..t.states.len() {
        if let Some(s) = t.states[k].as_mut() {
            s.flags |= state_flags::STANDBY_ACTIVE;
        }
        if let Some(tel) = t.telemetry[k].as_mut() {
            tel.sender = tightloop::contract::sender::STANDBY;
        }
    }
    let acc = account_with_kernel(&t, &samples, T0 + 1_100 * T);
    assert_eq!((acc.episodes[0].first_k, acc.episodes[0].explanation), (400, Explanation::None));
    let mut standby = samples.clone();
    if let KernelSample::Waited { role, .. } = &mut standby[0] {
        *role = tightloop_kernel::Role::Standby;
    }
    let acc = account_with_kernel(&t, &standby, T0 + 1_100 * T);
    assert_eq!(acc.episodes[0].explanation, Explanation::Preempted);
    assert_eq!(acc.episodes[0].kernel.unwrap().culprit, Some(hog()));
}

#[test]
fn a_late_timer_of_the_plant_explains_its_skips_as_the_hosts() {
    let mut t = Synth::new(1000);
    t.plant_stall(600, 3);
    let samples = [KernelSample::TimerLate {
        role: tightloop_kernel::Role::Plant,
        pid: 0,
        cpu: 1,
        expiry_ns: T0 + 600 * T,
        fired_ns: T0 + 603 * T,
    }];
    let acc = account_with_kernel(&t, &samples, T0 + 1_100 * T);
    let e = acc.episodes[0];
    assert_eq!((e.cause, e.skipped, e.explanation), (Cause::PlantStall, true, Explanation::TimerLate));
    assert_eq!(e.kernel.unwrap().timer_late_ns, 3 * T);
    assert_eq!(acc.unexplained(), 0);
    assert!(Explanation::TimerLate.by_host());
}

#[test]
fn a_run_queue_wait_the_kernels_record_does_not_show_is_preemption_by_an_unnamed_task() {
    let mut t = Synth::new(1000);
    t.plant_stall(600, 3);
    // schedstat: the plant waited 3 ms on its run queue over the stall; the record, complete
    // for the window, has no wait of the plant in it (its holes).
    for h in t.host.iter_mut().filter(|h| h.t_ns >= T0 + 603 * T) {
        h.runq_wait_ns[Role::Plant as usize] += 3 * T;
    }
    let acc = account_with_kernel(&t, &[], T0 + 1_100 * T);
    let e = acc.episodes[0];
    assert_eq!((e.cause, e.explanation, e.runq_wait_ns), (Cause::PlantStall, Explanation::Preempted, 3 * T));
    assert_eq!(e.kernel.unwrap().culprit, None, "unnamed: the record has no culprit");
}

#[test]
fn a_slow_driver_callback_explains_its_skips_as_the_drivers_unless_the_host_took_that_time() {
    let mut t = Synth::new(1000);
    t.plant_stall(600, 50);
    // The state after the stall says the driver's write took 50 ms.
    t.states[650].as_mut().unwrap().callback_ns = 50 * T;
    let acc = account_with_kernel(&t, &[], T0 + 1_100 * T);
    let e = acc.episodes[0];
    assert_eq!((e.cause, e.skipped, e.explanation), (Cause::PlantStall, true, Explanation::DriverCallback));
    assert!(!Explanation::DriverCallback.by_host());
    // The host took 45 ms of it: 5 ms left for the driver, and steal explains the episode.
    t.steal_on(Role::Plant, T0 + 610 * T, 45 * T);
    let acc = account_with_kernel(&t, &[], T0 + 1_100 * T);
    assert_eq!(acc.episodes[0].explanation, Explanation::HostSteal);
}

#[test]
fn on_a_host_that_steals_a_callback_shorter_than_two_steal_ticks_is_not_put_on_the_driver() {
    let mut t = Synth::new(1000);
    t.plant_stall(600, 5);
    t.states[605].as_mut().unwrap().callback_ns = 5 * T;
    // Steal on the plant's core, far from the stall: this host steals, in 10 ms ticks.
    t.steal_on(Role::Plant, T0 + 100 * T, 10 * T);
    let acc = account_with_kernel(&t, &[], T0 + 1_100 * T);
    assert_eq!(acc.episodes[0].explanation, Explanation::None, "a 5 ms vCPU stall would look the same");
}

#[test]
fn an_episode_waits_for_the_kernels_record_and_gives_up_on_one_that_stopped() {
    let (t, samples) = hogged(2000);
    // Streamed, the record covering only up to cycle 100: the episode at 400 is held back
    // until the host's readings are a second past it, then explained without the record.
    let mut a = Accountant::new(T);
    a.expect_kernel_record([0, 1]);
    for s in &samples {
        a.push_kernel(*s);
    }
    a.push_kernel(KernelSample::Progress { t_ns: T0 + 100 * T, events: 1, lost: 0, holes: 0 });
    let mut host = t.host.iter();
    for (s, tel) in t.states.iter().zip(&t.telemetry) {
        for h in host.by_ref().take(1) {
            a.push_host(*h);
        }
        if let Some(tel) = tel {
            a.push_telemetry(*tel);
        }
        if let Some(s) = s {
            a.push_state(*s);
        }
        while a.pop().is_some() {}
        if s.is_some_and(|s| s.k == 600) {
            assert!(a.accounting().episodes.is_empty(), "explained before the record covered it");
        }
    }
    for h in host {
        a.push_host(*h);
        while a.pop().is_some() {}
    }
    let acc = a.accounting();
    assert_eq!(acc.kernel_gave_up, 1);
    // The samples of its window had come: they still count.
    assert_eq!(acc.episodes[0].explanation, Explanation::Preempted);
}

#[test]
fn a_missing_state_is_lost_not_on_time() {
    let mut t = Synth::new(100);
    t.states[50] = None;
    let acc = t.account();
    assert_eq!(acc.lost, 2, "cycle 50 has no state and cycle 49 no report");
    assert!(reasons(&acc).iter().any(|l| l.contains("2 cycles lost")));
}

#[test]
fn a_torque_sent_after_the_deadline_is_late_even_if_the_plant_applied_it() {
    let mut t = Synth::new(1000);
    // The plant woke 600 µs late for cycle 501 and took a torque sent 400 µs after the deadline.
    let tel = t.telemetry[500].as_mut().unwrap();
    tel.received_ns = T0 + 501 * T + 390_000;
    tel.sent_ns = T0 + 501 * T + 400_000;
    t.states[501].as_mut().unwrap().torque_sent_ns = T0 + 501 * T + 400_000;
    let acc = t.account();
    assert!(
        matches!(acc.outcomes[500], Outcome::Late { cause: Cause::ControllerWake, lateness_ns: 400_000 }),
        "{:?}",
        acc.outcomes[500]
    );
}

#[test]
fn lockstep_has_no_deadlines_and_no_jitter() {
    let mut t = Synth::new(100);
    for s in t.states.iter_mut().flatten() {
        s.ideal_ns = 0;
        s.start_ns = 0;
    }
    let acc = t.account();
    assert_eq!((acc.on_time, acc.jitter.len()), (100, 0));
    assert!(acc.t0_ns.is_none());
}

#[test]
fn garbage_from_a_foreign_plant_does_not_panic() {
    let mut t = Synth::new(50);
    for (i, s) in t.states.iter_mut().flatten().enumerate() {
        s.ideal_ns = if i % 2 == 0 { u64::MAX } else { 1 };
        s.start_ns = 0;
        s.skipped_before = u32::MAX;
        s.published_ns = u64::MAX - i as u64;
        s.torque_taken_ns = 0;
    }
    let acc = t.account();
    assert_eq!(acc.cycles(), 50, "every cycle still has an outcome");
    let _ = verdict(&acc, &RunFacts::default(), &DeadlineBudget::default());
}

#[test]
fn the_accounting_on_the_stream_does_not_depend_on_how_the_samples_come_in() {
    let mut t = Synth::new(3000);
    t.plant_stall(400, 30);
    t.missed(1200);
    t.telemetry[2000] = None;
    t.steal_on(Role::Plant, T0 + 400 * T, 25 * T);
    let one_by_one = t.account();
    // As the supervisor drains them: a batch of states, then their telemetry, with the
    // host's readings last of all.
    let mut a = Accountant::new(T);
    let mut outcomes = Vec::new();
    let ks: Vec<usize> = (0..t.states.len()).collect();
    for batch in ks.chunks(97) {
        for &k in batch {
            if let Some(s) = t.states[k] {
                a.push_state(s);
            }
            outcomes.extend(std::iter::from_fn(|| a.pop()).map(|r| r.outcome));
        }
        for &k in batch {
            if let Some(x) = t.telemetry[k] {
                a.push_telemetry(x);
            }
            outcomes.extend(std::iter::from_fn(|| a.pop()).map(|r| r.outcome));
        }
    }
    for h in &t.host {
        a.push_host(*h);
    }
    outcomes.extend(a.finish().map(|r| r.outcome));
    let batched = a.into_accounting();
    assert_eq!(outcomes, one_by_one.outcomes);
    assert_eq!(batched.episodes, one_by_one.episodes);
    assert_eq!(batched.episodes[0].explanation, Explanation::HostSteal, "{:?}", batched.episodes);
    assert_eq!((batched.after_resolution, batched.duplicates), (0, 0));
    assert_eq!(batched.jitter, one_by_one.jitter);
    assert_eq!(batched.compute, one_by_one.compute);
}

#[test]
fn memory_is_bounded_by_the_lag_not_by_the_run() {
    let t = Synth::new(20_000);
    let mut a = Accountant::new(T);
    let mut most = 0;
    for (s, x) in t.states.iter().zip(&t.telemetry) {
        a.push_state(s.unwrap());
        if let Some(x) = x {
            a.push_telemetry(*x);
        }
        while a.pop().is_some() {}
        most = most.max(a.cycles_held());
    }
    assert!(most as u64 <= resolution_lag(T) + 2, "{most} cycles held");
    assert_eq!(a.finish().count() as u64, resolution_lag(T) - 1, "the rest, accounted at the end");
}

#[test]
fn a_sample_that_comes_after_its_cycle_was_accounted_is_counted_not_lost() {
    let t = Synth::new(1000);
    let mut a = Accountant::new(T);
    for s in t.states.iter().flatten() {
        a.push_state(*s);
        while a.pop().is_some() {}
    }
    // The telemetry of cycle 0 arrives 1000 states late.
    a.push_telemetry(t.telemetry[0].unwrap());
    a.push_state(t.states[5].unwrap());
    let rest = a.finish().count();
    let acc = a.into_accounting();
    assert_eq!(acc.after_resolution, 2, "a late telemetry and a duplicate state of an accounted cycle");
    assert_eq!(acc.cycles, 1000, "{rest}");
}

#[test]
fn a_host_that_misses_all_the_time_is_counted_in_full_with_a_bounded_list() {
    let mut t = Synth::new(6000);
    for k in (0..6000).step_by(3) {
        t.missed(k);
    }
    let acc = t.account();
    assert_eq!(acc.deadline_misses(), 2000);
    assert_eq!(acc.episodes_total(), 2000);
    assert_eq!(acc.episodes.len(), KEPT_EPISODES);
    let c = cause(&acc, Cause::Transport);
    assert_eq!((c.count, c.episodes), (2000, 2000));
    assert_eq!(acc.unexplained(), 2000);
}
