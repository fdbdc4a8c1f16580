//! A thread's cycles, rebuilt from the kernel's events alone: when it was due (the expiry its
//! own timer was programmed for, or the moment another task woke it), when it ran, how long
//! it held its CPU and when it blocked again. Pure: fed the record's events in time order,
//! tested on synthetic ones.

use serde::Serialize;
use tightloop_kernel::{RawEvent, RawKind};

/// Timers a thread keeps armed at once that the builder remembers (a sleep, a timeout).
const TIMERS_PER_THREAD: usize = 8;
/// A timer's expiry and a wake-up further apart than this are not cause and effect.
const WAKE_AFTER_FIRE_NS: u64 = 1_000_000;
/// An expiry this far from its firing is of another clock (realtime, boottime): its wake-up
/// is read as one by another task.
const SANE_LATENESS_NS: u64 = 10_000_000_000;

/// What woke the thread for a cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Wake {
    /// A timer the thread armed itself (clock_nanosleep, timerfd, a sleep in any language):
    /// the cycle was due at the timer's programmed expiry.
    Timer,
    /// Another task (an event, a socket, a futex): the cycle was due when it was woken.
    Woken,
}

/// One cycle of an observed thread, on CLOCK_MONOTONIC (the record's clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Cycle {
    pub tid: u32,
    pub wake: Wake,
    /// When it was due: the timer's programmed (soft) expiry, the time the program asked for;
    /// or the wake-up, for a thread woken by another.
    pub due_ns: u64,
    /// The timer's hard expiry, later than `due_ns` by the thread's timer slack (50 µs for a
    /// normal task, 0 for a real-time one): it fires between the two (= `due_ns` for a thread
    /// woken by another).
    pub expires_ns: u64,
    /// The timer fired (= `woken_ns` for a thread woken by another).
    pub fired_ns: u64,
    /// The kernel made it runnable.
    pub woken_ns: u64,
    /// It first ran (the switch to it).
    pub running_ns: u64,
    /// It returned to user space from its sleep (clock_nanosleep, nanosleep), where the
    /// program reads its clock; None for other waits (timerfd, poll, a futex).
    pub returned_ns: Option<u64>,
    /// It blocked for the last time before its next cycle: the cycle's work was done. A
    /// thread woken by its timer may block and be woken by others within a cycle (a lock, a
    /// reply, the torque it waits for): those are part of the cycle, until its timer wakes it
    /// again.
    pub end_ns: u64,
    /// Time on CPU between `running_ns` and `end_ns`.
    pub on_cpu_ns: u64,
    /// Time runnable but not running between `running_ns` and `end_ns` (preempted, or woken
    /// within the cycle and not yet running).
    pub preempted_ns: u64,
    /// Time blocked within the cycle (waiting for others) between `running_ns` and `end_ns`.
    pub blocked_ns: u64,
    /// The record had a gap (lost events, a cycle it could not rebuild) since this thread's
    /// previous cycle: the interval from that one's due time says nothing of skipped periods.
    pub after_gap: bool,
    /// Still running, or not yet run, when the observation ended: `end_ns` (and, if it never
    /// ran, `running_ns`) is that moment, so its response is a lower bound.
    pub unfinished: bool,
    /// The CPU it first ran on.
    pub cpu: u32,
}

impl Cycle {
    /// Wake-up latency: from due to the return from its sleep where the record has it (what
    /// cyclictest, and any loop that reads its clock after its sleep, measures), else to the
    /// switch to it.
    pub fn latency_ns(&self) -> u64 {
        self.returned_ns.unwrap_or(self.running_ns).saturating_sub(self.due_ns)
    }

    /// From due to the switch to it: the kernel's share of the wake-up alone.
    pub fn switch_latency_ns(&self) -> u64 {
        self.running_ns.saturating_sub(self.due_ns)
    }

    /// From due to blocked again.
    pub fn response_ns(&self) -> u64 {
        self.end_ns.saturating_sub(self.due_ns)
    }

    /// How late its timer fired against the hard expiry (the slack is no lateness).
    pub fn fire_delay_ns(&self) -> u64 {
        self.fired_ns.saturating_sub(self.expires_ns)
    }
}

#[derive(Debug, Clone, Copy)]
struct Open {
    wake: Wake,
    due_ns: u64,
    expires_ns: u64,
    fired_ns: u64,
    woken_ns: u64,
    running_ns: Option<u64>,
    returned_ns: Option<u64>,
    cpu: u32,
    on_cpu_ns: u64,
    preempted_ns: u64,
    blocked_ns: u64,
    in_since: Option<u64>,
    preempted_since: Option<u64>,
    /// Blocked since (a timer cycle waits here for its timer, or another's wake-up).
    blocked_since: Option<u64>,
    /// It last armed a timer (its next sleep, as a rule): where its work ended if its timer
    /// fires before it is seen to block.
    armed_ns: Option<u64>,
}

impl Open {
    /// It is on a CPU from `t_ns`: its first run, the end of a preemption or of a block.
    /// True where it was blocked: the record did not show its wake-up.
    fn runs_from(&mut self, t_ns: u64, cpu: u32) -> bool {
        if self.running_ns.is_none() {
            self.running_ns = Some(t_ns);
            self.cpu = cpu;
        }
        if let Some(since) = self.preempted_since.take() {
            self.preempted_ns += t_ns.saturating_sub(since);
        }
        let blocked = self.blocked_since.take();
        if let Some(since) = blocked {
            self.blocked_ns += t_ns.saturating_sub(since);
        }
        self.in_since = Some(t_ns);
        blocked.is_some()
    }

    fn cycle(&self, tid: u32, after_gap: bool) -> Option<Cycle> {
        Some(Cycle {
            tid,
            wake: self.wake,
            due_ns: self.due_ns,
            expires_ns: self.expires_ns,
            fired_ns: self.fired_ns,
            woken_ns: self.woken_ns,
            running_ns: self.running_ns?,
            returned_ns: self.returned_ns,
            end_ns: self.blocked_since.or(self.armed_ns)?,
            on_cpu_ns: self.on_cpu_ns,
            preempted_ns: self.preempted_ns,
            blocked_ns: self.blocked_ns,
            cpu: self.cpu,
            after_gap,
            unfinished: false,
        })
    }
}

#[derive(Debug, Clone, Default)]
struct Thread {
    tid: u32,
    /// Times the thread was seen running (an event of its own) where the record showed no
    /// switch to it: the record's holes. That cycle's `running_ns` is the first such event,
    /// so its latency is an upper bound.
    unseen_switch_ins: u64,
    /// Timers it armed and that have not fired: (address, programmed soft expiry, hard expiry).
    timers: Vec<(u64, u64, u64)>,
    /// Its timer that fired last and has not yet woken it: (soft expiry, hard expiry, fired).
    fired: Option<(u64, u64, u64)>,
    open: Option<Open>,
    /// A wake-up the record put before the thread's own switch-out (the waker on another CPU
    /// was recorded first): the thread did not sleep, or slept for no time.
    woken_on_cpu: Option<u64>,
    /// The record had a gap since its last cycle.
    after_gap: bool,
}

impl Thread {
    /// Its open cycle, finished (None if it had not run or not blocked).
    fn finish_open(&mut self) -> Option<Cycle> {
        let open = self.open.take()?;
        let c = open.cycle(self.tid, self.after_gap);
        // The flag goes with the first cycle after the gap; a cycle that cannot be rebuilt
        // is a gap of its own.
        self.after_gap = c.is_none();
        c
    }
}

/// The cycles of the followed threads, from the events of the record.
#[derive(Debug, Default)]
pub struct CycleBuilder {
    threads: Vec<Thread>,
    max_threads: usize,
    out: Vec<Cycle>,
}

impl CycleBuilder {
    /// Follows `tids`, and the threads they create up to `max_threads` in all.
    pub fn new(tids: &[u32], max_threads: usize) -> Self {
        let threads = tids.iter().map(|&tid| Thread { tid, ..Thread::default() }).collect();
        Self { threads, max_threads, out: Vec::new() }
    }

    /// The threads followed so far.
    pub fn tids(&self) -> impl Iterator<Item = u32> + '_ {
        self.threads.iter().map(|t| t.tid)
    }

    /// Ends the record at `now_ns`: each thread's last cycle is finished. One that had not
    /// blocked yet, or not even run, ends at `now_ns`, marked `unfinished`: a thread starved at
    /// the end is still judged, on a response of at least that long.
    pub fn finish(&mut self, now_ns: u64) {
        for t in &mut self.threads {
            let gap = std::mem::take(&mut t.after_gap);
            let Some(o) = t.open.take() else { continue };
            let c = match o.cycle(t.tid, gap) {
                Some(c) => c,
                None => Cycle {
                    tid: t.tid,
                    wake: o.wake,
                    due_ns: o.due_ns,
                    expires_ns: o.expires_ns,
                    fired_ns: o.fired_ns,
                    woken_ns: o.woken_ns,
                    running_ns: o.running_ns.unwrap_or(now_ns).max(o.woken_ns),
                    returned_ns: o.returned_ns,
                    end_ns: now_ns.max(o.woken_ns),
                    on_cpu_ns: o.on_cpu_ns + o.in_since.map_or(0, |s| now_ns.saturating_sub(s)),
                    preempted_ns: o.preempted_ns + o.preempted_since.map_or(0, |s| now_ns.saturating_sub(s)),
                    blocked_ns: o.blocked_ns,
                    cpu: o.cpu,
                    after_gap: gap,
                    unfinished: true,
                },
            };
            self.out.push(c);
        }
    }

    /// The cycles finished since the last call.
    pub fn take(&mut self) -> std::vec::Drain<'_, Cycle> {
        self.out.drain(..)
    }

    fn thread(&mut self, tid: u32) -> Option<&mut Thread> {
        if tid == 0 {
            return None;
        }
        self.threads.iter_mut().find(|t| t.tid == tid)
    }

    /// Switches into each thread that the record did not show, by thread.
    pub fn holes(&self) -> impl Iterator<Item = (u32, u64)> + '_ {
        self.threads.iter().map(|t| (t.tid, t.unseen_switch_ins))
    }

    /// An event of the thread's own (it armed a timer, woke another): it is on a CPU, whether
    /// or not the record showed the switch to it.
    fn seen_running(&mut self, tid: u32, t_ns: u64, cpu: u32) {
        let Some(t) = self.thread(tid) else { return };
        let Some(o) = t.open.as_mut() else { return };
        if o.in_since.is_some() {
            return;
        }
        o.runs_from(t_ns, cpu);
        t.unseen_switch_ins += 1;
    }

    pub fn push(&mut self, e: &RawEvent) {
        match e.kind {
            RawKind::Switch { .. } | RawKind::Lost { .. } => {}
            _ => self.seen_running(e.common_pid, e.t_ns, e.cpu),
        }
        match e.kind {
            RawKind::Lost { .. } => {
                // Who ran and who was woken is not known across the gap: no cycle spans it.
                for t in &mut self.threads {
                    t.open = None;
                    t.fired = None;
                    t.timers.clear();
                    t.woken_on_cpu = None;
                    t.after_gap = true;
                }
            }
            RawKind::TaskNew { pid }
                if self.thread(e.common_pid).is_some()
                    && self.thread(pid).is_none()
                    && self.threads.len() < self.max_threads =>
            {
                self.threads.push(Thread { tid: pid, ..Thread::default() });
            }
            RawKind::SleepReturn => {
                if let Some(o) = self.thread(e.common_pid).and_then(|t| t.open.as_mut()) {
                    // The return from the sleep that ended, not from a sleep within the work.
                    if o.running_ns.is_some()
                        && o.returned_ns.is_none()
                        && o.blocked_since.is_none()
                        && o.armed_ns.is_none()
                    {
                        o.returned_ns = Some(e.t_ns);
                    }
                }
            }
            RawKind::TimerStart { timer, expires, soft_expires } => {
                // An address is one timer: a thread's stack reused by another forgets the old.
                for t in &mut self.threads {
                    t.timers.retain(|&(a, _, _)| a != timer);
                }
                if let Some(t) = self.thread(e.common_pid) {
                    if t.timers.len() == TIMERS_PER_THREAD {
                        t.timers.remove(0);
                    }
                    t.timers.push((timer, soft_expires, expires));
                    if let Some(o) = t.open.as_mut() {
                        o.armed_ns = Some(e.t_ns);
                    }
                }
            }
            RawKind::TimerExpire { timer, now } => {
                for t in &mut self.threads {
                    if let Some(i) = t.timers.iter().position(|&(a, _, _)| a == timer) {
                        let (_, soft, hard) = t.timers.swap_remove(i);
                        t.fired = Some((soft, hard, now));
                        break;
                    }
                }
            }
            RawKind::Waking { pid, .. } => {
                let t_ns = e.t_ns;
                let Some(t) = self.thread(pid) else { return };
                let by_timer = t.fired.take().filter(|&(soft, _, fired)| {
                    fired <= t_ns
                        && t_ns - fired <= WAKE_AFTER_FIRE_NS
                        && soft <= fired.saturating_add(SANE_LATENESS_NS)
                        && fired.saturating_sub(soft) < SANE_LATENESS_NS
                });
                let tid = t.tid;
                // Its timer fired before it was seen to block: it armed the timer and was held
                // on its CPU (an interrupt, a vCPU the host did not run) until the expiry
                // passed, so it never slept. A new cycle, running from the wake-up on.
                let unblocked = t.open.as_ref().filter(|o| o.blocked_since.is_none());
                let on_cpu = unblocked.is_some_and(|o| o.in_since.is_some());
                let preempted = unblocked.is_some_and(|o| o.in_since.is_none());
                match (t.open.as_mut(), by_timer) {
                    (Some(o), Some(_)) if o.blocked_since.is_none() && o.armed_ns.is_some() => {
                        if let Some(since) = o.in_since.take() {
                            o.on_cpu_ns += t_ns.saturating_sub(since);
                        }
                    }
                    // Woken again while its cycle runs (a lock, a reply): the same cycle. If it
                    // is on its CPU, the wake-up may be the record's, before the thread's own
                    // switch-out on its CPU: remembered, so that switch-out is no sleep.
                    (Some(o), _) if o.blocked_since.is_none() => {
                        if o.in_since.is_some() {
                            t.woken_on_cpu = Some(t_ns);
                        }
                        return;
                    }
                    // A timer cycle blocked within its cycle, woken by another: it goes on.
                    (Some(o), None) if o.wake == Wake::Timer => {
                        if let Some(since) = o.blocked_since.take() {
                            o.blocked_ns += t_ns.saturating_sub(since);
                        }
                        o.preempted_since = Some(t_ns);
                        return;
                    }
                    _ => {}
                }
                // Its timer woke it (or it is woken by others and its last cycle ended when it
                // blocked): the last cycle is over, a new one begins.
                let _ = tid;
                let finished = t.finish_open();
                t.woken_on_cpu = None;
                let (wake, due_ns, expires_ns, fired_ns) = match by_timer {
                    Some((soft, hard, fired)) => (Wake::Timer, soft, hard, fired),
                    None => (Wake::Woken, t_ns, t_ns, t_ns),
                };
                t.open = Some(Open {
                    wake,
                    due_ns,
                    expires_ns,
                    fired_ns,
                    woken_ns: t_ns,
                    running_ns: on_cpu.then_some(t_ns),
                    returned_ns: None,
                    cpu: e.cpu,
                    on_cpu_ns: 0,
                    preempted_ns: 0,
                    blocked_ns: 0,
                    in_since: on_cpu.then_some(t_ns),
                    preempted_since: preempted.then_some(t_ns),
                    blocked_since: None,
                    armed_ns: None,
                });
                self.out.extend(finished);
            }
            RawKind::Switch { prev, prev_runnable, next } => {
                let (cpu, t_ns) = (e.cpu, e.t_ns);
                let mut finished = None;
                self.seen_running(prev.pid, t_ns, cpu);
                let mut reopen = None;
                if let Some(t) = self.thread(prev.pid) {
                    let woken = t.woken_on_cpu.take();
                    if let Some(o) = t.open.as_mut().filter(|o| o.blocked_since.is_none()) {
                        if let Some(since) = o.in_since.take() {
                            o.on_cpu_ns += t_ns.saturating_sub(since);
                        }
                        if prev_runnable {
                            o.preempted_since = Some(t_ns);
                        } else if o.running_ns.is_some() {
                            o.blocked_since = Some(t_ns);
                            // Woken by another: its cycle ends when it blocks. A timer cycle
                            // waits for its next timer to say it is over.
                            if o.wake == Wake::Woken {
                                finished = t.finish_open();
                                // Woken before this switch-out was recorded: its next cycle
                                // began then, and it waits to run from now.
                                reopen = woken;
                            } else if woken.is_some() {
                                // A timer cycle woken by another before it blocked: it goes
                                // on, runnable from now.
                                o.blocked_since = None;
                                o.preempted_since = Some(t_ns);
                            }
                        } else {
                            t.open = None; // blocked before it was seen to run: a gap
                            t.after_gap = true;
                        }
                    }
                    if let Some(woken_ns) = reopen {
                        t.open = Some(Open {
                            wake: Wake::Woken,
                            due_ns: woken_ns,
                            expires_ns: woken_ns,
                            fired_ns: woken_ns,
                            woken_ns,
                            running_ns: None,
                            returned_ns: None,
                            cpu,
                            on_cpu_ns: 0,
                            preempted_ns: 0,
                            blocked_ns: 0,
                            in_since: None,
                            preempted_since: Some(t_ns),
                            blocked_since: None,
                            armed_ns: None,
                        });
                    }
                }
                self.out.extend(finished);
                if let Some(t) = self.thread(next.pid) {
                    // Switched in while blocked: its wake-up is not in the record.
                    if t.open.as_mut().is_some_and(|o| o.runs_from(t_ns, cpu)) {
                        t.unseen_switch_ins += 1;
                    }
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tightloop_kernel::parse;

    fn feed(b: &mut CycleBuilder, lines: &[&str]) -> Vec<Cycle> {
        for l in lines {
            b.push(&parse(l).unwrap_or_else(|| panic!("unparsed: {l}")));
        }
        b.take().collect()
    }

    #[test]
    fn a_sleeping_thread_is_due_at_its_timers_programmed_expiry_and_ends_when_it_sleeps_again() {
        let mut b = CycleBuilder::new(&[300], 8);
        let out = feed(&mut b, &[
            // The task arms its sleep to 2.000000 (hard expiry later by its 50 µs slack).
            "  ct-300 [001] d..1. 1.999000: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2000050000 softexpires=2000000000 mode=ABS",
            "  ct-300 [001] d..2. 1.999001: sched_switch: prev_comm=ct prev_pid=300 prev_prio=49 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
            "  <idle>-0 [001] d.h1. 2.000010: hrtimer_expire_entry: hrtimer=00000000000000aa now=2000010000 function=hrtimer_wakeup/0x0",
            "  <idle>-0 [001] d.h2. 2.000011: sched_waking: comm=ct pid=300 prio=49 target_cpu=001",
            "  <idle>-0 [001] d..2. 2.000015: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=49",
            // Preempted for 100 µs, then back, then asleep.
            "  ct-300 [001] d..2. 2.000020: sched_switch: prev_comm=ct prev_pid=300 prev_prio=49 prev_state=R+ ==> next_comm=hog next_pid=9 next_prio=9",
            "  hog-9 [001] d..2. 2.000120: sched_switch: prev_comm=hog prev_pid=9 prev_prio=9 prev_state=S ==> next_comm=ct next_pid=300 next_prio=49",
            "  ct-300 [001] d..1. 2.000125: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2001050000 softexpires=2001000000 mode=ABS",
            "  ct-300 [001] d..2. 2.000130: sched_switch: prev_comm=ct prev_pid=300 prev_prio=49 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
        ]);
        assert!(out.is_empty(), "a timer cycle ends at the next timer's wake-up: {out:?}");
        let out = feed(&mut b, &[
            "  <idle>-0 [001] d.h1. 2.001002: hrtimer_expire_entry: hrtimer=00000000000000aa now=2001002000 function=hrtimer_wakeup/0x0",
            "  <idle>-0 [001] d.h2. 2.001003: sched_waking: comm=ct pid=300 prio=49 target_cpu=001",
        ]);
        let [c] = out[..] else { panic!("{out:?}") };
        assert_eq!(c.wake, Wake::Timer);
        assert_eq!(
            (c.due_ns, c.fired_ns, c.woken_ns, c.running_ns),
            (2_000_000_000, 2_000_010_000, 2_000_011_000, 2_000_015_000)
        );
        assert_eq!((c.latency_ns(), c.response_ns()), (15_000, 130_000));
        assert_eq!((c.on_cpu_ns, c.preempted_ns, c.blocked_ns, c.cpu), (15_000, 100_000, 0, 1));
        assert_eq!(c.returned_ns, None);
        // The observation ends 7 µs later: the cycle woken at 2.001003 has not run yet, and is
        // judged as unfinished, on what it has waited so far.
        b.finish(2_001_010_000);
        let out: Vec<_> = b.take().collect();
        let [c] = out[..] else { panic!("{out:?}") };
        assert!(c.unfinished && c.running_ns == 2_001_010_000 && c.response_ns() == 10_000, "{c:?}");
        assert_eq!(c.fire_delay_ns(), 0, "fired before its hard expiry (2.001050): no lateness");
    }

    #[test]
    fn a_timer_that_fires_before_its_thread_could_sleep_starts_the_next_cycle_on_cpu() {
        let mut b = CycleBuilder::new(&[300], 8);
        let out = feed(&mut b, &[
            "  ct-300 [001] d..1. 1.999000: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2000000000 softexpires=2000000000 mode=ABS",
            "  <idle>-0 [001] d.h1. 2.000002: hrtimer_expire_entry: hrtimer=00000000000000aa now=2000002000 function=hrtimer_wakeup/0x0",
            "  <idle>-0 [001] d.h2. 2.000003: sched_waking: comm=ct pid=300 prio=49 target_cpu=001",
            "  <idle>-0 [001] d..2. 2.000005: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=49",
            // It arms its next sleep, and the CPU is held 1.5 ms before it can: the expiry
            // passes while it is still on the CPU.
            "  ct-300 [001] d..1. 2.000010: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2001000000 softexpires=2001000000 mode=ABS",
            "  ct-300 [001] d.h1. 2.001500: hrtimer_expire_entry: hrtimer=00000000000000aa now=2001500000 function=hrtimer_wakeup/0x0",
            "  ct-300 [001] d.h2. 2.001501: sched_waking: comm=ct pid=300 prio=49 target_cpu=001",
            "  ct-300 [001] d..1. 2.001520: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2002000000 softexpires=2002000000 mode=ABS",
            "  ct-300 [001] d..2. 2.001521: sched_switch: prev_comm=ct prev_pid=300 prev_prio=49 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
        ]);
        let [first] = out[..] else { panic!("{out:?}") };
        assert_eq!((first.latency_ns(), first.response_ns()), (5_000, 10_000));
        b.finish(3_000_000_000);
        let out: Vec<_> = b.take().collect();
        let [late] = out[..] else { panic!("{out:?}") };
        assert_eq!((late.due_ns, late.latency_ns(), late.response_ns()), (2_001_000_000, 501_000, 521_000));
        assert_eq!(late.on_cpu_ns, 20_000);
    }

    #[test]
    fn a_thread_seen_running_without_its_switch_in_runs_from_its_first_event_and_the_hole_is_counted() {
        let mut b = CycleBuilder::new(&[300], 8);
        feed(&mut b, &[
            "  ct-300 [000] d..1. 1.999000: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2000000000 softexpires=2000000000 mode=ABS",
            "  tokio-348 [000] d.h1. 2.000002: hrtimer_expire_entry: hrtimer=00000000000000aa now=2000002000 function=hrtimer_wakeup/0x0",
            "  tokio-348 [000] d.h2. 2.000003: sched_waking: comm=ct pid=300 prio=49 target_cpu=000",
            // The switch from tokio to ct is missing from the record; ct's own events are not.
            "  ct-300 [000] d..1. 2.000060: hrtimer_start: hrtimer=00000000000000bb function=hrtimer_wakeup expires=2001000000 softexpires=2001000000 mode=ABS",
            "  ct-300 [000] d..2. 2.000062: sched_switch: prev_comm=ct prev_pid=300 prev_prio=49 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120",
        ]);
        b.finish(3_000_000_000);
        let out: Vec<_> = b.take().collect();
        let [c] = out[..] else { panic!("{out:?}") };
        assert_eq!((c.latency_ns(), c.on_cpu_ns, c.response_ns()), (60_000, 2_000, 62_000));
        assert_eq!(b.holes().collect::<Vec<_>>(), vec![(300, 1)]);
    }

    #[test]
    fn the_return_from_its_sleep_is_where_the_wake_up_latency_ends() {
        let mut b = CycleBuilder::new(&[300], 8);
        feed(&mut b, &[
            "  ct-300 [001] d..1. 1.999000: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2000000000 softexpires=2000000000 mode=ABS",
            "  <idle>-0 [001] d.h1. 2.000002: hrtimer_expire_entry: hrtimer=00000000000000aa now=2000002000 function=hrtimer_wakeup/0x0",
            "  <idle>-0 [001] d.h2. 2.000003: sched_waking: comm=ct pid=300 prio=49 target_cpu=001",
            "  <idle>-0 [001] d..2. 2.000005: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=49",
        ]);
        // The binary record's syscall exit (the text format does not name it).
        for t in [2_000_008_000, 2_000_030_000] {
            b.push(&RawEvent { cpu: 1, t_ns: t, common_pid: 300, kind: RawKind::SleepReturn });
        }
        feed(&mut b, &[
            "  ct-300 [001] d..2. 2.000040: sched_switch: prev_comm=ct prev_pid=300 prev_prio=49 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
        ]);
        b.finish(3_000_000_000);
        let out: Vec<_> = b.take().collect();
        let [c] = out[..] else { panic!("{out:?}") };
        assert_eq!((c.returned_ns, c.latency_ns(), c.switch_latency_ns()), (Some(2_000_008_000), 8_000, 5_000));
    }

    #[test]
    fn a_wake_up_recorded_before_its_switch_out_keeps_the_next_cycle_and_a_loss_is_a_gap() {
        let mut b = CycleBuilder::new(&[300], 8);
        let out = feed(&mut b, &[
            "  other-5 [000] d..4. 3.000000: sched_waking: comm=ct pid=300 prio=120 target_cpu=001",
            "  <idle>-0 [001] d..2. 3.000040: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=120",
            // The next wake-up, from CPU 0, is recorded before ct's own switch-out on CPU 1.
            "  other-5 [000] d..4. 3.000090: sched_waking: comm=ct pid=300 prio=120 target_cpu=001",
            "  ct-300 [001] d..2. 3.000100: sched_switch: prev_comm=ct prev_pid=300 prev_prio=120 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
            "  <idle>-0 [001] d..2. 3.000110: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=120",
            "  ct-300 [001] d..2. 3.000150: sched_switch: prev_comm=ct prev_pid=300 prev_prio=120 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
            "CPU:1 [LOST 3 EVENTS]",
            "  other-5 [000] d..4. 4.000000: sched_waking: comm=ct pid=300 prio=120 target_cpu=001",
            "  <idle>-0 [001] d..2. 4.000010: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=120",
            "  ct-300 [001] d..2. 4.000020: sched_switch: prev_comm=ct prev_pid=300 prev_prio=120 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
        ]);
        let [a, c, d] = out[..] else { panic!("{out:?}") };
        assert_eq!((a.due_ns, a.end_ns, a.after_gap), (3_000_000_000, 3_000_100_000, false));
        // Due at its wake-up (3.000090), runnable from the switch-out, ran from 3.000110.
        assert_eq!((c.due_ns, c.latency_ns(), c.preempted_ns, c.on_cpu_ns), (3_000_090_000, 20_000, 10_000, 40_000));
        assert!(!c.after_gap && d.after_gap, "the cycle after the loss says so: {d:?}");
    }

    #[test]
    fn a_timer_cycle_that_waits_for_another_task_within_the_cycle_stays_one_cycle() {
        let mut b = CycleBuilder::new(&[300], 8);
        feed(&mut b, &[
            "  ct-300 [001] d..1. 1.999000: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2000000000 softexpires=2000000000 mode=ABS",
            "  <idle>-0 [001] d.h1. 2.000002: hrtimer_expire_entry: hrtimer=00000000000000aa now=2000002000 function=hrtimer_wakeup/0x0",
            "  <idle>-0 [001] d.h2. 2.000003: sched_waking: comm=ct pid=300 prio=49 target_cpu=001",
            "  <idle>-0 [001] d..2. 2.000005: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=49",
            // It publishes and waits for the answer, which another task sends 40 µs later.
            "  ct-300 [001] d..2. 2.000010: sched_switch: prev_comm=ct prev_pid=300 prev_prio=49 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
            "  ctl-7 [000] d..4. 2.000050: sched_waking: comm=ct pid=300 prio=49 target_cpu=001",
            "  <idle>-0 [001] d..2. 2.000052: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=49",
            "  ct-300 [001] d..1. 2.000060: hrtimer_start: hrtimer=00000000000000aa function=hrtimer_wakeup expires=2001000000 softexpires=2001000000 mode=ABS",
            "  ct-300 [001] d..2. 2.000062: sched_switch: prev_comm=ct prev_pid=300 prev_prio=49 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
        ]);
        b.finish(3_000_000_000);
        let out: Vec<_> = b.take().collect();
        let [c] = out[..] else { panic!("{out:?}") };
        assert_eq!((c.latency_ns(), c.response_ns()), (5_000, 62_000));
        assert_eq!((c.on_cpu_ns, c.blocked_ns, c.preempted_ns), (15_000, 40_000, 2_000));
    }

    #[test]
    fn a_thread_woken_by_another_is_due_at_its_wake_up_and_a_gap_in_the_record_drops_the_cycle() {
        let mut b = CycleBuilder::new(&[300], 8);
        let out = feed(&mut b, &[
            "  other-5 [000] d..4. 3.000000: sched_waking: comm=ct pid=300 prio=120 target_cpu=001",
            "  <idle>-0 [001] d..2. 3.000040: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=ct next_pid=300 next_prio=120",
            "  ct-300 [001] d..2. 3.000100: sched_switch: prev_comm=ct prev_pid=300 prev_prio=120 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
            "  other-5 [000] d..4. 4.000000: sched_waking: comm=ct pid=300 prio=120 target_cpu=001",
            "CPU:1 [LOST 3 EVENTS]",
            "  ct-300 [001] d..2. 4.000100: sched_switch: prev_comm=ct prev_pid=300 prev_prio=120 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120",
        ]);
        let [c] = out[..] else { panic!("{out:?}") };
        assert_eq!((c.wake, c.due_ns, c.latency_ns(), c.on_cpu_ns), (Wake::Woken, 3_000_000_000, 40_000, 60_000));
    }

    #[test]
    fn threads_a_followed_thread_creates_are_followed_and_others_are_not() {
        let mut b = CycleBuilder::new(&[300], 3);
        feed(
            &mut b,
            &[
                "  ct-300 [000] d..1. 1.0: task_newtask: pid=301 comm=ct clone_flags=3d0f00 oom_score_adj=0",
                "  zz-77 [000] d..1. 1.0: task_newtask: pid=78 comm=zz clone_flags=3d0f00 oom_score_adj=0",
                "  ct-301 [000] d..1. 1.0: task_newtask: pid=302 comm=ct clone_flags=3d0f00 oom_score_adj=0",
                "  ct-302 [000] d..1. 1.0: task_newtask: pid=303 comm=ct clone_flags=3d0f00 oom_score_adj=0",
            ],
        );
        assert_eq!(b.tids().collect::<Vec<_>>(), vec![300, 301, 302]);
    }
}
