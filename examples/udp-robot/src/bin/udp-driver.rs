//! A tightloop plant for a robot reached over UDP: each cycle one torque datagram out and one
//! state datagram back, with sequence numbers, a CRC, and a deadline on every answer. Depends
//! on `tightloop-driver` only.

use std::net::UdpSocket;
use std::os::fd::AsRawFd;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use tightloop_driver::{Driver, DriverArgs, DriverError, JointState, Session};
use udp_robot::{Reply, Request, REPLY_BYTES};

#[derive(Parser)]
#[command(name = "udp-driver", about = "tightloop plant for a robot reached over UDP")]
struct Args {
    #[command(flatten)]
    driver: DriverArgs,
    /// The robot's address.
    #[arg(long, default_value = "127.0.0.1:9870")]
    device: String,
    /// How long the robot may take to answer, µs.
    #[arg(long, default_value_t = 800)]
    answer_timeout_us: u64,
    /// Answers that may be lost in a row before the driver faults (the state is then the
    /// last one received, as a robot's own interface would hold it).
    #[arg(long, default_value_t = 20)]
    max_lost_in_a_row: u32,
}

struct UdpRobot {
    socket: UdpSocket,
    seq: u32,
    timeout: Duration,
    state: ([f64; 2], [f64; 2]),
    /// Datagrams dropped for a bad CRC, a stale sequence number or a wrong size.
    dropped: u64,
    lost_in_a_row: u32,
    max_lost_in_a_row: u32,
}

impl UdpRobot {
    fn connect(device: &str, timeout: Duration, max_lost_in_a_row: u32) -> Result<Self, DriverError> {
        let any = if device.starts_with('[') { "[::]:0" } else { "0.0.0.0:0" };
        let socket = UdpSocket::bind(any).map_err(|e| DriverError::Io(e.to_string()))?;
        socket.connect(device).map_err(|e| DriverError::Io(format!("{device}: {e}")))?;
        socket.set_nonblocking(true).map_err(|e| DriverError::Io(e.to_string()))?;
        Ok(Self {
            socket,
            seq: 0,
            timeout,
            state: ([f64::NAN; 2], [f64::NAN; 2]),
            dropped: 0,
            lost_in_a_row: 0,
            max_lost_in_a_row,
        })
    }

    /// One request, one reply with its sequence number, within the timeout.
    fn exchange(&mut self, request: Request, timeout: Duration) -> Result<Reply, DriverError> {
        self.seq = self.seq.wrapping_add(1);
        self.socket.send(&request.encode(self.seq)).map_err(|e| DriverError::Io(e.to_string()))?;
        let deadline = std::time::Instant::now() + timeout;
        let mut buf = [0u8; 2 * REPLY_BYTES];
        loop {
            match self.socket.recv(&mut buf) {
                Ok(n) => match Reply::decode(&buf[..n]) {
                    Ok(r) if r.seq == self.seq && r.status == 2 => {
                        return Err(DriverError::Fault("the robot reports a fault".into()))
                    }
                    Ok(r) if r.seq == self.seq => return Ok(r),
                    _ => self.dropped += 1,
                },
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    let left = deadline.saturating_duration_since(std::time::Instant::now());
                    if left.is_zero() {
                        return Err(DriverError::Timeout(format!("no answer to datagram {} in {timeout:?}", self.seq)));
                    }
                    wait_readable(&self.socket, left);
                }
                Err(e) => return Err(DriverError::Io(e.to_string())),
            }
        }
    }
}

/// ppoll on the socket: a high-resolution timeout (a socket timeout would round to jiffies).
fn wait_readable(socket: &UdpSocket, left: Duration) {
    let ts = libc::timespec { tv_sec: left.as_secs() as _, tv_nsec: left.subsec_nanos() as _ };
    let mut fd = libc::pollfd { fd: socket.as_raw_fd(), events: libc::POLLIN, revents: 0 };
    // SAFETY: one valid pollfd for a socket we own, a valid timeout.
    unsafe { libc::ppoll(&mut fd, 1, &ts, std::ptr::null()) };
}

impl Driver for UdpRobot {
    fn configure(&mut self, session: &Session) -> Result<(), DriverError> {
        if Duration::from_nanos(session.period_ns) <= self.timeout {
            return Err(DriverError::Refused(format!(
                "a period of {} µs leaves no room for the robot's answer timeout of {} µs",
                session.period_ns / 1000,
                self.timeout.as_micros()
            )));
        }
        let request = Request::Configure {
            period_ns: session.period_ns,
            q0: session.q0,
            dq0: session.dq0,
            case: session.initial_case,
        };
        // Setting up may take the robot longer than a cycle.
        let reply = self
            .exchange(request, Duration::from_secs(1))
            .map_err(|e| DriverError::Refused(format!("the robot: {e}")))?;
        self.state = (reply.q, reply.dq);
        Ok(())
    }

    fn read(&mut self) -> Result<JointState, DriverError> {
        // The state came back with the last torque (or the configuration).
        let (q, dq) = self.state;
        Ok(JointState { q, dq })
    }

    fn write(&mut self, tau: [f64; 2]) -> Result<(), DriverError> {
        match self.exchange(Request::Torque(tau), self.timeout) {
            Ok(reply) if reply.status != 0 => {
                Err(DriverError::Fault(format!("the robot reports status {}", reply.status)))
            }
            Ok(reply) => {
                self.state = (reply.q, reply.dq);
                self.lost_in_a_row = 0;
                Ok(())
            }
            // A lost answer keeps the last state; too many in a row is a fault.
            Err(DriverError::Timeout(_)) if self.lost_in_a_row < self.max_lost_in_a_row => {
                self.lost_in_a_row += 1;
                Ok(())
            }
            // The fault names the rule it broke, so that a report tells a dead robot from one
            // late answer.
            Err(DriverError::Timeout(e)) => Err(DriverError::Timeout(format!(
                "{e}, after {} lost in a row (--max-lost-in-a-row {})",
                self.lost_in_a_row, self.max_lost_in_a_row
            ))),
            Err(e) => Err(e),
        }
    }

    fn safe_stop(&mut self) {
        // Best effort: the robot also stops by itself when torques stop coming.
        let _ = self.exchange(Request::Stop, Duration::from_millis(50));
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    match UdpRobot::connect(&args.device, Duration::from_micros(args.answer_timeout_us), args.max_lost_in_a_row) {
        Ok(mut robot) => tightloop_driver::run("udp-driver", &mut robot, &args.driver).into(),
        Err(e) => {
            eprintln!("udp-driver: {e}");
            ExitCode::FAILURE
        }
    }
}
