//! The wire format between the UDP driver and the robot, in the manner of robot arms'
//! real-time UDP interfaces: fixed little-endian datagrams, a sequence number that the robot
//! echoes, a CRC-32 over everything before it, and a deadline on every answer.

pub const MAGIC: u32 = 0x544c_5544; // "TLUD"

/// Driver -> robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Request {
    /// Set up a run: the period, the state to start in, the disturbance case.
    Configure { period_ns: u64, q0: [f64; 2], dq0: [f64; 2], case: u32 },
    /// Report the state without moving.
    Read,
    /// Apply τ for one period, then report the state.
    Torque([f64; 2]),
    /// Zero torque, brakes on.
    Stop,
}

/// Robot -> driver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub seq: u32,
    /// 0 ok, 1 stopped, 2 fault.
    pub status: u8,
    pub q: [f64; 2],
    pub dq: [f64; 2],
}

pub const REQUEST_BYTES: usize = 4 + 4 + 1 + 8 + 8 * 4 + 4 + 4;
pub const REPLY_BYTES: usize = 4 + 4 + 1 + 8 * 4 + 4;

/// CRC-32 (IEEE 802.3, reflected), bit by bit: small and exact.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

fn put_f64s(out: &mut Vec<u8>, values: &[f64]) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

fn f64_at(b: &[u8], at: usize) -> f64 {
    f64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

fn seal(mut out: Vec<u8>) -> Vec<u8> {
    let crc = crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

fn check(b: &[u8], len: usize) -> Result<(), String> {
    if b.len() != len {
        return Err(format!("datagram of {} bytes, expected {len}", b.len()));
    }
    if u32_at(b, 0) != MAGIC {
        return Err("bad magic".into());
    }
    let crc = u32_at(b, len - 4);
    if crc32(&b[..len - 4]) != crc {
        return Err("CRC mismatch".into());
    }
    Ok(())
}

impl Request {
    pub fn encode(&self, seq: u32) -> Vec<u8> {
        let mut out = Vec::with_capacity(REQUEST_BYTES);
        out.extend_from_slice(&MAGIC.to_le_bytes());
        out.extend_from_slice(&seq.to_le_bytes());
        let (kind, period, values, case): (u8, u64, [f64; 4], u32) = match *self {
            Request::Configure { period_ns, q0, dq0, case } => (0, period_ns, [q0[0], q0[1], dq0[0], dq0[1]], case),
            Request::Read => (1, 0, [0.0; 4], 0),
            Request::Torque(tau) => (2, 0, [tau[0], tau[1], 0.0, 0.0], 0),
            Request::Stop => (3, 0, [0.0; 4], 0),
        };
        out.push(kind);
        out.extend_from_slice(&period.to_le_bytes());
        put_f64s(&mut out, &values);
        out.extend_from_slice(&case.to_le_bytes());
        seal(out)
    }

    pub fn decode(b: &[u8]) -> Result<(u32, Request), String> {
        check(b, REQUEST_BYTES)?;
        let seq = u32_at(b, 4);
        let period_ns = u64::from_le_bytes(b[9..17].try_into().expect("8 bytes"));
        let v = [f64_at(b, 17), f64_at(b, 25), f64_at(b, 33), f64_at(b, 41)];
        let case = u32_at(b, 49);
        let request = match b[8] {
            0 => Request::Configure { period_ns, q0: [v[0], v[1]], dq0: [v[2], v[3]], case },
            1 => Request::Read,
            2 => Request::Torque([v[0], v[1]]),
            3 => Request::Stop,
            other => return Err(format!("unknown request kind {other}")),
        };
        Ok((seq, request))
    }
}

impl Reply {
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(REPLY_BYTES);
        out.extend_from_slice(&MAGIC.to_le_bytes());
        out.extend_from_slice(&self.seq.to_le_bytes());
        out.push(self.status);
        put_f64s(&mut out, &[self.q[0], self.q[1], self.dq[0], self.dq[1]]);
        seal(out)
    }

    pub fn decode(b: &[u8]) -> Result<Reply, String> {
        check(b, REPLY_BYTES)?;
        Ok(Reply {
            seq: u32_at(b, 4),
            status: b[8],
            q: [f64_at(b, 9), f64_at(b, 17)],
            dq: [f64_at(b, 25), f64_at(b, 33)],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn requests_and_replies_round_trip_and_a_flipped_bit_is_caught() {
        for r in [
            Request::Configure { period_ns: 1_000_000, q0: [0.1, -0.2], dq0: [0.0, 0.5], case: 3 },
            Request::Read,
            Request::Torque([1.5, -2.5]),
            Request::Stop,
        ] {
            let bytes = r.encode(7);
            assert_eq!(bytes.len(), REQUEST_BYTES);
            assert_eq!(Request::decode(&bytes).unwrap(), (7, r));
            let mut bad = bytes.clone();
            bad[20] ^= 1;
            assert_eq!(Request::decode(&bad).unwrap_err(), "CRC mismatch");
        }
        let reply = Reply { seq: 9, status: 0, q: [1.0, 2.0], dq: [3.0, 4.0] };
        assert_eq!(Reply::decode(&reply.encode()).unwrap(), reply);
        assert!(Reply::decode(&reply.encode()[..10]).unwrap_err().contains("10 bytes"));
    }
}
