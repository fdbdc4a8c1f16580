//! One robot per prefix: a supervisor, and a plant, take the prefix's lock for their role
//! before they open a port, and a second one is refused at once, with the pid that holds it.
//!
//! The lock is an flock(2) on a file in /tmp, which the kernel releases when its holder dies:
//! the file of a killed run stays behind, but its lock is free, so a stale lock is seen for
//! what it is and taken over, never obeyed. The descriptor is close-on-exec, so the processes
//! a supervisor launches do not hold it.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::PathBuf;

/// Held for as long as it lives; dropping it (or dying) frees the prefix.
#[derive(Debug)]
pub struct PrefixLock {
    _file: File,
    pub path: PathBuf,
}

/// Why the prefix could not be taken.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LockError {
    #[error("prefix `{prefix}` is in use: its {role} is pid {pid} ({path}); stop that run or choose another --prefix")]
    Held { prefix: String, role: String, pid: String, path: String },
    #[error("prefix `{prefix}`: cannot open its lock {path}: {why}")]
    Io { prefix: String, path: String, why: String },
}

/// The lock file of `role` under `prefix`: the prefix spelt in hex, so that any prefix makes
/// one plain file name.
pub fn lock_path(prefix: &str, role: &str) -> PathBuf {
    let mut hex: String = prefix.bytes().map(|b| format!("{b:02x}")).collect();
    if hex.len() > 200 {
        // A file name holds 255 bytes: a long prefix goes by its hash.
        hex = format!("fnv{:016x}", crate::session::fnv1a(prefix.as_bytes()));
    }
    PathBuf::from(format!("/tmp/tightloop-{hex}.{role}.lock"))
}

impl PrefixLock {
    /// Takes `role`'s lock of `prefix`, or says who holds it.
    pub fn take(prefix: &str, role: &str) -> Result<Self, LockError> {
        let path = lock_path(prefix, role);
        let io = |e: std::io::Error| LockError::Io {
            prefix: prefix.to_owned(),
            path: path.display().to_string(),
            why: e.to_string(),
        };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o644)
            // A symlink planted in /tmp is not followed (and truncated).
            .custom_flags(libc::O_NOFOLLOW)
            .open(&path)
            .map_err(io)?;
        // SAFETY: flock on a descriptor this File owns.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() != Some(libc::EWOULDBLOCK) {
                return Err(io(err));
            }
            let mut pid = String::new();
            let _ = file.read_to_string(&mut pid);
            let pid = pid.trim();
            return Err(LockError::Held {
                prefix: prefix.to_owned(),
                role: role.to_owned(),
                pid: if pid.is_empty() { "unknown".to_owned() } else { pid.to_owned() },
                path: path.display().to_string(),
            });
        }
        // Ours now (a stale file's pid is overwritten): say who holds it.
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        write!(file, "{}", std::process::id()).map_err(io)?;
        file.flush().map_err(io)?;
        Ok(Self { _file: file, path })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_and_a_dead_ones_lock_is_taken() {
        let prefix = format!("lock-test-{}", std::process::id());
        let first = PrefixLock::take(&prefix, "supervisor").unwrap();
        // flock locks belong to the open file: a second open in this process is refused too.
        match PrefixLock::take(&prefix, "supervisor") {
            Err(LockError::Held { pid, .. }) => assert_eq!(pid, std::process::id().to_string()),
            other => panic!("{other:?}"),
        }
        // Another role of the same prefix is another lock.
        let plant = PrefixLock::take(&prefix, "plant").unwrap();
        drop(first);
        // The file stays, as a killed holder's would; its lock is free and is taken.
        assert!(lock_path(&prefix, "supervisor").exists());
        let again = PrefixLock::take(&prefix, "supervisor").unwrap();
        drop((again, plant));
        for role in ["supervisor", "plant"] {
            let _ = std::fs::remove_file(lock_path(&prefix, role));
        }
    }

    #[test]
    fn any_prefix_makes_one_plain_file_name() {
        let path = lock_path("robots/arm 1", "plant");
        assert_eq!(path.parent(), Some(std::path::Path::new("/tmp")));
        assert!(!path.file_name().unwrap().to_string_lossy().contains(['/', ' ']));
    }
}
