//! How a peer waits: the plant for the next cycle's absolute deadline ([`Pacing`]), the
//! controller for the next state ([`Wait`]), and what the CPU did meanwhile (the longest gap
//! a spinning wait saw). One definition of each, for every process and the command line.

use crate as contract;

/// How the plant waits for the next cycle's absolute deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pacing {
    /// clock_nanosleep(TIMER_ABSTIME) to the deadline.
    Sleep,
    /// Sleep to a margin before the deadline, then spin on the clock.
    Hybrid,
    /// Spin on the clock.
    Spin,
}

/// How a controller waits for the next state, and how a lockstep plant waits for a torque.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Wait {
    /// Busy-poll the subscriber.
    Spin,
    /// Block on the peer's ready event.
    Event,
    /// Sleep until shortly before the next state is due (the last state's ideal start plus a
    /// period), then busy-poll: awake when it comes, without a spinner's CPU. It needs the
    /// wall clock, so a lockstep run refuses it.
    Predictive,
}

impl Pacing {
    /// The name on the command line and in the report.
    pub fn name(self) -> &'static str {
        match self {
            Pacing::Sleep => "sleep",
            Pacing::Hybrid => "hybrid",
            Pacing::Spin => "spin",
        }
    }
}

impl Wait {
    /// The name on the command line and in the report.
    pub fn name(self) -> &'static str {
        match self {
            Wait::Spin => "spin",
            Wait::Event => "event",
            Wait::Predictive => "predictive",
        }
    }
}

impl std::fmt::Display for Pacing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::fmt::Display for Wait {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec { tv_sec: (deadline_ns / 1_000_000_000) as _, tv_nsec: (deadline_ns % 1_000_000_000) as _ };
    // SAFETY: an absolute sleep on CLOCK_MONOTONIC with a valid timespec; EINTR just returns early.
    unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
}

/// The spin margin of hybrid pacing: long enough to absorb a timer's wake-up latency.
pub const HYBRID_MARGIN_NS: u64 = 80_000;

/// Spins on the clock until `deadline_ns`; returns the longest gap between two clock reads,
/// which is time the CPU was taken from the spinning plant (host steal, an interrupt, another
/// task on the core).
fn spin_until(deadline_ns: u64) -> u64 {
    let mut last = contract::monotonic_ns();
    let mut longest = 0;
    while last < deadline_ns {
        std::hint::spin_loop();
        let now = contract::monotonic_ns();
        longest = longest.max(now - last);
        last = now;
    }
    longest
}

/// One wake-up at an absolute deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WakeUp {
    /// When the wait returned (CLOCK_MONOTONIC ns).
    pub at_ns: u64,
    /// The longest gap the spin part of the wait saw; 0 when it only slept.
    pub spin_gap_ns: u64,
}

/// Waits until `deadline_ns` (CLOCK_MONOTONIC).
pub fn wait_until(pacing: Pacing, deadline_ns: u64, period_ns: u64) -> WakeUp {
    let spin_gap_ns = match pacing {
        Pacing::Sleep => {
            sleep_until(deadline_ns);
            0
        }
        Pacing::Hybrid => {
            let margin = HYBRID_MARGIN_NS.min(period_ns / 2);
            if contract::monotonic_ns() + margin < deadline_ns {
                sleep_until(deadline_ns - margin);
            }
            spin_until(deadline_ns)
        }
        Pacing::Spin => spin_until(deadline_ns),
    };
    loop {
        let now = contract::monotonic_ns();
        if now >= deadline_ns {
            return WakeUp { at_ns: now, spin_gap_ns };
        }
        // clock_nanosleep can return early on a signal.
        sleep_until(deadline_ns);
    }
}
