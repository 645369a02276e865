//! A policy server started from the torch venv (tools/serve/serve.py or a
//! test server) on a free port, stopped when dropped. Shared by tests/remote.rs
//! tests/lerobot.rs and benches/remote.rs.
#![allow(dead_code)] // each user takes its own subset

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The torch venv's python (tools/setup).
pub fn python() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".deps/torch-venv/bin/python")
}

pub struct Server {
    child: Child,
    pub port: u16,
}

impl Server {
    /// Runs `script` (relative to the repository) with `args`; it writes its
    /// port to the `--port-file` given here once listening.
    pub fn start(script: &str, args: &[&str], dir: &Path) -> Server {
        Server::start_with(&python(), script, args, dir)
    }

    /// The same with another venv's `python` (the lerobot venv's, say).
    pub fn start_with(python: &Path, script: &str, args: &[&str], dir: &Path) -> Server {
        let port_file = dir.join(format!("port-{}", std::process::id()));
        let _ = std::fs::remove_file(&port_file);
        let mut command = Command::new(python);
        command.arg(Path::new(env!("CARGO_MANIFEST_DIR")).join(script)).args(args).arg("--port-file").arg(&port_file);
        if script.ends_with("serve.py") {
            command.args(["--port", "0"]);
        }
        let child = command
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("{} runs (tools/setup): {e}", python.display()));
        let mut server = Server { child, port: 0 };
        let start = Instant::now();
        while server.port == 0 {
            if let Ok(text) = std::fs::read_to_string(&port_file) {
                server.port = text.trim().parse().unwrap();
            } else if let Ok(Some(status)) = server.child.try_wait() {
                panic!("{script} exited before listening: {status}");
            } else {
                assert!(start.elapsed() < Duration::from_secs(120), "{script} did not start listening");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        server
    }

    pub fn url(&self) -> String {
        format!("ws://127.0.0.1:{}", self.port)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
