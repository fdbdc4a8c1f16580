//! The session: before START the supervisor says what the run is, and the plant accepts it
//! or refuses it with a reason. A plant then needs no scenario file of its own, and a plant
//! that disagrees with the supervisor ends the run with a clear error on both sides.

use iceoryx2::prelude::*;

/// The version of the whole contract (payload layouts and protocol). A session of another
/// version is refused.
pub const CONTRACT_VERSION: u32 = 3;
/// Case switches a session carries at most.
pub const MAX_SCHEDULE: usize = 16;
/// Bytes of a refusal's reason.
pub const REASON_BYTES: usize = 192;

/// From cycle `from_k` on, the disturbance case is `case` (simulation only).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("tightloop.ScheduledCase.v1")]
pub struct ScheduledCase {
    pub from_k: u64,
    pub case: u32,
    pub reserved: u32,
}

/// What the run is, supervisor -> plant, published once the plant has subscribed to commands.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tightloop.Session.v2")]
pub struct Session {
    /// Names this session; the reply carries it back.
    pub session_id: u64,
    /// [`CONTRACT_VERSION`].
    pub contract_version: u32,
    /// The disturbance case at cycle 0 (simulation only).
    pub initial_case: u32,
    /// The control period T, ns.
    pub period_ns: u64,
    /// States k = 0 ..= cycles are published; the last is FINAL and not answered.
    pub cycles: u64,
    /// The plant trips after this many misses in a row.
    pub trip_after_misses: u32,
    /// Entries of `schedule` in use.
    pub schedule_len: u32,
    /// FNV-1a of the scenario file the supervisor resolved (a simulated plant that loads the
    /// same file checks it; a hardware plant may ignore it).
    pub scenario_hash: u64,
    /// |τ_i| above this is rejected, N m.
    pub torque_limit: [f64; 2],
    /// Where the reference starts: the state a simulated plant starts in, and where a
    /// hardware plant must be (within `q0_tolerance`) for the supervisor to start.
    pub q0: [f64; 2],
    pub dq0: [f64; 2],
    /// rad, on each joint.
    pub q0_tolerance: f64,
    pub schedule: [ScheduledCase; MAX_SCHEDULE],
    /// 0: one controller. N > 0: a hot standby answers too ([`crate::sender::STANDBY`]), and
    /// the plant takes it over once the primary has missed N cycles in a row (N below
    /// `trip_after_misses`, so that the takeover comes before the trip).
    pub takeover_after_misses: u32,
    pub reserved: u32,
}

impl Session {
    pub fn period_hz(&self) -> f64 {
        1e9 / self.period_ns.max(1) as f64
    }

    /// The case switches in use.
    pub fn switches(&self) -> &[ScheduledCase] {
        &self.schedule[..(self.schedule_len as usize).min(MAX_SCHEDULE)]
    }

    /// Whether the session is internally sound; the reason if not.
    pub fn check(&self) -> Result<(), String> {
        if self.contract_version != CONTRACT_VERSION {
            return Err(format!(
                "contract version {} offered, this plant speaks {CONTRACT_VERSION}",
                self.contract_version
            ));
        }
        if self.period_ns == 0 || self.cycles == 0 {
            return Err(format!("period {} ns and {} cycles: both must be positive", self.period_ns, self.cycles));
        }
        if self.period_ns > 1_000_000_000 || self.period_ns.checked_mul(self.cycles.saturating_add(1)).is_none() {
            return Err(format!("period {} ns x {} cycles is out of range", self.period_ns, self.cycles));
        }
        if !(self.q0_tolerance.is_finite() && self.q0_tolerance >= 0.0) {
            return Err(format!("q0_tolerance must be finite and not negative, got {}", self.q0_tolerance));
        }
        if let Some(s) = self.switches().iter().find(|s| s.from_k > self.cycles) {
            return Err(format!("a case switch at cycle {} lies beyond the run's {} cycles", s.from_k, self.cycles));
        }
        if self.trip_after_misses == 0 {
            return Err("trip_after_misses must be at least 1".into());
        }
        if self.takeover_after_misses >= self.trip_after_misses {
            return Err(format!(
                "takeover_after_misses {} must be below trip_after_misses {}: the takeover comes before the trip",
                self.takeover_after_misses, self.trip_after_misses
            ));
        }
        if self.schedule_len as usize > MAX_SCHEDULE {
            return Err(format!("{} case switches, at most {MAX_SCHEDULE}", self.schedule_len));
        }
        if !(self.torque_limit.iter().chain(&self.q0).chain(&self.dq0).all(|v| v.is_finite())) {
            return Err("torque limit, q0 and dq0 must be finite".into());
        }
        Ok(())
    }
}

/// The plant's answer, plant -> supervisor.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tightloop.SessionReply.v1")]
pub struct SessionReply {
    pub session_id: u64,
    /// 1: accepted; 0: refused (see `reason`).
    pub accepted: u32,
    /// The plant's process id (for the supervisor's host sampling).
    pub pid: u32,
    /// Where the robot is now (a simulated plant: where it will start).
    pub q: [f64; 2],
    pub dq: [f64; 2],
    /// UTF-8, NUL-padded: why the session was refused.
    pub reason: [u8; REASON_BYTES],
}

impl SessionReply {
    pub fn accept(session_id: u64, q: [f64; 2], dq: [f64; 2]) -> Self {
        Self { session_id, accepted: 1, pid: std::process::id(), q, dq, reason: [0; REASON_BYTES] }
    }

    /// A longer reason keeps its end (a traceback's last line is the exception), after "…".
    pub fn refuse(session_id: u64, reason: &str) -> Self {
        let reason = text_tail(reason);
        Self { session_id, accepted: 0, pid: std::process::id(), q: [f64::NAN; 2], dq: [f64::NAN; 2], reason }
    }

    pub fn reason_text(&self) -> String {
        text_of(&self.reason)
    }
}

/// Bytes of a fault's text.
pub const FAULT_TEXT_BYTES: usize = 2048;

/// Why the plant faulted, in its driver's own words (a device error, a Python traceback),
/// plant -> supervisor on `fault`, sent once before the state flagged FAULT | FINAL. The
/// report names the fault of a plant the supervisor did not launch from it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("tightloop.PlantFault.v1")]
pub struct PlantFault {
    pub session_id: u64,
    /// The cycle whose read or write failed.
    pub k: u64,
    /// UTF-8, NUL-padded. A longer text keeps its end (a traceback's last line is the
    /// exception), after "…".
    pub text: [u8; FAULT_TEXT_BYTES],
}

impl PlantFault {
    pub fn new(session_id: u64, k: u64, text: &str) -> Self {
        Self { session_id, k, text: text_tail(text) }
    }

    pub fn text(&self) -> String {
        text_of(&self.text)
    }
}

/// `text`'s first bytes that fit, cut on a character boundary so that it stays UTF-8.
fn text_head<const N: usize>(text: &str) -> [u8; N] {
    let mut bytes = [0u8; N];
    let mut end = text.len().min(N);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    bytes[..end].copy_from_slice(&text.as_bytes()[..end]);
    bytes
}

/// `text`'s last bytes that fit, after "…" where some were left off.
fn text_tail<const N: usize>(text: &str) -> [u8; N] {
    if text.len() <= N {
        return text_head(text);
    }
    const MORE: &str = "…";
    let mut start = text.len() - (N - MORE.len());
    while !text.is_char_boundary(start) {
        start += 1;
    }
    text_head(&format!("{MORE}{}", &text[start..]))
}

fn text_of(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// FNV-1a, 64 bits: the scenario's fingerprint in the session.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_fault_keeps_its_end_and_stays_utf8() {
        let short = PlantFault::new(1, 7, "encoder bus down");
        assert_eq!(short.text(), "encoder bus down");
        let long = format!("Traceback (most recent call last):\n{}ZeroDivisionError: é", "  x\n".repeat(1000));
        let text = PlantFault::new(1, 7, &long).text();
        assert!(text.starts_with('…') && text.ends_with("ZeroDivisionError: é"), "{text}");
        assert!(text.len() <= FAULT_TEXT_BYTES);
        let refused = SessionReply::refuse(1, &format!("{}the last line", "é".repeat(200))).reason_text();
        assert!(refused.len() <= REASON_BYTES && refused.ends_with("the last line"), "{refused}");
    }

    #[test]
    fn a_refusal_keeps_its_reason_and_cuts_long_ones_on_a_character_keeping_the_end() {
        let r = SessionReply::refuse(7, "period 2000000 ns: this plant runs at 1 kHz");
        assert_eq!(r.accepted, 0);
        assert_eq!(r.reason_text(), "period 2000000 ns: this plant runs at 1 kHz");
        let long = "é".repeat(200);
        let cut = SessionReply::refuse(7, &long).reason_text();
        assert!(cut.len() <= REASON_BYTES && cut.starts_with('…'), "{cut}");
        assert!(cut.chars().skip(1).all(|c| c == 'é'), "{cut}");
    }

    #[test]
    fn fnv1a_matches_its_reference_values() {
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    }

    #[test]
    fn the_session_checks_itself() {
        let mut s = Session {
            session_id: 1,
            contract_version: CONTRACT_VERSION,
            initial_case: 1,
            period_ns: 1_000_000,
            cycles: 10,
            trip_after_misses: 20,
            schedule_len: 0,
            scenario_hash: 0,
            torque_limit: [10.0; 2],
            q0: [0.0; 2],
            dq0: [0.0; 2],
            q0_tolerance: 0.05,
            schedule: [ScheduledCase::default(); MAX_SCHEDULE],
            takeover_after_misses: 3,
            reserved: 0,
        };
        assert!(s.check().is_ok());
        s.takeover_after_misses = 20;
        assert!(s.check().unwrap_err().contains("below trip_after_misses 20"));
        s.takeover_after_misses = 0;
        s.contract_version = 1;
        assert!(s.check().unwrap_err().contains("contract version 1"));
        s.contract_version = CONTRACT_VERSION;
        s.cycles = 0;
        assert!(s.check().is_err());
    }
}
