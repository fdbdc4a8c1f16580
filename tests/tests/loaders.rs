//! Property tests of the loaders: random mutations of the shipped scenario and robot files,
//! and random numbers on the command line, each give a valid load or one clear error, never a
//! panic. What loads is then used the way a run uses it (initial state, workspace, model), so
//! that a value the checks let through cannot panic later either.

use proptest::prelude::*;
use tests::fuzz::use_scenario;
use tests::{tightloop, workspace_root};
use tightloop::config::from_toml_str;
use tightloop::robot::RobotParams;
use tightloop::{Robot, Scenario, Vec2};

fn shipped(path: &str) -> String {
    std::fs::read_to_string(workspace_root().join(path)).unwrap()
}

/// Numbers that break things: huge, tiny, negative, zero, not finite, not numbers.
fn nasty_number() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("0".to_owned()),
        Just("-0.0".to_owned()),
        Just("1e308".to_owned()),
        Just("-1e308".to_owned()),
        Just("1e-320".to_owned()),
        Just("nan".to_owned()),
        Just("inf".to_owned()),
        Just("-inf".to_owned()),
        Just("18446744073709551616".to_owned()),
        Just("-1".to_owned()),
        Just("\"x\"".to_owned()),
        Just("[]".to_owned()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        any::<i64>().prop_map(|v| v.to_string()),
        (0u32..100_000).prop_map(|v| v.to_string()),
    ]
}

#[derive(Debug, Clone)]
enum Mutation {
    /// Replace the n-th number in the file.
    Number(usize, String),
    DeleteLine(usize),
    DuplicateLine(usize),
    Truncate(usize),
    InsertByte(usize, u8),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (any::<usize>(), nasty_number()).prop_map(|(n, v)| Mutation::Number(n, v)),
        1 => any::<usize>().prop_map(Mutation::DeleteLine),
        1 => any::<usize>().prop_map(Mutation::DuplicateLine),
        1 => any::<usize>().prop_map(Mutation::Truncate),
        1 => (any::<usize>(), any::<u8>()).prop_map(|(at, b)| Mutation::InsertByte(at, b)),
    ]
}

fn apply(text: &str, m: &Mutation) -> String {
    match m {
        Mutation::Number(n, v) => {
            // Spans of the numbers on the lines `key = value` (values only, not keys).
            let mut spans = Vec::new();
            let bytes = text.as_bytes();
            let mut i = 0;
            while i < bytes.len() {
                let starts = (bytes[i].is_ascii_digit() || bytes[i] == b'-')
                    && (i == 0 || matches!(bytes[i - 1], b' ' | b'[' | b','));
                if starts {
                    let j = (i + 1..bytes.len())
                        .find(|&j| !(bytes[j].is_ascii_alphanumeric() || matches!(bytes[j], b'.' | b'-' | b'+')))
                        .unwrap_or(bytes.len());
                    spans.push((i, j));
                    i = j;
                } else {
                    i += 1;
                }
            }
            if spans.is_empty() {
                return text.to_owned();
            }
            let (a, b) = spans[n % spans.len()];
            format!("{}{}{}", &text[..a], v, &text[b..])
        }
        Mutation::DeleteLine(n) => {
            let lines: Vec<&str> = text.lines().collect();
            let skip = n % lines.len().max(1);
            lines.iter().enumerate().filter(|(i, _)| *i != skip).map(|(_, l)| *l).collect::<Vec<_>>().join("\n")
        }
        Mutation::DuplicateLine(n) => {
            let lines: Vec<&str> = text.lines().collect();
            if lines.is_empty() {
                return text.to_owned();
            }
            let at = n % lines.len();
            let mut out: Vec<&str> = lines.clone();
            out.insert(at, lines[at]);
            out.join("\n")
        }
        Mutation::Truncate(n) => {
            let mut at = n % (text.len() + 1);
            while !text.is_char_boundary(at) {
                at -= 1;
            }
            text[..at].to_owned()
        }
        Mutation::InsertByte(at, b) => {
            let mut bytes = text.as_bytes().to_vec();
            bytes.insert(at % (bytes.len() + 1), *b);
            String::from_utf8_lossy(&bytes).into_owned()
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn a_mutated_scenario_loads_or_gets_one_error(ms in proptest::collection::vec(mutation(), 1..4)) {
        let mut text = shipped("config/scenarios/default.toml");
        for m in &ms {
            text = apply(&text, m);
        }
        let robot = Robot::new(RobotParams::default()).unwrap();
        match from_toml_str::<Scenario>(&text, "mutated.toml") {
            Ok(s) => use_scenario(&s, &robot),
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(!msg.is_empty() && msg.lines().count() < 40, "{msg}");
            }
        }
    }

    #[test]
    fn a_mutated_robot_loads_or_gets_one_error(ms in proptest::collection::vec(mutation(), 1..4)) {
        let mut text = shipped("config/robots/five-bar.toml");
        for m in &ms {
            text = apply(&text, m);
        }
        let loaded = from_toml_str::<RobotParams>(&text, "mutated.toml").map_err(|e| e.to_string()).and_then(|p| Robot::new(p).map_err(|e| e.to_string()));
        match loaded {
            Ok(robot) => {
                let s = Scenario::shipped("default").unwrap();
                use_scenario(&s, &robot);
                let _ = robot.dynamics(Vec2::new(3.6, 2.3), Vec2::new(1e3, -1e3));
            }
            Err(msg) => prop_assert!(!msg.is_empty(), "{msg}"),
        }
    }
}

proptest! {
    // Each case starts the binary (and exits at once with --dry-run or an error).
    #![proptest_config(ProptestConfig { cases: 48, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn numbers_on_the_command_line_load_or_get_one_error(
        rate in nasty_number(), duration in nasty_number(), case in nasty_number(), at in nasty_number(), arg in nasty_number(),
    ) {
        let drill = format!("stop-controller@{at}:{arg}");
        let output = tightloop()
            .args(["run", "--dry-run", "--quiet", "--rate", &rate, "--duration", &duration, "--case", &case, "--drill", &drill])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&output.stderr).into_owned();
        prop_assert!(!err.contains("panicked"), "{err}");
        match output.status.code() {
            Some(0) => prop_assert!(String::from_utf8_lossy(&output.stdout).starts_with("ok: ")),
            // clap's usage errors exit 2, ours 1; either way one error line.
            Some(1) | Some(2) => prop_assert_eq!(err.lines().filter(|l| l.starts_with("error")).count(), 1, "{}", err),
            other => prop_assert!(false, "exit {other:?}: {err}"),
        }
    }
}

#[test]
fn a_pair_with_more_or_fewer_than_two_numbers_is_refused() {
    for (file, key, line) in [
        ("config/scenarios/default.toml", "offset", "offset = [0.0, 0.0]"),
        ("config/scenarios/default.toml", "coulomb", "coulomb = [0.4976, 0.4570]"),
        ("config/robots/five-bar.toml", "torque_limit", "torque_limit = [100.0, 100.0]"),
    ] {
        let text = shipped(file);
        assert!(text.contains(line), "{file} has no `{line}`");
        for values in ["[0.1, 0.2, 0.3]", "[0.1]"] {
            let bad = text.replace(line, &format!("{key} = {values}"));
            let err = if file.contains("robots") {
                from_toml_str::<tightloop::RobotParams>(&bad, file).map(drop).unwrap_err().to_string()
            } else {
                from_toml_str::<Scenario>(&bad, file).map(drop).unwrap_err().to_string()
            };
            assert!(err.contains(key) && err.contains("exactly 2 values"), "{key} = {values}: {err}");
        }
    }
    // A table per joint, too: a third disturbance term is refused, not dropped.
    let text = shipped("config/scenarios/case1.toml");
    let last = "  { wave = \"cos\", frequency = 0.3, bias = 0.0, velocity_gain = 0.8 },\n]";
    assert!(text.contains(last), "case1.toml's disturbance moved");
    let three = text.replace(
        last,
        &last.replace("\n]", "\n  { wave = \"sin\", frequency = 1.0, bias = 0.0, velocity_gain = 0.0 },\n]"),
    );
    let err = from_toml_str::<Scenario>(&three, "case1.toml").map(drop).unwrap_err().to_string();
    assert!(err.contains("joints") && err.contains("exactly 2"), "{err}");
}

#[test]
fn a_busy_foxglove_port_and_a_hostile_scenario_name_are_refused_or_escaped_before_anything_is_made() {
    let busy = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = busy.local_addr().unwrap().to_string();
    let out = tests::scratch("busy_foxglove");
    let run_dir = out.join("run");
    for dry in [true, false] {
        let mut cmd = tightloop();
        cmd.args(["run", "--quiet", "--prefix", &tests::prefix("busy-foxglove"), "--foxglove", &addr, "--out"])
            .arg(&run_dir);
        if dry {
            cmd.arg("--dry-run");
        }
        let output = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(1), "dry {dry}: {err}");
        assert!(err.contains(&addr), "dry {dry}: the error does not name {addr}: {err}");
        assert!(!run_dir.exists(), "dry {dry}: the refused run made its folder");
    }
    // A scenario whose name retitles and clears the terminal: shown escaped by --dry-run.
    let text = shipped("config/scenarios/default.toml");
    let line = text.lines().find(|l| l.starts_with("name")).expect("the default scenario has a name").to_owned();
    let hostile = text.replace(&line, "name = \"arm\\u001b]0;owned\\u0007\\u001b[2J\"");
    let path = out.join("hostile.toml");
    std::fs::write(&path, hostile).unwrap();
    let output = tightloop().args(["run", "--dry-run", "--scenario"]).arg(&path).output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(stdout.contains("arm\\x1b]0;owned\\x07\\x1b[2J") && !stdout.contains('\x1b'), "{stdout}");
    drop(busy);
}
