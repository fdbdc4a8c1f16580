//! Helpers for the end-to-end tests: the real `tightloop` binary, built by the same cargo
//! and profile as the tests, and scratch folders.

pub mod fuzz;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The target folder's profile directory of the running test binary (`target/debug`).
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test binary knows its path");
    // target/<profile>/deps/<test binary>
    exe.parent().and_then(Path::parent).expect("test binary inside target/<profile>/deps").to_path_buf()
}

/// Builds the workspace's binaries and libraries (the C ABI's among them), once per test
/// process, a no-op when up to date. With the tests' own targets selected too: cargo resolves
/// features over what it builds, and the dev-dependencies (proptest, cbindgen) turn on
/// features of shared crates (bitflags, regex-syntax, toml), so that a build of the binaries
/// alone would build half the graph again beside `cargo test --workspace`'s (5 minutes of CI).
fn build_workspace() {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    let built = BUILT.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_owned());
        let mut cmd = Command::new(cargo);
        // The Python package's module is pip's to build (tests/run), with its interpreter.
        cmd.args(["build", "--quiet", "--workspace", "--exclude", "tightloop-python", "--lib", "--bins", "--tests"])
            .arg("--manifest-path")
            .arg(workspace_root().join("Cargo.toml"));
        if profile_dir().file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        match cmd.status() {
            Ok(s) if s.success() => Ok(()),
            Ok(s) => Err(format!("cargo build of the workspace's binaries and libraries failed: {s}")),
            Err(e) => Err(format!("cannot run cargo: {e}")),
        }
    });
    if let Err(e) = built {
        panic!("{e}");
    }
}

/// Path of a workspace binary, built once per test process if needed.
pub fn binary(name: &str) -> PathBuf {
    build_workspace();
    let path = profile_dir().join(name);
    assert!(path.exists(), "{} was not built", path.display());
    path
}

pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ sits in the workspace root").to_path_buf()
}

/// A fresh scratch folder under the target directory, named for the test.
pub fn scratch(test: &str) -> PathBuf {
    let dir = profile_dir().join("e2e").join(test);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch folder");
    dir
}

/// The shipped case 1, `duration_s` long, with `extra` TOML appended (a `[[schedule]]`, say),
/// written to `dir/name`.
pub fn case1_scenario(dir: &Path, name: &str, duration_s: f64, extra: &str) -> PathBuf {
    let text = std::fs::read_to_string(workspace_root().join("config/scenarios/case1.toml")).expect("case1.toml ships");
    assert!(text.contains("duration_s = 10.0"), "case1.toml's duration moved");
    let path = dir.join(name);
    std::fs::write(&path, text.replace("duration_s = 10.0", &format!("duration_s = {duration_s:?}")) + extra)
        .expect("the scratch folder is writable");
    path
}

/// The shipped default scenario with the trip rule at `trip_after` misses in a row, written to
/// `dir`. A real-time test of anything but the trip sets it above the host's stalls (gaps of up
/// to about 25 ms on a shared machine, each a run of misses), which would otherwise trip a sound
/// loop and end the run early; the misses are still counted and reported.
pub fn default_scenario_tripping_after(dir: &Path, trip_after: u32) -> PathBuf {
    let text =
        std::fs::read_to_string(workspace_root().join("config/scenarios/default.toml")).expect("default.toml ships");
    assert!(text.contains("trip_after_misses = 20"), "default.toml's trip rule moved");
    std::fs::create_dir_all(dir).expect("the scratch folder is writable");
    let path = dir.join(format!("default-trip{trip_after}.toml"));
    std::fs::write(&path, text.replace("trip_after_misses = 20", &format!("trip_after_misses = {trip_after}")))
        .expect("the scratch folder is writable");
    path
}

/// [`default_scenario_tripping_after`] with a trip rule no host stall reaches: 1000 misses.
pub fn patient_default_scenario(dir: &Path) -> PathBuf {
    default_scenario_tripping_after(dir, 1000)
}

/// Runs `cmd` to its end and checks that it succeeded: the failure says its stderr.
pub fn succeeds(cmd: &mut Command) -> std::process::Output {
    let output = cmd.output().expect("the command starts");
    assert!(output.status.success(), "{:?}: {}", cmd, String::from_utf8_lossy(&output.stderr));
    output
}

pub fn tightloop() -> Command {
    Command::new(binary("tightloop"))
}

/// Tests that run a real-time loop take this lock: on two cores, two such loops at once
/// would measure each other.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// A service prefix unique to this test process and name.
pub fn prefix(test: &str) -> String {
    format!("tl-test-{}-{test}", std::process::id())
}

/// The trace of the in-process lockstep run of a scenario file written by `tightloop run`.
pub fn in_process_trace(scenario_file: &Path, out: &Path) -> String {
    let scenario: tightloop::Scenario = tightloop::config::from_toml_file(scenario_file).expect("scenario");
    let robot = tightloop::Robot::default();
    let preset = controller::Preset::load(&scenario.controller.preset, scenario.rate_hz).expect("preset");
    let record = tightloop_study::lockstep::run(&robot, &scenario, scenario.controller.law, &preset).expect("run");
    tightloop_study::study::write_trace(out, &record).expect("trace");
    std::fs::read_to_string(out).expect("read trace")
}

/// Whether this test may act as root with `tools` at hand (to switch users, to take rights
/// away). Where it may not, the test says so and skips; but under `.ci/run`
/// (`TIGHTLOOP_REQUIRE_ROOT_TESTS=1`) it fails instead, so that a test that needs root can
/// never pass by skipping where it is meant to run.
pub fn privileged(tools: &[&str], what: &str) -> bool {
    // SAFETY: getuid only reads this process's uid.
    let root = unsafe { libc::getuid() } == 0;
    let missing: Vec<&str> =
        tools.iter().copied().filter(|t| Command::new(t).arg("--version").output().is_err()).collect();
    if root && missing.is_empty() {
        return true;
    }
    let why = format!(
        "{what} needs root{}",
        if missing.is_empty() { String::new() } else { format!(" and {}", missing.join(", ")) }
    );
    assert!(std::env::var_os("TIGHTLOOP_REQUIRE_ROOT_TESTS").is_none(), "{why}, and .ci/run requires this test to run");
    eprintln!("skipped: {why}");
    false
}

/// A C program of the workspace's (`source`, from its root) compiled against the C ABI's
/// static library (built with the workspace): the binary's path.
pub fn build_c(source: &str, name: &str) -> PathBuf {
    build_workspace();
    let lib = profile_dir().join("libtightloop_c.a");
    assert!(lib.exists(), "{} was not built", lib.display());
    let out = scratch(&format!("{name}_build")).join(name);
    let root = workspace_root();
    let status = Command::new("cc")
        .args(["-O2", "-std=c11", "-Wall", "-Wextra", "-Werror", "-I"])
        .arg(root.join("include"))
        .arg(root.join(source))
        .arg(&lib)
        .args(["-lpthread", "-ldl", "-lm", "-o"])
        .arg(&out)
        .status()
        .expect("cc is installed");
    assert!(status.success(), "cc failed: {status}");
    out
}
