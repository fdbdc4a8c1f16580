//! `tightloop._native`: what the Python package runs in Rust.
//!
//! - The three programs (`tightloop`, `tightloop-plant`, `tightloop-controller`) as functions
//!   over a command line, for the console scripts pip installs: the same code and flags as
//!   the binaries.
//! - [`run_driver`]: a plant whose device is a Python object, on the Rust plant runtime. The
//!   session, pacing, hold, trip, skips, FINAL, RELEASE, standby and the safe stop stay in
//!   Rust; the interpreter is entered only for the callbacks.
//! - [`Stream`] and [`analyse`]: a run's recording read as column batches (numpy arrays on
//!   the Python side), in constant memory, and its report rebuilt by the same accounting.

use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Mutex;

use clap::Parser;
use hdrhistogram::Histogram;
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList, PyTuple};
use tightloop::contract::monotonic_ns;
use tightloop::contract::session::Session;
use tightloop::realtime::CountingAllocator;
use tightloop_driver::{Driver, DriverArgs, DriverError, JointState};
use tightloop_record::measure::{histogram, percentiles};
use tightloop_run::recording::{self, Item};

// The steady-loop check counts the Rust side's allocations (Python's own go elsewhere).
#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// Which program a console script is.
#[pyclass(eq, eq_int, frozen, module = "tightloop._native")]
#[derive(Clone, Copy, PartialEq, Eq)]
enum Program {
    Tightloop,
    Plant,
    Controller,
}

/// Runs `program` over `argv` (`argv[0]` its name) with the interpreter released, launching
/// the loop's processes from `programs` (the folder of the console scripts). Its exit status.
#[pyfunction]
#[pyo3(signature = (program, argv, programs=None))]
fn main(py: Python<'_>, program: Program, argv: Vec<String>, programs: Option<PathBuf>) -> u8 {
    if let Some(dir) = programs {
        tightloop_run::launch::launch_from(dir);
    }
    py.detach(|| match program {
        Program::Tightloop => supervisor::main(argv),
        Program::Plant => plant::process::main(argv, Some(CountingAllocator::count)),
        Program::Controller => controller::process::main(argv),
    })
}

/// The callbacks of a Python driver object, as a [`Driver`].
struct PyDriver {
    device: Py<PyAny>,
    /// `tightloop.Refused`: a refusal, not a fault.
    refused: Py<PyAny>,
    /// What each cycle's `read` and `write` cost the loop, interpreter entry and conversions
    /// included, ns (the histograms are made before the loop: recording allocates nothing).
    read_ns: Histogram<u64>,
    write_ns: Histogram<u64>,
}

impl PyDriver {
    /// Calls `method` with `args`, turning an exception into the driver's error.
    fn call<T>(
        &self,
        method: &str,
        args: impl for<'py> FnOnce(Python<'py>) -> PyResult<Bound<'py, PyTuple>>,
        extract: impl for<'py> FnOnce(&Bound<'py, PyAny>) -> PyResult<T>,
    ) -> Result<T, DriverError> {
        Python::attach(|py| {
            let result = args(py).and_then(|args| self.device.bind(py).call_method1(method, args));
            result
                .and_then(|value| {
                    extract(&value).map_err(|e| {
                        let text = format!("{method}() returned {}: {e}", short_repr(&value));
                        PyValueError::new_err(text)
                    })
                })
                .map_err(|e| self.driver_error(py, method, e))
        })
    }

    fn driver_error(&self, py: Python<'_>, method: &str, e: PyErr) -> DriverError {
        let value = e.value(py);
        if value.is_instance(self.refused.bind(py)).unwrap_or(false) {
            return DriverError::Refused(value.str().map(|s| s.to_string()).unwrap_or_default());
        }
        let text = format!("{method}() raised: {}", traceback_text(py, &e));
        eprintln!("{text}");
        if e.is_instance_of::<pyo3::exceptions::PyTimeoutError>(py) {
            DriverError::Timeout(text)
        } else if e.is_instance_of::<PyOSError>(py) {
            DriverError::Io(text)
        } else {
            DriverError::Fault(text)
        }
    }
}

fn short_repr(value: &Bound<'_, PyAny>) -> String {
    let text = value.repr().map(|r| r.to_string()).unwrap_or_else(|_| "?".into());
    if text.chars().count() > 80 {
        format!("{}…", text.chars().take(80).collect::<String>())
    } else {
        text
    }
}

fn joint_state(value: &Bound<'_, PyAny>) -> PyResult<JointState> {
    let (q, dq): ([f64; 2], [f64; 2]) = value.extract().map_err(|_| {
        PyValueError::new_err("expected (q, dq): two pairs of floats, joint angles in rad and rates in rad/s")
    })?;
    Ok(JointState { q, dq })
}

fn no_args(py: Python<'_>) -> PyResult<Bound<'_, PyTuple>> {
    Ok(PyTuple::empty(py))
}

fn session_dict<'py>(py: Python<'py>, s: &Session) -> PyResult<Bound<'py, PyTuple>> {
    let d = PyDict::new(py);
    d.set_item("session_id", s.session_id)?;
    d.set_item("contract_version", s.contract_version)?;
    d.set_item("period_ns", s.period_ns)?;
    d.set_item("rate_hz", s.period_hz())?;
    d.set_item("cycles", s.cycles)?;
    d.set_item("trip_after_misses", s.trip_after_misses)?;
    d.set_item("torque_limit", s.torque_limit)?;
    d.set_item("q0", s.q0)?;
    d.set_item("dq0", s.dq0)?;
    d.set_item("q0_tolerance", s.q0_tolerance)?;
    d.set_item("initial_case", s.initial_case)?;
    let schedule: Vec<(u64, u32)> = s.switches().iter().map(|c| (c.from_k, c.case)).collect();
    d.set_item("schedule", schedule)?;
    d.set_item("takeover_after_misses", s.takeover_after_misses)?;
    d.set_item("scenario_hash", s.scenario_hash)?;
    PyTuple::new(py, [d])
}

impl Driver for PyDriver {
    fn configure(&mut self, session: &Session) -> Result<(), DriverError> {
        let session = *session;
        self.call("configure", move |py| session_dict(py, &session), |_| Ok(()))
    }

    fn position(&mut self) -> Result<JointState, DriverError> {
        self.call("position", no_args, joint_state)
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        self.call("activate", no_args, |_| Ok(()))
    }

    fn read(&mut self) -> Result<JointState, DriverError> {
        let start = monotonic_ns();
        let state = self.call("read", no_args, joint_state);
        let _ = self.read_ns.record(monotonic_ns().saturating_sub(start).max(1));
        state
    }

    fn write(&mut self, tau: [f64; 2]) -> Result<(), DriverError> {
        let start = monotonic_ns();
        let written = self.call("write", move |py| PyTuple::new(py, [PyTuple::new(py, tau)?]), |_| Ok(()));
        let _ = self.write_ns.record(monotonic_ns().saturating_sub(start).max(1));
        written
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.call("deactivate", no_args, |_| Ok(()))
    }

    fn safe_stop(&mut self) {
        // It must not fail: an exception is printed and the stop goes on.
        let _ = self.call("safe_stop", no_args, |_| Ok(()));
    }
}

/// SIGINT's and SIGTERM's handling, put back after a run: the runtime takes them to stop
/// safely, and the interpreter's own (KeyboardInterrupt) returns afterwards.
struct SavedSignals([(libc::c_int, libc::sigaction); 2]);

impl SavedSignals {
    fn save() -> Self {
        // SAFETY: sigaction with a null new action only reads the current one.
        Self([libc::SIGINT, libc::SIGTERM].map(|signal| unsafe {
            let mut old: libc::sigaction = std::mem::zeroed();
            libc::sigaction(signal, std::ptr::null(), &mut old);
            (signal, old)
        }))
    }
}

impl Drop for SavedSignals {
    fn drop(&mut self) {
        for (signal, old) in &self.0 {
            // SAFETY: restores an action read by `save`.
            unsafe { libc::sigaction(*signal, old, std::ptr::null_mut()) };
        }
    }
}

/// A command line as parsed: the arguments, None after `--help` (printed), or a `ValueError`
/// that names what is wrong.
fn arguments<A>(parsed: Result<A, clap::Error>) -> PyResult<Option<A>> {
    match parsed {
        Ok(args) => Ok(Some(args)),
        Err(e) if e.exit_code() == 0 => {
            print!("{}", e.render());
            Ok(None)
        }
        Err(e) => Err(PyValueError::new_err(e.render().to_string())),
    }
}

/// Runs `device` (a `tightloop.Driver`) as a plant under the contract, with the command line
/// of every tightloop plant in `argv` (`argv[0]` the program's name). Returns the exit status
/// (0 done, 3 trip or fault, 1 error, 2 bad arguments) and the outcome as JSON, or the error.
#[pyfunction]
fn run_driver(
    py: Python<'_>,
    device: Py<PyAny>,
    argv: Vec<String>,
    refused: Py<PyAny>,
) -> PyResult<(u8, Option<String>, Option<String>)> {
    let Some(args) = arguments(DriverArgs::try_parse_from(&argv))? else { return Ok((0, None, None)) };
    let role = argv.first().map_or("python-plant", |s| s.as_str()).to_owned();
    let mut driver = PyDriver { device, refused, read_ns: histogram(), write_ns: histogram() };
    let _saved = SavedSignals::save();
    let (exit, result) = py.detach(|| tightloop_driver::run_to_outcome(&role, &mut driver, &args));
    match result {
        Ok(outcome) => {
            let mut json = serde_json::to_value(&outcome).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
            json["callback_ns"] = serde_json::json!({
                "read": percentiles(&driver.read_ns),
                "write": percentiles(&driver.write_ns),
            });
            Ok((exit.code(), Some(json.to_string()), None))
        }
        Err(e) => Ok((exit.code(), None, Some(e.to_string()))),
    }
}

/// A Python law object (`tightloop.Law`) as a [`controller::law::ControlLaw`].
struct PyLaw {
    law: Py<PyAny>,
    name: String,
    /// `tightloop.Refused`: a refusal of the run, in its words.
    refused: Py<PyAny>,
}

/// An exception's traceback as Python prints it (it names the line that failed), after the
/// exception itself: a report that bounds the text keeps what was raised.
fn traceback_text(py: Python<'_>, e: &PyErr) -> String {
    let traceback = py
        .import("traceback")
        .and_then(|tb| tb.call_method1("format_exception", (e.get_type(py), e.value(py), e.traceback(py))))
        .and_then(|lines| lines.extract::<Vec<String>>())
        .map(|lines| lines.concat().trim_end().to_owned())
        .unwrap_or_default();
    format!("{e}; {traceback}")
}

impl controller::law::ControlLaw for PyLaw {
    fn name(&self) -> &str {
        &self.name
    }

    fn configure(&mut self, setup: &controller::law::LawSetup) -> Result<(), String> {
        Python::attach(|py| {
            let d = PyDict::new(py);
            let fill = || -> PyResult<()> {
                d.set_item("rate_hz", setup.rate_hz)?;
                d.set_item("period_s", setup.period_s)?;
                d.set_item("cycles", setup.cycles)?;
                d.set_item("torque_limit", <[f64; 2]>::from(setup.torque_limit))?;
                Ok(())
            };
            fill().and_then(|()| self.law.bind(py).call_method1("configure", (d,))).map(|_| ()).map_err(|e| {
                if e.value(py).is_instance(self.refused.bind(py)).unwrap_or(false) {
                    e.value(py).str().map(|s| s.to_string()).unwrap_or_default()
                } else {
                    format!("configure() raised: {}", traceback_text(py, &e))
                }
            })
        })
    }

    fn torque(&mut self, x: &controller::law::LawInput) -> Result<controller::law::LawOutput, String> {
        let m = x.model.m;
        let pair = |v: tightloop::Vec2| (v[0], v[1]);
        Python::attach(|py| {
            let args = (
                x.k,
                x.t,
                x.dt,
                pair(x.q),
                pair(x.dq),
                (pair(x.target.q), pair(x.target.dq), pair(x.target.ddq)),
                ((m[(0, 0)], m[(0, 1)]), (m[(1, 0)], m[(1, 1)])),
                pair(x.model.c_dq),
                pair(x.model.g),
            );
            let value = self
                .law
                .bind(py)
                .call_method1("_tightloop_torque", args)
                .map_err(|e| format!("torque() raised: {}", traceback_text(py, &e)))?;
            let (a, b): (f64, f64) = value
                .extract()
                .map_err(|_| format!("torque() returned {}: expected two torques (N m)", short_repr(&value)))?;
            Ok(controller::law::LawOutput::torque(tightloop::Vec2::new(a, b)))
        })
    }
}

/// Runs `law` (a `tightloop.Law`) as a controller under the contract, with the command line
/// of every tightloop controller in `argv` (`argv[0]` the program's name). The exit status (0
/// the run ended, 1 it could not run, 2 bad arguments).
#[pyfunction]
fn run_law(py: Python<'_>, law: Py<PyAny>, name: String, argv: Vec<String>, refused: Py<PyAny>) -> PyResult<u8> {
    let Some(args) = arguments(controller::ControllerArgs::try_parse_from(&argv))? else { return Ok(0) };
    let law = PyLaw { law, name, refused };
    let _saved = SavedSignals::save();
    Ok(py.detach(|| controller::run(law, &args)))
}

/// One column of a batch.
enum Column {
    F64(Vec<f64>),
    U64(Vec<u64>),
    Text(Vec<String>),
}

impl Column {
    fn to_python<'py>(&self, py: Python<'py>) -> PyResult<(&'static str, Bound<'py, PyAny>)> {
        Ok(match self {
            Column::F64(v) => {
                ("<f8", PyBytes::new(py, &v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>()).into_any())
            }
            Column::U64(v) => {
                ("<u8", PyBytes::new(py, &v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<_>>()).into_any())
            }
            Column::Text(v) => ("str", PyList::new(py, v)?.into_any()),
        })
    }
}

/// Rows of one stream, column by column.
struct Batch {
    names: Vec<String>,
    columns: Vec<Column>,
}

/// The streams a recording holds, and the tables its accounting writes.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Topic {
    State,
    Telemetry,
    Host,
    Events,
}

impl Topic {
    fn of(name: &str) -> PyResult<Self> {
        Ok(match name {
            "state" => Topic::State,
            "telemetry" => Topic::Telemetry,
            "host" => Topic::Host,
            "events" => Topic::Events,
            other => {
                return Err(PyValueError::new_err(format!(
                    "no stream {other:?} in a recording: state, telemetry, host or events"
                )))
            }
        })
    }
}

/// Fills a batch from samples of one kind: each field a column, a pair two (`q1`, `q2`).
struct Filler {
    names: Vec<String>,
    columns: Vec<Column>,
    rows: usize,
}

impl Filler {
    fn new() -> Self {
        Self { names: Vec::new(), columns: Vec::new(), rows: 0 }
    }

    /// The column `i` of the row being filled, made on the first row.
    fn slot(&mut self, i: usize, name: &str, make: fn() -> Column) -> &mut Column {
        if self.columns.len() == i {
            self.names.push(name.to_owned());
            self.columns.push(make());
        }
        &mut self.columns[i]
    }

    fn row(&mut self) -> Row<'_> {
        self.rows += 1;
        Row { filler: self, i: 0 }
    }

    /// Empties every column, keeping them.
    fn clear(&mut self) {
        self.rows = 0;
        for column in &mut self.columns {
            match column {
                Column::F64(v) => v.clear(),
                Column::U64(v) => v.clear(),
                Column::Text(v) => v.clear(),
            }
        }
    }

    fn take(&mut self) -> Batch {
        self.rows = 0;
        Batch { names: std::mem::take(&mut self.names), columns: std::mem::take(&mut self.columns) }
    }
}

struct Row<'a> {
    filler: &'a mut Filler,
    i: usize,
}

impl Row<'_> {
    fn u(&mut self, name: &str, v: u64) -> &mut Self {
        if let Column::U64(c) = self.filler.slot(self.i, name, || Column::U64(Vec::new())) {
            c.push(v);
        }
        self.i += 1;
        self
    }

    fn f(&mut self, name: &str, v: f64) -> &mut Self {
        if let Column::F64(c) = self.filler.slot(self.i, name, || Column::F64(Vec::new())) {
            c.push(v);
        }
        self.i += 1;
        self
    }

    fn pair(&mut self, name: &str, v: [f64; 2]) -> &mut Self {
        self.f(&format!("{name}1"), v[0]).f(&format!("{name}2"), v[1])
    }

    fn upair(&mut self, name: &str, v: [u64; 2]) -> &mut Self {
        self.u(&format!("{name}1"), v[0]).u(&format!("{name}2"), v[1])
    }

    fn text(&mut self, name: &str, v: String) -> &mut Self {
        if let Column::Text(c) = self.filler.slot(self.i, name, || Column::Text(Vec::new())) {
            c.push(v);
        }
        self.i += 1;
        self
    }
}

fn fill(filler: &mut Filler, item: &Item) {
    match item {
        Item::State(s) => {
            filler
                .row()
                .u("k", s.k)
                .u("published_ns", s.published_ns)
                .u("ideal_ns", s.ideal_ns)
                .u("start_ns", s.start_ns)
                .pair("q", s.q)
                .pair("dq", s.dq)
                .pair("tau_applied", s.tau_applied)
                .pair("F", s.uncertainty)
                .u("misses", s.misses)
                .u("skipped", s.skipped)
                .u("torque_sent_ns", s.torque_sent_ns)
                .u("torque_taken_ns", s.torque_taken_ns)
                .u("wait_gap_ns", s.wait_gap_ns)
                .u("misses_in_row", u64::from(s.misses_in_row))
                .u("flags", u64::from(s.flags))
                .u("case", u64::from(s.case))
                .u("skipped_before", u64::from(s.skipped_before))
                .u("callback_ns", s.callback_ns);
        }
        Item::Telemetry(t) => {
            filler
                .row()
                .u("k", t.k)
                .u("state_ns", t.state_ns)
                .u("received_ns", t.received_ns)
                .u("sent_ns", t.sent_ns)
                .u("compute_ns", t.compute_ns)
                .pair("tau", t.tau)
                .pair("qa", t.q_a)
                .pair("dqa", t.dq_a)
                .pair("s", t.s)
                .pair("m0hat", t.adaptive_bound)
                .pair("kphat", t.kp_hat)
                .pair("kdhat", t.kd_hat)
                .u("wait_gap_ns", t.wait_gap_ns)
                .u("flags", u64::from(t.flags))
                .u("sender", u64::from(t.sender));
        }
        Item::Host(h) => {
            filler.row().u("t_ns", h.t_ns).upair("steal_ns", h.steal_ns).upair("runq_wait_ns", h.runq_wait_ns);
        }
        Item::Drill(_) | Item::Kernel(_) => {}
    }
}

fn wants(topic: Topic, item: &Item) -> bool {
    matches!(
        (topic, item),
        (Topic::State, Item::State(_)) | (Topic::Telemetry, Item::Telemetry(_)) | (Topic::Host, Item::Host(_))
    )
}

type Sent = Result<Batch, String>;

/// Streams one topic of a recording as batches of `rows` rows, read on a thread of its own
/// two batches ahead: the file is read once, and never held whole.
#[pyclass(module = "tightloop._native")]
struct Stream {
    batches: Mutex<Option<Receiver<Sent>>>,
}

/// Sends the batch once it is full; whether it did. An error once the reader has gone ends
/// the reading.
fn send_full(tx: &SyncSender<Sent>, filler: &mut Filler, rows: usize) -> anyhow::Result<bool> {
    if filler.rows < rows {
        return Ok(false);
    }
    tx.send(Ok(filler.take())).map_err(|_| anyhow::anyhow!("the reader was dropped"))?;
    Ok(true)
}

#[pymethods]
impl Stream {
    #[new]
    fn new(dir: PathBuf, topic: &str, rows: usize) -> PyResult<Self> {
        let topic = Topic::of(topic)?;
        let rows = rows.max(1);
        let (tx, rx) = sync_channel::<Sent>(2);
        std::thread::Builder::new()
            .name("tightloop-read".into())
            .spawn(move || read_stream(&dir, topic, rows, &tx))
            .map_err(|e| PyOSError::new_err(e.to_string()))?;
        Ok(Self { batches: Mutex::new(Some(rx)) })
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    /// The next batch: a list of (name, dtype, bytes or list of str); StopIteration at the end.
    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyList>>> {
        // The lock is taken with the interpreter released: a second thread waiting on it must
        // not hold the interpreter that this one needs back.
        let received = py.detach(|| {
            let mut guard = self.batches.lock().map_err(|_| "the stream's lock was poisoned".to_owned())?;
            let Some(rx) = guard.as_ref() else { return Ok(None) };
            match rx.recv() {
                Ok(Ok(batch)) => Ok(Some(batch)),
                Ok(Err(e)) => {
                    *guard = None;
                    Err(e)
                }
                Err(_) => {
                    *guard = None;
                    Ok(None)
                }
            }
        });
        match received {
            Ok(Some(batch)) => batch_to_python(py, batch).map(Some),
            Ok(None) => Ok(None),
            Err(e) => Err(PyOSError::new_err(e)),
        }
    }
}

/// The reading thread of a [`Stream`]: batches go out as they fill, then the last one. A
/// stream with no sample at all still sends its columns, empty, so that its array has fields.
fn read_stream(dir: &std::path::Path, topic: Topic, rows: usize, tx: &SyncSender<Sent>) {
    let mut filler = Filler::new();
    let mut events = Filler::new();
    let sent = std::cell::Cell::new(false);
    let result = recording::read_all(
        dir,
        |_| Ok(()),
        |item| {
            if wants(topic, &item) {
                fill(&mut filler, &item);
                sent.set(sent.get() | send_full(tx, &mut filler, rows)?);
            }
            Ok(())
        },
        |data| {
            if topic == Topic::Events {
                fill_event(&mut events, &serde_json::from_slice(data).unwrap_or_default());
                sent.set(sent.get() | send_full(tx, &mut events, rows)?);
            }
            Ok(())
        },
    );
    let mut last = if topic == Topic::Events { events } else { filler };
    if last.rows > 0 || !sent.get() {
        if last.rows == 0 {
            // One row of defaults makes the columns; it is taken out again.
            match topic {
                Topic::State => fill(&mut last, &Item::State(Default::default())),
                Topic::Telemetry => fill(&mut last, &Item::Telemetry(Default::default())),
                Topic::Host => fill(&mut last, &Item::Host(Default::default())),
                Topic::Events => fill_event(&mut last, &serde_json::Value::Null),
            }
            last.clear();
        }
        let _ = tx.send(Ok(last.take()));
    }
    if let Err(e) = result {
        let _ = tx.send(Err(format!("{e:#}")));
    }
}

fn fill_event(filler: &mut Filler, event: &serde_json::Value) {
    filler
        .row()
        .u("t_ns", event["t_ns"].as_u64().unwrap_or(0))
        .text("process", event["process"].as_str().unwrap_or("").to_owned())
        .text("level", event["level"].as_str().unwrap_or("").to_owned())
        .text("event", event["event"].as_str().unwrap_or("").to_owned())
        .text("json", event.to_string());
}

/// The run in `dir` through this tightloop's accounting: its report (JSON), with trace.csv
/// and outcomes.csv written into `scratch`. The recording is streamed; a truncated one is
/// accounted as far as it goes and says so.
#[pyfunction]
fn analyse(py: Python<'_>, dir: PathBuf, scratch: PathBuf) -> PyResult<String> {
    py.detach(|| tightloop_run::rebuild::report_of(&dir, &scratch))
        .map(|report| report.to_string())
        .map_err(|e| PyOSError::new_err(format!("{e:#}")))
}

/// trace.csv or outcomes.csv as batches of `rows` rows, read line by line: numbers as f8 or
/// u8 by column, text as str.
#[pyclass(module = "tightloop._native")]
struct Table {
    lines: Mutex<(std::io::Lines<std::io::BufReader<std::fs::File>>, usize)>,
    path: PathBuf,
    header: Vec<String>,
    rows: usize,
}

#[pymethods]
impl Table {
    #[new]
    fn new(path: PathBuf, rows: usize) -> PyResult<Self> {
        use std::io::BufRead;
        let file = std::fs::File::open(&path).map_err(|e| PyOSError::new_err(format!("{}: {e}", path.display())))?;
        let mut lines = std::io::BufReader::new(file).lines();
        let header = match lines.next() {
            Some(Ok(line)) => line.split(',').map(str::to_owned).collect(),
            _ => return Err(PyValueError::new_err(format!("{}: no header line", path.display()))),
        };
        Ok(Self { lines: Mutex::new((lines, 1)), path, header, rows: rows.max(1) })
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyList>>> {
        // Read with the interpreter released (and the lock taken without it).
        let batch = py.detach(|| self.next_rows())?;
        match batch {
            Some(batch) => batch_to_python(py, batch).map(Some),
            None => Ok(None),
        }
    }
}

impl Table {
    fn next_rows(&self) -> PyResult<Option<Batch>> {
        let mut guard = self.lines.lock().map_err(|_| PyRuntimeError::new_err("the table's lock was poisoned"))?;
        let (lines, line_no) = &mut *guard;
        let mut filler = Filler::new();
        while filler.rows < self.rows {
            let Some(line) = lines.next() else { break };
            let line = line.map_err(|e| PyOSError::new_err(format!("{}: {e}", self.path.display())))?;
            *line_no += 1;
            let mut row = filler.row();
            for (name, field) in self.header.iter().zip(line.split(',')) {
                match Self::kind(name) {
                    'S' => row.text(name, field.to_owned()),
                    'U' => row.u(name, field.parse().map_err(|_| bad_field(&self.path, *line_no, name, field))?),
                    _ if field.is_empty() => row.f(name, f64::NAN),
                    _ => row.f(name, field.parse().map_err(|_| bad_field(&self.path, *line_no, name, field))?),
                };
            }
        }
        if filler.rows > 0 {
            return Ok(Some(filler.take()));
        }
        if *line_no == 1 {
            // A table with no rows still gives its columns, once.
            *line_no += 1;
            let mut row = filler.row();
            for name in &self.header {
                match Self::kind(name) {
                    'S' => row.text(name, String::new()),
                    'U' => row.u(name, 0),
                    _ => row.f(name, 0.0),
                };
            }
            filler.clear();
            return Ok(Some(filler.take()));
        }
        Ok(None)
    }

    /// A column's type by its name: text, unsigned, or (the rest) float.
    fn kind(name: &str) -> char {
        match name {
            "outcome" | "cause" => 'S',
            "k" | "lateness_ns" | "clamped" | "answered" => 'U',
            _ => 'F',
        }
    }
}

fn bad_field(path: &std::path::Path, line: usize, name: &str, field: &str) -> PyErr {
    PyValueError::new_err(format!("{}:{line}: {name} = {field:?} is not a number", path.display()))
}

fn batch_to_python(py: Python<'_>, batch: Batch) -> PyResult<Bound<'_, PyList>> {
    let out = PyList::empty(py);
    for (name, column) in batch.names.iter().zip(&batch.columns) {
        let (dtype, data) = column.to_python(py)?;
        out.append((name, dtype, data))?;
    }
    Ok(out)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Program>()?;
    m.add_class::<Stream>()?;
    m.add_function(wrap_pyfunction!(main, m)?)?;
    m.add_function(wrap_pyfunction!(run_driver, m)?)?;
    m.add_function(wrap_pyfunction!(run_law, m)?)?;
    m.add_function(wrap_pyfunction!(analyse, m)?)?;
    m.add_class::<Table>()?;
    m.add("CONTRACT_VERSION", tightloop::contract::session::CONTRACT_VERSION)?;
    Ok(())
}
