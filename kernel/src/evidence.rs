//! The kernel's record of one window summed for the processes that were late in it.

use serde::Serialize;

use crate::sample::{KernelSample, Role, Task};

/// What the kernel's record shows in an episode's window, for its late processes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Evidence {
    /// The latest any timer of theirs fired against its programmed expiry: the CPU was not
    /// running when it was due (on a VM, the host had not scheduled the vCPU).
    pub timer_late_ns: u64,
    /// How long they were runnable but not running.
    pub waited_ns: u64,
    /// The task that held their CPU longest while they waited, and for how long.
    pub culprit: Option<Task>,
    pub culprit_ns: u64,
    /// Of the wait, time their CPU ran nothing: a wake-up from an idle state, or a vCPU
    /// the host had not run yet.
    pub idle_ns: u64,
    /// Interrupts (hard and soft) of 10 µs or more on their cores.
    pub irq_ns: u64,
    /// Their user page faults.
    pub page_faults: u32,
}

/// Sums the samples that overlap [from, to] for `roles` (and, for interrupts, their `cpus`).
pub fn evidence(samples: &[KernelSample], roles: &[Role], cpus: &[u32], from: u64, to: u64) -> Evidence {
    evidence_of(samples, |role, _| roles.contains(&role), cpus, from, to)
}

/// Sums the samples that overlap [from, to] of the tasks `late` picks by role and thread id
/// (and, for interrupts, of `cpus`): one thread of an observed program among several.
pub fn evidence_of(
    samples: &[KernelSample],
    late: impl Fn(Role, u32) -> bool,
    cpus: &[u32],
    from: u64,
    to: u64,
) -> Evidence {
    let mut e = Evidence::default();
    let mut culprits: Vec<(Task, u64)> = Vec::new();
    for s in samples.iter().filter(|s| s.t_ns() <= to && s.end_ns() >= from) {
        match *s {
            KernelSample::Waited { role, pid, since_ns, until_ns, culprit, culprit_ns, idle_ns, .. }
                if late(role, pid) =>
            {
                e.waited_ns += until_ns.saturating_sub(since_ns);
                e.idle_ns += idle_ns;
                if culprit_ns > 0 {
                    match culprits.iter_mut().find(|(t, _)| t.pid == culprit.pid) {
                        Some((_, ns)) => *ns += culprit_ns,
                        None => culprits.push((culprit, culprit_ns)),
                    }
                }
            }
            KernelSample::TimerLate { role, pid, expiry_ns, fired_ns, .. } if late(role, pid) => {
                e.timer_late_ns = e.timer_late_ns.max(fired_ns.saturating_sub(expiry_ns));
            }
            KernelSample::Irq { cpu, ns, .. } if cpus.contains(&cpu) => e.irq_ns += ns,
            KernelSample::PageFault { role, pid, .. } if late(role, pid) => e.page_faults += 1,
            _ => {}
        }
    }
    if let Some((task, ns)) = culprits.into_iter().max_by_key(|&(t, ns)| (ns, std::cmp::Reverse(t.pid))) {
        e.culprit = Some(task);
        e.culprit_ns = ns;
    }
    e
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::{Comm, Policy};

    fn task(name: &str, pid: u32) -> Task {
        Task { comm: Comm::new(name), pid, policy: Policy::Fifo, priority: 90 }
    }

    fn waited(role: Role, since: u64, until: u64, culprit: Task, culprit_ns: u64) -> KernelSample {
        KernelSample::Waited {
            role,
            pid: 0,
            cpu: 0,
            woken: true,
            since_ns: since,
            until_ns: until,
            culprit,
            culprit_ns,
            idle_ns: 0,
            irq_ns: 0,
        }
    }

    #[test]
    fn the_culprit_is_who_held_the_late_process_off_longest_within_the_window_only() {
        let samples = [
            waited(Role::Controller, 100, 200, task("a", 1), 90),
            waited(Role::Controller, 300, 500, task("b", 2), 60),
            waited(Role::Controller, 600, 700, task("b", 2), 60),
            waited(Role::Plant, 300, 900, task("c", 3), 600),
            waited(Role::Controller, 5_000, 9_000, task("d", 4), 4_000),
            KernelSample::TimerLate { role: Role::Controller, pid: 0, cpu: 0, expiry_ns: 150, fired_ns: 190 },
            KernelSample::Irq { cpu: 0, start_ns: 400, ns: 20, soft: false, name: Comm::new("virtio") },
            KernelSample::Irq { cpu: 1, start_ns: 400, ns: 20, soft: false, name: Comm::new("virtio") },
        ];
        let e = evidence(&samples, &[Role::Controller], &[0], 0, 1_000);
        assert_eq!(e.culprit.map(|t| t.pid), Some(2));
        assert_eq!((e.culprit_ns, e.waited_ns, e.timer_late_ns, e.irq_ns), (120, 400, 40, 20));
        assert_eq!(evidence(&samples, &[Role::Plant], &[1], 0, 1_000).culprit.map(|t| t.pid), Some(3));
        assert_eq!(evidence(&samples, &[Role::Controller], &[0], 10_000, 20_000), Evidence::default());
    }
}
