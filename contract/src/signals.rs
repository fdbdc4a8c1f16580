//! SIGINT and SIGTERM as a request to stop, from a process's first instruction to its last:
//! [`block`] them before anything is created, [`catch`] them once the process knows it will
//! stop safely on a request (pending ones are delivered then), and look at [`requested`] in
//! every phase. A process that does not catch them gets the default (it dies) on [`unblock`].

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_termination(_: libc::c_int) {
    // An atomic store is async-signal-safe.
    REQUESTED.store(true, Ordering::SeqCst);
}

fn mask(how: libc::c_int) {
    // SAFETY: a signal set we own, filled by sigemptyset/sigaddset, and the process's mask.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        libc::pthread_sigmask(how, &set, std::ptr::null_mut());
    }
}

/// Holds SIGINT and SIGTERM pending (call it first in `main`, before any thread exists: the
/// threads made later inherit the mask).
pub fn block() {
    mask(libc::SIG_BLOCK);
}

/// Lets SIGINT and SIGTERM through again, with whatever handling they have.
pub fn unblock() {
    mask(libc::SIG_UNBLOCK);
}

/// From now on SIGINT and SIGTERM set [`requested`] (one that was pending while blocked
/// included), and interrupt a sleep rather than the process.
pub fn catch() {
    for signal in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: the handler only stores to an atomic; sigaction with a zeroed mask.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_termination as *const () as libc::sighandler_t;
            libc::sigemptyset(&mut action.sa_mask);
            // A driver's blocking read() goes on; the waits that must end on a request
            // (nanosleep, ppoll, clock_nanosleep) return early whatever this says.
            action.sa_flags = libc::SA_RESTART;
            libc::sigaction(signal, &action, std::ptr::null_mut());
        }
    }
    unblock();
}

/// Whether SIGINT or SIGTERM came (or [`request`] was called).
pub fn requested() -> bool {
    REQUESTED.load(Ordering::Relaxed)
}

/// Asks for a stop as the signals do (tests, a caller of the library).
pub fn request() {
    REQUESTED.store(true, Ordering::SeqCst);
}

/// Forgets a request: one run's stop does not stop the next run in the same process.
pub fn clear() {
    REQUESTED.store(false, Ordering::SeqCst);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_signal_that_came_while_blocked_is_a_request_once_caught() {
        clear();
        block();
        // SAFETY: signalling this very thread; the signal is blocked, so it stays pending.
        unsafe { libc::pthread_kill(libc::pthread_self(), libc::SIGTERM) };
        assert!(!requested(), "blocked: nothing yet");
        catch();
        assert!(requested(), "delivered on unblock, to the handler, not the default");
        clear();
        assert!(!requested());
    }
}
