//! The fleet on Zenoh, across two network namespaces joined by a veth pair (a real Zenoh
//! session between real processes): a run watched from the other side through a cut of the
//! link, two prefixes in one watch, and remote commands under Zenoh's access control.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use serde_json::Value;
use tests::{binary, prefix, privileged, scratch, serial, tightloop};

/// Two network namespaces, `a` at 10.77.0.1 and `b` at 10.77.0.2, joined by a veth pair;
/// removed (with the pair) on drop.
struct Link {
    a: String,
    b: String,
    veth_a: String,
}

fn ip(args: &[&str]) {
    let out = Command::new("ip").args(args).output().expect("ip runs");
    assert!(out.status.success(), "ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr));
}

impl Link {
    fn new(tag: &str) -> Self {
        let id = format!("{}{tag}", std::process::id() % 10_000);
        let (a, b) = (format!("tla{id}"), format!("tlb{id}"));
        let (veth_a, veth_b) = (format!("va{id}"), format!("vb{id}"));
        let _ = Command::new("ip").args(["netns", "del", &a]).output();
        let _ = Command::new("ip").args(["netns", "del", &b]).output();
        // Made before the namespaces, so that a step that fails still removes them.
        let link = Self { a: a.clone(), b: b.clone(), veth_a: veth_a.clone() };
        ip(&["netns", "add", &a]);
        ip(&["netns", "add", &b]);
        ip(&["link", "add", &veth_a, "type", "veth", "peer", "name", &veth_b]);
        ip(&["link", "set", &veth_a, "netns", &a]);
        ip(&["link", "set", &veth_b, "netns", &b]);
        ip(&["-n", &a, "addr", "add", "10.77.0.1/24", "dev", &veth_a]);
        ip(&["-n", &b, "addr", "add", "10.77.0.2/24", "dev", &veth_b]);
        for (ns, dev) in [(&a, &veth_a), (&b, &veth_b)] {
            ip(&["-n", ns, "link", "set", dev, "up"]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        link
    }

    /// `tightloop args...` inside namespace `ns`.
    fn tightloop(&self, ns: &str, args: &[&str]) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", ns]).arg(binary("tightloop")).args(args);
        cmd
    }

    /// `tightloop watch args...` in namespace `b`, its lines piped.
    fn watcher(&self, args: &[&str]) -> Guarded {
        let mut all = vec!["watch"];
        all.extend_from_slice(args);
        Guarded(self.tightloop(&self.b, &all).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap())
    }

    fn set(&self, up: bool) {
        ip(&["-n", &self.a, "link", "set", &self.veth_a, if up { "up" } else { "down" }]);
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        let _ = Command::new("ip").args(["netns", "del", &self.a]).output();
        let _ = Command::new("ip").args(["netns", "del", &self.b]).output();
    }
}

/// The default scenario, `seconds` long, one case, with a trip rule the host's own stalls
/// cannot meet (these tests are of the fleet, not of the host).
fn scenario(dir: &Path, seconds: f64) -> String {
    let text = std::fs::read_to_string(tests::workspace_root().join("config/scenarios/default.toml")).unwrap();
    let text = text
        .replace("duration_s = 10.0", &format!("duration_s = {seconds}"))
        .replace("trip_after_misses = 20", "trip_after_misses = 1000");
    let text = text.split("[[schedule]]").next().unwrap().to_owned();
    let path = dir.join("s.toml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

/// A child killed if the test ends first (a failed assertion must not leave a loop running
/// on the cores of the tests after it).
struct Guarded(Child);

impl Drop for Guarded {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn run_in(link: &Link, ns: &str, scenario: &str, prefix: &str, out: &Path, zenoh: &[&str]) -> Guarded {
    let mut args = vec!["run", "--scenario", scenario, "--quiet", "--prefix", prefix, "--out"];
    args.push(out.to_str().unwrap());
    args.extend_from_slice(zenoh);
    Guarded(link.tightloop(ns, &args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap())
}

/// The watcher's JSON lines, as they come.
fn watch_lines(child: &mut Guarded) -> std::sync::mpsc::Receiver<Value> {
    let (tx, rx) = std::sync::mpsc::channel();
    let stdout = child.0.stdout.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Ok(v) = serde_json::from_str::<Value>(&line) {
                let _ = tx.send(v);
            }
        }
    });
    rx
}

fn report(out: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report.json")).unwrap()
}

#[test]
fn a_run_is_watched_from_another_namespace_through_a_cut_of_the_link() {
    if !privileged(&[], "the fleet test (network namespaces)") {
        return;
    }
    let _guard = serial();
    let dir = scratch("fleet-watch");
    let link = Link::new("w");
    let p = prefix("fleet-watch");
    let out = dir.join("run");
    let mut run = run_in(&link, &link.a, &scenario(&dir, 8.0), &p, &out, &["--zenoh-listen", "tcp/10.77.0.1:7447"]);
    let mut watcher = link.watcher(&["--zenoh-connect", "tcp/10.77.0.1:7447", "--json", "--seconds", "14"]);
    let lines = watch_lines(&mut watcher);
    // Live first, with a growing cycle count.
    let mine = |v: &Value| v["prefix"] == p.as_str();
    let mut live = Vec::new();
    while live.len() < 3 {
        let v = lines.recv_timeout(Duration::from_secs(15)).expect("the watcher saw the run");
        if mine(&v) && v["state"] == "live" && v["k"].as_u64().is_some() {
            live.push(v["k"].as_u64().unwrap());
        }
    }
    // Two ticks may see one status; three see two.
    assert!(live[2] > live[0], "{live:?}");
    // The link down: the loop goes stale (within 2.5 s of its last status), the run goes on.
    link.set(false);
    let mut stale = false;
    let cut = std::time::Instant::now();
    while cut.elapsed() < Duration::from_secs(4) && (!stale || cut.elapsed() < Duration::from_secs(2)) {
        if let Ok(v) = lines.recv_timeout(Duration::from_millis(200)) {
            stale |= mine(&v) && v["state"] == "stale";
        }
    }
    link.set(true);
    assert!(stale, "the watcher marked the loop stale during the cut");
    // And back: live (or ended) again, further on.
    let mut back = false;
    while let Ok(v) = lines.recv_timeout(Duration::from_secs(10)) {
        if mine(&v) && v["state"] != "stale" && v["k"].as_u64().is_some_and(|k| k > live[1]) {
            back = true;
            break;
        }
    }
    assert!(back, "the watcher picked the loop up again after the cut");
    assert!(run.0.wait().unwrap().code().is_some_and(|c| c == 0 || c == 2));
    drop(watcher);
    let r = report(&out);
    assert_eq!(r["phase"], "done", "the cut never touched the loop: {r}");
    assert_eq!(r["cycles"], 8000, "{r}");
}

#[test]
fn two_prefixes_appear_in_one_watch() {
    if !privileged(&[], "the fleet test (network namespaces)") {
        return;
    }
    let _guard = serial();
    let dir = scratch("fleet-two");
    let link = Link::new("t");
    let s = scenario(&dir, 4.0);
    let (p1, p2) = (prefix("fleet-left"), prefix("fleet-right"));
    // The watcher listens; both supervisors connect to it.
    let mut watcher = link.watcher(&["--zenoh-listen", "tcp/10.77.0.2:7447", "--json", "--seconds", "8"]);
    let lines = watch_lines(&mut watcher);
    std::thread::sleep(Duration::from_millis(500));
    let zenoh = ["--zenoh-connect", "tcp/10.77.0.2:7447"];
    let mut left = run_in(&link, &link.a, &s, &p1, &dir.join("left"), &zenoh);
    let mut right = run_in(&link, &link.a, &s, &p2, &dir.join("right"), &zenoh);
    let mut seen = std::collections::BTreeSet::new();
    while let Ok(v) = lines.recv_timeout(Duration::from_secs(10)) {
        if v["k"].as_u64().is_some() {
            seen.insert(v["prefix"].as_str().unwrap_or("").to_owned());
        }
        if seen.contains(&p1) && seen.contains(&p2) {
            break;
        }
    }
    let _ = left.0.wait();
    let _ = right.0.wait();
    drop(watcher);
    assert!(seen.contains(&p1) && seen.contains(&p2), "{seen:?}");
}

/// The supervisor's Zenoh configuration: usrpwd authentication with a dictionary of the three
/// users, and an access control that denies `viewer` any command.
fn acl_configs(dir: &Path) -> (String, String, String) {
    let credentials = dir.join("credentials.txt");
    std::fs::write(&credentials, "operator:operator-pw\nviewer:viewer-pw\n").unwrap();
    let robot = format!(
        r#"{{
  mode: "peer",
  scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{ auth: {{ usrpwd: {{ user: "robot", password: "robot-pw", dictionary_file: "{}" }} }} }},
  access_control: {{
    enabled: true,
    default_permission: "allow",
    rules: [
      {{ id: "no-commands", permission: "deny", flows: ["ingress"], messages: ["query"], key_exprs: ["tightloop/**/command/**"] }},
    ],
    subjects: [ {{ id: "viewers", usernames: ["viewer"] }} ],
    policies: [ {{ rules: ["no-commands"], subjects: ["viewers"] }} ],
  }},
}}"#,
        credentials.display()
    );
    let user = |name: &str| {
        format!(
            r#"{{ mode: "peer", scouting: {{ multicast: {{ enabled: false }} }},
  transport: {{ auth: {{ usrpwd: {{ user: "{name}", password: "{name}-pw" }} }} }} }}"#
        )
    };
    let write = |name: &str, text: String| {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path.to_str().unwrap().to_owned()
    };
    (write("robot.json5", robot), write("operator.json5", user("operator")), write("viewer.json5", user("viewer")))
}

#[test]
fn a_command_without_rights_is_refused_and_logged_and_with_rights_it_drills_and_stops_the_run_safely() {
    if !privileged(&[], "the fleet test (network namespaces)") {
        return;
    }
    let _guard = serial();
    let dir = scratch("fleet-command");
    let link = Link::new("c");
    let (robot, operator, viewer) = acl_configs(&dir);
    let p = prefix("fleet-command");
    let out = dir.join("run");
    let mut run = run_in(
        &link,
        &link.a,
        &scenario(&dir, 20.0),
        &p,
        &out,
        &["--zenoh-listen", "tcp/10.77.0.1:7447", "--zenoh-config", &robot],
    );
    std::thread::sleep(Duration::from_secs(2));
    let host = tightloop_fleet::host_name();
    let to = format!("{host}/{p}");
    let send = |config: &str, user: &str, command: &[&str]| {
        link.tightloop(
            &link.b,
            &["command", "--to", &to, "--as", user, "--zenoh-connect", "tcp/10.77.0.1:7447", "--zenoh-config", config]
                .iter()
                .chain(command)
                .copied()
                .collect::<Vec<_>>(),
        )
        .output()
        .unwrap()
    };
    let refused = send(&viewer, "viewer", &["stop"]);
    assert_eq!(refused.status.code(), Some(2), "{}", String::from_utf8_lossy(&refused.stderr));
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("refused"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    let drill_refused = send(&viewer, "viewer", &["drill", "nan-torque"]);
    assert_eq!(drill_refused.status.code(), Some(2), "{}", String::from_utf8_lossy(&drill_refused.stderr));
    // A drill started from afar is tracked as the scenario's are: a NaN torque, rejected.
    let drill = send(&operator, "operator", &["drill", "nan-torque"]);
    assert!(drill.status.success(), "{}", String::from_utf8_lossy(&drill.stderr));
    std::thread::sleep(Duration::from_secs(3));
    let accepted = send(&operator, "operator", &["stop"]);
    assert!(accepted.status.success(), "{}", String::from_utf8_lossy(&accepted.stderr));
    let status = run.0.wait().unwrap();
    let r = report(&out);
    assert_eq!(status.code(), Some(2), "{r}");
    assert_eq!(r["stopped_by"], "operator", "{r}");
    let reasons = r["verdict_reasons"].to_string();
    assert!(reasons.contains("by a remote command from `operator`"), "{reasons}");
    assert!(r["cycles"].as_u64().unwrap() < 15_000, "stopped well before its 20 s: {r}");
    // The plant stopped safely: its last state is FINAL, not a trip.
    assert!(r["trip"].is_null(), "{r}");
    let events = std::fs::read_to_string(out.join("events.jsonl")).unwrap();
    let commands: Vec<Value> = events
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|e| e["event"] == "remote_command")
        .collect();
    assert!(
        commands.iter().any(|e| e["accepted"] == false && e["by_claimed"] == "viewer"),
        "the refusal is logged: {commands:?}"
    );
    assert!(commands.iter().any(|e| e["accepted"] == true && e["by"] == "operator"), "{commands:?}");
    assert!(
        commands.iter().any(|e| e["command"] == "drill" && e["accepted"] == true && e["by"] == "operator"),
        "{commands:?}"
    );
    assert!(
        !commands.iter().any(|e| e["command"] == "drill" && e["by"] == "viewer" && e["accepted"] == true),
        "{commands:?}"
    );
    let drills = r["drills"].as_array().unwrap();
    assert_eq!(drills.len(), 1, "only the operator's drill: {r}");
    let d = &drills[0];
    assert_eq!(
        (d["kind"].as_str(), d["added"].as_bool(), d["outcome"].as_str()),
        (Some("nan-torque"), Some(true), Some("rejected")),
        "{d}"
    );
    assert!(d["rejected"].as_u64().unwrap() >= 1, "{d}");
    // The drill is in the recording: the rebuilt report tracks it the same.
    let rebuilt = dir.join("rebuilt");
    let status = tightloop().arg("report").arg(&out).arg("--out").arg(&rebuilt).output().unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let again: Value = serde_json::from_str(&std::fs::read_to_string(rebuilt.join("report.json")).unwrap()).unwrap();
    assert_eq!(again["drills"], r["drills"]);
}
