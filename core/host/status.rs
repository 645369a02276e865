//! `check` on a run's output directory: how far the run is, counted as a
//! resume would count it, read without changing episodes.jsonl (a run may be
//! appending to it).

use std::collections::HashMap;
use std::path::Path;

use anyhow::Result;
use vlaps_config::RunOrder;

use crate::identity::Planned;
use crate::prepare::Prepared;
use crate::results::{render, seconds, EpisodeRecord, OutputDir};

#[derive(Default)]
struct Cell {
    planned: usize,
    finished: usize,
    successes: usize,
    wall_s: f64,
}

impl Cell {
    fn mean_wall_s(&self) -> Option<f64> {
        (self.finished > 0).then(|| self.wall_s / self.finished as f64)
    }
}

/// Per variant and mode, in plan order: episodes finished of planned, their
/// successes and mean wall time, and an estimate of the time left; `None`
/// when `out_dir` holds no episodes.jsonl.
pub fn status(prepared: &[Prepared], planned: &[Planned], out_dir: &Path) -> Result<Option<String>> {
    let out = OutputDir::new(out_dir);
    let path = out.episodes_path();
    if !path.exists() {
        return Ok(None);
    }
    let records = out.parse_finished()?.records;
    // An episode that ended with a plugin error is run again, as on a resume.
    let finished: HashMap<&str, &EpisodeRecord> =
        records.iter().filter(|r| r.error.is_none()).map(|r| (r.key.as_str(), r)).collect();
    let mut order: Vec<(usize, &str)> = Vec::new();
    let mut cells: HashMap<(usize, &str), Cell> = HashMap::new();
    for p in planned {
        let id = (p.variant, p.mode.name());
        let cell = cells.entry(id).or_insert_with(|| {
            order.push(id);
            Cell::default()
        });
        cell.planned += 1;
        if let Some(r) = finished.get(p.key.as_str()) {
            cell.finished += 1;
            cell.successes += r.outcome.success as usize;
            cell.wall_s += r.outcome.wall_time_s;
        }
    }

    let mut rows = vec![["variant", "mode", "finished", "success so far", "wall per episode", "left (one worker)"]
        .map(String::from)
        .to_vec()];
    // A cell with none finished is estimated at its mode's mean over the run.
    let mut of_mode: HashMap<&str, Cell> = HashMap::new();
    for ((_, mode), cell) in &cells {
        let sum = of_mode.entry(mode).or_default();
        sum.finished += cell.finished;
        sum.wall_s += cell.wall_s;
    }
    let (mut left_s, mut unestimated) = (0.0, 0);
    for id in &order {
        let cell = &cells[id];
        let left = cell.planned - cell.finished;
        let estimate = cell.mean_wall_s().or_else(|| of_mode[id.1].mean_wall_s()).map(|mean| mean * left as f64);
        match estimate {
            Some(s) => left_s += s,
            None => unestimated += left,
        }
        let name = &prepared[id.0].name;
        rows.push(vec![
            if name.is_empty() { "-".into() } else { name.clone() },
            id.1.to_string(),
            format!("{}/{}", cell.finished, cell.planned),
            match cell.finished {
                0 => "-".into(),
                n => format!("{:.1}% ({}/{n})", 100.0 * cell.successes as f64 / n as f64, cell.successes),
            },
            cell.mean_wall_s().map_or("-".into(), seconds),
            if left == 0 { "done".into() } else { estimate.map_or("-".into(), hours) },
        ]);
    }
    let total: usize = cells.values().map(|c| c.planned).sum();
    let done: usize = cells.values().map(|c| c.finished).sum();
    let workers = crate::prepare::workers(prepared).max(1);
    let mut text = format!("{}: {done} of {total} planned episodes finished", path.display());
    text += &same_experiment(planned, &out, &records);
    if done < total {
        text += &match out.running_host() {
            Some(holder) => format!("; a host is running on it now ({holder}), with {} to go", total - done),
            None => format!("; the same run command resumes with the other {}", total - done),
        };
        text += &format!(
            ".\nAt the finished episodes' mean wall time per cell \
             (this machine's; a cell with none finished at its mode's mean), about {} left with {workers} worker(s)",
            hours(left_s / workers as f64)
        );
        if unestimated > 0 {
            text += &format!(", not counting {unestimated} episodes of a mode with none finished yet");
        }
        if crate::prepare::order(prepared) == RunOrder::Rounds {
            let rounds = planned.iter().map(|p| p.round + 1).max().unwrap_or(0);
            let complete = (0..rounds)
                .take_while(|&r| planned.iter().filter(|p| p.round == r).all(|p| finished.contains_key(p.key.as_str())))
                .count();
            text += &format!(".\nIn rounds: {complete} of {rounds} complete, every cell holding their episodes");
        }
    }
    Ok(Some(format!("{text}.\n{}", render(&rows))))
}

/// Whether the directory holds this experiment as a resume would judge it: its
/// run.json's experiment fingerprint, and each record's against the plan's.
fn same_experiment(planned: &[Planned], out: &OutputDir, records: &[EpisodeRecord]) -> String {
    let recorded =
        out.run_info().ok().flatten().and_then(|info| info["experiment_fingerprint"].as_str().map(String::from));
    let differing = crate::identity::foreign(planned, records).len();
    let experiment = crate::identity::experiment_fingerprint(planned);
    let mut text = match recorded {
        Some(f) if f == experiment => format!(" (experiment fingerprint {f}, as in run.json)"),
        Some(f) => format!(" (experiment fingerprint {experiment}, run.json has {f}: a resume refuses the directory)"),
        None => format!(" (experiment fingerprint {experiment}; no readable run.json)"),
    };
    if differing > 0 {
        text += &format!(" ({differing} records have another fingerprint than the plan's)");
    }
    text
}

/// Hours, or minutes below one.
fn hours(s: f64) -> String {
    if s >= 3600.0 {
        format!("{:.1} h", s / 3600.0)
    } else {
        format!("{:.0} min", s / 60.0)
    }
}
