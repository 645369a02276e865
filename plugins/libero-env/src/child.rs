//! The child process: LIBERO's env behind `tools/libero/world_server.py`, one
//! request and one answer at a time over its stdin and stdout. A reader thread
//! hands answers over a channel, so that a hung child is a timeout, not a hung
//! host; its stderr's last lines go into every error about it.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, BufWriter};
use std::path::PathBuf;
use std::process::{Child as Process, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use vlaps_wire::{self as wire, Field, Value};

/// stderr lines kept for error messages.
const TAIL_LINES: usize = 12;

/// How to start a child.
#[derive(Debug, Clone)]
pub struct Launch {
    pub python: PathBuf,
    pub server: PathBuf,
    pub timeout: Duration,
}

pub struct Child {
    process: Process,
    stdin: BufWriter<ChildStdin>,
    answers: Receiver<std::io::Result<Option<Vec<u8>>>>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    timeout: Duration,
}

impl Child {
    pub fn start(launch: &Launch) -> Result<Child, String> {
        let mut process = Command::new(&launch.python)
            .arg(&launch.server)
            .env("PYTHONUNBUFFERED", "1")
            .env("MUJOCO_GL", std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| format!("cannot start {} {}: {e}", launch.python.display(), launch.server.display()))?;
        let stdin = BufWriter::new(process.stdin.take().expect("piped"));
        let mut stdout = process.stdout.take().expect("piped");
        let (sender, answers) = mpsc::channel();
        std::thread::spawn(move || loop {
            let frame = wire::read_frame(&mut stdout);
            let done = !matches!(frame, Ok(Some(_)));
            if sender.send(frame).is_err() || done {
                return;
            }
        });
        let stderr = Arc::new(Mutex::new(VecDeque::new()));
        let tail = stderr.clone();
        let pipe = process.stderr.take().expect("piped");
        std::thread::spawn(move || {
            for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                let mut tail = tail.lock().unwrap_or_else(|p| p.into_inner());
                if tail.len() == TAIL_LINES {
                    tail.pop_front();
                }
                tail.push_back(line);
            }
        });
        Ok(Child { process, stdin, answers, stderr, timeout: launch.timeout })
    }

    fn stderr_tail(&self) -> String {
        // The reader thread may still be draining the pipe of a child that just died.
        std::thread::sleep(Duration::from_millis(50));
        let tail = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        match tail.is_empty() {
            true => "it wrote nothing on stderr".into(),
            false => format!("its last stderr lines:\n  {}", tail.iter().cloned().collect::<Vec<_>>().join("\n  ")),
        }
    }

    /// Whether the child is gone (then every call fails, and the plugin starts a new one).
    pub fn exited(&mut self) -> bool {
        !matches!(self.process.try_wait(), Ok(None))
    }

    /// Sends `method` with `args`; the `ok` value of the answer. Errors name
    /// the method and what the child said, or how it died.
    pub fn call(&mut self, method: &str, args: Vec<(String, Field)>) -> Result<Value, String> {
        let pid = self.process.id();
        let mut fields = vec![("method".to_string(), Field::Text(method.into()))];
        fields.extend(args);
        let request = wire::encode_request(&fields);
        if let Err(e) = wire::write_frame(&mut self.stdin, &request) {
            return Err(self.death(method, &format!("could not be written to ({e})")));
        }
        let frame = match self.answers.recv_timeout(self.timeout) {
            Ok(Ok(Some(frame))) => frame,
            Ok(Ok(None)) | Err(RecvTimeoutError::Disconnected) => return Err(self.death(method, "closed its output")),
            Ok(Err(e)) => return Err(self.death(method, &format!("sent a broken frame ({e})"))),
            Err(RecvTimeoutError::Timeout) => {
                let _ = self.process.kill();
                let _ = self.process.wait();
                return Err(format!(
                    "LIBERO's env (child process {pid}) did not answer `{method}` within {:.0} s (timeout_s) and was stopped; {}",
                    self.timeout.as_secs_f64(),
                    self.stderr_tail()
                ));
            }
        };
        let answer =
            wire::decode(&frame).map_err(|e| format!("LIBERO's env answered `{method}` with a frame that is {e}"))?;
        if let Some(ok) = wire::entry(&answer, "ok") {
            return Ok(ok.clone());
        }
        match wire::entry(&answer, "error").and_then(Value::as_str) {
            Some(traceback) => {
                let last = traceback.trim_end().lines().last().unwrap_or("").trim();
                Err(format!("LIBERO's env failed in `{method}`: {last}\n{}", traceback.trim_end()))
            }
            None => Err(format!("LIBERO's env answered `{method}` with {}", wire::summarize(&answer))),
        }
    }

    fn death(&mut self, method: &str, what: &str) -> String {
        let pid = self.process.id();
        let status = match self.process.wait() {
            Ok(status) => status.to_string(),
            Err(e) => format!("unknown status ({e})"),
        };
        format!(
            "LIBERO's env (child process {pid}) {what} during `{method}`: it ended with {status}; {}",
            self.stderr_tail()
        )
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        // The child holds nothing worth a graceful end: an env and a GL context.
        let _ = self.process.kill();
        let _ = self.process.wait();
    }
}
