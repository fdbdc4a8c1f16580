//! `tightloop-kernel-check`: can this user open the kernel's record of the loop's cores?
//! Prints the status as JSON (the `kernel_evidence` object a run's report carries). Exit 0 if
//! available, 1 if not.

fn main() -> std::process::ExitCode {
    let status = tightloop_kernel::probe();
    match serde_json::to_string(&status) {
        Ok(line) => println!("{line}"),
        Err(e) => eprintln!("error: {e}"),
    }
    if matches!(status, tightloop_kernel::Status::Available { .. }) {
        std::process::ExitCode::SUCCESS
    } else {
        std::process::ExitCode::from(1)
    }
}
