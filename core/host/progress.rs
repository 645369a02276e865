//! A run's progress on stderr.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::results::EpisodeRecord;

/// Progress on stderr: on a terminal an indicatif bar with the successes per
/// mode, the rate and the ETA; elsewhere (a pipe, a Slurm log) a line per
/// episode; nothing with `--quiet`.
pub struct Progress {
    total: usize,
    finished: usize,
    /// Successes and episodes per mode, this run's and the resumed ones'.
    successes: BTreeMap<String, (usize, usize)>,
    display: Display,
}

enum Display {
    Quiet,
    Lines,
    Bar(ProgressBar),
}

impl Progress {
    pub fn new(total: usize, finished: usize, quiet: bool) -> Self {
        let display = match (quiet, std::io::stderr().is_terminal()) {
            (true, _) => Display::Quiet,
            (false, false) => Display::Lines,
            (false, true) => Display::Bar(bar(total, finished)),
        };
        Progress { total, finished, successes: BTreeMap::new(), display }
    }

    pub fn note(&self, message: &str) {
        match &self.display {
            Display::Quiet => {}
            Display::Lines => say(format_args!("{message}\n")),
            Display::Bar(bar) => bar.println(message),
        }
    }

    pub fn finished(&mut self, record: &EpisodeRecord) {
        self.finished += 1;
        let entry = self.successes.entry(record.mode.clone()).or_default();
        entry.0 += record.outcome.success as usize;
        entry.1 += 1;
        match &self.display {
            Display::Quiet => {}
            Display::Lines => say(format_args!("{}\n", self.line(record))),
            Display::Bar(bar) => {
                bar.set_position(self.finished as u64);
                bar.set_message(self.successes_so_far());
            }
        }
    }

    pub fn done(&self) {
        if let Display::Bar(bar) = &self.display {
            // Left drawn, and the cursor below it for what the run prints next.
            bar.abandon();
        }
    }

    /// "vla_only 3/5  vlaps 4/5": successes of the episodes this run finished.
    fn successes_so_far(&self) -> String {
        let modes: Vec<String> = self.successes.iter().map(|(m, (s, n))| format!("{m} {s}/{n}")).collect();
        modes.join("  ")
    }

    fn line(&self, record: &EpisodeRecord) -> String {
        let variant = if record.variant.is_empty() { String::new() } else { format!(" [{}]", record.variant) };
        format!(
            "[{}/{}]{variant} {} {}#{} seed {}: {} in {} steps ({:.2} s){}",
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
        )
    }
}

/// The bar starts at the episodes a resumed run already has, and its rate and
/// ETA count only the episodes this run finishes.
fn bar(total: usize, finished: usize) -> ProgressBar {
    let style =
        ProgressStyle::with_template("[{bar:20}] {pos}/{len} episodes  {msg}  {per_hour} episodes/h  ETA {eta}")
            .expect("the template is valid")
            .with_key("per_hour", |state: &indicatif::ProgressState, out: &mut dyn std::fmt::Write| {
                let _ = write!(out, "{:.1}", state.per_sec() * 3600.0);
            })
            .progress_chars("#>-");
    let bar = ProgressBar::with_draw_target(Some(total as u64), ProgressDrawTarget::stderr())
        .with_style(style)
        .with_position(finished as u64);
    bar.reset_eta();
    // Redrawn every second, so the ETA moves between episodes minutes apart.
    bar.enable_steady_tick(Duration::from_secs(1));
    bar
}

/// Writes to stderr, ignoring a closed one: progress is never worth a worker.
fn say(text: std::fmt::Arguments) {
    let _ = std::io::stderr().write_fmt(text);
}
