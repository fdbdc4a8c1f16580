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
    /// PM QoS: "held at N µs" (/dev/cpu_dma_latency, for the process's life), "not
    /// requested", or the error.
    pub pm_qos: String,
}

/// The open /dev/cpu_dma_latency: the request holds as long as the file is open, so it is
/// kept for the life of the process.
static PM_QOS: std::sync::OnceLock<std::fs::File> = std::sync::OnceLock::new();

/// Asks the kernel's PM QoS for a wake-up latency of at most `us` µs on every CPU (0: the
/// CPUs stay out of deep idle states, on a VM they poll instead of halting), as cyclictest
/// does. The request lasts until the process exits.
pub fn hold_cpu_dma_latency(us: u32) -> Result<(), String> {
    use std::io::Write;
    if PM_QOS.get().is_some() {
        return Err("refused: this process already holds a PM QoS request".into());
    }
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .map_err(|e| format!("refused: /dev/cpu_dma_latency: {e}"))?;
    // The device takes a binary s32 (or a hex string); binary is what cyclictest writes.
    let value = i32::try_from(us).map_err(|_| format!("refused: {us} µs is out of range"))?;
    file.write_all(&value.to_ne_bytes()).map_err(|e| format!("refused: writing /dev/cpu_dma_latency: {e}"))?;
    let _ = PM_QOS.set(file);
    Ok(())
}

/// The latency the kernel's PM QoS now allows, µs (the strictest of every holder's).
pub fn cpu_dma_latency_now() -> Option<i32> {
    use std::io::Read;
    let mut file = std::fs::File::open("/dev/cpu_dma_latency").ok()?;
    let mut bytes = [0u8; 4];
    file.read_exact(&mut bytes).ok()?;
    Some(i32::from_ne_bytes(bytes))
}

/// The arguments that place one process of a robot instance, the same for the plant (or a
/// driver in its place) and the controller: the robot's prefix, a core, a priority, PM QoS.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct InstanceArgs {
    /// Service prefix of this robot instance (the supervisor's `--prefix`).
    #[arg(long, default_value = "tightloop", value_parser = crate::parse_prefix)]
    pub prefix: String,
    /// Pin to this core.
    #[arg(long)]
    pub core: Option<usize>,
    /// Ask for SCHED_FIFO at this priority.
    #[arg(long)]
    pub fifo_priority: Option<i32>,
    /// Hold /dev/cpu_dma_latency (PM QoS) at this many µs while the process runs: the CPUs
    /// stay out of deep idle states, so a wake-up is not also a wake from idle.
    #[arg(long, value_name = "US")]
    pub cpu_dma_latency: Option<u32>,
}

impl InstanceArgs {
    /// The same arguments as a command line, for launching a child.
    pub fn to_args(&self) -> Vec<String> {
        let mut args = vec!["--prefix".to_owned(), self.prefix.clone()];
        if let Some(core) = self.core {
            args.extend(["--core".to_owned(), core.to_string()]);
        }
        if let Some(priority) = self.fifo_priority {
            args.extend(["--fifo-priority".to_owned(), priority.to_string()]);
        }
        if let Some(us) = self.cpu_dma_latency {
            args.extend(["--cpu-dma-latency".to_owned(), us.to_string()]);
        }
        args
    }

    /// [`set_up`] with these arguments.
    pub fn set_up(&self, role: &str, die_with_parent: bool) -> RealtimeReport {
        set_up(role, self.core, self.fifo_priority, self.cpu_dma_latency, die_with_parent)
    }
}

/// Pins to `core` (if given), asks for SCHED_FIFO at `priority` (if requested), holds PM
/// QoS at `cpu_dma_latency_us` (if requested) and locks memory. `die_with_parent` is for processes the supervisor launched: a `kill -9` of the
/// supervisor then leaves no orphan holding the services. A hardware driver started on its
/// own must not set it: it stops safely when the supervisor goes, by its own detection.
pub fn set_up(
    role: &str,
    core: Option<usize>,
    fifo_priority: Option<i32>,
    cpu_dma_latency_us: Option<u32>,
    die_with_parent: bool,
) -> RealtimeReport {
    if die_with_parent {
        // SAFETY: prctl with PR_SET_PDEATHSIG only sets this process's death signal.
        unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) };
    }
    // Timers fire when asked, not up to 50 µs later (the default slack of a normal task).
    // SAFETY: prctl with PR_SET_TIMERSLACK only changes this thread's timer slack.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1) };
    let pinning = match core {
        None => "not requested".to_owned(),
        Some(id) => match pin_current_thread(id) {
            Ok(()) => "ok".to_owned(),
            Err(e) => e,
        },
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
    let pm_qos = match cpu_dma_latency_us {
        None => "not requested".to_owned(),
        Some(us) => match hold_cpu_dma_latency(us) {
            Ok(()) => format!("held at {us} µs"),
            Err(e) => e,
        },
    };
    RealtimeReport {
        pm_qos,
        role: role.to_owned(),
        pid: std::process::id(),
        core: if pinning == "ok" { core } else { None },
        pinning,
        sched_fifo,
        mlockall,
    }
}

/// CPUs online on this machine, whatever this process's affinity mask allows (a child
/// inherits its parent's mask, so the mask says nothing about the machine).
pub fn online_cores() -> usize {
    // SAFETY: sysconf only reads a system value.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    usize::try_from(n).unwrap_or(1).max(1)
}

/// Pins the calling thread to CPU `core`. Works from a process whose inherited mask does not
/// contain `core` (core_affinity's `get_core_ids` lists only the cores the mask allows).
pub fn pin_current_thread(core: usize) -> Result<(), String> {
    if core >= online_cores() {
        return Err(format!("no core {core} on this machine (cores 0 to {})", online_cores() - 1));
    }
    if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        Ok(())
    } else {
        Err(format!("sched_setaffinity to core {core} failed"))
    }
}

/// Lets the calling thread run on every online CPU again (for launching processes that must
/// not inherit a pinned mask).
pub fn unpin_current_thread() -> Result<(), String> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET and sched_setaffinity only
    // touch the set we own and this thread's affinity.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for cpu in 0..online_cores() {
            libc::CPU_SET(cpu, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
            Ok(())
        } else {
            Err(format!("sched_setaffinity to all cores failed: {}", std::io::Error::last_os_error()))
        }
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

    /// Whether this process's global allocator is this one (a binary installs it with
    /// `#[global_allocator]`): where it is not, [`CountingAllocator::count`] stays 0, and a
    /// count of 0 would claim what was never counted.
    pub fn counting() -> bool {
        let before = Self::count();
        drop(std::hint::black_box(Box::new(0u64)));
        Self::count() > before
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
