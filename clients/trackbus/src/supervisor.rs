//! Starting, watching, restarting and stopping the processes of a lab.

use std::collections::VecDeque;
use std::ffi::OsString;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use file_rotate::compression::Compression;
use file_rotate::suffix::AppendCount;
use file_rotate::{ContentLimit, FileRotate};
use trackbus_support::lab::{RestartPolicy, RestartSection};

/// How a supervised process's log file is rotated: when it passes
/// `max_bytes` it becomes `<key>.log.1` (the older ones move up), and only
/// `keep` old files are kept. A process that logs forever fills at most
/// `(keep + 1) × max_bytes` of the runtime directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LogRotation {
    /// Size after which the file is rotated (at the end of a line).
    pub max_bytes: usize,
    /// Rotated files kept.
    pub keep: usize,
}

impl Default for LogRotation {
    fn default() -> Self {
        Self {
            max_bytes: 4 << 20,
            keep: 3,
        }
    }
}

type LogFile = FileRotate<AppendCount>;

/// How to run one process of the lab.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcSpec {
    /// `fusion` or the device id.
    pub key: String,
    /// What it is, for the screen: `fusion`, `sim`, `fastrak`, ...
    pub kind: String,
    /// The program.
    pub program: PathBuf,
    /// Its arguments.
    pub args: Vec<OsString>,
    /// A fingerprint of the configuration it runs with: when it changes the
    /// process is restarted.
    pub fingerprint: String,
}

/// Where a supervised process is in its life.
#[derive(Debug, Clone, PartialEq)]
pub enum ProcState {
    /// Running with this pid.
    Running(u32),
    /// Waiting to be restarted.
    Backoff {
        /// When.
        until: Instant,
    },
    /// Exited and will not be restarted (policy).
    Exited(String),
    /// Restarted too often; not restarted again.
    GaveUp(String),
    /// Stopped on request.
    Stopped,
}

/// The last warning or error a process logged.
#[derive(Debug, Clone, Default)]
pub struct LogTail {
    /// Level and message.
    pub last_problem: Option<(String, String)>,
}

/// One supervised process.
#[derive(Debug)]
pub struct Proc {
    /// What to run.
    pub spec: ProcSpec,
    child: Option<Child>,
    /// Current state.
    pub state: ProcState,
    restarts: VecDeque<Instant>,
    /// Restarts since `trackbus up` started.
    pub restarts_total: u32,
    /// How the last run ended.
    pub last_exit: Option<String>,
    started: Option<Instant>,
    /// The log file.
    pub log_path: PathBuf,
    /// The last warning or error it logged.
    pub tail: Arc<Mutex<LogTail>>,
    /// How its log is rotated.
    pub rotation: LogRotation,
}

/// How an exit status reads.
pub fn describe_exit(s: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(0), _) => "exited normally".into(),
        (Some(c), _) => format!("exited with code {c}"),
        (None, Some(9)) => "killed (SIGKILL)".into(),
        (None, Some(11)) => "crashed (SIGSEGV)".into(),
        (None, Some(6)) => "aborted (SIGABRT)".into(),
        (None, Some(sig)) => format!("killed by signal {sig}"),
        (None, None) => "ended".into(),
    }
}

/// Sends `sig` to `pid`.
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) with a pid we spawned; failure (already gone) is harmless.
    unsafe {
        libc::kill(pid as libc::pid_t, sig);
    }
}

impl Proc {
    /// A process that is not started yet.
    pub fn new(spec: ProcSpec, log_dir: &Path) -> Self {
        let log_path = log_dir.join(format!("{}.log", spec.key));
        Self {
            spec,
            child: None,
            state: ProcState::Stopped,
            restarts: VecDeque::new(),
            restarts_total: 0,
            last_exit: None,
            started: None,
            log_path,
            tail: Arc::new(Mutex::new(LogTail::default())),
            rotation: LogRotation::default(),
        }
    }

    /// The pid, when running.
    pub fn pid(&self) -> Option<u32> {
        match self.state {
            ProcState::Running(p) => Some(p),
            _ => None,
        }
    }

    /// Starts the process; its stderr goes to its log file (and the last
    /// warning is kept for the screen).
    pub fn start(&mut self) -> std::io::Result<()> {
        let mut log: LogFile = FileRotate::new(
            &self.log_path,
            AppendCount::new(self.rotation.keep.max(1)),
            ContentLimit::BytesSurpassed(self.rotation.max_bytes.max(1)),
            Compression::None,
            None,
        );
        // One JSON object like the processes' own lines: a path may hold
        // quotes and backslashes.
        let line = serde_json::json!({
            "launcher": "starting",
            "program": self.spec.program.to_string_lossy(),
            "args": self
                .spec
                .args
                .iter()
                .map(|a| a.to_string_lossy())
                .collect::<Vec<_>>(),
        });
        let _ = writeln!(log, "{line}");
        let mut command = Command::new(&self.spec.program);
        command
            .args(&self.spec.args)
            // Own process group: a Ctrl-C in the terminal reaches only the
            // launcher, which then stops everything in order.
            .process_group(0);
        // SAFETY: prctl is async-signal-safe; it makes the child get SIGTERM
        // if the launcher dies without stopping it (even by kill -9).
        unsafe {
            command.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let mut child = command
            .env(trackbus_support::logging::LOG_FORMAT_ENV, "json")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()?;
        if let Some(stderr) = child.stderr.take() {
            let tail = self.tail.clone();
            std::thread::spawn(move || copy_log(stderr, log, tail));
        }
        self.state = ProcState::Running(child.id());
        self.started = Some(Instant::now());
        self.child = Some(child);
        Ok(())
    }

    /// Checks whether the process exited; if so applies the restart policy.
    /// Returns a message when something happened worth telling the user.
    pub fn poll(&mut self, policy: &RestartSection, stopping: bool) -> Option<String> {
        match &self.state {
            ProcState::Running(_) => {
                let child = self.child.as_mut()?;
                let status = match child.try_wait() {
                    Ok(Some(s)) => s,
                    Ok(None) => return None,
                    Err(_) => return None,
                };
                self.child = None;
                let how = describe_exit(&status);
                self.last_exit = Some(how.clone());
                if stopping {
                    self.state = ProcState::Stopped;
                    return None;
                }
                let restart = match policy.policy {
                    RestartPolicy::Never => false,
                    RestartPolicy::OnFailure => !status.success(),
                    RestartPolicy::Always => true,
                };
                if !restart {
                    self.state = ProcState::Exited(how.clone());
                    return Some(format!(
                        "{} {how}; not restarting (restart policy)",
                        self.spec.key
                    ));
                }
                let now = Instant::now();
                let window = Duration::from_secs(policy.window_s);
                while self
                    .restarts
                    .front()
                    .is_some_and(|t| now.duration_since(*t) > window)
                {
                    self.restarts.pop_front();
                }
                if self.restarts.len() as u32 >= policy.max_restarts {
                    let why = format!(
                        "{} {how}; gave up after {} restarts within {} s — see {}",
                        self.spec.key,
                        self.restarts.len(),
                        policy.window_s,
                        self.log_path.display()
                    );
                    self.state = ProcState::GaveUp(why.clone());
                    return Some(why);
                }
                // A process that ran a long time before failing starts over
                // with the shortest delay.
                let ran = self
                    .started
                    .map(|s| now.duration_since(s))
                    .unwrap_or_default();
                let n = if ran > window {
                    0
                } else {
                    self.restarts.len() as u32
                };
                let delay = policy
                    .initial_backoff_ms
                    .saturating_mul(1u64 << n.min(16))
                    .min(policy.max_backoff_ms);
                self.restarts.push_back(now);
                self.restarts_total += 1;
                self.state = ProcState::Backoff {
                    until: now + Duration::from_millis(delay),
                };
                Some(format!("{} {how}; restarting in {delay} ms", self.spec.key))
            }
            ProcState::Backoff { until } if !stopping && Instant::now() >= *until => {
                match self.start() {
                    Ok(()) => None,
                    Err(e) => {
                        let why = format!("{} cannot be started: {e}", self.spec.key);
                        self.state = ProcState::GaveUp(why.clone());
                        Some(why)
                    }
                }
            }
            _ => None,
        }
    }

    /// Asks the process to stop (SIGTERM).
    pub fn terminate(&mut self) {
        if let Some(pid) = self.pid() {
            signal(pid, libc::SIGTERM);
        }
        if matches!(self.state, ProcState::Backoff { .. }) {
            self.state = ProcState::Stopped;
        }
    }

    /// Stops the process: SIGTERM, then SIGKILL after `timeout`; always reaps it.
    pub fn stop(&mut self, timeout: Duration) {
        self.terminate();
        let deadline = Instant::now() + timeout;
        if let Some(child) = self.child.as_mut() {
            loop {
                match child.try_wait() {
                    Ok(Some(s)) => {
                        self.last_exit = Some(describe_exit(&s));
                        break;
                    }
                    Ok(None) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(10))
                    }
                    _ => {
                        let _ = child.kill();
                        if let Ok(s) = child.wait() {
                            self.last_exit =
                                Some(format!("{} after SIGTERM timeout", describe_exit(&s)));
                        }
                        break;
                    }
                }
            }
        }
        self.child = None;
        self.state = ProcState::Stopped;
    }
}

/// Copies a child's stderr into its log file, remembering the last warning
/// or error (JSON lines from trackbus processes, plain text otherwise).
fn copy_log(stderr: std::process::ChildStderr, mut log: LogFile, tail: Arc<Mutex<LogTail>>) {
    let reader = BufReader::new(stderr);
    for line in reader.lines() {
        let Ok(line) = line else { break };
        // One write per line: the file is rotated only between lines.
        let _ = log.write_all(format!("{line}\n").as_bytes());
        let problem = match serde_json::from_str::<serde_json::Value>(&line) {
            Ok(v) => {
                let level = v.get("level").and_then(|l| l.as_str()).unwrap_or("");
                if level == "WARN" || level == "ERROR" {
                    let msg = v
                        .get("message")
                        .and_then(|m| m.as_str())
                        .unwrap_or("")
                        .to_owned();
                    Some((level.to_owned(), msg))
                } else {
                    None
                }
            }
            Err(_) if !line.trim().is_empty() => Some(("OUTPUT".to_owned(), line.clone())),
            Err(_) => None,
        };
        if let Some(p) = problem
            && let Ok(mut t) = tail.lock()
        {
            t.last_problem = Some(p);
        }
    }
}

/// Finds a trackbus binary: next to this executable first (a cargo build
/// puts them all in one directory), then on PATH (`which`: only files this
/// user may execute).
pub fn find_binary(name: &str) -> Result<PathBuf, String> {
    let beside = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(Path::to_owned));
    if let Some(dir) = beside
        && let Ok(p) = which::which_in(name, Some(&dir), &dir)
    {
        return Ok(p);
    }
    which::which(name).map_err(|_| {
        format!(
            "cannot find the program {name:?} next to trackbus or on PATH; build every binary with `cargo build --workspace --bins`"
        )
    })
}

/// Finds the program of an `exec` device: a bare name on PATH, a path with
/// a directory relative to the lab file's directory (`base`). It must be
/// an executable file.
pub fn find_command(command: &Path, base: &Path) -> Result<PathBuf, String> {
    if command.components().count() > 1 {
        let p = if command.is_absolute() {
            command.to_owned()
        } else {
            base.join(command)
        };
        // `which` with a path checks that it is an executable file.
        which::which(&p).map_err(|_| {
            if p.is_file() {
                format!("{} is not executable (chmod +x it)", p.display())
            } else {
                format!(
                    "{} does not exist (the command {:?} is resolved relative to the lab file's directory)",
                    p.display(),
                    command.display().to_string()
                )
            }
        })
    } else {
        which::which(command).map_err(|_| {
            format!(
                "cannot find the program {:?} on PATH",
                command.display().to_string()
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(program: &str, args: &[&str]) -> ProcSpec {
        ProcSpec {
            key: "t".into(),
            kind: "test".into(),
            program: program.into(),
            args: args.iter().map(OsString::from).collect(),
            fingerprint: String::new(),
        }
    }

    fn policy(max_restarts: u32) -> RestartSection {
        RestartSection {
            initial_backoff_ms: 10,
            max_backoff_ms: 40,
            max_restarts,
            ..RestartSection::default()
        }
    }

    fn wait_for(
        p: &mut Proc,
        pol: &RestartSection,
        what: impl Fn(&ProcState) -> bool,
    ) -> Vec<String> {
        let mut msgs = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(10);
        while !what(&p.state) {
            assert!(
                Instant::now() < deadline,
                "timed out in state {:?}",
                p.state
            );
            if let Some(m) = p.poll(pol, false) {
                msgs.push(m);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        msgs
    }

    #[test]
    fn the_launcher_line_is_json_whatever_the_path_holds() {
        let dir = std::env::temp_dir().join(format!("tb-json-{}", std::process::id()));
        let odd = dir.join("a \"quoted\" \\ dir");
        std::fs::create_dir_all(&odd).unwrap();
        let program = odd.join("tr\"ue");
        std::os::unix::fs::symlink(which::which("true").unwrap(), &program).unwrap();
        let mut p = Proc::new(
            spec(program.to_str().unwrap(), &["x\"y", "back\\slash"]),
            &dir,
        );
        p.start().unwrap();
        wait_for(&mut p, &policy(0), |s| !matches!(s, ProcState::Running(_)));
        let log = std::fs::read_to_string(&p.log_path).unwrap();
        let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
        assert_eq!(first["launcher"], "starting");
        assert_eq!(first["program"], program.to_str().unwrap());
        assert_eq!(first["args"], serde_json::json!(["x\"y", "back\\slash"]));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_process_that_logs_forever_has_its_log_rotated_and_old_files_dropped() {
        let dir = std::env::temp_dir().join(format!("tb-rot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut p = Proc::new(
            spec(
                "sh",
                &[
                    "-c",
                    "i=0; while [ $i -lt 400 ]; do i=$((i+1)); echo line-$i-of-a-chatty-driver >&2; done",
                ],
            ),
            &dir,
        );
        p.rotation = LogRotation {
            max_bytes: 1000,
            keep: 2,
        };
        p.start().unwrap();
        wait_for(&mut p, &policy(0), |s| !matches!(s, ProcState::Running(_)));
        let deadline = Instant::now() + Duration::from_secs(10);
        let current = || std::fs::read_to_string(&p.log_path).unwrap_or_default();
        while !current().contains("line-400-") && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, ["t.log", "t.log.1", "t.log.2"]);
        for n in &names {
            let text = std::fs::read_to_string(dir.join(n)).unwrap();
            // Rotated only after a whole line, never far past the limit.
            assert!(text.len() < 1000 + 64, "{n}: {} bytes", text.len());
            assert!(text.ends_with('\n'), "{n} ends mid-line");
        }
        // The newest lines are in the current file, the oldest are gone.
        assert!(current().contains("line-400-of"));
        let all: String = names
            .iter()
            .map(|n| std::fs::read_to_string(dir.join(n)).unwrap())
            .collect();
        assert!(!all.contains("line-1-of"), "the oldest lines were kept");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn exec_commands_are_found_relative_to_the_lab_and_must_be_executable() {
        let dir = std::env::temp_dir().join(format!("tb-find-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let e = find_command(Path::new("./nope"), &dir).unwrap_err();
        assert!(
            e.contains(&dir.join("./nope").display().to_string()) && e.contains("does not exist"),
            "{e}"
        );
        let script = dir.join("drv.sh");
        std::fs::write(&script, "#!/bin/sh\n").unwrap();
        let e = find_command(Path::new("./drv.sh"), &dir).unwrap_err();
        assert!(e.contains("not executable"), "{e}");
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
        let found = find_command(Path::new("./drv.sh"), &dir).unwrap();
        assert_eq!(
            found.canonicalize().unwrap(),
            script.canonicalize().unwrap()
        );
        assert!(find_command(Path::new("sh"), &dir).is_ok());
        assert!(find_command(Path::new("no-such-program-tb"), &dir).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_crashing_process_is_restarted_with_backoff_then_given_up() {
        let dir = std::env::temp_dir().join(format!("tb-sup-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut p = Proc::new(spec("sh", &["-c", "echo boom >&2; exit 3"]), &dir);
        let pol = policy(2);
        p.start().unwrap();
        let msgs = wait_for(&mut p, &pol, |s| matches!(s, ProcState::GaveUp(_)));
        assert_eq!(p.restarts_total, 2, "{msgs:?}");
        assert!(
            msgs[0].contains("exited with code 3") && msgs[0].contains("restarting in 10 ms"),
            "{msgs:?}"
        );
        assert!(msgs[1].contains("restarting in 20 ms"), "{msgs:?}");
        assert!(
            msgs.last().unwrap().contains("gave up after 2 restarts"),
            "{msgs:?}"
        );
        // The log copier thread of the last run may still be writing.
        let deadline = Instant::now() + Duration::from_secs(5);
        let count = || {
            let log = std::fs::read_to_string(&p.log_path).unwrap();
            log.lines().filter(|l| *l == "boom").count()
        };
        while count() < 3 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(count(), 3);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_clean_exit_is_not_restarted_on_failure_policy_and_stop_reaps() {
        let dir = std::env::temp_dir().join(format!("tb-sup2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let pol = policy(5);
        let mut p = Proc::new(spec("true", &[]), &dir);
        p.start().unwrap();
        wait_for(&mut p, &pol, |s| matches!(s, ProcState::Exited(_)));

        // A process that ignores SIGTERM is killed after the timeout, and reaped.
        let mut q = Proc::new(
            spec("sh", &["-c", "trap '' TERM; while :; do sleep 0.05; done"]),
            &dir,
        );
        q.start().unwrap();
        let pid = q.pid().unwrap();
        std::thread::sleep(Duration::from_millis(100));
        q.stop(Duration::from_millis(200));
        assert_eq!(q.state, ProcState::Stopped);
        assert!(
            q.last_exit.as_deref().unwrap().contains("SIGTERM timeout"),
            "{:?}",
            q.last_exit
        );
        // SAFETY: probing a pid with signal 0 has no effect on it.
        let alive = unsafe { libc::kill(pid as i32, 0) } == 0;
        assert!(!alive, "child still exists (zombie or running)");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
