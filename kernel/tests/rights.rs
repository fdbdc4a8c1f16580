//! The kernel's record needs root: another user gets a clear reason, not a panic or a hang.

use std::process::Command;

fn check(as_uid: Option<u32>) -> (bool, serde_json::Value) {
    let exe = env!("CARGO_BIN_EXE_tightloop-kernel-check");
    let output = match as_uid {
        Some(uid) => Command::new("setpriv")
            .args(["--reuid", &uid.to_string(), "--regid", &uid.to_string(), "--clear-groups", exe])
            .output()
            .unwrap(),
        None => Command::new(exe).output().unwrap(),
    };
    let text = String::from_utf8_lossy(&output.stdout);
    let status = serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{e}: {text:?}"));
    (output.status.success(), status)
}

#[test]
fn root_opens_the_record_and_another_user_is_told_why_not() {
    // SAFETY: getuid only reads this process's uid.
    if unsafe { libc::getuid() } != 0 || Command::new("setpriv").arg("--version").output().is_err() {
        // As a user the record is refused outright; switching users needs root and setpriv.
        let (ok, status) = check(None);
        assert!(!ok && status["status"] == "unavailable", "{status}");
        assert!(status["reason"].as_str().unwrap().contains("root"), "{status}");
        eprintln!("skipped the root half: needs root and setpriv");
        return;
    }
    let (ok, status) = check(None);
    assert!(ok, "root could not open the kernel's record: {status}");
    assert_eq!(status["status"], "available");
    assert!(status["events"].as_array().unwrap().iter().any(|e| e == "sched:sched_switch"), "{status}");
    let (ok, status) = check(Some(65534));
    assert!(!ok, "{status}");
    assert_eq!(status["status"], "unavailable", "{status}");
    let reason = status["reason"].as_str().unwrap();
    assert!(reason.contains("root is needed"), "{reason}");
}
