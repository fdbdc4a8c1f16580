//! The raw events of the loop's cores into [`KernelSample`]s: a small state machine per CPU
//! (who runs, since when, which interrupt) and per loop task (waiting to run since when, and
//! who held its CPU meanwhile). Pure: fed parsed events, tested on synthetic ones.

use std::collections::HashMap;

use crate::parse::{RawEvent, RawKind, SwitchTask};
use crate::sample::{Comm, KernelSample, Policy, Role, Task};

/// A wait to run shorter than this is the scheduler's normal cost and is not kept.
pub const WAIT_THRESHOLD_NS: u64 = 20_000;
/// An interrupt shorter than this is not kept (it still counts in a wait's `irq_ns`).
pub const IRQ_THRESHOLD_NS: u64 = 10_000;
/// A timer that fires this much late or more is kept.
const TIMER_LATE_NS: u64 = 20_000;
/// Lateness beyond this is a timer on another clock (realtime, boottime), not a late one.
const TIMER_SANE_NS: u64 = 10_000_000_000;
/// Tasks a wait remembers as occupants of its CPU (the longest wins; more is noise).
const OCCUPANTS: usize = 8;

/// A process of the loop, which the record follows by its pid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoopTask {
    pub role: Role,
    pub pid: u32,
}

#[derive(Debug, Clone)]
struct Waiting {
    cpu: u32,
    since_ns: u64,
    woken: bool,
    occupants: Vec<(Task, u64)>,
    irq_ns: u64,
}

#[derive(Debug, Clone, Copy)]
struct Cpu {
    current: Task,
    since_ns: u64,
    irq: Option<(u64, Comm)>,
    softirq: Option<(u64, Comm)>,
}

/// Reads a task's scheduling policy and real-time priority from its pid (None once gone).
pub type PolicyLookup = Box<dyn FnMut(u32) -> Option<(Policy, i32)> + Send>;

/// The most tasks a digest follows: a program that spawns threads without end is followed in
/// its first ones.
const MAX_TASKS: usize = 1024;

pub struct Digest {
    tasks: Vec<(LoopTask, Option<Waiting>)>,
    /// Threads (and children) a followed task creates are followed too, in its role.
    follow_children: bool,
    cpus: Vec<Option<Cpu>>,
    timers: HashMap<u64, (Role, u32, u64)>,
    policies: HashMap<u32, (Policy, i32)>,
    lookup: PolicyLookup,
    out: Vec<KernelSample>,
    events: u64,
    lost: u64,
    holes: u64,
    newest_ns: u64,
    progress_ns: u64,
}

impl Digest {
    pub fn new(tasks: &[LoopTask], lookup: PolicyLookup) -> Self {
        Self {
            tasks: tasks.iter().map(|&t| (t, None)).collect(),
            follow_children: false,
            cpus: Vec::new(),
            timers: HashMap::new(),
            policies: HashMap::new(),
            lookup,
            out: Vec::new(),
            events: 0,
            lost: 0,
            holes: 0,
            newest_ns: 0,
            progress_ns: 0,
        }
    }

    /// Follows, from now on, every task a followed task creates (`task_newtask`), in its
    /// creator's role: a program observed from its start, whose threads come later.
    pub fn follow_children(mut self) -> Self {
        self.follow_children = true;
        self
    }

    /// The samples made since the last call.
    pub fn take(&mut self) -> std::vec::Drain<'_, KernelSample> {
        self.out.drain(..)
    }

    /// Events read and lost so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.events, self.lost)
    }

    /// Says how far the record is complete (call when the reader has caught up).
    pub fn progress(&mut self) {
        if self.newest_ns > self.progress_ns {
            self.progress_ns = self.newest_ns;
            self.out.push(KernelSample::Progress {
                t_ns: self.newest_ns,
                events: self.events,
                lost: self.lost,
                holes: self.holes,
            });
        }
    }

    fn role_of(&self, pid: u32) -> Option<usize> {
        self.tasks.iter().position(|(t, _)| t.pid == pid && pid != 0)
    }

    fn task(&mut self, t: &SwitchTask) -> Task {
        if t.pid == 0 {
            return Task::idle();
        }
        if t.prio >= 100 {
            return Task { comm: t.comm, pid: t.pid, policy: Policy::Normal, priority: t.prio - 120 };
        }
        if self.policies.len() > 4096 {
            self.policies.clear();
        }
        let lookup = &mut self.lookup;
        let (policy, priority) =
            *self.policies.entry(t.pid).or_insert_with(|| lookup(t.pid).unwrap_or((Policy::Rt, 99 - t.prio)));
        Task { comm: t.comm, pid: t.pid, policy, priority }
    }

    fn cpu(&mut self, cpu: u32) -> &mut Option<Cpu> {
        let i = cpu as usize;
        if self.cpus.len() <= i {
            self.cpus.resize(i + 1, None);
        }
        &mut self.cpus[i]
    }

    pub fn push(&mut self, e: RawEvent) {
        self.events += 1;
        self.newest_ns = self.newest_ns.max(e.t_ns);
        if !matches!(e.kind, RawKind::Switch { .. } | RawKind::Lost { .. }) {
            self.seen_running(e.common_pid, e.cpu, e.t_ns);
        }
        match e.kind {
            RawKind::Lost { n } => {
                // Events are missing: who runs where, and who waits since when, is no longer
                // known; a wait carried over the gap would explain everything after it.
                self.lost += n;
                self.cpus.clear();
                for (_, w) in self.tasks.iter_mut() {
                    *w = None;
                }
                self.timers.clear();
            }
            RawKind::Switch { prev, prev_runnable, next } => self.switch(e.cpu, e.t_ns, prev, prev_runnable, next),
            RawKind::Waking { pid, target_cpu } => {
                let running = self.cpus.iter().flatten().any(|c| c.current.pid == pid);
                if let Some(i) = self.role_of(pid).filter(|_| !running) {
                    let slot = &mut self.tasks[i].1;
                    if slot.is_none() {
                        *slot = Some(Waiting {
                            cpu: target_cpu,
                            since_ns: e.t_ns,
                            woken: true,
                            occupants: Vec::new(),
                            irq_ns: 0,
                        });
                    }
                }
            }
            RawKind::TimerStart { timer, expires, .. } => {
                if let Some(i) = self.role_of(e.common_pid) {
                    if self.timers.len() > 1024 {
                        self.timers.clear();
                    }
                    self.timers.insert(timer, (self.tasks[i].0.role, e.common_pid, expires));
                }
            }
            RawKind::TimerExpire { timer, now } => {
                if let Some((role, pid, expiry)) = self.timers.remove(&timer) {
                    let late = now.saturating_sub(expiry);
                    if (TIMER_LATE_NS..TIMER_SANE_NS).contains(&late) {
                        self.out.push(KernelSample::TimerLate {
                            role,
                            pid,
                            cpu: e.cpu,
                            expiry_ns: expiry,
                            fired_ns: now,
                        });
                    }
                }
            }
            RawKind::TaskNew { pid } => {
                if let Some(i) = self.role_of(e.common_pid).filter(|_| self.follow_children) {
                    if self.tasks.len() < MAX_TASKS && self.role_of(pid).is_none() {
                        let role = self.tasks[i].0.role;
                        self.tasks.push((LoopTask { role, pid }, None));
                    }
                }
            }
            RawKind::IrqEntry { soft, name } => {
                if let Some(c) = self.cpu(e.cpu).as_mut() {
                    *(if soft { &mut c.softirq } else { &mut c.irq }) = Some((e.t_ns, name));
                }
            }
            RawKind::IrqExit { soft } => {
                let Some(c) = self.cpu(e.cpu).as_mut() else { return };
                let Some((start, name)) = (if soft { c.softirq.take() } else { c.irq.take() }) else { return };
                let ns = e.t_ns.saturating_sub(start);
                for (_, w) in self.tasks.iter_mut() {
                    if let Some(w) = w.as_mut().filter(|w| w.cpu == e.cpu) {
                        w.irq_ns += ns;
                    }
                }
                if ns >= IRQ_THRESHOLD_NS {
                    self.out.push(KernelSample::Irq { cpu: e.cpu, start_ns: start, ns, soft, name });
                }
            }
            RawKind::SleepReturn => {}
            RawKind::PageFault => {
                if let Some(i) = self.role_of(e.common_pid) {
                    let role = self.tasks[i].0.role;
                    self.out.push(KernelSample::PageFault { role, pid: e.common_pid, t_ns: e.t_ns });
                }
            }
        }
    }

    /// An event of a loop task's own (it armed a timer, woke another, faulted) while the
    /// record has it waiting: it runs, and the switch to it is missing from the record. Its
    /// wait ends here, and the hole is counted.
    fn seen_running(&mut self, pid: u32, cpu: u32, t: u64) {
        let Some(i) = self.role_of(pid) else { return };
        let Some(w) = self.tasks[i].1.take() else { return };
        self.holes += 1;
        let role = self.tasks[i].0.role;
        self.emit_wait(role, pid, cpu, w, t);
    }

    fn emit_wait(&mut self, role: Role, pid: u32, cpu: u32, w: Waiting, t: u64) {
        if t.saturating_sub(w.since_ns) < WAIT_THRESHOLD_NS {
            return;
        }
        let idle_ns = w.occupants.iter().filter(|(o, _)| o.is_idle()).map(|(_, ns)| ns).sum();
        let culprit = w.occupants.iter().filter(|(o, _)| !o.is_idle()).max_by_key(|(_, ns)| *ns).copied();
        let (culprit, culprit_ns) = culprit.unwrap_or((Task::idle(), 0));
        self.out.push(KernelSample::Waited {
            role,
            pid,
            cpu,
            woken: w.woken,
            since_ns: w.since_ns,
            until_ns: t,
            culprit,
            culprit_ns,
            idle_ns,
            irq_ns: w.irq_ns,
        });
    }

    fn switch(&mut self, cpu: u32, t: u64, prev: SwitchTask, prev_runnable: bool, next: SwitchTask) {
        let next_task = self.task(&next);
        // The leaving task as it is now: its name and priority may have changed since it came
        // in (a new thread names itself, a task raises its own priority).
        let prev_task = self.task(&prev);
        let before = self.cpu(cpu).replace(Cpu { current: next_task, since_ns: t, irq: None, softirq: None });
        // Who held the CPU until now counts for every loop task that waited on it.
        if let Some(mut b) = before {
            if b.current.pid == prev_task.pid {
                b.current = prev_task;
            }
            let held = t.saturating_sub(b.since_ns);
            for (task, w) in self.tasks.iter_mut() {
                let Some(w) = w.as_mut().filter(|w| w.cpu == cpu && b.current.pid != task.pid) else { continue };
                let held = t.saturating_sub(b.since_ns.max(w.since_ns)).min(held);
                if let Some(i) = w.occupants.iter().position(|(o, _)| o.pid == b.current.pid) {
                    w.occupants[i] = (b.current, w.occupants[i].1 + held);
                } else if w.occupants.len() < OCCUPANTS {
                    w.occupants.push((b.current, held));
                }
            }
        }
        // A loop task leaving the CPU was running: a wait of its still open (its switch-in
        // was not seen) is over, and a new one starts if it was preempted.
        if let Some(i) = self.role_of(prev.pid) {
            self.tasks[i].1 =
                prev_runnable.then(|| Waiting { cpu, since_ns: t, woken: false, occupants: Vec::new(), irq_ns: 0 });
        }
        if let Some(i) = self.role_of(next.pid) {
            let role = self.tasks[i].0.role;
            if let Some(w) = self.tasks[i].1.take() {
                self.emit_wait(role, next.pid, cpu, w, t);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::parse::parse;

    fn digest() -> Digest {
        let tasks = [LoopTask { role: Role::Controller, pid: 100 }, LoopTask { role: Role::Plant, pid: 200 }];
        Digest::new(&tasks, Box::new(|pid| (pid == 4242).then_some((Policy::Fifo, 90))))
    }

    fn feed(d: &mut Digest, lines: &[&str]) -> Vec<KernelSample> {
        for l in lines {
            d.push(parse(l).unwrap_or_else(|| panic!("unparsed: {l}")));
        }
        d.take().collect()
    }

    #[test]
    fn a_woken_controller_kept_off_its_cpu_by_a_fifo_90_hog_names_the_hog() {
        let mut d = digest();
        let out = feed(&mut d, &[
            "  <idle>-0 [000] d..2. 1.000000: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=hog next_pid=4242 next_prio=9",
            "  plant-200 [001] d..4. 1.001000: sched_waking: comm=ctl pid=100 prio=49 target_cpu=000",
            "  hog-4242 [000] d.h1. 1.010000: irq_handler_entry: irq=24 name=virtio0",
            "  hog-4242 [000] d.h1. 1.010050: irq_handler_exit: irq=24 ret=handled",
            "  hog-4242 [000] d..2. 1.031000: sched_switch: prev_comm=hog prev_pid=4242 prev_prio=9 prev_state=S ==> next_comm=ctl next_pid=100 next_prio=49",
        ]);
        let [KernelSample::Irq { ns: 50_000, .. }, KernelSample::Waited { role, woken, since_ns, until_ns, culprit, culprit_ns, idle_ns, irq_ns, .. }] =
            out[..]
        else {
            panic!("{out:?}")
        };
        assert_eq!((role, woken, since_ns, until_ns), (Role::Controller, true, 1_001_000_000, 1_031_000_000));
        assert_eq!(culprit.describe(), "hog (pid 4242, fifo 90)");
        assert_eq!((culprit_ns, idle_ns, irq_ns), (30_000_000, 0, 50_000));
    }

    #[test]
    fn a_wake_up_into_an_idle_cpu_is_idle_time_and_a_short_wait_is_not_kept() {
        let mut d = digest();
        let out = feed(&mut d, &[
            "  ctl-100 [000] d..2. 1.000000: sched_switch: prev_comm=ctl prev_pid=100 prev_prio=49 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120",
            "  plant-200 [001] d..4. 1.001000: sched_waking: comm=ctl pid=100 prio=49 target_cpu=000",
            "  <idle>-0 [000] d..2. 1.001090: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ctl next_pid=100 next_prio=49",
            "  ctl-100 [000] d..2. 1.001200: sched_switch: prev_comm=ctl prev_pid=100 prev_prio=49 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120",
            "  plant-200 [001] d..4. 1.002000: sched_waking: comm=ctl pid=100 prio=49 target_cpu=000",
            "  <idle>-0 [000] d..2. 1.002005: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ctl next_pid=100 next_prio=49",
        ]);
        let [KernelSample::Waited { culprit, culprit_ns: 0, idle_ns: 90_000, .. }] = out[..] else { panic!("{out:?}") };
        assert!(culprit.is_idle());
    }

    #[test]
    fn a_timer_of_the_plant_that_fires_late_is_kept_with_its_expiry() {
        let mut d = digest();
        let out = feed(&mut d, &[
            "  plant-200 [001] d..1. 1.000000: hrtimer_start: hrtimer=00000000000000ab function=hrtimer_wakeup expires=1001000000 softexpires=1000950000 mode=ABS",
            "  <idle>-0 [001] d.h1. 1.004000: hrtimer_expire_entry: hrtimer=00000000000000ab now=1004000000 function=hrtimer_wakeup/0x0",
            "  other-9 [001] d..1. 1.005000: hrtimer_start: hrtimer=00000000000000cd function=x expires=1 softexpires=1 mode=ABS",
            "  <idle>-0 [001] d.h1. 1.006000: hrtimer_expire_entry: hrtimer=00000000000000cd now=1006000000 function=x",
        ]);
        assert_eq!(
            out,
            vec![KernelSample::TimerLate {
                role: Role::Plant,
                pid: 200,
                cpu: 1,
                expiry_ns: 1_001_000_000,
                fired_ns: 1_004_000_000
            }]
        );
    }

    #[test]
    fn lost_events_and_an_unseen_switch_in_do_not_carry_a_wait_over_the_gap() {
        let mut d = digest();
        let out = feed(&mut d, &[
            "  plant-200 [001] d..4. 1.000000: sched_waking: comm=ctl pid=100 prio=49 target_cpu=000",
            "CPU:0 [LOST 50 EVENTS]",
            "  plant-200 [001] d..4. 1.500000: sched_waking: comm=ctl pid=100 prio=49 target_cpu=000",
            "  <idle>-0 [000] d..2. 1.500010: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ctl next_pid=100 next_prio=49",
            // Woken, then seen leaving the CPU without its switch-in: that wait is over.
            "  plant-200 [001] d..4. 2.000000: sched_waking: comm=ctl pid=100 prio=49 target_cpu=000",
            "  ctl-100 [000] d..2. 2.000100: sched_switch: prev_comm=ctl prev_pid=100 prev_prio=49 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120",
            "  plant-200 [001] d..4. 3.000000: sched_waking: comm=ctl pid=100 prio=49 target_cpu=000",
            "  <idle>-0 [000] d..2. 3.000005: sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ctl next_pid=100 next_prio=49",
        ]);
        assert!(out.is_empty(), "a wait spanned a gap in the record: {out:?}");
    }

    #[test]
    fn a_loop_tasks_own_event_ends_a_wait_whose_switch_in_the_record_missed_and_counts_the_hole() {
        let mut d = digest();
        let out = feed(&mut d, &[
            "  tokio-348 [000] d..4. 1.000000: sched_waking: comm=ctl pid=100 prio=49 target_cpu=000",
            // The switch from tokio to ctl is not in the record; ctl's own timer is.
            "  ctl-100 [000] d..1. 1.000300: hrtimer_start: hrtimer=00000000000000ab function=hrtimer_wakeup expires=1001000000 softexpires=1001000000 mode=ABS",
            "  ctl-100 [000] d..2. 1.000310: sched_switch: prev_comm=ctl prev_pid=100 prev_prio=49 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120",
        ]);
        let [KernelSample::Waited { role: Role::Controller, pid: 100, since_ns, until_ns, .. }] = out[..] else {
            panic!("{out:?}")
        };
        assert_eq!((since_ns, until_ns), (1_000_000_000, 1_000_300_000));
        d.progress();
        let progress: Vec<_> = d.take().collect();
        assert!(matches!(progress[..], [KernelSample::Progress { holes: 1, .. }]), "{progress:?}");
    }

    #[test]
    fn a_preempted_plant_waits_from_its_preemption_and_lost_events_are_counted() {
        let mut d = digest();
        let out = feed(&mut d, &[
            "  plant-200 [001] d..2. 2.000000: sched_switch: prev_comm=plant prev_pid=200 prev_prio=49 prev_state=R+ ==> next_comm=kworker/1:1 next_pid=31 next_prio=120",
            "  kworker/1:1-31 [001] d..2. 2.000500: sched_switch: prev_comm=kworker/1:1 prev_pid=31 prev_prio=120 prev_state=S ==> next_comm=plant next_pid=200 next_prio=49",
            "CPU:1 [LOST 7 EVENTS]",
        ]);
        let [KernelSample::Waited { role: Role::Plant, woken: false, culprit, culprit_ns: 500_000, .. }] = out[..]
        else {
            panic!("{out:?}")
        };
        assert_eq!(culprit.describe(), "kworker/1:1 (pid 31, nice 0)");
        assert_eq!(d.counts(), (3, 7));
        d.progress();
        assert_eq!(
            d.take().collect::<Vec<_>>(),
            vec![KernelSample::Progress { t_ns: 2_000_500_000, events: 3, lost: 7, holes: 0 }]
        );
    }
}
