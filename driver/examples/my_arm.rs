//! The driver of docs/driver.md, compiled by the workspace so that it stays true.

use clap::Parser;
use tightloop_driver::{Driver, DriverArgs, DriverError, JointState, Session};

struct MyArm {/* the device handle */}

impl Driver for MyArm {
    fn configure(&mut self, s: &Session) -> Result<(), DriverError> {
        if s.period_ns < 1_000_000 {
            return Err(DriverError::Refused(format!("{:.0} Hz is faster than this arm", s.period_hz())));
        }
        Ok(())
    }
    fn read(&mut self) -> Result<JointState, DriverError> {
        Ok(JointState { q: [0.0; 2], dq: [0.0; 2] }) // q, q̇ from the encoders
    }
    fn write(&mut self, tau: [f64; 2]) -> Result<(), DriverError> {
        let _ = tau; // to the drives
        Ok(())
    }
    fn safe_stop(&mut self) { /* zero torque, brakes on */
    }
}

fn main() -> std::process::ExitCode {
    tightloop_driver::run("my-arm", &mut MyArm {}, &DriverArgs::parse()).into()
}
