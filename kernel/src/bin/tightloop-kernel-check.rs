//! `tightloop-kernel-check`: can this user open the kernel's record of the loop's cores?
//! Opens a record of this process on CPU 0 for a moment and prints the status as JSON (the
//! same `kernel_evidence` object a run's report carries). Exit 0 if available, 1 if not.

fn main() -> std::process::ExitCode {
    let me = tightloop_kernel::LoopTask { role: tightloop_kernel::Role::Controller, pid: std::process::id() };
    let status = match tightloop_kernel::Tracer::start(&[me], &[0]) {
        Ok(t) => {
            let status = t.status().clone();
            t.finish();
            status
        }
        Err(reason) => tightloop_kernel::Status::Unavailable { reason },
    };
    let available = matches!(status, tightloop_kernel::Status::Available { .. });
    match serde_json::to_string(&status) {
        Ok(line) => println!("{line}"),
        Err(e) => eprintln!("error: {e}"),
    }
    if available {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::from(1)
    }
}
