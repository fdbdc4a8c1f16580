//! The C ABI of tightloop: a plant written in C or C++ supplies its device as callbacks (read
//! the joints, write the torques, stop safely) and calls [`tl_run_plant`], which runs the
//! same plant runtime as every Rust driver: the session, pacing by absolute deadlines, hold
//! and trip, skipped cycles, commands, a hot standby's takeover, FINAL, RELEASE and a safe
//! stop on every way out. The C side has no clock, sleep or protocol code of its own. A
//! control law in C likewise supplies its torque as a callback to `tl_run_controller`
//! ([`law`]), on the runtime the paper's laws run on.
//!
//! `include/tightloop.h` is generated from this file by cbindgen (a test fails when it is
//! stale). `examples/c-plant/plant.c` is a whole plant over it, `examples/c-law/law.c` a law.

#![allow(non_camel_case_types)]
// Every pointer argument is checked for null; the C caller owns the memory behind it.
#![allow(clippy::missing_safety_doc, clippy::not_unsafe_ptr_arg_deref)]

use std::cell::RefCell;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::panic::{catch_unwind, AssertUnwindSafe};

use clap::Parser;
use tightloop_contract::session::Session;
use tightloop_driver::{Driver, DriverArgs, DriverError, JointState};

pub mod law;

/// The version of the contract this library speaks (`tl_session.contract_version`).
pub const TL_CONTRACT_VERSION: u32 = 3;
/// Case switches a session carries at most.
pub const TL_MAX_SCHEDULE: usize = 16;
/// The longest reason a `configure` callback may give for refusing, with its NUL.
pub const TL_REASON_LEN: usize = 200;

/// A plant's device, as callbacks. `user` is passed back to each. `read`, `write` and
/// `safe_stop` are required; the others may be NULL.
///
/// Callbacks return 0 for success and anything else for failure; before failing, a
/// callback may call `tl_driver_error` with a text, which then names the fault in the run's
/// report. The runtime calls, in order: `configure` (once, with the session), `position`
/// (where the robot is; NULL: `read`), `activate`, then each cycle `read` and `write`, then
/// `deactivate` at the end; `safe_stop` exactly once on every way out.
#[repr(C)]
pub struct tl_driver {
    pub user: *mut c_void,
    /// Takes the session, or refuses it: nonzero, with a NUL-terminated reason written into
    /// `reason` (room for `TL_REASON_LEN` bytes). NULL: every session is taken.
    pub configure: Option<extern "C" fn(user: *mut c_void, session: *const Session, reason: *mut c_char) -> c_int>,
    /// Where the robot is before it is driven. NULL: `read`.
    pub position: Option<extern "C" fn(user: *mut c_void, out: *mut JointState) -> c_int>,
    /// Powers the drives. NULL: nothing to do.
    pub activate: Option<extern "C" fn(user: *mut c_void) -> c_int>,
    /// The joint state now.
    pub read: Option<extern "C" fn(user: *mut c_void, out: *mut JointState) -> c_int>,
    /// Applies the two torques `tau` (N m) for the coming period.
    pub write: Option<extern "C" fn(user: *mut c_void, tau: *const f64) -> c_int>,
    /// The end of a run that went well, before `safe_stop`. NULL: nothing to do.
    pub deactivate: Option<extern "C" fn(user: *mut c_void) -> c_int>,
    /// Zero torque, or a brake. Must not fail.
    pub safe_stop: Option<extern "C" fn(user: *mut c_void)>,
}

thread_local! {
    static DRIVER_ERROR: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// Names why the callback about to return failure failed (a NUL-terminated text; NULL is
/// ignored). Call it from inside a callback.
#[no_mangle]
pub extern "C" fn tl_driver_error(text: *const c_char) {
    if !text.is_null() {
        // SAFETY: checked for NULL; the caller passes a NUL-terminated string.
        let text = unsafe { CStr::from_ptr(text) }.to_string_lossy().into_owned();
        DRIVER_ERROR.with(|e| *e.borrow_mut() = Some(text));
    }
}

/// CLOCK_MONOTONIC now, ns: the clock of every stamp in the contract.
#[no_mangle]
pub extern "C" fn tl_monotonic_ns() -> u64 {
    tightloop_contract::monotonic_ns()
}

/// The C callbacks as a [`Driver`].
struct Callbacks {
    user: *mut c_void,
    configure: Option<extern "C" fn(*mut c_void, *const Session, *mut c_char) -> c_int>,
    position: Option<extern "C" fn(*mut c_void, *mut JointState) -> c_int>,
    activate: Option<extern "C" fn(*mut c_void) -> c_int>,
    read: extern "C" fn(*mut c_void, *mut JointState) -> c_int,
    write: extern "C" fn(*mut c_void, *const f64) -> c_int,
    deactivate: Option<extern "C" fn(*mut c_void) -> c_int>,
    safe_stop: extern "C" fn(*mut c_void),
}

/// The text a failing callback left, or what failed and its code.
fn failure(what: &str, code: c_int) -> String {
    DRIVER_ERROR.with(|e| e.borrow_mut().take()).unwrap_or_else(|| format!("{what} returned {code}"))
}

/// Forgets a text left by a callback that then succeeded, before the next call.
fn fresh() {
    DRIVER_ERROR.with(|e| e.borrow_mut().take());
}

fn checked(what: &str, code: c_int) -> Result<(), DriverError> {
    match code {
        0 => Ok(()),
        code => Err(DriverError::Fault(failure(what, code))),
    }
}

impl Driver for Callbacks {
    fn configure(&mut self, session: &Session) -> Result<(), DriverError> {
        let Some(configure) = self.configure else { return Ok(()) };
        let mut reason = [0 as c_char; TL_REASON_LEN];
        fresh();
        match configure(self.user, session, reason.as_mut_ptr()) {
            0 => Ok(()),
            code => {
                reason[TL_REASON_LEN - 1] = 0;
                // SAFETY: NUL-terminated above, within the buffer.
                let text = unsafe { CStr::from_ptr(reason.as_ptr()) }.to_string_lossy().into_owned();
                Err(DriverError::Refused(if text.is_empty() { failure("configure", code) } else { text }))
            }
        }
    }

    fn position(&mut self) -> Result<JointState, DriverError> {
        let Some(position) = self.position else { return self.read() };
        let mut state = JointState::default();
        fresh();
        checked("position", position(self.user, &mut state))?;
        Ok(state)
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        fresh();
        self.activate.map_or(Ok(()), |activate| checked("activate", activate(self.user)))
    }

    fn read(&mut self) -> Result<JointState, DriverError> {
        let mut state = JointState::default();
        fresh();
        checked("read", (self.read)(self.user, &mut state))?;
        Ok(state)
    }

    fn write(&mut self, tau: [f64; 2]) -> Result<(), DriverError> {
        fresh();
        checked("write", (self.write)(self.user, tau.as_ptr()))
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        fresh();
        self.deactivate.map_or(Ok(()), |deactivate| checked("deactivate", deactivate(self.user)))
    }

    fn safe_stop(&mut self) {
        (self.safe_stop)(self.user)
    }
}

/// Runs a plant over `driver`'s callbacks, with the command line of every tightloop plant
/// (`argv[0]` is the program; `--prefix`, `--core`, `--fifo-priority`, `--cpu-dma-latency`,
/// `--pacing`, `--start-timeout`, `--die-with-parent`; `--help` lists them). It sets the
/// process up (pinning, SCHED_FIFO, mlockall, PM QoS, SIGTERM and SIGINT), speaks the whole
/// contract, prints the outcome line, and returns the process's exit status: 0 for a run that
/// ended normally or by command, 3 for a trip or a fault, 1 for an error (a refused session,
/// no supervisor, a required callback missing), 2 for bad arguments (0 after `--help`).
#[no_mangle]
pub extern "C" fn tl_run_plant(driver: *const tl_driver, argc: c_int, argv: *const *const c_char) -> c_int {
    // SAFETY: NULL or a tl_driver the caller filled.
    let Some(driver) = (unsafe { driver.as_ref() }) else {
        eprintln!("tl_run_plant: the driver is NULL");
        return 1;
    };
    let (Some(read), Some(write), Some(safe_stop)) = (driver.read, driver.write, driver.safe_stop) else {
        eprintln!("tl_run_plant: read, write and safe_stop are required callbacks");
        return 1;
    };
    let args = match DriverArgs::try_parse_from(c_args(argc, argv)) {
        Ok(args) => args,
        Err(e) => {
            let _ = e.print();
            return e.exit_code();
        }
    };
    let mut callbacks = Callbacks {
        user: driver.user,
        configure: driver.configure,
        position: driver.position,
        activate: driver.activate,
        read,
        write,
        deactivate: driver.deactivate,
        safe_stop,
    };
    // A panic must not unwind into C; the runtime has stopped the device safely by then.
    match catch_unwind(AssertUnwindSafe(|| tightloop_driver::run("c-plant", &mut callbacks, &args))) {
        Ok(exit) => c_int::from(exit.code()),
        Err(_) => {
            eprintln!("tl_run_plant: the runtime panicked; the device was stopped safely");
            1
        }
    }
}

/// A C `main`'s arguments as strings.
fn c_args(argc: c_int, argv: *const *const c_char) -> Vec<String> {
    let mut args = Vec::new();
    let argc = if argv.is_null() { 0 } else { usize::try_from(argc).unwrap_or(0) };
    for i in 0..argc {
        // SAFETY: argv holds argc pointers, as main's does; each NULL or NUL-terminated.
        let arg = unsafe { *argv.add(i) };
        if !arg.is_null() {
            // SAFETY: checked for NULL.
            args.push(unsafe { CStr::from_ptr(arg) }.to_string_lossy().into_owned());
        }
    }
    args
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_c_constants_are_the_contracts() {
        assert_eq!(TL_CONTRACT_VERSION, tightloop_contract::session::CONTRACT_VERSION);
        assert_eq!(TL_MAX_SCHEDULE, tightloop_contract::session::MAX_SCHEDULE);
        assert_eq!(std::mem::size_of::<JointState>(), 32);
    }

    #[test]
    fn the_committed_header_is_the_generated_one() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).expect("cbindgen.toml");
        let mut generated = Vec::new();
        cbindgen::Builder::new()
            .with_crate(dir)
            .with_config(config)
            .generate()
            .expect("cbindgen generates the header")
            .write(&mut generated);
        let generated = c_words(&String::from_utf8(generated).expect("the header is UTF-8"));
        let path = dir.join("../include/tightloop.h");
        if std::env::var_os("TIGHTLOOP_WRITE_HEADER").is_some() {
            std::fs::write(&path, &generated).unwrap();
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == generated,
            "include/tightloop.h is stale: regenerate it with `TIGHTLOOP_WRITE_HEADER=1 cargo test -p tightloop-capi`"
        );
        assert!(!generated.contains("[`"), "a rustdoc link reached the C header");
    }

    /// The doc comments cbindgen copies are rustdoc's: its links name Rust items. In C they
    /// become plain code words, with the C names where the header defines them.
    fn c_words(header: &str) -> String {
        let mut out = header.replace("[`crate::sender::STANDBY`]", "`sender` 2 (the standby)");
        for (rust, c) in [("CONTRACT_VERSION", "TL_CONTRACT_VERSION"), ("MAX_SCHEDULE", "TL_MAX_SCHEDULE")] {
            out = out.replace(&format!("[`{rust}`]"), &format!("`{c}`"));
        }
        while let Some(start) = out.find("[`") {
            let Some(len) = out[start..].find("`]") else { break };
            let word = out[start + 2..start + len].to_owned();
            out.replace_range(start..start + len + 2, &format!("`{word}`"));
        }
        out
    }

    extern "C" fn read_nothing(_: *mut c_void, _: *mut JointState) -> c_int {
        0
    }

    #[test]
    fn a_driver_without_its_required_callbacks_is_an_error_not_a_crash() {
        assert_eq!(tl_run_plant(std::ptr::null(), 0, std::ptr::null()), 1);
        let partial = tl_driver {
            user: std::ptr::null_mut(),
            configure: None,
            position: None,
            activate: None,
            read: Some(read_nothing),
            write: None,
            deactivate: None,
            safe_stop: None,
        };
        assert_eq!(tl_run_plant(&partial, 0, std::ptr::null()), 1);
    }

    #[test]
    fn a_failing_callback_is_named_with_its_own_words() {
        extern "C" fn broken(_: *mut c_void, _: *mut JointState) -> c_int {
            tl_driver_error(c"encoder bus down".as_ptr());
            -1
        }
        extern "C" fn write(_: *mut c_void, _: *const f64) -> c_int {
            0
        }
        extern "C" fn stop(_: *mut c_void) {}
        let mut callbacks = Callbacks {
            user: std::ptr::null_mut(),
            configure: None,
            position: None,
            activate: None,
            read: broken,
            write,
            deactivate: None,
            safe_stop: stop,
        };
        assert_eq!(callbacks.read(), Err(DriverError::Fault("encoder bus down".into())));
        callbacks.read = read_nothing;
        assert_eq!(callbacks.position(), Ok(JointState::default()), "no position callback: a read");
    }
}
