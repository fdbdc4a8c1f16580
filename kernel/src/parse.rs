//! One line of tracefs's `trace_pipe` (the text format, clock `mono`) into a [`RawEvent`].

use crate::sample::Comm;

/// A task as sched_switch names it: command, pid and the kernel's priority (0-99 real time,
/// counted down from 99; 100-139 normal, 120 being nice 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SwitchTask {
    pub comm: Comm,
    pub pid: u32,
    pub prio: i32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawKind {
    /// `prev` left the CPU (still runnable if `prev_runnable`: preempted) and `next` took it.
    Switch {
        prev: SwitchTask,
        prev_runnable: bool,
        next: SwitchTask,
    },
    /// `pid` was woken to run on `target_cpu`.
    Waking {
        pid: u32,
        target_cpu: u32,
    },
    /// The task `common_pid` armed `timer` to fire by `expires` (its hard expiry, ns of the
    /// timer's clock), and no earlier than `soft_expires`: the time the task asked for (the
    /// hard one is later by the task's timer slack, 50 µs for a normal task, 0 for a
    /// real-time one).
    TimerStart {
        timer: u64,
        expires: u64,
        soft_expires: u64,
    },
    /// `timer` fired at `now`.
    TimerExpire {
        timer: u64,
        now: u64,
    },
    IrqEntry {
        soft: bool,
        name: Comm,
    },
    IrqExit {
        soft: bool,
    },
    PageFault,
    /// The task `common_pid` returned from clock_nanosleep or nanosleep (read from the
    /// binary record only: the text format does not name the syscall's exit).
    SleepReturn,
    /// The task `common_pid` created the task `pid` (a thread, or a process).
    TaskNew {
        pid: u32,
    },
    /// The kernel's buffer dropped `n` events of this CPU.
    Lost {
        n: u64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawEvent {
    pub cpu: u32,
    pub t_ns: u64,
    pub common_pid: u32,
    pub kind: RawKind,
}

/// The event on one line, or None for a line of an event this crate does not read (or not an
/// event at all).
pub fn parse(line: &str) -> Option<RawEvent> {
    if let Some(lost) = parse_lost(line) {
        return Some(lost);
    }
    let open = find_cpu_field(line)?;
    let close = open + line[open..].find(']')?;
    let cpu: u32 = line[open + 1..close].parse().ok()?;
    let task = line[..open].trim();
    let common_pid: u32 = task.rsplit_once('-')?.1.parse().ok()?;
    let rest = &line[close + 1..];
    // Optional flags ("d..2."), then "SECONDS.MICROS:", then "event:", then the fields.
    let mut at = 0;
    let mut t_ns = None;
    let mut name = None;
    for token in rest.split_ascii_whitespace() {
        let start = at + rest[at..].find(token)?;
        at = start + token.len();
        let Some(stripped) = token.strip_suffix(':') else { continue };
        if t_ns.is_none() {
            t_ns = parse_seconds(stripped);
            if t_ns.is_some() {
                continue;
            }
        } else {
            name = Some(stripped);
            break;
        }
    }
    let (t_ns, name) = (t_ns?, name?);
    let fields = rest[at..].trim();
    let kind = match name {
        "sched_switch" => parse_switch(fields)?,
        "sched_waking" => RawKind::Waking {
            pid: field(fields, "pid")?.parse().ok()?,
            target_cpu: field(fields, "target_cpu")?.parse().ok()?,
        },
        "hrtimer_start" => {
            let expires = field(fields, "expires")?.parse().ok()?;
            RawKind::TimerStart {
                timer: u64::from_str_radix(field(fields, "hrtimer")?, 16).ok()?,
                expires,
                soft_expires: field(fields, "softexpires").and_then(|v| v.parse().ok()).unwrap_or(expires),
            }
        }
        "hrtimer_expire_entry" => RawKind::TimerExpire {
            timer: u64::from_str_radix(field(fields, "hrtimer")?, 16).ok()?,
            now: field(fields, "now")?.parse().ok()?,
        },
        "irq_handler_entry" => {
            RawKind::IrqEntry { soft: false, name: Comm::new(field(fields, "name").unwrap_or("irq")) }
        }
        "irq_handler_exit" => RawKind::IrqExit { soft: false },
        "softirq_entry" => {
            let action = fields.split("action=").nth(1).map(|a| a.trim_end_matches(']')).unwrap_or("softirq");
            RawKind::IrqEntry { soft: true, name: Comm::new(action) }
        }
        "softirq_exit" => RawKind::IrqExit { soft: true },
        "page_fault_user" => RawKind::PageFault,
        "task_newtask" => RawKind::TaskNew { pid: field(fields, "pid")?.parse().ok()? },
        // The x86 vectors (local timer, reschedule, function calls): interrupts too.
        other => match (other.strip_suffix("_entry"), other.strip_suffix("_exit")) {
            (Some(vector), _) => RawKind::IrqEntry { soft: false, name: Comm::new(vector) },
            (_, Some(_)) => RawKind::IrqExit { soft: false },
            _ => return None,
        },
    };
    Some(RawEvent { cpu, t_ns, common_pid, kind })
}

/// The position of the "[NNN]" CPU field: the first '[' followed by digits and ']'.
fn find_cpu_field(line: &str) -> Option<usize> {
    let bytes = line.as_bytes();
    let mut from = 0;
    while let Some(i) = line[from..].find('[').map(|i| i + from) {
        let digits = bytes[i + 1..].iter().take_while(|b| b.is_ascii_digit()).count();
        if digits > 0 && bytes.get(i + 1 + digits) == Some(&b']') {
            return Some(i);
        }
        from = i + 1;
    }
    None
}

/// "CPU:1 [LOST 123 EVENTS]"
fn parse_lost(line: &str) -> Option<RawEvent> {
    let rest = line.trim().strip_prefix("CPU:")?;
    let (cpu, rest) = rest.split_once(' ')?;
    let n = rest.trim().strip_prefix("[LOST ")?.split_ascii_whitespace().next()?.parse().ok()?;
    Some(RawEvent { cpu: cpu.parse().ok()?, t_ns: 0, common_pid: 0, kind: RawKind::Lost { n } })
}

/// "12345.678901" (seconds, any number of decimals) to ns.
fn parse_seconds(s: &str) -> Option<u64> {
    let (whole, frac) = s.split_once('.').unwrap_or((s, ""));
    if whole.is_empty() || !whole.bytes().all(|b| b.is_ascii_digit()) || !frac.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let secs: u64 = whole.parse().ok()?;
    let digits = frac.len().min(9);
    let frac_ns: u64 = if digits == 0 { 0 } else { frac[..digits].parse::<u64>().ok()? * 10u64.pow(9 - digits as u32) };
    secs.checked_mul(1_000_000_000)?.checked_add(frac_ns)
}

/// The value of `name=` among space-separated fields.
fn field<'a>(fields: &'a str, name: &str) -> Option<&'a str> {
    fields.split_ascii_whitespace().find_map(|f| f.strip_prefix(name)?.strip_prefix('='))
}

fn parse_switch(fields: &str) -> Option<RawKind> {
    let (prev, next) = fields.split_once(" ==> ")?;
    let task = |half: &str, side: &str| -> Option<SwitchTask> {
        let comm_key = format!("{side}_comm=");
        let pid_key = format!(" {side}_pid=");
        let start = half.find(&comm_key)? + comm_key.len();
        // A command name may hold spaces: it ends where the pid field begins.
        let end = half.rfind(&pid_key)?;
        let after = &half[end + 1..];
        Some(SwitchTask {
            comm: Comm::new(half.get(start..end)?),
            pid: field(after, &format!("{side}_pid"))?.parse().ok()?,
            prio: field(after, &format!("{side}_prio"))?.parse().ok()?,
        })
    };
    let state = field(prev, "prev_state").unwrap_or("S");
    Some(RawKind::Switch {
        prev: task(prev, "prev")?,
        prev_runnable: state.starts_with('R'),
        next: task(next, "next")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_events_the_digest_reads_are_parsed_from_their_trace_pipe_lines() {
        let e = parse("          <idle>-0       [001] d..2. 1234.567890: sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=Web Content next_pid=4242 next_prio=9").unwrap();
        assert_eq!((e.cpu, e.t_ns, e.common_pid), (1, 1_234_567_890_000, 0));
        let RawKind::Switch { prev, prev_runnable, next } = e.kind else { panic!("{e:?}") };
        assert_eq!((prev.comm.as_str(), prev.pid, prev.prio, prev_runnable), ("swapper/1", 0, 120, true));
        assert_eq!((next.comm.as_str(), next.pid, next.prio), ("Web Content", 4242, 9));
        let e = parse(" tightloop-plant-77 [001] d..5. 10.000001: sched_switch: prev_comm=tightloop-plant prev_pid=77 prev_prio=49 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120").unwrap();
        assert!(matches!(e.kind, RawKind::Switch { prev_runnable: false, .. }));
        let e = parse("   tightloop-pla-77      [001] d..4. 10.5: sched_waking: comm=tightloop-contr pid=78 prio=49 target_cpu=000").unwrap();
        assert_eq!((e.common_pid, e.t_ns, e.kind), (77, 10_500_000_000, RawKind::Waking { pid: 78, target_cpu: 0 }));
        let e = parse("  x-77 [001] d..1. 1.000002: hrtimer_start: hrtimer=000000006c1ae4f2 function=hrtimer_wakeup expires=1000550000 softexpires=1000500000 mode=ABS was_armed=0").unwrap();
        assert_eq!(
            e.kind,
            RawKind::TimerStart { timer: 0x6c1ae4f2, expires: 1_000_550_000, soft_expires: 1_000_500_000 }
        );
        let e = parse("  <idle>-0 [001] d.h1. 1.000600: hrtimer_expire_entry: hrtimer=000000006c1ae4f2 now=1000600123 function=hrtimer_wakeup/0x0").unwrap();
        assert_eq!(e.kind, RawKind::TimerExpire { timer: 0x6c1ae4f2, now: 1_000_600_123 });
        let e = parse("  <idle>-0 [000] ..s1. 2.0: softirq_entry: vec=1 [action=TIMER]").unwrap();
        assert!(matches!(e.kind, RawKind::IrqEntry { soft: true, name } if name.as_str() == "TIMER"));
        let e = parse("  <idle>-0 [000] d.h1. 2.0: local_timer_entry: vector=236").unwrap();
        assert!(matches!(e.kind, RawKind::IrqEntry { soft: false, name } if name.as_str() == "local_timer"));
        assert!(matches!(
            parse("  a-1 [000] d.h1. 2.0: irq_handler_exit: irq=24 ret=handled").unwrap().kind,
            RawKind::IrqExit { soft: false }
        ));
        assert_eq!(parse("CPU:1 [LOST 123 EVENTS]").unwrap().kind, RawKind::Lost { n: 123 });
    }

    #[test]
    fn lines_that_are_not_events_of_ours_are_none_not_a_panic() {
        for line in [
            "",
            "# tracer: nop",
            "  a-1 [000] d.h1. 2.0: sched_stat_runtime: comm=a pid=1",
            "[",
            "x [1",
            "a-b [0] :",
            "  a-1 [000] d.h1. x: sched_waking: pid=1",
            "  a-1 [000] 1.0: sched_waking: comm=a pid=z prio=1 target_cpu=000",
        ] {
            assert!(parse(line).is_none(), "{line}");
        }
    }
}
