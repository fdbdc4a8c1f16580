//! Process set-up for a real-time loop: CPU pinning, SCHED_FIFO, mlockall. What could not
//! be set is reported, never hidden. Also the counting allocator that the processes install
//! to prove their steady loops allocate nothing.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;

/// What a process obtained; printed as its first stdout line (JSON) for the supervisor.
#[derive(Debug, Clone, Serialize)]
pub struct RealtimeReport {
    pub role: String,
    pub pid: u32,
    /// The core the process is pinned to, if pinning worked.
    pub core: Option<usize>,
    /// "ok", "not requested" or the error.
    pub pinning: String,
    pub sched_fifo: String,
    pub mlockall: String,
}

/// Pins to `core` (if given), asks for SCHED_FIFO at `priority` (if requested) and locks
/// memory.
pub fn set_up(role: &str, core: Option<usize>, fifo_priority: Option<i32>) -> RealtimeReport {
    // A child of the supervisor dies with it, so a `kill -9` of the supervisor leaves no
    // orphan holding the services.
    // SAFETY: prctl with PR_SET_PDEATHSIG only sets this process's death signal.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) };
    let pinning = match core {
        None => "not requested".to_owned(),
        Some(id) => {
            let known = core_affinity::get_core_ids().unwrap_or_default();
            match known.into_iter().find(|c| c.id == id) {
                Some(c) if core_affinity::set_for_current(c) => "ok".to_owned(),
                Some(_) => format!("sched_setaffinity to core {id} failed"),
                None => format!("no core {id} on this machine"),
            }
        }
    };
    let sched_fifo = match fifo_priority {
        None => "not requested".to_owned(),
        Some(priority) => {
            let param = libc::sched_param { sched_priority: priority };
            // SAFETY: plain syscall on the calling process with a valid parameter struct.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
                "ok".to_owned()
            } else {
                format!("refused: {}", std::io::Error::last_os_error())
            }
        }
    };
    // SAFETY: mlockall only changes the paging of this process.
    let mlockall = if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        "ok".to_owned()
    } else {
        format!("refused: {}", std::io::Error::last_os_error())
    };
    RealtimeReport {
        role: role.to_owned(),
        pid: std::process::id(),
        core: if pinning == "ok" { core } else { None },
        pinning,
        sched_fifo,
        mlockall,
    }
}

/// A global allocator that counts allocations, for the zero-allocation check of the steady
/// loops. Install with `#[global_allocator]`.
pub struct CountingAllocator;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

impl CountingAllocator {
    /// Allocations (alloc, alloc_zeroed, realloc) since the process started.
    pub fn count() -> u64 {
        ALLOCATIONS.load(Ordering::Relaxed)
    }
}

// SAFETY: defers to the system allocator; the counter has no effect on the memory handed out.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded as is.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded as is.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: forwarded as is.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded as is.
        unsafe { System.dealloc(ptr, layout) }
    }
}
