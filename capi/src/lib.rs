//! The C ABI of the tightloop contract: what a plant written in C or C++ needs to take part
//! in a supervised run (open the ports by prefix, the session, START, publish a state, take
//! the torque for k, commands, RELEASE). The payloads are the contract's own `#[repr(C)]`
//! types; `include/tightloop.h` is generated from this file by cbindgen (a test fails when it
//! is stale). The protocol is in docs/contract.md; `examples/c-plant/plant.c` follows it.
//!
//! Every function returns 1 for "yes / got one", 0 for "no / timed out" and -1 for an error,
//! whose text `tl_last_error` gives.

#![allow(non_camel_case_types)]
// Every pointer argument is checked for null; the C caller owns the memory behind it.
#![allow(clippy::missing_safety_doc, clippy::not_unsafe_ptr_arg_deref)]

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use tightloop_contract::session::{Session, SessionReply};
use tightloop_contract::{self as contract, Command, Ipc, StateSample, TorqueSample};

/// The version of the contract this library speaks (`Session.contract_version`).
pub const TL_CONTRACT_VERSION: u32 = 3;
/// `StateSample.flags` bits.
pub const TL_STATE_MISSED: u32 = 1;
pub const TL_STATE_TRIPPED: u32 = 2;
pub const TL_STATE_FINAL: u32 = 4;
pub const TL_STATE_REJECTED: u32 = 8;
pub const TL_STATE_FAULT: u32 = 16;
/// `TorqueSample.flags` bits.
pub const TL_TORQUE_CLAMPED: u32 = 1;
pub const TL_TORQUE_FAULT: u32 = 2;
/// `Command.kind` values.
pub const TL_COMMAND_STOP: u32 = 1;
pub const TL_COMMAND_SET_CASE: u32 = 2;
pub const TL_COMMAND_START: u32 = 3;
pub const TL_COMMAND_RELEASE: u32 = 4;
/// Case switches a session carries at most.
pub const TL_MAX_SCHEDULE: usize = 16;

/// A plant's ports under one prefix. Opaque to C.
pub struct tl_plant {
    _node: Node<Ipc>,
    states: Publisher<Ipc, StateSample, ()>,
    torques: Subscriber<Ipc, TorqueSample, ()>,
    sessions: Subscriber<Ipc, Session, ()>,
    replies: Publisher<Ipc, SessionReply, ()>,
    commands: Subscriber<Ipc, Command, ()>,
    command_service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, Command, ()>,
    state_ready: contract::Wake,
    torque_ready: Listener<Ipc>,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn fail<T>(message: impl std::fmt::Display, value: T) -> T {
    let text = CString::new(message.to_string().replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = text);
    value
}

/// The text of the last error on this thread ("" if none). Valid until the next call.
#[no_mangle]
pub extern "C" fn tl_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// CLOCK_MONOTONIC now, ns (the clock of every stamp in the contract).
#[no_mangle]
pub extern "C" fn tl_monotonic_ns() -> u64 {
    contract::monotonic_ns()
}

/// Sleeps until CLOCK_MONOTONIC reaches `deadline_ns` (an absolute deadline).
#[no_mangle]
pub extern "C" fn tl_sleep_until(deadline_ns: u64) {
    loop {
        let now = contract::monotonic_ns();
        if now >= deadline_ns {
            return;
        }
        std::thread::sleep(Duration::from_nanos(deadline_ns - now));
    }
}

fn open(prefix: &str) -> Result<tl_plant, String> {
    let e = |e: Box<dyn std::error::Error>| e.to_string();
    let d = |e: &dyn std::fmt::Debug| format!("{e:?}");
    let node = contract::node("plant").map_err(e)?;
    let command_service = contract::pubsub::<Command>(&node, prefix, contract::topic::COMMAND).map_err(e)?;
    let plant = tl_plant {
        states: contract::pubsub::<StateSample>(&node, prefix, contract::topic::STATE)
            .map_err(e)?
            .publisher_builder()
            .create()
            .map_err(|x| d(&x))?,
        torques: contract::pubsub::<TorqueSample>(&node, prefix, contract::topic::TORQUE)
            .map_err(e)?
            .subscriber_builder()
            .buffer_size(16)
            .create()
            .map_err(|x| d(&x))?,
        sessions: contract::pubsub::<Session>(&node, prefix, contract::topic::SESSION)
            .map_err(e)?
            .subscriber_builder()
            .buffer_size(4)
            .create()
            .map_err(|x| d(&x))?,
        replies: contract::pubsub::<SessionReply>(&node, prefix, contract::topic::SESSION_REPLY)
            .map_err(e)?
            .publisher_builder()
            .create()
            .map_err(|x| d(&x))?,
        // Notifies only where a controller blocks on it (a spinning one has no listener).
        state_ready: contract::Wake::new(&node, prefix, contract::topic::STATE_READY, false).map_err(e)?,
        torque_ready: contract::event(&node, prefix, contract::topic::TORQUE_READY)
            .map_err(e)?
            .listener_builder()
            .create()
            .map_err(|x| d(&x))?,
        // Subscribed last: the supervisor counts command subscribers to know the plant is up.
        commands: command_service.subscriber_builder().buffer_size(64).create().map_err(|x| d(&x))?,
        command_service,
        _node: node,
    };
    Ok(plant)
}

/// Opens every port of the contract under `prefix` (also cleaning what killed processes left
/// behind). NULL on error.
#[no_mangle]
pub extern "C" fn tl_plant_open(prefix: *const c_char) -> *mut tl_plant {
    if prefix.is_null() {
        return fail("tl_plant_open: prefix is NULL", std::ptr::null_mut());
    }
    // SAFETY: checked for NULL; the caller passes a NUL-terminated string.
    let Ok(prefix) = unsafe { CStr::from_ptr(prefix) }.to_str() else {
        return fail("tl_plant_open: prefix is not UTF-8", std::ptr::null_mut());
    };
    contract::quiet_logs();
    contract::clean_stale_resources();
    match open(prefix) {
        Ok(p) => Box::into_raw(Box::new(p)),
        Err(e) => fail(format!("tl_plant_open({prefix}): {e}"), std::ptr::null_mut()),
    }
}

/// Closes the ports. NULL is ignored.
#[no_mangle]
pub extern "C" fn tl_plant_close(plant: *mut tl_plant) {
    if !plant.is_null() {
        // SAFETY: a pointer from tl_plant_open, closed once.
        drop(unsafe { Box::from_raw(plant) });
    }
}

fn plant<'a>(p: *mut tl_plant) -> Option<&'a mut tl_plant> {
    // SAFETY: NULL or a pointer from tl_plant_open that is still open.
    unsafe { p.as_mut() }
}

/// Waits up to `timeout_ns` for the supervisor's session.
#[no_mangle]
pub extern "C" fn tl_wait_session(p: *mut tl_plant, out: *mut Session, timeout_ns: u64) -> i32 {
    let (Some(p), false) = (plant(p), out.is_null()) else { return fail("tl_wait_session: NULL argument", -1) };
    let until = contract::monotonic_ns().saturating_add(timeout_ns);
    loop {
        match p.sessions.receive() {
            Ok(Some(s)) => {
                // SAFETY: `out` checked for NULL; a Session is plain data.
                unsafe { out.write(*s) };
                return 1;
            }
            Ok(None) => {}
            Err(e) => return fail(format!("session: {e:?}"), -1),
        }
        if contract::monotonic_ns() >= until {
            return 0;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Answers the session: `accepted` 1 with where the robot is (`q`, `dq`, two doubles each),
/// or 0 with a `reason`.
#[no_mangle]
pub extern "C" fn tl_reply_session(
    p: *mut tl_plant,
    session_id: u64,
    accepted: i32,
    q: *const f64,
    dq: *const f64,
    reason: *const c_char,
) -> i32 {
    let Some(p) = plant(p) else { return fail("tl_reply_session: NULL plant", -1) };
    let pair = |v: *const f64| {
        // SAFETY: NULL or two doubles, as the header says.
        if v.is_null() {
            [f64::NAN; 2]
        } else {
            unsafe { [*v, *v.add(1)] }
        }
    };
    let reply = if accepted == 1 {
        SessionReply::accept(session_id, pair(q), pair(dq))
    } else {
        // SAFETY: NULL or a NUL-terminated string.
        let text = (!reason.is_null()).then(|| unsafe { CStr::from_ptr(reason) }.to_string_lossy().into_owned());
        SessionReply::refuse(session_id, text.as_deref().unwrap_or("refused"))
    };
    p.replies.send_copy(reply).map_or_else(|e| fail(format!("session-reply: {e:?}"), -1), |_| 1)
}

/// Takes the next command, if one is there.
#[no_mangle]
pub extern "C" fn tl_poll_command(p: *mut tl_plant, out: *mut Command) -> i32 {
    let (Some(p), false) = (plant(p), out.is_null()) else { return fail("tl_poll_command: NULL argument", -1) };
    match p.commands.receive() {
        Ok(Some(c)) => {
            // SAFETY: `out` checked for NULL.
            unsafe { out.write(*c) };
            1
        }
        Ok(None) => 0,
        Err(e) => fail(format!("command: {e:?}"), -1),
    }
}

/// Whether the supervisor's command publisher is there (0: it is gone; stop safely).
#[no_mangle]
pub extern "C" fn tl_supervisor_present(p: *mut tl_plant) -> i32 {
    let Some(p) = plant(p) else { return fail("tl_supervisor_present: NULL plant", -1) };
    i32::from(p.command_service.dynamic_config().number_of_publishers() > 0)
}

/// Publishes a state sample and notifies `state-ready`.
#[no_mangle]
pub extern "C" fn tl_publish_state(p: *mut tl_plant, state: *const StateSample) -> i32 {
    let Some(p) = plant(p) else { return fail("tl_publish_state: NULL plant", -1) };
    // SAFETY: NULL or a StateSample the caller filled.
    let Some(s) = (unsafe { state.as_ref() }) else { return fail("tl_publish_state: NULL state", -1) };
    if let Err(e) = p.states.send_copy(*s) {
        return fail(format!("state: {e:?}"), -1);
    }
    p.state_ready.notify().map_or_else(|e| fail(format!("state-ready: {e}"), -1), |_| 1)
}

/// Drains the torque subscriber and returns the primary controller's sample that answers
/// `k`, if it came, with the time it was taken in `taken_ns` (may be NULL). Older answers are
/// dropped, and so are a standby's: this API does not take a standby over, so a plant built
/// on it refuses a session whose `takeover_after_misses` is not 0.
#[no_mangle]
pub extern "C" fn tl_take_torque(p: *mut tl_plant, k: u64, out: *mut TorqueSample, taken_ns: *mut u64) -> i32 {
    let (Some(p), false) = (plant(p), out.is_null()) else { return fail("tl_take_torque: NULL argument", -1) };
    let mut found = 0;
    loop {
        match p.torques.receive() {
            Ok(Some(t)) if t.k == k && t.sender == contract::sender::PRIMARY => {
                // SAFETY: `out` checked for NULL; `taken_ns` NULL or writable.
                unsafe {
                    out.write(*t);
                    if !taken_ns.is_null() {
                        taken_ns.write(contract::monotonic_ns());
                    }
                }
                found = 1;
            }
            Ok(Some(_)) => {}
            Ok(None) => return found,
            Err(e) => return fail(format!("torque: {e:?}"), -1),
        }
    }
}

/// Blocks until the controller notifies `torque-ready` or CLOCK_MONOTONIC reaches `until_ns`
/// (a high-resolution timeout).
#[no_mangle]
pub extern "C" fn tl_wait_torque_event(p: *mut tl_plant, until_ns: u64) -> i32 {
    let Some(p) = plant(p) else { return fail("tl_wait_torque_event: NULL plant", -1) };
    match contract::wait_event_until(&p.torque_ready, until_ns) {
        Ok(came) => i32::from(came),
        Err(e) => fail(format!("torque-ready: {e}"), -1),
    }
}

/// After the FINAL sample: waits up to `timeout_ns` for RELEASE before the caller closes.
#[no_mangle]
pub extern "C" fn tl_await_release(p: *mut tl_plant, timeout_ns: u64) -> i32 {
    let Some(p) = plant(p) else { return fail("tl_await_release: NULL plant", -1) };
    i32::from(contract::await_release(&p.commands, Duration::from_nanos(timeout_ns)))
}

#[cfg(test)]
mod tests {
    use tightloop_contract::{command_kind, state_flags, torque_flags};

    use super::*;

    #[test]
    fn the_c_constants_are_the_contracts() {
        assert_eq!(TL_CONTRACT_VERSION, tightloop_contract::session::CONTRACT_VERSION);
        assert_eq!(TL_MAX_SCHEDULE, tightloop_contract::session::MAX_SCHEDULE);
        assert_eq!(
            [TL_STATE_MISSED, TL_STATE_TRIPPED, TL_STATE_FINAL, TL_STATE_REJECTED, TL_STATE_FAULT],
            [state_flags::MISSED, state_flags::TRIPPED, state_flags::FINAL, state_flags::REJECTED, state_flags::FAULT]
        );
        assert_eq!([TL_TORQUE_CLAMPED, TL_TORQUE_FAULT], [torque_flags::CLAMPED, torque_flags::FAULT]);
        assert_eq!(
            [TL_COMMAND_STOP, TL_COMMAND_SET_CASE, TL_COMMAND_START, TL_COMMAND_RELEASE],
            [command_kind::STOP, command_kind::SET_CASE, command_kind::START, command_kind::RELEASE]
        );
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
        let path = dir.join("../include/tightloop.h");
        if std::env::var_os("TIGHTLOOP_WRITE_HEADER").is_some() {
            std::fs::write(&path, &generated).unwrap();
        }
        let committed = std::fs::read(&path).unwrap_or_default();
        assert!(
            committed == generated,
            "include/tightloop.h is stale: regenerate it with `TIGHTLOOP_WRITE_HEADER=1 cargo test -p tightloop-capi`"
        );
    }

    #[test]
    fn bad_arguments_give_an_error_not_a_crash() {
        assert!(tl_plant_open(std::ptr::null()).is_null());
        // SAFETY: tl_last_error returns a valid C string.
        let text = unsafe { CStr::from_ptr(tl_last_error()) }.to_string_lossy().into_owned();
        assert!(text.contains("NULL"), "{text}");
        assert_eq!(tl_publish_state(std::ptr::null_mut(), std::ptr::null()), -1);
        assert_eq!(tl_take_torque(std::ptr::null_mut(), 0, std::ptr::null_mut(), std::ptr::null_mut()), -1);
    }
}
