//! One robot per prefix: a supervisor, a plant and each controller (primary, standby) take
//! the prefix's lock for their role before they open a port, and a second one is refused at
//! once, with the pid that holds it.
//!
//! The lock is an flock(2) on a file the kernel releases when its holder dies: the file of a
//! killed run stays behind, but its lock is free, so a stale lock is seen for what it is and
//! taken over, never obeyed. The descriptor is close-on-exec, so the processes a supervisor
//! launches do not hold it. A holder removes its file when it lets go.
//!
//! The files live in a folder only the run's user can write ([`lock_dir`]): in a
//! world-writable /tmp another local user could plant a FIFO, a file or a sparse file where
//! the lock goes, and block, refuse or bloat the run. Every file is opened without following
//! links and without blocking, and is refused unless it is a regular file of the user's own;
//! what is read of it is bounded.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Who takes a prefix's lock: each of these holds its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LockRole {
    Supervisor,
    Plant,
    /// The primary controller.
    Controller,
    /// The hot standby controller.
    Standby,
}

impl LockRole {
    pub fn name(self) -> &'static str {
        match self {
            Self::Supervisor => "supervisor",
            Self::Plant => "plant",
            Self::Controller => "controller",
            Self::Standby => "standby",
        }
    }
}

impl std::fmt::Display for LockRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Held for as long as it lives; dropping it (or dying) frees the prefix.
#[derive(Debug)]
pub struct PrefixLock {
    file: File,
    pub path: PathBuf,
}

/// Why the prefix could not be taken.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LockError {
    #[error("prefix `{prefix}` is in use: its {role} is {holder} ({path}); stop that run or choose another --prefix")]
    Held { prefix: String, role: LockRole, holder: String, path: String },
    #[error("prefix `{prefix}`: cannot take its {role} lock {path}: {why}")]
    Io { prefix: String, role: LockRole, path: String, why: String },
    #[error("the lock folder {path} {why}; remove it, or run as its owner")]
    Folder { path: String, why: String },
}

/// The most of a lock file that is read: a pid and a newline.
const HOLDER_BYTES: usize = 24;

/// This user's lock folder, chosen by the uid alone (two processes of one user find the same
/// folder whatever their environment): /run/tightloop for root (/run is root's alone), else
/// `/run/user/<uid>/tightloop` where the system made that 0700 folder for the user, else
/// `/tmp/tightloop-<uid>`, and if another user took that name first, the user's
/// `~/.local/state/tightloop`. Made 0700 if it is missing; refused unless it is a real folder
/// (not a link) of this user's that no one else can write into.
pub fn lock_dir() -> Result<PathBuf, LockError> {
    // SAFETY: geteuid has no preconditions.
    let uid = unsafe { libc::geteuid() };
    let mut candidates = Vec::new();
    if uid == 0 {
        candidates.push(PathBuf::from("/run/tightloop"));
    } else {
        let runtime = PathBuf::from(format!("/run/user/{uid}"));
        if owned_private_dir(&runtime, uid).is_ok() {
            candidates.push(runtime.join("tightloop"));
        }
    }
    candidates.push(PathBuf::from(format!("/tmp/tightloop-{uid}")));
    if let Some(home) = std::env::var_os("HOME").map(PathBuf::from).filter(|h| h.is_absolute()) {
        candidates.push(home.join(".local/state/tightloop"));
    }
    let mut last = None;
    for dir in candidates {
        match make_private_dir(&dir, uid) {
            Ok(()) => return Ok(dir),
            Err(e) => last = Some(e),
        }
    }
    Err(last.expect("at least one candidate"))
}

fn make_private_dir(dir: &Path, uid: u32) -> Result<(), LockError> {
    let folder = |why: String| LockError::Folder { path: dir.display().to_string(), why };
    match std::fs::DirBuilder::new().mode(0o700).recursive(true).create(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
        Err(e) => return Err(folder(format!("cannot be made ({e})"))),
    }
    owned_private_dir(dir, uid).map_err(folder)
}

/// Whether `dir` itself (not a link to it) is a folder owned by `uid` that no one else can
/// write into.
fn owned_private_dir(dir: &Path, uid: u32) -> Result<(), String> {
    let meta = std::fs::symlink_metadata(dir).map_err(|e| format!("cannot be read ({e})"))?;
    if !meta.file_type().is_dir() {
        return Err("is not a folder".into());
    }
    if meta.uid() != uid {
        return Err(format!("belongs to uid {}, not to this user (uid {uid})", meta.uid()));
    }
    if meta.permissions().mode() & 0o022 != 0 {
        return Err(format!("can be written by others (mode {:o})", meta.permissions().mode() & 0o777));
    }
    Ok(())
}

/// The lock file's name for `role` under `prefix`: the prefix spelt in hex, so that any
/// prefix makes one plain file name.
pub fn lock_file_name(prefix: &str, role: LockRole) -> String {
    let mut hex: String = prefix.bytes().map(|b| format!("{b:02x}")).collect();
    if hex.len() > 200 {
        // A file name holds 255 bytes: a long prefix goes by its hash.
        hex = format!("fnv{:016x}", crate::session::fnv1a(prefix.as_bytes()));
    }
    format!("tightloop-{hex}.{role}.lock")
}

/// The lock file of `role` under `prefix`, in this user's [`lock_dir`].
pub fn lock_path(prefix: &str, role: LockRole) -> Result<PathBuf, LockError> {
    Ok(lock_dir()?.join(lock_file_name(prefix, role)))
}

impl PrefixLock {
    /// Takes `role`'s lock of `prefix`, or says who holds it. Never blocks.
    pub fn take(prefix: &str, role: LockRole) -> Result<Self, LockError> {
        let path = lock_path(prefix, role)?;
        // A holder that lets go removes its file; one that opened the old file just before
        // may then lock a file no longer in the folder. Such a lock is worthless: try again.
        for _ in 0..8 {
            if let Some(lock) = Self::try_take(prefix, role, &path)? {
                return Ok(lock);
            }
        }
        Err(LockError::Io {
            prefix: prefix.to_owned(),
            role,
            path: path.display().to_string(),
            why: "its file kept being replaced while it was taken".into(),
        })
    }

    fn try_take(prefix: &str, role: LockRole, path: &Path) -> Result<Option<Self>, LockError> {
        let io = |why: String| LockError::Io { prefix: prefix.to_owned(), role, path: path.display().to_string(), why };
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            // A link is not followed, and a FIFO does not block the open.
            .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK | libc::O_CLOEXEC)
            .open(path)
            .map_err(|e| io(e.to_string()))?;
        let meta = file.metadata().map_err(|e| io(e.to_string()))?;
        // SAFETY: geteuid has no preconditions.
        let uid = unsafe { libc::geteuid() };
        if !meta.file_type().is_file() {
            return Err(io("it is not a regular file; remove it".into()));
        }
        if meta.uid() != uid {
            return Err(io(format!("it belongs to uid {}, not to this user (uid {uid}); remove it", meta.uid())));
        }
        // SAFETY: flock on a descriptor this File owns.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() != Some(libc::EWOULDBLOCK) {
                return Err(io(err.to_string()));
            }
            return Err(LockError::Held {
                prefix: prefix.to_owned(),
                role,
                holder: holder(&mut file),
                path: path.display().to_string(),
            });
        }
        // The file locked must still be the one at the path (see `take`).
        let now = std::fs::symlink_metadata(path).ok();
        if now.is_none_or(|m| m.ino() != meta.ino() || m.dev() != meta.dev()) {
            return Ok(None);
        }
        // Ours now (a stale file's pid is overwritten): say who holds it.
        file.set_len(0).map_err(|e| io(e.to_string()))?;
        file.rewind().map_err(|e| io(e.to_string()))?;
        write!(file, "{}", std::process::id()).map_err(|e| io(e.to_string()))?;
        file.flush().map_err(|e| io(e.to_string()))?;
        Ok(Some(Self { file, path: path.to_owned() }))
    }
}

impl Drop for PrefixLock {
    fn drop(&mut self) {
        // Removed while still locked (whoever opens the path next makes a new file), and only
        // if the path is still this lock's file, not a successor's.
        let ours = self.file.metadata().ok();
        let there = std::fs::symlink_metadata(&self.path).ok();
        if let (Some(a), Some(b)) = (ours, there) {
            if a.ino() == b.ino() && a.dev() == b.dev() {
                let _ = std::fs::remove_file(&self.path);
            }
        }
    }
}

/// "pid N" from a held lock's file, read no further than a pid's length; anything else in
/// it is not repeated.
fn holder(file: &mut File) -> String {
    let mut bytes = [0u8; HOLDER_BYTES];
    let n = file.read(&mut bytes).unwrap_or(0);
    match std::str::from_utf8(&bytes[..n]).ok().map(str::trim).and_then(|s| s.parse::<u32>().ok()) {
        Some(pid) => format!("pid {pid}"),
        None => "a process whose pid its file does not say".to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_and_a_dead_ones_lock_is_taken() {
        let prefix = format!("lock-test-{}", std::process::id());
        let first = PrefixLock::take(&prefix, LockRole::Supervisor).unwrap();
        // flock locks belong to the open file: a second open in this process is refused too.
        match PrefixLock::take(&prefix, LockRole::Supervisor) {
            Err(LockError::Held { holder, .. }) => assert_eq!(holder, format!("pid {}", std::process::id())),
            other => panic!("{other:?}"),
        }
        // Another role of the same prefix is another lock.
        let plant = PrefixLock::take(&prefix, LockRole::Plant).unwrap();
        let path = first.path.clone();
        drop(first);
        assert!(!path.exists(), "a holder that lets go removes its file");
        // A killed holder's file stays, unlocked: it is taken over.
        std::fs::write(&path, "12345").unwrap();
        let again = PrefixLock::take(&prefix, LockRole::Supervisor).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), std::process::id().to_string());
        drop((again, plant));
    }

    #[test]
    fn any_prefix_makes_one_plain_file_name_in_a_private_folder() {
        let name = lock_file_name("robots/arm 1", LockRole::Plant);
        assert!(!name.contains(['/', ' ']), "{name}");
        let dir = lock_dir().unwrap();
        let meta = std::fs::symlink_metadata(&dir).unwrap();
        assert!(meta.is_dir());
        assert_eq!(meta.permissions().mode() & 0o077, 0, "{}", dir.display());
    }

    #[test]
    fn a_fifo_or_a_garbage_file_at_the_lock_path_is_refused_at_once_and_not_echoed() {
        let prefix = format!("lock-planted-{}", std::process::id());
        let path = lock_path(&prefix, LockRole::Controller).unwrap();
        let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a valid C string; mkfifo makes a FIFO at it.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let started = std::time::Instant::now();
        let err = PrefixLock::take(&prefix, LockRole::Controller).unwrap_err();
        assert!(started.elapsed() < std::time::Duration::from_secs(1));
        assert!(err.to_string().contains("not a regular file"), "{err}");
        std::fs::remove_file(&path).unwrap();

        // A held lock whose file says something other than a pid: the words are not repeated.
        let first = PrefixLock::take(&prefix, LockRole::Controller).unwrap();
        std::fs::write(&path, "\x1b]0;pwned\x07".repeat(1000)).unwrap();
        let err = PrefixLock::take(&prefix, LockRole::Controller).unwrap_err().to_string();
        assert!(!err.contains('\x1b') && err.len() < 400, "{err}");
        drop(first);
    }
}
