//! The `tightloop` binary: [`supervisor::main`] over the process's command line.

use tightloop::contract::signals;

/// SIGINT and SIGTERM are held from before `main`: the loader runs this as soon as the
/// libraries are in place, which shortens the moment in which a signal still kills the
/// process outright (it has created nothing then) to the dynamic loader's own.
#[used]
#[link_section = ".init_array"]
static HOLD_SIGNALS_BEFORE_MAIN: extern "C" fn() = hold_signals_before_main;

extern "C" fn hold_signals_before_main() {
    signals::block();
}

fn main() -> std::process::ExitCode {
    supervisor::main(std::env::args_os()).into()
}
