//! A control law written in C: its callbacks run on the controller runtime, the one the
//! paper's laws run on (`tl_run_controller`).

use std::ffi::{c_char, c_int, c_void, CStr};
use std::panic::{catch_unwind, AssertUnwindSafe};

use controller::law::{ControlLaw, LawInput, LawOutput, LawSetup};

use crate::{failure, fresh, TL_REASON_LEN};

/// What a law is told once, before the first cycle.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct tl_law_setup {
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// Control period, s.
    pub period_s: f64,
    /// Cycles in the run.
    pub cycles: u64,
    /// The actuators' torque limit per joint, N m: the runtime clamps the law's torque to it.
    pub torque_limit: [f64; 2],
}

/// One cycle's input, computed by the runtime before the law is called.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct tl_law_input {
    /// The cycle, and its time k × period (s), and the period (s).
    pub k: u64,
    pub t: f64,
    pub dt: f64,
    /// The measured active joint angles (rad) and rates (rad/s); always finite.
    pub q: [f64; 2],
    pub dq: [f64; 2],
    /// The reference q_d, q̇_d, q̈_d at t.
    pub q_d: [f64; 2],
    pub dq_d: [f64; 2],
    pub ddq_d: [f64; 2],
    /// The nominal model at (q, q̇): the inertia matrix M(q), row by row (m[0] m[1] / m[2]
    /// m[3]), the Coriolis and centrifugal torques C(q, q̇) q̇, and gravity G(q).
    pub m: [f64; 4],
    pub c_dq: [f64; 2],
    pub g: [f64; 2],
}

/// A control law, as callbacks. `user` is passed back to each; `name` (NUL-terminated,
/// required) is how the report names the law; `torque` is required, `configure` may be NULL.
///
/// Callbacks return 0 for success and anything else for failure; before failing, a callback
/// may call `tl_law_error` with a text, which then names the fault in the run's report.
#[repr(C)]
pub struct tl_law {
    pub user: *mut c_void,
    pub name: *const c_char,
    /// Takes the run, or refuses it: nonzero, with a NUL-terminated reason written into
    /// `reason` (room for `TL_REASON_LEN` bytes). NULL: every run is taken.
    pub configure: Option<extern "C" fn(user: *mut c_void, setup: *const tl_law_setup, reason: *mut c_char) -> c_int>,
    /// Writes the two torques (N m, before the clamp) for one cycle into `tau`. A failure, or
    /// a torque that is not finite, is a controller fault of this cycle: the plant holds.
    pub torque: Option<extern "C" fn(user: *mut c_void, input: *const tl_law_input, tau: *mut f64) -> c_int>,
}

/// Names why the law callback about to return failure failed (a NUL-terminated text; NULL
/// is ignored). Call it from inside a callback.
#[no_mangle]
pub extern "C" fn tl_law_error(text: *const c_char) {
    crate::tl_driver_error(text);
}

/// The C callbacks as a [`ControlLaw`].
struct Callbacks {
    user: *mut c_void,
    name: String,
    configure: Option<extern "C" fn(*mut c_void, *const tl_law_setup, *mut c_char) -> c_int>,
    torque: extern "C" fn(*mut c_void, *const tl_law_input, *mut f64) -> c_int,
}

impl ControlLaw for Callbacks {
    fn name(&self) -> &str {
        &self.name
    }

    fn configure(&mut self, setup: &LawSetup) -> Result<(), String> {
        let Some(configure) = self.configure else { return Ok(()) };
        let c = tl_law_setup {
            rate_hz: setup.rate_hz,
            period_s: setup.period_s,
            cycles: setup.cycles,
            torque_limit: setup.torque_limit.into(),
        };
        let mut reason = [0 as c_char; TL_REASON_LEN];
        fresh();
        match configure(self.user, &c, reason.as_mut_ptr()) {
            0 => Ok(()),
            code => {
                reason[TL_REASON_LEN - 1] = 0;
                // SAFETY: NUL-terminated above, within the buffer.
                let text = unsafe { CStr::from_ptr(reason.as_ptr()) }.to_string_lossy().into_owned();
                Err(if text.is_empty() { failure("configure", code) } else { text })
            }
        }
    }

    fn torque(&mut self, x: &LawInput) -> Result<LawOutput, String> {
        let m = x.model.m;
        let input = tl_law_input {
            k: x.k,
            t: x.t,
            dt: x.dt,
            q: x.q.into(),
            dq: x.dq.into(),
            q_d: x.target.q.into(),
            dq_d: x.target.dq.into(),
            ddq_d: x.target.ddq.into(),
            m: [m[(0, 0)], m[(0, 1)], m[(1, 0)], m[(1, 1)]],
            c_dq: x.model.c_dq.into(),
            g: x.model.g.into(),
        };
        // NaN until written: a callback that writes nothing is a non-finite torque.
        let mut tau = [f64::NAN; 2];
        fresh();
        match (self.torque)(self.user, &input, tau.as_mut_ptr()) {
            0 => Ok(LawOutput::torque(tau.into())),
            code => Err(failure("torque", code)),
        }
    }
}

/// Runs a control law over `law`'s callbacks, with the command line of every tightloop
/// controller (`argv[0]` is the program; `--scenario`, `--prefix`, `--core`, `--wait`,
/// `--role`, ...; `--help` lists them), which the supervisor appends to `--controller-cmd`.
/// It sets the process up (pinning, SCHED_FIFO, mlockall, PM QoS), computes the reference and
/// the nominal model, clamps, speaks the whole contract, prints the outcome line, and returns
/// the process's exit status: 0 when the run ended (the law's faults are the report's), 1 for
/// an error (a refused run, a required callback or the name missing), 2 for bad arguments
/// (0 after `--help`).
#[no_mangle]
pub extern "C" fn tl_run_controller(law: *const tl_law, argc: c_int, argv: *const *const c_char) -> c_int {
    // SAFETY: NULL or a tl_law the caller filled.
    let Some(law) = (unsafe { law.as_ref() }) else {
        eprintln!("tl_run_controller: the law is NULL");
        return 1;
    };
    let (Some(torque), false) = (law.torque, law.name.is_null()) else {
        eprintln!("tl_run_controller: name and torque are required");
        return 1;
    };
    // SAFETY: checked for NULL; the caller passes a NUL-terminated string.
    let name = unsafe { CStr::from_ptr(law.name) }.to_string_lossy().into_owned();
    let args = match controller::ControllerArgs::try_parse_from(crate::c_args(argc, argv)) {
        Ok(args) => args,
        Err(e) => {
            let _ = e.print();
            return e.exit_code();
        }
    };
    let callbacks = Callbacks { user: law.user, name, configure: law.configure, torque };
    // A panic must not unwind into C.
    match catch_unwind(AssertUnwindSafe(|| controller::run(callbacks, &args))) {
        Ok(code) => c_int::from(code),
        Err(_) => {
            eprintln!("tl_run_controller: the runtime panicked");
            1
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use controller::law::{Dynamics, JointTarget, Mat2, Vec2};

    /// Answers with M's off-diagonal terms as they arrived: m[1] (row 1, column 2) and m[2].
    extern "C" fn off_diagonal(_: *mut c_void, x: *const tl_law_input, tau: *mut f64) -> c_int {
        // SAFETY: the runtime passes a valid input and room for two torques.
        unsafe {
            *tau = (*x).m[1];
            *tau.add(1) = (*x).m[2];
        }
        0
    }

    #[test]
    fn the_inertia_matrix_reaches_c_row_by_row() {
        let mut law = Callbacks { user: std::ptr::null_mut(), name: "t".into(), configure: None, torque: off_diagonal };
        let zero = Vec2::zeros();
        let model = Dynamics { m: Mat2::new(1.0, 2.0, 3.0, 4.0), c_dq: zero, g: zero, dphi: zero };
        let input = LawInput {
            k: 0,
            t: 0.0,
            dt: 1e-3,
            q: zero,
            dq: zero,
            target: JointTarget { q: zero, dq: zero, ddq: zero },
            model,
        };
        // Mat2::new takes rows: M = [1 2; 3 4], so m[1] = 2 and m[2] = 3.
        assert_eq!(law.torque(&input).unwrap().tau, Vec2::new(2.0, 3.0));
    }
}
