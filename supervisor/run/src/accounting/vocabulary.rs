//! What a cycle's outcome, a miss's cause and an episode's explanation are called, in the
//! report's words.

use serde::Serialize;
use tightloop_host::host::Role;
use tightloop_kernel::Evidence;

/// Why a cycle's torque was not applied at its deadline (or why the cycle never ran).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Cause {
    /// The plant woke a period or more late (skipped cycles), or published its state so late
    /// that the state reached the controller after the deadline.
    PlantStall,
    /// The state was published in time but reached the controller after the deadline.
    ControllerWake,
    /// The controller had the state in time but sent the torque after the deadline.
    ComputeOverrun,
    /// The torque was sent before the deadline but the plant did not have it at its wake-up.
    Transport,
    /// The controller never answered the state.
    ControllerSilent,
    /// The controller answered with a torque the plant rejected (not finite, over the limit,
    /// or flagged FAULT).
    ControllerFault,
}

impl Cause {
    pub const ALL: [Cause; 6] = [
        Cause::PlantStall,
        Cause::ControllerWake,
        Cause::ComputeOverrun,
        Cause::Transport,
        Cause::ControllerSilent,
        Cause::ControllerFault,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Cause::PlantStall => "plant_stall",
            Cause::ControllerWake => "controller_wake",
            Cause::ComputeOverrun => "compute_overrun",
            Cause::Transport => "transport",
            Cause::ControllerSilent => "controller_silent",
            Cause::ControllerFault => "controller_fault",
        }
    }

    /// The processes whose lateness this cause is.
    pub(super) fn late_roles(self) -> &'static [Role] {
        match self {
            Cause::PlantStall => &[Role::Plant],
            Cause::Transport => &[Role::Controller, Role::Plant],
            _ => &[Role::Controller],
        }
    }
}

/// The outcome of one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case", tag = "outcome")]
pub enum Outcome {
    /// The plant applied the answer at the cycle's deadline.
    OnTime,
    /// Answered, but not taken at the deadline: the torque was sent `lateness_ns` after it
    /// (0 for a transport delay).
    Late { cause: Cause, lateness_ns: u64 },
    /// Never answered.
    Unanswered,
    /// Answered with a torque the plant rejected.
    Rejected,
    /// The plant woke a period or more late and never ran this cycle.
    Skipped,
    /// The supervisor has no record of the cycle's state (a recording gap).
    Lost,
}

impl Outcome {
    pub fn cause(self) -> Option<Cause> {
        match self {
            Outcome::OnTime | Outcome::Lost => None,
            Outcome::Late { cause, .. } => Some(cause),
            Outcome::Unanswered => Some(Cause::ControllerSilent),
            Outcome::Rejected => Some(Cause::ControllerFault),
            Outcome::Skipped => Some(Cause::PlantStall),
        }
    }

    pub fn is_miss(self) -> bool {
        matches!(self, Outcome::Late { .. } | Outcome::Unanswered | Outcome::Rejected)
    }

    pub fn name(self) -> &'static str {
        match self {
            Outcome::OnTime => "on_time",
            Outcome::Late { .. } => "late",
            Outcome::Unanswered => "unanswered",
            Outcome::Rejected => "rejected",
            Outcome::Skipped => "skipped",
            Outcome::Lost => "lost",
        }
    }
}

/// What explains an episode of misses or skips: the evidence that accounts for the most of
/// it (see `explain`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Explanation {
    /// The hypervisor took the late process's core: steal grew on it during the episode.
    HostSteal,
    /// The kernel's record: a timer of the late process fired late against its programmed
    /// expiry, so the CPU was not running when it was due (the host did not run the vCPU).
    TimerLate,
    /// The late process's own spin loop saw the CPU taken from it while it waited on no run
    /// queue: the host or the kernel (interrupts), not another task.
    HostGap,
    /// Another task ran on the late process's core while it was runnable. Not the host: a
    /// scheduling matter of this machine, the user's to fix (SCHED_FIFO, isolcpus). With
    /// the kernel's record the episode names the task (`kernel.culprit`).
    Preempted,
    /// The kernel's record: the late process was woken, but its CPU ran nothing until it ran:
    /// the exit latency of an idle state, or, with PM QoS held at 0 (the CPU polls), a
    /// vCPU the host had not run. The host's, like steal.
    WakeFromIdle,
    /// The kernel's record: interrupts on the late process's core took the time.
    Interrupts,
    /// The kernel's record: the late process held its CPU and was slow by itself (its own
    /// compute, page faults); nothing took the CPU from it.
    OnCpu,
    /// The plant's driver callbacks (its `read` and `write`, the user's code on the plant's
    /// path) took the time, beyond what the host and other tasks took meanwhile: the
    /// driver's or its device's to fix.
    DriverCallback,
    /// The law's own compute (its callback, as its runtime timed it) took the time, beyond
    /// what the host and other tasks took meanwhile: the law's to fix.
    LawCallback,
    /// `tightloop observe`: the late thread was blocked within its cycle, waiting for another
    /// task (a lock, a reply, I/O), longer than anything else took: the program's own design.
    Blocked,
    /// No evidence of any kind.
    None,
}

impl Explanation {
    pub const ALL: [Explanation; 11] = [
        Explanation::HostSteal,
        Explanation::TimerLate,
        Explanation::HostGap,
        Explanation::Preempted,
        Explanation::WakeFromIdle,
        Explanation::Interrupts,
        Explanation::OnCpu,
        Explanation::DriverCallback,
        Explanation::LawCallback,
        Explanation::Blocked,
        Explanation::None,
    ];

    /// The host took the time (the hypervisor), not this machine's tasks or the loop.
    pub fn by_host(self) -> bool {
        matches!(
            self,
            Explanation::HostSteal | Explanation::HostGap | Explanation::TimerLate | Explanation::WakeFromIdle
        )
    }
}

/// Consecutive cycles with the same cause.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Episode {
    pub cause: Cause,
    /// Skipped cycles (the plant never ran them), or misses (the plant held a torque).
    pub skipped: bool,
    pub first_k: u64,
    pub cycles: u64,
    /// Ideal start of the first cycle and deadline of the last (0 in lockstep).
    pub start_ns: u64,
    pub end_ns: u64,
    pub explanation: Explanation,
    /// Steal on the late process's core in the episode's window, ns.
    pub steal_ns: u64,
    /// The longest spin gap the late process reported in the episode, ns.
    pub spin_gap_ns: u64,
    /// Run-queue wait of the late process in the episode's window, ns.
    pub runq_wait_ns: u64,
    /// The kernel's record of the window, where the run had one.
    pub kernel: Option<Evidence>,
}

impl Episode {
    pub fn length_ns(&self, period_ns: u64) -> u64 {
        self.cycles * period_ns
    }
}

/// A cause's line in the report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct CauseCount {
    pub count: u64,
    pub episodes: u64,
    pub longest_ns: u64,
}
