//! `tightloop-controller`: the controller process (`controller::process`), with the counting
//! allocator that checks its steady loop allocates nothing.

use tightloop::realtime::CountingAllocator;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn main() -> std::process::ExitCode {
    controller::process::main(std::env::args_os()).into()
}
