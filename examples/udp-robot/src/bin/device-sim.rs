//! The robot at the far end of the UDP link: the true five-bar robot (the simulator), one
//! period per torque datagram. It prints the address it listens on, then serves until killed.

use std::net::UdpSocket;
use std::process::ExitCode;

use clap::Parser;
use plant::{Simulator, TrueRobot};
use tightloop::{Scenario, Vec2};
use udp_robot::{Reply, Request, REQUEST_BYTES};

#[derive(Parser)]
#[command(name = "device-sim", about = "The five-bar robot behind a UDP link, for udp-driver")]
struct Args {
    /// Address to listen on (port 0: any free port, printed on stdout).
    #[arg(long, default_value = "127.0.0.1:9870")]
    listen: String,
}

fn main() -> ExitCode {
    let args = Args::parse();
    match serve(&args.listen) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("device-sim: {e}");
            ExitCode::FAILURE
        }
    }
}

fn serve(listen: &str) -> Result<(), Box<dyn std::error::Error>> {
    let socket = UdpSocket::bind(listen)?;
    println!("{}", socket.local_addr()?);
    let scenario = Scenario::shipped("default")?;
    let robot = tightloop::Robot::default();
    let mut sim: Option<Simulator> = None;
    let mut stopped = false;
    let mut buf = [0u8; 2 * REQUEST_BYTES];
    loop {
        let (n, from) = socket.recv_from(&mut buf)?;
        // A damaged datagram is dropped, as a robot's interface would.
        let Ok((seq, request)) = Request::decode(&buf[..n]) else { continue };
        let status = match request {
            Request::Configure { period_ns, q0, dq0, case } => {
                let uncertainty = u8::try_from(case)
                    .ok()
                    .and_then(|c| scenario.uncertainty_for(c))
                    .unwrap_or_else(|| scenario.uncertainty());
                let true_robot = TrueRobot { robot: robot.clone(), uncertainty };
                let period = period_ns as f64 / 1e9;
                sim = Some(Simulator::new(true_robot, Vec2::from(q0), Vec2::from(dq0), period, scenario.substeps));
                stopped = false;
                0
            }
            Request::Read => 0,
            Request::Torque(tau) => match sim.as_mut() {
                Some(s) if !stopped => s.advance(Vec2::from(tau)).map_or(2, |()| 0),
                _ => 1,
            },
            Request::Stop => {
                stopped = true;
                1
            }
        };
        let (q, dq) = sim.as_ref().map_or(([f64::NAN; 2], [f64::NAN; 2]), |s| {
            let (q, dq) = s.state();
            (q.into(), dq.into())
        });
        socket.send_to(&Reply { seq, status, q, dq }.encode(), from)?;
    }
}
