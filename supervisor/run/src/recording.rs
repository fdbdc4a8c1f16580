//! run.mcap, the run's recording: every state, torque, telemetry and host sample as the
//! supervisor took them, the event log, and what the run was (`/run`) and how it ended
//! (`/run_end`). JSON messages with JSON schemas, so that Foxglove and PlotJuggler open it;
//! full samples in arrival order, so that `tightloop report` feeds them through the same
//! accounting again. Written as the run goes (zstd chunks of 4 MiB at most, closed every second
//! so that a killed run loses at most the last second), read back as a stream: memory
//! depends on neither the run's length nor the file's.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Serialize;
use serde_json::{json, Value};
use tightloop::contract::{StateSample, Telemetry};

use tightloop_host::host::HostSample;

/// The recording's own version: what `/run` and `/run_end` hold and how the samples read.
pub const RECORDING_VERSION: u64 = 3;
/// The oldest version this one reads: 3 added drills asked for while the run goes (an
/// `added` mark carrying the drill); a version 2 recording has none.
pub const OLDEST_READABLE_VERSION: u64 = 2;
pub const FILE: &str = "run.mcap";

/// One sample of the stream the accounting reads.
#[derive(Debug, Clone, Copy)]
pub enum Item {
    State(StateSample),
    Telemetry(Telemetry),
    Host(HostSample),
    Drill(crate::drills::DrillMark),
    /// What the kernel's record says about the loop (tightloop_kernel's digest).
    Kernel(tightloop_kernel::KernelSample),
}

const TOPICS: [&str; 9] =
    ["/run", "/state", "/torque", "/telemetry", "/host", "/events", "/run_end", "/drill", "/kernel"];
const RUN: usize = 0;
const STATE: usize = 1;
const TORQUE: usize = 2;
const TELEMETRY: usize = 3;
const HOST: usize = 4;
const EVENTS: usize = 5;
const RUN_END: usize = 6;
const DRILL: usize = 7;
const KERNEL: usize = 8;

fn schema(name: &str) -> Value {
    let number = json!({"type": "number"});
    let integer = json!({"type": "integer"});
    let pair = json!({"type": "array", "items": {"type": ["number", "string"]}, "minItems": 2, "maxItems": 2});
    let ints = json!({"type": "array", "items": {"type": "integer"}});
    let props = |fields: &[(&str, &Value)]| -> Value {
        let map: serde_json::Map<String, Value> = fields.iter().map(|(k, v)| ((*k).to_owned(), (*v).clone())).collect();
        json!({"type": "object", "properties": map})
    };
    match name {
        "/state" => {
            let mut fields = vec![("t", &number)];
            for f in ["k", "published_ns", "ideal_ns", "start_ns", "misses", "skipped", "torque_sent_ns"] {
                fields.push((f, &integer));
            }
            for f in
                ["torque_taken_ns", "wait_gap_ns", "misses_in_row", "flags", "case", "skipped_before", "callback_ns"]
            {
                fields.push((f, &integer));
            }
            for f in ["q", "dq", "tau_applied", "uncertainty"] {
                fields.push((f, &pair));
            }
            props(&fields)
        }
        "/telemetry" => {
            let mut fields = vec![("t", &number)];
            for f in ["k", "state_ns", "received_ns", "sent_ns", "compute_ns", "wait_gap_ns", "flags", "sender"] {
                fields.push((f, &integer));
            }
            for f in ["tau", "q_a", "dq_a", "s", "adaptive_bound", "kp_hat", "kd_hat"] {
                fields.push((f, &pair));
            }
            props(&fields)
        }
        "/torque" => props(&[("t", &number), ("k", &integer), ("tau", &pair), ("flags", &integer)]),
        "/host" => props(&[("t", &number), ("t_ns", &integer), ("steal_ns", &ints), ("runq_wait_ns", &ints)]),
        "/drill" => props(&[
            ("t", &number),
            ("index", &integer),
            ("mark", &json!({"type": "string"})),
            ("k", &integer),
            ("t_ns", &integer),
            ("drill", &json!({"type": "object"})),
        ]),
        _ => json!({"type": "object"}),
    }
}

/// The live server's topics: run.mcap's, in its order and with its schemas, then the run's
/// status each second ([`LIVE_STATUS`]), the deadline's running counts ([`LIVE_DEADLINE`]) and
/// each cycle's error and jitter ([`LIVE_CYCLE`]).
pub fn live_topics() -> Vec<tightloop_live::Topic> {
    let mut topics: Vec<tightloop_live::Topic> = TOPICS
        .iter()
        .map(|t| tightloop_live::Topic {
            topic: (*t).to_owned(),
            schema_name: format!("tightloop{}", t.replace('/', ".")),
            schema: serde_json::to_vec(&schema(t)).unwrap_or_default(),
        })
        .collect();
    let integer = json!({"type": "integer"});
    let number = json!({"type": "number"});
    let object = |fields: &[&str], ty: &Value| {
        let map: serde_json::Map<String, Value> = fields.iter().map(|f| ((*f).to_owned(), ty.clone())).collect();
        serde_json::to_vec(&json!({"type": "object", "properties": map})).unwrap_or_default()
    };
    topics.push(tightloop_live::Topic {
        topic: "/status".into(),
        schema_name: "tightloop.status".into(),
        schema: object(
            &["t", "k", "cycles", "on_time", "misses", "skipped", "lost", "unexplained", "steal_pct"],
            &number,
        ),
    });
    topics.push(tightloop_live::Topic {
        topic: "/deadline".into(),
        schema_name: "tightloop.deadline".into(),
        schema: object(
            &[
                "t",
                "k",
                "on_time",
                "misses",
                "skipped",
                "lost",
                "unexplained",
                "misses_in_row",
                "longest_misses_in_a_row",
                "longest_skipped_in_a_row",
            ],
            &integer,
        ),
    });
    topics.push(tightloop_live::Topic {
        topic: "/cycle".into(),
        schema_name: "tightloop.cycle".into(),
        schema: serde_json::to_vec(&json!({"type": "object", "properties": {
            "t": number, "k": integer, "jitter_ns": integer,
            "e": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        }}))
        .unwrap_or_default(),
    });
    topics
}

/// The live topic of the status each second.
pub const LIVE_STATUS: usize = TOPICS.len();
/// The live topic of the deadline's running counts, ten times a second.
pub const LIVE_DEADLINE: usize = TOPICS.len() + 1;
/// The live topic of each answered cycle: the joints' tracking error e = q - q_d (rad) and
/// the plant's wake-up jitter (start - ideal, ns).
pub const LIVE_CYCLE: usize = TOPICS.len() + 2;

/// A sample with its time in seconds from the run's origin, for the plots.
#[derive(Serialize)]
struct Stamped<'a, T: Serialize> {
    t: f64,
    #[serde(flatten)]
    sample: &'a T,
}

pub struct Writer {
    w: mcap::Writer<BufWriter<File>>,
    /// The live server, where the run serves one: every message recorded is offered to it as
    /// the same JSON bytes.
    live: Option<std::sync::Arc<tightloop_live::Foxglove>>,
    /// The newest state's cycle, joint angles and wake-up jitter, for the live `/cycle`.
    live_q: Option<(u64, [f64; 2], i64)>,
    channels: [u16; TOPICS.len()],
    sequence: [u32; TOPICS.len()],
    origin_ns: u64,
    path: PathBuf,
}

impl Writer {
    /// Starts the recording with what the run is (`header`, the `/run` message); times in the
    /// messages' `t` count from `origin_ns`.
    pub fn create(path: &Path, header: &Value, origin_ns: u64) -> anyhow::Result<Self> {
        let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(1)
            .compression_threads(0)
            // The writer keeps one index entry per chunk until the end: 4 MiB chunks keep that
            // to about 100 kB an hour at 1 kHz.
            .chunk_size(Some(CHUNK_BYTES as u64))
            .profile("");
        let mut w = options
            .create(BufWriter::new(file))
            .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), with_causes(&e)))?;
        let mut channels = [0u16; TOPICS.len()];
        for (i, topic) in TOPICS.iter().enumerate() {
            let schema_name = format!("tightloop{}", topic.replace('/', "."));
            let schema = w
                .add_schema(&schema_name, "jsonschema", &serde_json::to_vec(&schema(topic))?)
                .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), with_causes(&e)))?;
            channels[i] = w
                .add_channel(schema, topic, "json", &BTreeMap::new())
                .map_err(|e| anyhow::anyhow!("{}: {}", path.display(), with_causes(&e)))?;
        }
        let mut writer = Self {
            w,
            live: None,
            live_q: None,
            channels,
            sequence: [0; TOPICS.len()],
            origin_ns,
            path: path.to_owned(),
        };
        let mut header = header.clone();
        header["recording_version"] = json!(RECORDING_VERSION);
        header["contract_version"] = json!(tightloop::contract::session::CONTRACT_VERSION);
        header["tightloop_version"] = json!(env!("CARGO_PKG_VERSION"));
        writer.put(RUN, origin_ns, &header)?;
        // The header in a chunk of its own on disk at once: a run killed at any moment after
        // this leaves a recording that `report` recovers.
        writer.flush()?;
        Ok(writer)
    }

    /// From here on, every message recorded is also offered to `live`, whose topics are
    /// [`live_topics`].
    pub fn serve_live(&mut self, live: std::sync::Arc<tightloop_live::Foxglove>) {
        self.live = Some(live);
    }

    /// Closes the current chunk and hands it to the file: what was recorded so far survives
    /// the supervisor's death (a SIGKILL; not a power cut, for which it would be fsync'ed).
    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.w.flush().map_err(|e| anyhow::anyhow!("{}: {}", self.path.display(), with_causes(&e)))
    }

    fn put(&mut self, topic: usize, at_ns: u64, message: &impl Serialize) -> anyhow::Result<()> {
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[topic],
            sequence: self.sequence[topic],
            log_time: at_ns,
            publish_time: at_ns,
        };
        self.sequence[topic] = self.sequence[topic].wrapping_add(1);
        let bytes = serde_json::to_vec(message)?;
        if let Some(live) = &self.live {
            live.log(topic, at_ns, &bytes);
        }
        self.w
            .write_to_known_channel(&header, &bytes)
            .map_err(|e| anyhow::anyhow!("{}: {}", self.path.display(), with_causes(&e)))
    }

    /// Seconds from the recording's origin, as every message's `t`.
    pub fn t(&self, ns: u64) -> f64 {
        (ns as i128 - self.origin_ns as i128) as f64 / 1e9
    }

    pub fn item(&mut self, item: &Item) -> anyhow::Result<()> {
        match item {
            Item::State(s) => {
                if self.live.is_some() {
                    self.live_q = Some((s.k, s.q, s.start_ns as i64 - s.ideal_ns as i64));
                }
                self.put(STATE, s.published_ns, &Stamped { t: self.t(s.published_ns), sample: s })
            }
            Item::Telemetry(x) => {
                let t = self.t(x.sent_ns);
                // Live only: the cycle this answers, its tracking error e = q - q_d and the
                // plant's wake-up jitter (what a plot cannot take from two topics).
                if let (Some(live), Some((k, q, jitter_ns))) = (&self.live, self.live_q) {
                    // The primary's answer: a standby's would send each cycle twice.
                    if k == x.k && x.sender == tightloop::contract::sender::PRIMARY && live.wanted(LIVE_CYCLE) {
                        let e =
                            json!({"t": t, "k": k, "e": [q[0] - x.q_a[0], q[1] - x.q_a[1]], "jitter_ns": jitter_ns});
                        live.log(LIVE_CYCLE, x.sent_ns, e.to_string().as_bytes());
                    }
                }
                let torque = json!({"t": t, "k": x.k, "tau": [x.tau[0], x.tau[1]], "flags": x.flags});
                self.put(TORQUE, x.sent_ns, &torque)?;
                self.put(TELEMETRY, x.sent_ns, &Stamped { t, sample: x })
            }
            Item::Host(h) => self.put(HOST, h.t_ns, &Stamped { t: self.t(h.t_ns), sample: h }),
            Item::Drill(d) => self.put(
                DRILL,
                d.t_ns.max(self.origin_ns),
                &Stamped { t: self.t(d.t_ns.max(self.origin_ns)), sample: d },
            ),
            Item::Kernel(k) => {
                let at = k.t_ns().max(self.origin_ns);
                self.put(KERNEL, at, &Stamped { t: self.t(at), sample: k })
            }
        }
    }

    pub fn event(&mut self, e: &Value) -> anyhow::Result<()> {
        self.put(EVENTS, e["t_ns"].as_u64().unwrap_or(self.origin_ns), e)
    }

    /// Ends the recording with how the run ended (`/run_end`); a recording without it was
    /// cut off.
    pub fn finish(mut self, end: &Value, at_ns: u64) -> anyhow::Result<()> {
        self.put(RUN_END, at_ns, end)?;
        self.w.finish().map_err(|e| anyhow::anyhow!("{}: {}", self.path.display(), with_causes(&e)))?;
        Ok(())
    }
}

/// What a recording says about its run, beside the samples.
#[derive(Debug, Clone)]
pub struct Recording {
    pub header: Value,
    /// How the run ended (`/run_end`); for a recording cut off, what is known of it:
    /// `truncated`, and `ended_by` saying where the record stops.
    pub end: Value,
    /// Why the recording stops before its `/run_end` (the supervisor killed, the disk full),
    /// where it does. Every complete chunk before the cut has been read (the MCAP tools call
    /// this recovering a file).
    pub truncated: Option<String>,
}

/// A chunk's size before compression, as written.
const CHUNK_BYTES: usize = 4 << 20;
/// The longest record the reader takes: twice a chunk as written.
const RECORD_LENGTH_LIMIT: usize = 2 * CHUNK_BYTES;

/// Reads a run folder's recording, handing every sample to `on_item` in the order it was
/// recorded. A file that is not a recording of this version is refused with one error. One
/// cut short after its header (a supervisor killed, a full disk) is recovered: every
/// complete chunk before the cut is read, and the recording says it was truncated.
pub fn read(dir: &Path, on_item: impl FnMut(Item) -> anyhow::Result<()>) -> anyhow::Result<Recording> {
    read_with_header(dir, |_| Ok(()), on_item)
}

/// As [`read`], with the `/run` header handed to `on_header` before any sample.
pub fn read_with_header(
    dir: &Path,
    on_header: impl FnMut(&Value) -> anyhow::Result<()>,
    on_item: impl FnMut(Item) -> anyhow::Result<()>,
) -> anyhow::Result<Recording> {
    read_all(dir, on_header, on_item, |_| Ok(()))
}

/// As [`read_with_header`], with each `/events` entry's JSON handed to `on_event` in its
/// place among the samples, unparsed (the Python package's `events`).
pub fn read_all(
    dir: &Path,
    on_header: impl FnMut(&Value) -> anyhow::Result<()>,
    on_item: impl FnMut(Item) -> anyhow::Result<()>,
    on_event: impl FnMut(&[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<Recording> {
    if !dir.is_dir() {
        bail!("{}: no such run folder", dir.display());
    }
    let path = dir.join(FILE);
    let mut file = match tightloop::contract::files::open_regular(&path) {
        Ok(file) => file,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => bail!(
            "{}: no {FILE} in this folder (not a run folder, or a run of a tightloop before recordings)",
            dir.display()
        ),
        Err(e) => bail!("{}: {e}", path.display()),
    };
    let mut r = Reading {
        path: &path,
        on_header,
        on_item,
        on_event,
        topics: HashMap::new(),
        header: None,
        end: None,
        messages: 0,
        truncated: None,
    };
    let mut left = file.metadata().map_err(|e| r.bad(e.to_string()))?.len() as usize;
    // A record longer than this is not one this tightloop wrote (its chunks hold 4 MiB, and
    // a message of under 1 KiB may overshoot): a garbage length must be an error, not an
    // allocation of whatever it says. Chunks come whole, and are opened here (`unchunk`):
    // mcap 0.24's own decompression spins for ever on a chunk whose compressed bytes end
    // before its stated size (found by the fuzz harness, docs/fuzzing.md).
    let options = mcap::sans_io::linear_reader::LinearReaderOptions::default()
        .with_record_length_limit(RECORD_LENGTH_LIMIT)
        .with_emit_chunks(true);
    let mut reader = mcap::sans_io::linear_reader::LinearReader::new_with_options(options);
    'file: while let Some(event) = reader.next_event() {
        let event = match event {
            Ok(event) => event,
            Err(e) => {
                r.cut(format!("{e}; truncated?"))?;
                break;
            }
        };
        match event {
            mcap::sans_io::linear_reader::LinearReadEvent::ReadRequest(need) => {
                // 0 bytes is the end of the file, which the reader reports as an error if
                // it comes mid-record (cut off). Never more than the file still holds (and 1
                // at its end, to read the end): a length the bytes claim is not allocated
                // before the bytes are there.
                let n = file.read(reader.insert(need.min(left.max(1)))).map_err(|e| r.bad(e.to_string()))?;
                left = left.saturating_sub(n);
                reader.notify_read(n);
            }
            mcap::sans_io::linear_reader::LinearReadEvent::Record { opcode, data } => {
                let record = match Rec::of(opcode, data) {
                    Ok(record) => record,
                    Err(why) => {
                        r.cut(format!("a bad record ({why})"))?;
                        break;
                    }
                };
                let Rec::Chunk { uncompressed_size, uncompressed_crc, compression, records } = record else {
                    r.record(record)?;
                    continue;
                };
                // The whole chunk is checked before any of its records is handed on: a
                // damaged chunk gives nothing, and the cut comes before it.
                let records = match unchunk(uncompressed_size, uncompressed_crc, compression, records) {
                    Ok(records) => records,
                    Err(why) => {
                        r.cut(why)?;
                        break;
                    }
                };
                let mut rest = &records[..];
                while !rest.is_empty() {
                    let Some((opcode, body, after)) = next_record(rest) else {
                        r.cut("a record cut inside its chunk".into())?;
                        break 'file;
                    };
                    match Rec::of(opcode, body) {
                        Ok(record) => r.record(record)?,
                        Err(why) => {
                            r.cut(format!("a bad record in a chunk ({why})"))?;
                            break 'file;
                        }
                    }
                    rest = after;
                }
            }
        }
    }
    let header = r.header.take().ok_or_else(|| r.bad("no /run header: not a tightloop recording".into()))?;
    let (end, truncated) = match (r.end.take(), r.truncated.take()) {
        // Damage past `/run_end` is in the file's index, which this reader does not need:
        // the run's record is whole.
        (Some(end), _) => (end, None),
        (None, cut) => {
            let why = cut.unwrap_or_else(|| "it ends before /run_end".to_owned());
            let why = format!("the recording {} was cut off before the run ended ({why})", path.display());
            let mut end = serde_json::json!({});
            end["truncated"] = Value::Bool(true);
            end["ended_by"] = Value::String(why.clone());
            (end, Some(why))
        }
    };
    Ok(Recording { header, end, truncated })
}

/// What the reader has learnt of the recording so far, and where its samples go.
struct Reading<'a, H, I, E> {
    path: &'a Path,
    on_header: H,
    on_item: I,
    on_event: E,
    topics: HashMap<u16, usize>,
    header: Option<Value>,
    end: Option<Value>,
    messages: u64,
    truncated: Option<String>,
}

impl<H, I, E> Reading<'_, H, I, E>
where
    H: FnMut(&Value) -> anyhow::Result<()>,
    I: FnMut(Item) -> anyhow::Result<()>,
    E: FnMut(&[u8]) -> anyhow::Result<()>,
{
    fn bad(&self, why: String) -> anyhow::Error {
        anyhow::anyhow!("{}: {why}", self.path.display())
    }

    /// A fault in the file itself: before the header, not a recording; after it, the cut.
    fn cut(&mut self, why: String) -> anyhow::Result<()> {
        match self.header {
            Some(_) => {
                self.truncated = Some(why);
                Ok(())
            }
            None => Err(self.bad(format!("not a readable MCAP file ({why})"))),
        }
    }

    /// One record, from the data section or from inside a chunk.
    fn record(&mut self, record: Rec) -> anyhow::Result<()> {
        match record {
            Rec::Channel { id, topic } => {
                if let Some(i) = TOPICS.iter().position(|t| t.as_bytes() == topic) {
                    self.topics.insert(id, i);
                }
            }
            Rec::Message { channel_id, data } => {
                self.messages += 1;
                let Some(&topic) = self.topics.get(&channel_id) else { return Ok(()) };
                let at = format!("message {} on {}", self.messages, TOPICS[topic]);
                let item = |parsed: serde_json::Result<Item>| parsed.map_err(|e| self.bad(format!("{at}: {e}")));
                match topic {
                    RUN => {
                        let h: Value = parse(data).map_err(|e| self.bad(format!("{at}: {e}")))?;
                        check_version(&h).map_err(|e| self.bad(e.to_string()))?;
                        (self.on_header)(&h)?;
                        self.header = Some(h);
                    }
                    RUN_END => self.end = Some(parse(data).map_err(|e| self.bad(format!("{at}: {e}")))?),
                    EVENTS if self.header.is_some() => (self.on_event)(data)?,
                    STATE | TELEMETRY | HOST | DRILL | KERNEL if self.header.is_none() => {
                        bail!(self.bad("samples before the /run header: not a tightloop recording".into()))
                    }
                    STATE | TELEMETRY | HOST | DRILL | KERNEL => {
                        let parsed = match topic {
                            STATE => parse(data).map(Item::State),
                            TELEMETRY => parse(data).map(Item::Telemetry),
                            HOST => parse(data).map(Item::Host),
                            DRILL => parse(data).map(Item::Drill),
                            _ => parse(data).map(Item::Kernel),
                        };
                        let it = item(parsed)?;
                        (self.on_item)(it)?
                    }
                    _ => {}
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// The three records the reader uses, read by hand (MCAP's layout, little-endian): mcap's own
/// parser reserves what a string's length field says before it checks it against the record.
#[derive(Debug, PartialEq, Eq)]
enum Rec<'a> {
    Channel {
        id: u16,
        topic: &'a [u8],
    },
    Message {
        channel_id: u16,
        data: &'a [u8],
    },
    Chunk {
        uncompressed_size: u64,
        uncompressed_crc: u32,
        compression: &'a [u8],
        records: &'a [u8],
    },
    /// Any other record: the header, schemas, indexes, statistics, the footer.
    Other,
}

/// A little-endian reader over one record's body that says which field ran past its end.
struct Body<'a>(&'a [u8]);

impl<'a> Body<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        if n > self.0.len() {
            return Err(format!("{what} runs past the record's end"));
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Ok(head)
    }
    fn u16(&mut self, what: &str) -> Result<u16, String> {
        Ok(u16::from_le_bytes(self.take(2, what)?.try_into().expect("2 bytes")))
    }
    fn u32(&mut self, what: &str) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    fn u64(&mut self, what: &str) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }
    /// A string or bytes with a u32 length first.
    fn text(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u32(what)? as usize;
        self.take(n, what)
    }
}

impl<'a> Rec<'a> {
    fn of(opcode: u8, body: &'a [u8]) -> Result<Self, String> {
        use mcap::records::op;
        let mut b = Body(body);
        Ok(match opcode {
            op::CHANNEL => {
                let id = b.u16("a channel's id")?;
                b.u16("a channel's schema id")?;
                Rec::Channel { id, topic: b.text("a channel's topic")? }
            }
            op::MESSAGE => {
                let channel_id = b.u16("a message's channel")?;
                b.take(4 + 8 + 8, "a message's sequence and times")?;
                Rec::Message { channel_id, data: b.0 }
            }
            op::CHUNK => {
                b.take(16, "a chunk's times")?;
                let uncompressed_size = b.u64("a chunk's size")?;
                let uncompressed_crc = b.u32("a chunk's CRC")?;
                let compression = b.text("a chunk's compression")?;
                let n = usize::try_from(b.u64("a chunk's length")?).unwrap_or(usize::MAX);
                Rec::Chunk {
                    uncompressed_size,
                    uncompressed_crc,
                    compression,
                    records: b.take(n, "a chunk's records")?,
                }
            }
            _ => Rec::Other,
        })
    }
}

/// A chunk's records, decompressed and checked against the size and the CRC it states.
fn unchunk(size: u64, crc: u32, compression: &[u8], data: &[u8]) -> Result<Vec<u8>, String> {
    let size = usize::try_from(size)
        .ok()
        .filter(|&n| n <= RECORD_LENGTH_LIMIT)
        .ok_or_else(|| format!("a chunk that says it holds {size} bytes"))?;
    let records = match compression {
        b"" => data.to_vec(),
        b"zstd" => zstd::bulk::decompress(data, size).map_err(|e| format!("a chunk that does not decompress ({e})"))?,
        other => {
            return Err(format!(
                "a chunk compressed with `{}`, which this tightloop does not write",
                String::from_utf8_lossy(other)
            ))
        }
    };
    if records.len() != size {
        return Err(format!("a chunk of {} bytes that says it holds {size}", records.len()));
    }
    if crc != 0 && crc32fast::hash(&records) != crc {
        return Err("a chunk whose CRC does not match its bytes".into());
    }
    Ok(records)
}

/// The record at the start of `bytes` (opcode, 8-byte length, body) and what follows it,
/// or None where the bytes end inside it.
fn next_record(bytes: &[u8]) -> Option<(u8, &[u8], &[u8])> {
    let (&opcode, rest) = bytes.split_first()?;
    let (len, rest) = rest.split_first_chunk::<8>()?;
    let len = usize::try_from(u64::from_le_bytes(*len)).ok()?;
    (len <= rest.len()).then(|| (opcode, &rest[..len], &rest[len..]))
}

/// An error and what caused it, as one line: mcap's I/O error says only "I/O error from
/// writing"; its cause says "No space left on device".
fn with_causes(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        text = format!("{text}: {c}");
        cause = c.source();
    }
    text
}

fn parse<T: serde::de::DeserializeOwned>(data: &[u8]) -> serde_json::Result<T> {
    serde_json::from_slice(data)
}

fn check_version(header: &Value) -> anyhow::Result<()> {
    let version = header["recording_version"].as_u64();
    if !version.is_some_and(|v| (OLDEST_READABLE_VERSION..=RECORDING_VERSION).contains(&v)) {
        bail!(
            "a recording of version {} (written by tightloop {}); this tightloop reads versions {OLDEST_READABLE_VERSION} to {RECORDING_VERSION}",
            version.map_or("unknown".into(), |v| v.to_string()),
            header["tightloop_version"].as_str().unwrap_or("?")
        );
    }
    Ok(())
}
