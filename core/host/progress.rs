//! A run's progress on stderr.

use std::collections::HashMap;
use std::io::{IsTerminal, Write};

use crate::results::EpisodeRecord;

/// Progress on stderr: a redrawn bar on a terminal, a line per episode otherwise.
pub struct Progress {
    total: usize,
    finished: usize,
    successes: HashMap<String, (usize, usize)>,
    terminal: bool,
    quiet: bool,
}

impl Progress {
    pub fn new(total: usize, finished: usize, quiet: bool) -> Self {
        Progress { total, finished, successes: HashMap::new(), terminal: std::io::stderr().is_terminal(), quiet }
    }

    pub fn note(&self, message: &str) {
        if !self.quiet {
            say(format_args!("{message}\n"));
        }
    }

    pub fn finished(&mut self, record: &EpisodeRecord) {
        self.finished += 1;
        let entry = self.successes.entry(record.mode.clone()).or_default();
        entry.0 += record.outcome.success as usize;
        entry.1 += 1;
        if self.quiet {
            return;
        }
        if self.terminal {
            let width = 30;
            let filled = width * self.finished / self.total.max(1);
            let mut modes: Vec<String> = self.successes.iter().map(|(m, (s, n))| format!("{m} {s}/{n}")).collect();
            modes.sort();
            say(format_args!(
                "\r[{}{}] {}/{} episodes  {}   ",
                "#".repeat(filled),
                "-".repeat(width - filled),
                self.finished,
                self.total,
                modes.join("  ")
            ));
        } else {
            let variant = if record.variant.is_empty() { String::new() } else { format!(" [{}]", record.variant) };
            say(format_args!(
                "[{}/{}]{variant} {} {}#{} seed {}: {} in {} steps ({:.2} s){}\n",
                self.finished,
                self.total,
                record.mode,
                record.task,
                record.init_state,
                record.seed,
                if record.outcome.success { "success" } else { "failure" },
                record.outcome.steps,
                record.outcome.wall_time_s,
                record.outcome.failure.as_ref().map_or(String::new(), |f| format!(", {f}")),
            ));
        }
    }

    pub fn done(&self) {
        if self.terminal && !self.quiet {
            say(format_args!("\n"));
        }
    }
}

/// Writes to stderr, ignoring a closed one: progress is never worth a worker.
fn say(text: std::fmt::Arguments) {
    let _ = std::io::stderr().write_fmt(text);
}
