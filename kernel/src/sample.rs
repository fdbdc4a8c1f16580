//! What the supervisor keeps of the kernel's record: a few compact samples per episode of
//! trouble, each stamped on CLOCK_MONOTONIC (the loop's own clock, tracefs's `mono`).

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// A task's command name as the kernel holds it (16 bytes, NUL-padded).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct Comm(pub [u8; 16]);

impl Comm {
    pub fn new(name: &str) -> Self {
        let mut bytes = [0u8; 16];
        let n = name.len().min(15);
        bytes[..n].copy_from_slice(&name.as_bytes()[..n]);
        Self(bytes)
    }

    pub fn as_str(&self) -> &str {
        let end = self.0.iter().position(|&b| b == 0).unwrap_or(16);
        // Cut on a char boundary: a name the kernel truncated mid-character stays readable.
        let mut s = &self.0[..end];
        loop {
            match std::str::from_utf8(s) {
                Ok(text) => return text,
                Err(e) => s = &s[..e.valid_up_to()],
            }
        }
    }
}

impl Serialize for Comm {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for Comm {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        Ok(Comm::new(&s))
    }
}

/// A task's scheduling class, as read when it was first seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    /// SCHED_OTHER, SCHED_BATCH or SCHED_IDLE.
    #[default]
    Normal,
    Fifo,
    Rr,
    Deadline,
    /// The CPU's idle task (pid 0): nothing ran.
    Idle,
    /// A real-time task gone before its policy could be read (FIFO or RR).
    Rt,
}

/// A task of this machine, as the scheduler saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, Serialize, Deserialize)]
pub struct Task {
    pub comm: Comm,
    pub pid: u32,
    pub policy: Policy,
    /// SCHED_FIFO/RR priority (1-99) for a real-time task, the nice value for a normal one.
    pub priority: i32,
}

impl Task {
    pub fn idle() -> Self {
        Task { comm: Comm::new("idle"), pid: 0, policy: Policy::Idle, priority: 0 }
    }

    pub fn is_idle(&self) -> bool {
        self.policy == Policy::Idle
    }

    /// "stress (pid 4242, fifo 90)", for a person.
    pub fn describe(&self) -> String {
        let class = match self.policy {
            Policy::Normal => format!("nice {}", self.priority),
            Policy::Fifo => format!("fifo {}", self.priority),
            Policy::Rr => format!("rr {}", self.priority),
            Policy::Rt => format!("rt {}", self.priority),
            Policy::Deadline => "deadline".to_owned(),
            Policy::Idle => return "the idle CPU".to_owned(),
        };
        format!("{} (pid {}, {class})", self.comm.as_str(), self.pid)
    }
}

/// The loop's processes, as the kernel record tags them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Controller,
    Plant,
    Standby,
    /// A thread of a program `tightloop observe` watches (not one of ours).
    Observed,
}

/// One thing the kernel's record says about the loop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum KernelSample {
    /// A loop task was runnable but not running from `since_ns` (woken, or preempted while it
    /// ran) to `until_ns`, when it ran again. `culprit` held its CPU longest meanwhile
    /// (`culprit_ns` of it); `idle_ns` of the wait the CPU ran nothing (it was waking from an
    /// idle state, or the host had not scheduled the vCPU); `irq_ns` went to interrupts.
    Waited {
        role: Role,
        /// The waiting task (its thread id; 0 in recordings made before it was kept).
        #[serde(default)]
        pid: u32,
        cpu: u32,
        woken: bool,
        since_ns: u64,
        until_ns: u64,
        culprit: Task,
        culprit_ns: u64,
        idle_ns: u64,
        irq_ns: u64,
    },
    /// A timer a loop task armed fired `fired_ns - expiry_ns` late: the CPU did not take the
    /// interrupt when it was due (the host did not run the vCPU, or interrupts were off).
    TimerLate {
        role: Role,
        #[serde(default)]
        pid: u32,
        cpu: u32,
        expiry_ns: u64,
        fired_ns: u64,
    },
    /// A hard or soft interrupt on a loop core that took `ns` from `start_ns`.
    Irq { cpu: u32, start_ns: u64, ns: u64, soft: bool, name: Comm },
    /// A user page fault of a loop task.
    PageFault {
        role: Role,
        #[serde(default)]
        pid: u32,
        t_ns: u64,
    },
    /// The record is complete up to `t_ns`; `events` read and `lost` dropped by the kernel's
    /// buffer so far, and `holes`: times a loop task was seen running (an event of its own)
    /// while the record had it waiting, its switch-in missing (this VM's kernel drops some).
    Progress {
        t_ns: u64,
        events: u64,
        lost: u64,
        #[serde(default)]
        holes: u64,
    },
}

impl KernelSample {
    /// The time the sample is filed under (its start).
    pub fn t_ns(&self) -> u64 {
        match *self {
            KernelSample::Waited { since_ns, .. } => since_ns,
            KernelSample::TimerLate { expiry_ns, .. } => expiry_ns,
            KernelSample::Irq { start_ns, .. } => start_ns,
            KernelSample::PageFault { t_ns, .. } | KernelSample::Progress { t_ns, .. } => t_ns,
        }
    }

    /// The time it ends.
    pub fn end_ns(&self) -> u64 {
        match *self {
            KernelSample::Waited { until_ns, .. } => until_ns,
            KernelSample::TimerLate { fired_ns, .. } => fired_ns,
            KernelSample::Irq { start_ns, ns, .. } => start_ns.saturating_add(ns),
            _ => self.t_ns(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_comm_round_trips_and_a_long_one_is_cut_to_the_kernels_15_bytes() {
        assert_eq!(Comm::new("tightloop-plant").as_str(), "tightloop-plant");
        assert_eq!(Comm::new("a-name-longer-than-fifteen").as_str(), "a-name-longer-t");
        let t = Task { comm: Comm::new("hog"), pid: 42, policy: Policy::Fifo, priority: 90 };
        let json = serde_json::to_string(&t).unwrap();
        assert!(json.contains("\"comm\":\"hog\""), "{json}");
        assert_eq!(serde_json::from_str::<Task>(&json).unwrap(), t);
        assert_eq!(t.describe(), "hog (pid 42, fifo 90)");
    }
}
