//! The kernel's binary record: the pages of a per-CPU `trace_pipe_raw`, decoded with the
//! field offsets that each event's `format` file gives, into the same [`RawEvent`]s as the
//! text parser. Reading pages costs the kernel a copy; reading `trace_pipe` costs it the
//! formatting of every event as text, on the cores the loop runs on.
//!
//! A page is a header (a u64 timestamp of its first event, then a u64 `commit`: the bytes of
//! events, with the flags for events lost before it) and events, each a 32-bit header
//! (5 bits of type or length, 27 bits of time delta) and its payload (`events/header_page`,
//! `events/header_event`, and libtraceevent's kbuffer, which this follows).

use std::collections::HashMap;
use std::path::Path;

use crate::parse::{RawEvent, RawKind, SwitchTask};
use crate::sample::Comm;

/// The page header's size: the timestamp and `commit`.
const PAGE_HEADER: usize = 16;
/// The bytes of events in `commit`; the bits above are flags.
const COMMIT_MASK: u64 = (1 << 27) - 1;
/// Events were lost before this page ...
const MISSED_EVENTS: u64 = 1 << 31;
/// ... and how many is stored after the page's events.
const MISSED_STORED: u64 = 1 << 30;
const TYPE_PADDING: u32 = 29;
const TYPE_TIME_EXTEND: u32 = 30;
const TYPE_TIME_STAMP: u32 = 31;
/// The time delta's width in an event header; an extension holds the bits above.
const TS_SHIFT: u32 = 27;
/// softirq_entry's `vec`, named as the text format names it.
const SOFTIRQS: [&str; 10] =
    ["HI", "TIMER", "NET_TX", "NET_RX", "BLOCK", "IRQ_POLL", "TASKLET", "SCHED", "HRTIMER", "RCU"];

/// One field of an event: where it is in the payload and how wide.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Field {
    offset: usize,
    size: usize,
}

/// How to read one kind of event, with the offsets its format file gives.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Decoder {
    Switch {
        prev_comm: Field,
        prev_pid: Field,
        prev_prio: Field,
        prev_state: Field,
        next_comm: Field,
        next_pid: Field,
        next_prio: Field,
    },
    Waking {
        pid: Field,
        target_cpu: Field,
    },
    TimerStart {
        timer: Field,
        expires: Field,
        soft_expires: Option<Field>,
    },
    TimerExpire {
        timer: Field,
        now: Field,
    },
    IrqEntry {
        name: Field,
    },
    SoftirqEntry {
        vec: Field,
    },
    /// An interrupt's exit (hard or soft), or an x86 vector's entry and exit, named after the event.
    Exit {
        soft: bool,
    },
    Vector {
        name: Comm,
    },
    PageFault,
    TaskNew {
        pid: Field,
    },
    SleepReturn,
}

/// The decoders of the events a record enabled, by the id in each event's `common_type`.
#[derive(Debug, Clone, Default)]
pub struct Formats {
    by_id: HashMap<u16, Decoder>,
}

/// `field:TYPE NAME;\toffset:N;\tsize:N;\tsigned:N;` lines of a format file, by name.
fn fields(format: &str) -> HashMap<String, Field> {
    let mut out = HashMap::new();
    for line in format.lines() {
        let Some(decl) = line.trim().strip_prefix("field:") else { continue };
        let mut parts = decl.split(';').map(str::trim);
        let Some(name) = parts.next().and_then(|d| d.split_whitespace().last()) else { continue };
        // "prev_comm[16]" is named "prev_comm".
        let name = name.split('[').next().unwrap_or(name).to_owned();
        let value = |key: &str| parts.clone().find_map(|p| p.strip_prefix(key)?.parse::<usize>().ok());
        if let (Some(offset), Some(size)) = (value("offset:"), value("size:")) {
            out.insert(name, Field { offset, size });
        }
    }
    out
}

fn id_of(format: &str) -> Option<u16> {
    format.lines().find_map(|l| l.trim().strip_prefix("ID:")?.trim().parse().ok())
}

impl Formats {
    /// The decoder of `system:event` from its format file's text; Err names what is missing.
    pub fn add(&mut self, system: &str, event: &str, format: &str) -> Result<(), String> {
        let id = id_of(format).ok_or_else(|| format!("{system}:{event}: no ID in its format"))?;
        let f = fields(format);
        let get = |name: &str| f.get(name).copied().ok_or_else(|| format!("{system}:{event}: no field {name}"));
        let decoder = match (system, event) {
            ("sched", "sched_switch") => Decoder::Switch {
                prev_comm: get("prev_comm")?,
                prev_pid: get("prev_pid")?,
                prev_prio: get("prev_prio")?,
                prev_state: get("prev_state")?,
                next_comm: get("next_comm")?,
                next_pid: get("next_pid")?,
                next_prio: get("next_prio")?,
            },
            ("sched", "sched_waking") => Decoder::Waking { pid: get("pid")?, target_cpu: get("target_cpu")? },
            ("timer", "hrtimer_start") => Decoder::TimerStart {
                timer: get("hrtimer")?,
                expires: get("expires")?,
                soft_expires: f.get("softexpires").copied(),
            },
            ("timer", "hrtimer_expire_entry") => Decoder::TimerExpire { timer: get("hrtimer")?, now: get("now")? },
            ("irq", "irq_handler_entry") => Decoder::IrqEntry { name: get("name")? },
            ("irq", "softirq_entry") => Decoder::SoftirqEntry { vec: get("vec")? },
            ("irq", "irq_handler_exit") => Decoder::Exit { soft: false },
            ("irq", "softirq_exit") => Decoder::Exit { soft: true },
            ("exceptions", "page_fault_user") => Decoder::PageFault,
            ("task", "task_newtask") => Decoder::TaskNew { pid: get("pid")? },
            ("syscalls", "sys_exit_clock_nanosleep" | "sys_exit_nanosleep") => Decoder::SleepReturn,
            (_, name) => match (name.strip_suffix("_entry"), name.strip_suffix("_exit")) {
                (Some(vector), _) => Decoder::Vector { name: Comm::new(vector) },
                (_, Some(_)) => Decoder::Exit { soft: false },
                _ => return Err(format!("{system}:{event}: not an event this reader decodes")),
            },
        };
        self.by_id.insert(id, decoder);
        Ok(())
    }

    /// The decoders of `events` from the format files under `events_dir` (an instance's
    /// `events/`).
    pub fn load(events_dir: &Path, events: &[(&str, &str)]) -> Result<Self, String> {
        let mut formats = Self::default();
        for (system, event) in events {
            let path = events_dir.join(system).join(event).join("format");
            let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            formats.add(system, event, &text)?;
        }
        Ok(formats)
    }
}

fn bytes_at(data: &[u8], f: Field) -> Option<&[u8]> {
    data.get(f.offset..f.offset.checked_add(f.size)?)
}

/// An integer field of 1, 2, 4 or 8 bytes (native order), sign-extended where asked.
fn int(data: &[u8], f: Field, signed: bool) -> Option<i64> {
    let b = bytes_at(data, f)?;
    Some(match (b.len(), signed) {
        (1, false) => i64::from(b[0]),
        (1, true) => i64::from(b[0] as i8),
        (2, false) => i64::from(u16::from_ne_bytes(b.try_into().ok()?)),
        (2, true) => i64::from(i16::from_ne_bytes(b.try_into().ok()?)),
        (4, false) => i64::from(u32::from_ne_bytes(b.try_into().ok()?)),
        (4, true) => i64::from(i32::from_ne_bytes(b.try_into().ok()?)),
        (8, _) => i64::from_ne_bytes(b.try_into().ok()?),
        _ => return None,
    })
}

fn uint(data: &[u8], f: Field) -> Option<u64> {
    int(data, f, false).map(|v| v as u64)
}

/// A fixed char array, to its first NUL.
fn comm(data: &[u8], f: Field) -> Option<Comm> {
    let b = bytes_at(data, f)?;
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    Some(Comm::new(&String::from_utf8_lossy(&b[..end])))
}

/// A `__data_loc char[]`: a u32 whose low half is the string's offset in the payload and
/// whose high half is its length.
fn data_loc(data: &[u8], f: Field) -> Option<Comm> {
    let loc = u32::try_from(uint(data, f)?).ok()?;
    let (at, len) = ((loc & 0xffff) as usize, (loc >> 16) as usize);
    comm(data, Field { offset: at, size: len })
}

impl Decoder {
    fn decode(&self, data: &[u8]) -> Option<RawKind> {
        Some(match self {
            Decoder::Switch { prev_comm, prev_pid, prev_prio, prev_state, next_comm, next_pid, next_prio } => {
                let task = |c, p, pr| -> Option<SwitchTask> {
                    Some(SwitchTask {
                        comm: comm(data, c)?,
                        pid: int(data, p, true)? as u32,
                        prio: int(data, pr, true)? as i32,
                    })
                };
                // The text format prints "R" (or "R+") for a state with none of the report
                // bits (0xff) set: still runnable, so preempted.
                let state = int(data, *prev_state, true)?;
                RawKind::Switch {
                    prev: task(*prev_comm, *prev_pid, *prev_prio)?,
                    prev_runnable: state & 0xff == 0,
                    next: task(*next_comm, *next_pid, *next_prio)?,
                }
            }
            Decoder::Waking { pid, target_cpu } => {
                RawKind::Waking { pid: int(data, *pid, true)? as u32, target_cpu: int(data, *target_cpu, true)? as u32 }
            }
            Decoder::TimerStart { timer, expires, soft_expires } => {
                let expires = int(data, *expires, true)? as u64;
                let soft_expires = soft_expires.and_then(|f| int(data, f, true)).map_or(expires, |v| v as u64);
                RawKind::TimerStart { timer: uint(data, *timer)?, expires, soft_expires }
            }
            Decoder::TimerExpire { timer, now } => {
                RawKind::TimerExpire { timer: uint(data, *timer)?, now: int(data, *now, true)? as u64 }
            }
            Decoder::IrqEntry { name } => {
                RawKind::IrqEntry { soft: false, name: data_loc(data, *name).unwrap_or_else(|| Comm::new("irq")) }
            }
            Decoder::SoftirqEntry { vec } => {
                let name = uint(data, *vec).and_then(|v| SOFTIRQS.get(v as usize)).copied().unwrap_or("softirq");
                RawKind::IrqEntry { soft: true, name: Comm::new(name) }
            }
            Decoder::Exit { soft } => RawKind::IrqExit { soft: *soft },
            Decoder::Vector { name } => RawKind::IrqEntry { soft: false, name: *name },
            Decoder::PageFault => RawKind::PageFault,
            Decoder::TaskNew { pid } => RawKind::TaskNew { pid: int(data, *pid, true)? as u32 },
            Decoder::SleepReturn => RawKind::SleepReturn,
        })
    }
}

fn u32_at(page: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_ne_bytes(page.get(at..at.checked_add(4)?)?.try_into().ok()?))
}

fn u64_at(page: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_ne_bytes(page.get(at..at.checked_add(8)?)?.try_into().ok()?))
}

/// The events of one page of `cpu`'s buffer, in order, appended to `out` (a lost-events mark
/// first, where the kernel dropped some before the page). Events of ids without a decoder
/// are passed over; a page that ends inside an event stops there.
pub fn decode_page(page: &[u8], cpu: u32, formats: &Formats, out: &mut Vec<RawEvent>) {
    let (Some(mut ts), Some(commit)) = (u64_at(page, 0), u64_at(page, 8)) else { return };
    let size = ((commit & COMMIT_MASK) as usize).min(page.len().saturating_sub(PAGE_HEADER));
    let data = &page[PAGE_HEADER..PAGE_HEADER + size];
    if commit & MISSED_EVENTS != 0 {
        let stored = if commit & MISSED_STORED != 0 { u64_at(page, PAGE_HEADER + size) } else { None };
        // At the page's own stamp: after the events before the loss (of every CPU, once the
        // streams are merged) and before this page's.
        out.push(RawEvent { cpu, t_ns: ts, common_pid: 0, kind: RawKind::Lost { n: stored.unwrap_or(1).max(1) } });
    }
    let mut at = 0usize;
    while let Some(header) = u32_at(data, at) {
        at += 4;
        let (type_len, delta) = (header & 0x1f, u64::from(header >> 5));
        let (payload, next) = match type_len {
            TYPE_PADDING => {
                // A padding of no time is the end of the page's events.
                if delta == 0 {
                    return;
                }
                ts = ts.wrapping_add(delta);
                let Some(len) = u32_at(data, at) else { return };
                at = at.saturating_add(len as usize);
                continue;
            }
            TYPE_TIME_EXTEND | TYPE_TIME_STAMP => {
                let Some(high) = u32_at(data, at) else { return };
                let t = (u64::from(high) << TS_SHIFT) + delta;
                if type_len == TYPE_TIME_EXTEND {
                    ts = ts.wrapping_add(t);
                } else {
                    // An absolute stamp holds the low 59 bits; the page's stamp the rest.
                    ts = (ts & !((1u64 << 59) - 1)) | t;
                }
                at += 4;
                continue;
            }
            0 => {
                let Some(len) = u32_at(data, at) else { return };
                let len = (len as usize).saturating_sub(4).next_multiple_of(4);
                (at + 4, (at + 4).saturating_add(len))
            }
            words => (at, at + words as usize * 4),
        };
        ts = ts.wrapping_add(delta);
        let Some(event) = data.get(payload..next) else { return };
        at = next;
        let (Some(id), Some(pid)) = (event.get(0..2), event.get(4..8)) else { continue };
        let id = u16::from_ne_bytes([id[0], id[1]]);
        let common_pid = i32::from_ne_bytes([pid[0], pid[1], pid[2], pid[3]]) as u32;
        if let Some(kind) = formats.by_id.get(&id).and_then(|d| d.decode(event)) {
            out.push(RawEvent { cpu, t_ns: ts, common_pid, kind });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// sched_switch's format file as this project's VM (Linux 6.18, x86_64) gives it.
    const SWITCH: &str = include_str!("../tests/sched_switch.format");

    fn switch_payload(prev: &str, prev_pid: i32, state: i64, next: &str, next_pid: i32, next_prio: i32) -> Vec<u8> {
        let mut p = vec![0u8; 64];
        p[0..2].copy_from_slice(&372u16.to_ne_bytes());
        p[4..8].copy_from_slice(&prev_pid.to_ne_bytes());
        p[8..8 + prev.len()].copy_from_slice(prev.as_bytes());
        p[24..28].copy_from_slice(&prev_pid.to_ne_bytes());
        p[28..32].copy_from_slice(&120i32.to_ne_bytes());
        p[32..40].copy_from_slice(&state.to_ne_bytes());
        p[40..40 + next.len()].copy_from_slice(next.as_bytes());
        p[56..60].copy_from_slice(&next_pid.to_ne_bytes());
        p[60..64].copy_from_slice(&next_prio.to_ne_bytes());
        p
    }

    /// A page as the kernel writes it: header, then each (delta, payload) as a data event,
    /// with a time extension where a delta does not fit 27 bits.
    fn page(start_ns: u64, events: &[(u64, Vec<u8>)], missed: Option<u64>) -> Vec<u8> {
        let mut data = Vec::new();
        for (delta, payload) in events {
            let mut delta = *delta;
            if delta >> TS_SHIFT != 0 {
                data.extend_from_slice(
                    &(TYPE_TIME_EXTEND | (((delta & ((1 << TS_SHIFT) - 1)) as u32) << 5)).to_ne_bytes(),
                );
                data.extend_from_slice(&((delta >> TS_SHIFT) as u32).to_ne_bytes());
                delta = 0;
            }
            assert_eq!(payload.len() % 4, 0);
            data.extend_from_slice(&((payload.len() as u32 / 4) | ((delta as u32) << 5)).to_ne_bytes());
            data.extend_from_slice(payload);
        }
        let mut commit = data.len() as u64;
        let mut page = start_ns.to_ne_bytes().to_vec();
        if let Some(n) = missed {
            commit |= MISSED_EVENTS | MISSED_STORED;
            data.extend_from_slice(&n.to_ne_bytes());
        }
        page.extend_from_slice(&commit.to_ne_bytes());
        page.extend_from_slice(&data);
        page.resize(4096, 0);
        page
    }

    #[test]
    fn a_page_of_switches_decodes_to_the_events_the_text_parser_gives() {
        let mut formats = Formats::default();
        formats.add("sched", "sched_switch", SWITCH).unwrap();
        let p = page(
            1_000_000_000,
            &[
                // Preempted (state 0, "R"), then blocked (state 1, "S") 3 s later.
                (500, switch_payload("plant", 41, 0, "hog", 99, 9)),
                (3_000_000_000, switch_payload("hog", 99, 1, "swapper/1", 0, 120)),
            ],
            Some(7),
        );
        let mut out = Vec::new();
        decode_page(&p, 1, &formats, &mut out);
        assert_eq!(out.len(), 3, "{out:?}");
        assert_eq!(out[0].kind, RawKind::Lost { n: 7 });
        assert_eq!(out[0].t_ns, 1_000_000_000, "the loss is marked at the page's stamp");
        assert_eq!(out[1].t_ns, 1_000_000_500);
        assert_eq!(out[1].common_pid, 41);
        let RawKind::Switch { prev, prev_runnable, next } = out[1].kind else { panic!("{:?}", out[1]) };
        assert_eq!((prev.comm, prev.pid, prev.prio, prev_runnable), (Comm::new("plant"), 41, 120, true));
        assert_eq!((next.comm, next.pid, next.prio), (Comm::new("hog"), 99, 9));
        // The time extension carried the 3 s.
        assert_eq!(out[2].t_ns, 4_000_000_500);
        assert!(matches!(out[2].kind, RawKind::Switch { prev_runnable: false, .. }), "{:?}", out[2]);
    }

    #[test]
    fn a_page_cut_or_of_unknown_events_gives_what_it_holds_and_no_panic() {
        let mut formats = Formats::default();
        formats.add("sched", "sched_switch", SWITCH).unwrap();
        let mut unknown = switch_payload("a", 1, 0, "b", 2, 120);
        unknown[0..2].copy_from_slice(&999u16.to_ne_bytes());
        let p = page(5, &[(1, unknown), (1, switch_payload("c", 3, 0, "d", 4, 120))], None);
        let mut out = Vec::new();
        decode_page(&p, 0, &formats, &mut out);
        assert_eq!(out.len(), 1, "the unknown id is passed over: {out:?}");
        assert_eq!(out[0].t_ns, 7);
        for cut in [0, 7, 16, 20, 40, 100, 150] {
            let mut out = Vec::new();
            decode_page(&p[..cut], 0, &formats, &mut out);
            assert!(out.len() <= 1);
        }
        // A stamp at the end of u64 wraps, as the kernel's own arithmetic would, not a panic.
        let late = page(u64::MAX - 1, &[(5, switch_payload("c", 3, 0, "d", 4, 120))], None);
        decode_page(&late, 0, &formats, &mut Vec::new());
        // Garbage: any bytes decode to something or nothing.
        let mut out = Vec::new();
        let noise: Vec<u8> = (0..4096u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
        decode_page(&noise, 0, &formats, &mut out);
    }

    #[test]
    fn the_format_files_give_the_offsets_and_the_id() {
        let f = fields(SWITCH);
        assert_eq!(f["prev_comm"], Field { offset: 8, size: 16 });
        assert_eq!(f["next_prio"], Field { offset: 60, size: 4 });
        assert_eq!(id_of(SWITCH), Some(372));
        let mut formats = Formats::default();
        let err = formats.add("sched", "sched_switch", "ID: 3\nformat:\n").unwrap_err();
        assert!(err.contains("no field prev_comm"), "{err}");
    }
}
