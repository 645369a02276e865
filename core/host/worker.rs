//! `experiment.isolation = "process"`: each worker of a run is a child process
//! (`vlaps-host worker`, with the run's own config, overrides and output
//! directory) that plays the episodes the host sends it, one at a time, and
//! answers with their outcomes. An abort, a segfault, an out-of-memory kill or
//! a hang then ends only the child: the host records that episode with the
//! signal or the timeout and starts a fresh child for the next one.
//!
//! The protocol is one JSON line each way per episode: the request names the
//! planned episode by its key, the reply is a [`Reply`]. The child writes its
//! episode's action, tree and video files itself, as a thread worker would.
//! Its stdout is the protocol channel, so it points fd 1 at stderr for
//! whatever its plugins print.

use std::collections::{HashMap, VecDeque};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use vlaps_search::{DecisionTree, EpisodeOutcome};

use crate::boundary::CallWatch;
use crate::identity::Planned;
use crate::prepare::{Instances, Prepared};
use crate::results::OutputDir;
use crate::run::{play, save_files, to_record, WATCH_PERIOD};

/// How to start a worker process: the host binary and its arguments.
#[derive(Debug, Clone)]
pub struct WorkerCommand {
    pub exe: PathBuf,
    pub args: Vec<String>,
}

#[derive(Serialize, Deserialize)]
struct Request {
    key: String,
}

#[derive(Serialize, Deserialize)]
enum Reply {
    /// The episode's outcome with the parts its record's file names come
    /// from (serde leaves them out of the record itself).
    Finished { outcome: Box<EpisodeOutcome>, actions: Vec<f32>, trees: Vec<DecisionTree> },
    /// An error the worker survived (a plugin error or panic): it goes on.
    Failed { error: String },
    /// A plugin call outlived its timeout: the worker is to be killed.
    Hung { error: String },
}

/// How a worker process's episode ended other than with an outcome.
pub enum Ended {
    /// The episode failed; the process is fine and takes the next one.
    Failed(anyhow::Error),
    /// The process crashed, hung (and was killed) or could not start.
    Crashed(anyhow::Error),
}

/// The most of a worker's stderr kept to quote when it dies.
const LAST_WORDS_BYTES: usize = 2048;

/// The host's side of one worker process.
pub struct WorkerProcess {
    child: Child,
    requests: ChildStdin,
    replies: BufReader<ChildStdout>,
    /// The end of what the child wrote to stderr (it is also passed on).
    last_words: Arc<Mutex<VecDeque<u8>>>,
}

impl WorkerProcess {
    pub fn spawn(command: &WorkerCommand) -> Result<Self> {
        let mut child = Command::new(&command.exe)
            .args(&command.args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            // Ctrl-C at the terminal is the host's to handle: it stops the
            // run and the children die with it (PR_SET_PDEATHSIG).
            .process_group(0)
            .spawn()
            .with_context(|| format!("starting a worker process ({})", command.exe.display()))?;
        let (requests, replies) = (child.stdin.take().expect("piped"), child.stdout.take().expect("piped"));
        let stderr = child.stderr.take().expect("piped");
        let last_words = Arc::new(Mutex::new(VecDeque::new()));
        let tail = last_words.clone();
        std::thread::spawn(move || pass_on(stderr, &tail));
        Ok(WorkerProcess { child, requests, replies: BufReader::new(replies), last_words })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Plays episode `key` in the child.
    pub fn run(&mut self, key: &str) -> Result<EpisodeOutcome, Ended> {
        let request = serde_json::to_string(&Request { key: key.into() }).expect("a key serializes");
        let mut line = String::new();
        let answered = writeln!(self.requests, "{request}")
            .and_then(|()| self.requests.flush())
            .and_then(|()| self.replies.read_line(&mut line));
        match answered {
            Ok(n) if n > 0 => {}
            _ => return Err(Ended::Crashed(self.died())),
        }
        match serde_json::from_str::<Reply>(&line) {
            Ok(Reply::Finished { mut outcome, actions, trees }) => {
                (outcome.actions, outcome.trees) = (actions, trees);
                Ok(*outcome)
            }
            Ok(Reply::Failed { error }) => Err(Ended::Failed(anyhow!(error))),
            Ok(Reply::Hung { error }) => {
                self.kill();
                Err(Ended::Crashed(anyhow!("{error}; its worker process (pid {}) was killed", self.pid())))
            }
            Err(e) => {
                self.kill();
                Err(Ended::Crashed(anyhow!("worker process (pid {}) answered what is no reply ({e})", self.pid())))
            }
        }
    }

    /// Why the child stopped answering, once it has ended.
    fn died(&mut self) -> anyhow::Error {
        let status = self.child.wait();
        // The stderr thread may still be passing on the last lines.
        std::thread::sleep(WATCH_PERIOD);
        let mut words = self.last_words.lock().unwrap_or_else(|e| e.into_inner());
        let words = String::from_utf8_lossy(words.make_contiguous()).trim().to_string();
        let how = match status {
            Ok(status) => describe_exit(status),
            Err(e) => format!("could not be waited for ({e})"),
        };
        let said = match words.is_empty() {
            true => String::new(),
            false => format!("; its last words: {}", words.replace('\n', " | ")),
        };
        anyhow!("the worker process (pid {}) {how}{said}", self.pid())
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for WorkerProcess {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Copies the child's stderr to ours, keeping its end.
fn pass_on(mut stderr: impl Read, tail: &Mutex<VecDeque<u8>>) {
    let mut buffer = [0u8; 4096];
    while let Ok(n) = stderr.read(&mut buffer) {
        if n == 0 {
            break;
        }
        // A closed stderr of our own is no reason to stop reading the child's.
        let _ = std::io::stderr().write_all(&buffer[..n]);
        let mut tail = tail.lock().unwrap_or_else(|e| e.into_inner());
        tail.extend(&buffer[..n]);
        let excess = tail.len().saturating_sub(LAST_WORDS_BYTES);
        tail.drain(..excess);
    }
}

fn describe_exit(status: ExitStatus) -> String {
    if let Some(signal) = status.signal() {
        let what = match signal {
            libc::SIGABRT => "SIGABRT, an abort",
            libc::SIGSEGV => "SIGSEGV, a segmentation fault",
            libc::SIGBUS => "SIGBUS, a bus error (a truncated or replaced library gives one)",
            libc::SIGKILL => "SIGKILL: killed, as the out-of-memory killer does",
            libc::SIGFPE => "SIGFPE, an arithmetic fault",
            libc::SIGILL => "SIGILL, an illegal instruction",
            libc::SIGTERM => "SIGTERM",
            _ => "a signal",
        };
        return format!("died of signal {signal} ({what})");
    }
    match status.code() {
        Some(code) => format!("exited with status {code}"),
        None => "ended".into(),
    }
}

/// The child's side: serves the host's requests until its stdin closes.
pub fn serve(prepared: &[Prepared], plan: &[Planned], out: &OutputDir) -> Result<()> {
    let channel = Arc::new(Mutex::new(protocol_channel()?));
    die_with_parent();
    if let Some(mb) = prepared[0].config.worker_memory_mb {
        limit_memory(mb)?;
    }
    let watch = Arc::new(CallWatch::default());
    watch_calls(watch.clone(), channel.clone());
    let planned: HashMap<&str, &Planned> = plan.iter().map(|p| (p.key.as_str(), p)).collect();
    let mut instances: HashMap<usize, Instances> = HashMap::new();
    for line in std::io::stdin().lock().lines() {
        let line = line.context("reading the host's request")?;
        let request: Request = serde_json::from_str(&line).context("the host's request")?;
        let Some(&p) = planned.get(request.key.as_str()) else { bail!("no planned episode {}", request.key) };
        let played = play(out, prepared, p, &mut instances, &watch).and_then(|outcome| {
            save_files(out, prepared, p, &to_record(prepared, p, outcome.clone(), false)).map(|()| outcome)
        });
        let reply = match played {
            Ok(mut outcome) => Reply::Finished {
                actions: std::mem::take(&mut outcome.actions),
                trees: std::mem::take(&mut outcome.trees),
                outcome: Box::new(outcome),
            },
            Err(e) => Reply::Failed { error: format!("{e:#}") },
        };
        send(&channel, &reply)?;
    }
    Ok(())
}

fn send(channel: &Mutex<std::fs::File>, reply: &Reply) -> Result<()> {
    let line = serde_json::to_string(reply)?;
    let mut channel = channel.lock().unwrap_or_else(|e| e.into_inner());
    writeln!(channel, "{line}").and_then(|()| channel.flush()).context("answering the host")
}

/// Reports the first call that outlives its timeout as `Hung`; the host then
/// kills this process, so the thread has nothing more to do.
fn watch_calls(watch: Arc<CallWatch>, channel: Arc<Mutex<std::fs::File>>) {
    std::thread::spawn(move || loop {
        std::thread::sleep(WATCH_PERIOD);
        if let Some(call) = watch.overdue(Instant::now()) {
            let _ = send(&channel, &Reply::Hung { error: call.describe_timeout() });
            return;
        }
    });
}

/// The protocol's end of stdout, with fd 1 pointed at stderr from then on.
fn protocol_channel() -> Result<std::fs::File> {
    use std::os::fd::FromRawFd;
    std::io::stdout().flush()?;
    // SAFETY: dup and dup2 on the process's own standard descriptors; the new
    // descriptor is owned by the File alone.
    unsafe {
        let protocol = libc::dup(1);
        if protocol < 0 || libc::dup2(2, 1) < 0 {
            bail!("redirecting stdout: {}", std::io::Error::last_os_error());
        }
        Ok(std::fs::File::from_raw_fd(protocol))
    }
}

/// A worker outlives no host, however the host ends.
fn die_with_parent() {
    // SAFETY: prctl with PR_SET_PDEATHSIG only sets a flag of this process.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
    }
}

fn limit_memory(mb: u64) -> Result<()> {
    let bytes = mb.saturating_mul(1 << 20);
    let limit = libc::rlimit { rlim_cur: bytes, rlim_max: bytes };
    // SAFETY: setrlimit reads the struct it is given.
    if unsafe { libc::setrlimit(libc::RLIMIT_AS, &limit) } != 0 {
        bail!("experiment.worker_memory_mb = {mb}: setrlimit: {}", std::io::Error::last_os_error());
    }
    Ok(())
}
