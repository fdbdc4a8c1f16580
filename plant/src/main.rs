//! `tightloop-plant`: the simulated robot as a plant process (`plant::process`), with the
//! counting allocator that checks its steady loop allocates nothing.

use tightloop::realtime::CountingAllocator;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn main() -> std::process::ExitCode {
    plant::process::main(std::env::args_os(), Some(CountingAllocator::count)).into()
}
