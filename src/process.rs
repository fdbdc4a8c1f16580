//! What plant and controller processes share: the command-line arguments the supervisor
//! launches them with (one definition, used on both sides), loading their configuration,
//! and the JSON lines they report on stdout.

use std::path::{Path, PathBuf};

use crate::config::{from_toml_file, ConfigError};
use crate::{Robot, RobotParams, Scenario};
pub use tightloop_contract::realtime::InstanceArgs;

/// The arguments every process of a robot instance takes.
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct ProcessArgs {
    /// Scenario file (the supervisor writes the resolved one).
    #[arg(long)]
    pub scenario: PathBuf,
    /// Robot description file; default: the shipped five-bar.
    #[arg(long)]
    pub robot: Option<PathBuf>,
    #[command(flatten)]
    pub instance: InstanceArgs,
}

impl ProcessArgs {
    /// The same arguments as a command line, for launching a child.
    pub fn to_args(&self) -> Vec<String> {
        let mut args = vec!["--scenario".to_owned(), self.scenario.display().to_string()];
        if let Some(robot) = &self.robot {
            args.extend(["--robot".to_owned(), robot.display().to_string()]);
        }
        args.extend(self.instance.to_args());
        args
    }

    /// The scenario and the robot the arguments name.
    pub fn load(&self) -> Result<(Scenario, Robot), ConfigError> {
        Ok((from_toml_file(&self.scenario)?, load_robot(self.robot.as_deref())?))
    }
}

/// The robot of a description file, or the shipped default.
/// A program's command line parsed, or the exit status after clap has printed why not (0
/// after `--help`): the one way the programs' `main`s, run by a binary or by the Python
/// package, read their arguments.
pub fn parse_command_line<P, I, T>(args: I) -> Result<P, u8>
where
    P: clap::Parser,
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    P::try_parse_from(args).map_err(|e| {
        let _ = e.print();
        u8::try_from(e.exit_code()).unwrap_or(2)
    })
}

pub fn load_robot(path: Option<&Path>) -> Result<Robot, ConfigError> {
    let params: RobotParams = match path {
        Some(p) => from_toml_file(p)?,
        None => RobotParams::default(),
    };
    Robot::new(params)
}

pub use tightloop_contract::report_line;

/// The memory this machine has available now (MemAvailable), bytes.
pub fn memory_available_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kb: u64 = text
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

/// The bytes free to this user on the file system that holds `path` (or, for a path that does
/// not exist yet, its nearest existing ancestor).
pub fn disk_free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let mut dir = if path.as_os_str().is_empty() { Path::new(".") } else { path };
    while !dir.exists() {
        // Up to the root, or to "." for a relative path; neither there: nothing to say.
        dir = match dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            Some(parent) => parent,
            None if dir != Path::new(".") && dir.is_relative() => Path::new("."),
            None => return None,
        };
    }
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: a NUL-terminated path and a statvfs we own.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: as above; statvfs only writes into `st`.
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return None;
    }
    Some(st.f_bavail as u64 * st.f_frsize as u64)
}

/// Bytes for people: GB with one decimal, or MB.
pub fn fmt_bytes(bytes: u64) -> String {
    if bytes >= 1_000_000_000 {
        format!("{:.1} GB", bytes as f64 / 1e9)
    } else {
        format!("{:.1} MB", bytes as f64 / 1e6)
    }
}

/// Waits up to `grace` for a child to exit, then kills it. Returns its exit code (None when
/// it was killed or died by a signal).
pub fn stop_child(child: &mut std::process::Child, grace: std::time::Duration) -> Option<i32> {
    let until = std::time::Instant::now() + grace;
    loop {
        match child.try_wait() {
            Ok(Some(status)) => return status.code(),
            Ok(None) if std::time::Instant::now() < until => std::thread::sleep(std::time::Duration::from_millis(5)),
            _ => {
                let _ = child.kill();
                return child.wait().ok().and_then(|s| s.code());
            }
        }
    }
}

/// A command line of the user's (`--controller-cmd`) with `args` appended, run by `/bin/sh`:
/// `exec`, so that the pid the caller pins, signals and kills is the program's, not a shell's;
/// `"$@"` keeps each appended argument whole. `name` is the shell's `$0` (its error messages).
pub fn user_command(line: &str, name: &str, args: &[String]) -> std::process::Command {
    let mut cmd = std::process::Command::new("/bin/sh");
    cmd.arg("-c").arg(format!("exec {line} \"$@\"")).arg(name).args(args);
    cmd
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        process: ProcessArgs,
    }

    #[test]
    fn the_launch_command_line_parses_back_to_the_same_arguments() {
        let args = ProcessArgs {
            scenario: "out/scenario.toml".into(),
            robot: Some("my robot.toml".into()),
            instance: InstanceArgs {
                prefix: "tightloop/a".into(),
                core: Some(1),
                fifo_priority: Some(80),
                cpu_dma_latency: Some(0),
            },
        };
        let parsed = Cli::parse_from(std::iter::once("child".to_owned()).chain(args.to_args())).process;
        assert_eq!(parsed, args);
        let bare = ProcessArgs {
            robot: None,
            instance: InstanceArgs { core: None, fifo_priority: None, cpu_dma_latency: None, ..args.instance.clone() },
            ..args
        };
        assert_eq!(Cli::parse_from(std::iter::once("child".to_owned()).chain(bare.to_args())).process, bare);
    }
}
