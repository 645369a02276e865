//! Running every planned episode, in parallel workers, appending each result to
//! `episodes.jsonl` as it finishes so that an interrupted run resumes where it stopped.

use std::collections::{HashMap, HashSet, VecDeque};
use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Mutex};

use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;
use serde_json::json;
use vlaps_search::rng::Rng;
use vlaps_search::{run_episode, EpisodeOutcome, EpisodeParts, Mode};

use crate::prepare::{Instances, Prepared};
use crate::records::{fingerprint, summarize, table, EpisodeRecord, Summary};

/// One episode to run: which variant, mode, task, initial state and seed.
#[derive(Debug, Clone)]
pub struct Planned {
    pub variant: usize,
    pub mode: Mode,
    pub task_index: u32,
    pub task: String,
    pub init_state: u32,
    pub seed: u64,
    pub key: String,
    pub fingerprint: String,
}

/// The episodes of all variants, in a fixed order.
pub fn plan(prepared: &[Prepared]) -> Vec<Planned> {
    let mut planned = Vec::new();
    for (v, p) in prepared.iter().enumerate() {
        let c = &p.config;
        for &mode in &c.modes {
            // Only what the outcome depends on: a VLA-only episode ignores the search
            // settings, so sweep variants that differ only there share it.
            let shared = json!({
                "world": &c.world, "vla": &c.vla, "episode": &c.episode, "chunk_steps": c.search.chunk_steps,
                "versions": [&p.world.record.version, &p.vla.record.version],
            });
            let depends_on = match mode {
                Mode::VlaOnly => shared,
                Mode::Vlaps => json!({
                    "shared": shared, "search": &c.search, "library": &c.library,
                    "distance": &c.distance, "selection": &c.selection,
                    "versions": p.plugin_records().iter().map(|r| r.version.clone()).collect::<Vec<_>>(),
                }),
            };
            for (task_index, task) in &p.tasks {
                for init_state in p.init_states(task) {
                    for &seed in &c.seeds {
                        let identity = json!({
                            "mode": mode.name(), "task": task.name.as_str(), "task_digest": task.digest.as_str(),
                            "init": init_state, "seed": seed,
                        });
                        planned.push(Planned {
                            variant: v,
                            mode,
                            task_index: *task_index,
                            task: task.name.to_string(),
                            init_state,
                            seed,
                            key: format!("{}|{}|{}|{init_state}|{seed}", p.name, mode.name(), task.name),
                            fingerprint: fingerprint(&json!({"identity": identity, "config": depends_on}).to_string()),
                        });
                    }
                }
            }
        }
    }
    planned
}

/// Metadata written once per output directory: what the results depend on.
#[derive(Serialize)]
struct RunInfo<'a> {
    vlaps_host_version: &'static str,
    plugin_api_version: &'static str,
    git_revision: &'static str,
    config_path: &'a Path,
    command_line: Vec<String>,
    started_unix_s: u64,
    /// Hash of every planned episode's fingerprint; a resume must match it.
    experiment_fingerprint: String,
    variants: Vec<serde_json::Value>,
}

pub struct RunOptions<'a> {
    pub config_path: &'a Path,
    pub out_dir: PathBuf,
    pub quiet: bool,
}

pub fn run(prepared: &[Prepared], options: &RunOptions) -> Result<Summary> {
    let planned = plan(prepared);
    let experiment_fingerprint = fingerprint(&planned.iter().map(|p| p.fingerprint.as_str()).collect::<Vec<_>>().join(","));
    fs::create_dir_all(&options.out_dir).with_context(|| format!("creating {}", options.out_dir.display()))?;
    write_run_info(prepared, options, &experiment_fingerprint)?;

    let episodes_path = options.out_dir.join("episodes.jsonl");
    let mut records = read_finished(&episodes_path)?;
    let planned_keys: HashSet<&str> = planned.iter().map(|p| p.key.as_str()).collect();
    records.retain(|r| planned_keys.contains(r.key.as_str()));
    let done: HashMap<String, EpisodeRecord> = records.iter().map(|r| (r.key.clone(), r.clone())).collect();

    // Episodes still to do, grouped by fingerprint: each group is run once.
    let mut groups: Vec<Vec<&Planned>> = Vec::new();
    let mut group_of: HashMap<&str, usize> = HashMap::new();
    for p in planned.iter().filter(|p| !done.contains_key(&p.key)) {
        let g = *group_of.entry(p.fingerprint.as_str()).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(p);
    }
    let mut file = OpenOptions::new()
        .create(true)
        .append(true)
        .open(&episodes_path)
        .with_context(|| format!("opening {}", episodes_path.display()))?;
    let mut progress = Progress::new(planned.len(), records.len(), options.quiet);
    if !records.is_empty() {
        progress.note(&format!("resuming: {} of {} episodes already in {}", records.len(), planned.len(), episodes_path.display()));
    }

    // Groups whose outcome is already known from a finished identical episode.
    let finished_by_fingerprint: HashMap<String, EpisodeOutcome> =
        records.iter().map(|r| (r.fingerprint.clone(), r.outcome.clone())).collect();
    let mut queue = VecDeque::new();
    for (g, members) in groups.iter().enumerate() {
        match finished_by_fingerprint.get(&members[0].fingerprint) {
            Some(outcome) => {
                for p in members {
                    let record = to_record(prepared, p, outcome.clone(), true);
                    append(&mut file, &record, &episodes_path)?;
                    progress.finished(&record);
                    records.push(record);
                }
            }
            None => queue.push_back(g),
        }
    }

    let workers = prepared.iter().map(|p| p.config.workers).max().unwrap_or(1).min(queue.len().max(1));
    let queue = Mutex::new(queue);
    let abort = AtomicBool::new(false);
    let (sender, receiver) = mpsc::channel::<(usize, Result<EpisodeOutcome>)>();
    let mut first_error: Option<anyhow::Error> = None;
    std::thread::scope(|scope| {
        for _ in 0..workers {
            let sender = sender.clone();
            let (queue, abort, groups) = (&queue, &abort, &groups);
            scope.spawn(move || {
                let mut instances: HashMap<usize, Instances> = HashMap::new();
                loop {
                    if abort.load(Ordering::Relaxed) {
                        break;
                    }
                    let Some(g) = queue.lock().unwrap_or_else(|e| e.into_inner()).pop_front() else { break };
                    let result = run_planned(prepared, groups[g][0], &mut instances);
                    if sender.send((g, result)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(sender);
        for (g, result) in receiver {
            match result {
                Ok(outcome) => {
                    for (i, p) in groups[g].iter().enumerate() {
                        let record = to_record(prepared, p, outcome.clone(), i > 0);
                        let action_dim = prepared[p.variant].chunk_shape.action_dim as usize;
                        let written = save_actions(&options.out_dir, &record, action_dim)
                            .and_then(|()| append(&mut file, &record, &episodes_path));
                        if let Err(e) = written {
                            first_error.get_or_insert(e);
                            abort.store(true, Ordering::Relaxed);
                        }
                        progress.finished(&record);
                        records.push(record);
                    }
                }
                Err(e) => {
                    first_error.get_or_insert(e);
                    abort.store(true, Ordering::Relaxed);
                }
            }
        }
    });
    progress.done();
    if let Some(e) = first_error {
        return Err(anyhow!(
            "{e:#}\nthe run stopped; its {} finished episodes are kept in {} and the same command resumes it",
            records.len(),
            episodes_path.display()
        ));
    }

    let order: HashMap<&str, usize> = planned.iter().enumerate().map(|(i, p)| (p.key.as_str(), i)).collect();
    records.sort_by_key(|r| order.get(r.key.as_str()).copied().unwrap_or(usize::MAX));
    let summary = summarize(&records, prepared.len() > 1 || !prepared[0].name.is_empty());
    let summary_path = options.out_dir.join("summary.json");
    fs::write(&summary_path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("writing {}", summary_path.display()))?;
    fs::write(options.out_dir.join("table.txt"), table(&summary))?;
    Ok(summary)
}

fn run_planned(prepared: &[Prepared], p: &Planned, cache: &mut HashMap<usize, Instances>) -> Result<EpisodeOutcome> {
    let variant = &prepared[p.variant];
    let instances = match cache.entry(p.variant) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(e) => e.insert(variant.instances()?),
    };
    let describe = || {
        let variant_name = if variant.name.is_empty() { String::new() } else { format!(" of variant [{}]", variant.name) };
        format!("episode {} task \"{}\" init state {} seed {}{variant_name}", p.mode.name(), p.task, p.init_state, p.seed)
    };
    let (distance, selection, library) = match p.mode {
        Mode::Vlaps => (
            instances.distance.as_ref(),
            instances.selection.as_ref(),
            variant.library.as_ref(),
        ),
        Mode::VlaOnly => (None, None, None),
    };
    let parts = EpisodeParts {
        real: &mut instances.world,
        vla: &mut instances.vla,
        distance,
        selection,
        library,
    };
    // The episode's stream depends on its seed, task and initial state only, so
    // both modes face the same episodes.
    let stream = (p.task_index as u64) << 32 | p.init_state as u64;
    let seed = Rng::derive(p.seed, stream).next_u64();
    run_episode(p.mode, parts, &variant.config.search, &variant.config.episode, p.task_index, p.init_state, seed)
        .map_err(|e| {
            let plugin = match &e {
                vlaps_search::SearchError::World(_) => Some(&variant.world.record),
                vlaps_search::SearchError::Vla(_) => Some(&variant.vla.record),
                vlaps_search::SearchError::Selection(_) => variant.selection.as_ref().map(|s| &s.record),
                vlaps_search::SearchError::Setup(_) => None,
            };
            match plugin {
                Some(r) => anyhow!("{}: {e} (plugin {} {} at {})", describe(), r.name, r.version, r.path.display()),
                None => anyhow!("{}: {e}", describe()),
            }
        })
}

fn to_record(prepared: &[Prepared], p: &Planned, outcome: EpisodeOutcome, reused: bool) -> EpisodeRecord {
    let variant = &prepared[p.variant];
    let actions_file = (variant.config.save_actions && !outcome.actions.is_empty()).then(|| format!("actions/{}.npy", p.fingerprint));
    EpisodeRecord {
        key: p.key.clone(),
        fingerprint: p.fingerprint.clone(),
        variant: prepared[p.variant].name.clone(),
        mode: p.mode.name().into(),
        task: p.task.clone(),
        init_state: p.init_state,
        seed: p.seed,
        reused,
        actions_file,
        outcome,
    }
}

/// Writes an episode's executed actions where its record says.
fn save_actions(out_dir: &Path, record: &EpisodeRecord, action_dim: usize) -> Result<()> {
    let Some(file) = &record.actions_file else { return Ok(()) };
    let path = out_dir.join(file);
    if path.exists() {
        return Ok(());
    }
    fs::create_dir_all(path.parent().expect("actions/ has a parent"))?;
    let values: Vec<f64> = record.outcome.actions.iter().map(|&x| x as f64).collect();
    vlaps_npy::write(&path, &[values.len() / action_dim, action_dim], &values, vlaps_npy::Dtype::F32)?;
    Ok(())
}

fn append(file: &mut File, record: &EpisodeRecord, path: &Path) -> Result<()> {
    let line = serde_json::to_string(record)? + "\n";
    file.write_all(line.as_bytes())
        .and_then(|_| file.flush())
        .with_context(|| format!("appending to {}", path.display()))
}

/// Finished episodes from an earlier, interrupted run. A torn last line (the
/// process died mid-write) is cut off so appending continues cleanly.
fn read_finished(path: &Path) -> Result<Vec<EpisodeRecord>> {
    let Ok(file) = File::open(path) else { return Ok(Vec::new()) };
    let mut records = Vec::new();
    let mut good_bytes = 0u64;
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        if line.trim().is_empty() {
            good_bytes += line.len() as u64 + 1;
            continue;
        }
        match serde_json::from_str::<EpisodeRecord>(&line) {
            Ok(record) => {
                records.push(record);
                good_bytes += line.len() as u64 + 1;
            }
            Err(e) => {
                let total = fs::metadata(path)?.len();
                if good_bytes + line.len() as u64 >= total {
                    eprintln!("warning: {}: dropping an incomplete last line ({e})", path.display());
                    OpenOptions::new().write(true).open(path)?.set_len(good_bytes)?;
                    break;
                }
                bail!("{}: line {} is not an episode record: {e}", path.display(), i + 1);
            }
        }
    }
    Ok(records)
}

fn write_run_info(prepared: &[Prepared], options: &RunOptions, experiment_fingerprint: &str) -> Result<()> {
    let path = options.out_dir.join("run.json");
    if let Ok(text) = fs::read_to_string(&path) {
        let earlier: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
        if earlier["experiment_fingerprint"] != experiment_fingerprint {
            bail!(
                "{} holds results of a different experiment (config, seeds or plugin versions changed); \
                 use another --out directory or remove it",
                options.out_dir.display()
            );
        }
        return Ok(());
    }
    let variants = prepared
        .iter()
        .map(|p| {
            json!({
                "name": p.name,
                "config": p.resolved,
                "plugins": p.plugin_records(),
                "library": p.library.as_ref().map(|l| json!({
                    "path": l.source, "chunks": l.len(), "steps": l.shape.steps, "action_dim": l.shape.action_dim,
                    "normalization": l.normalization,
                })),
                "seeds": p.config.seeds,
                "tasks": p.tasks.iter().map(|(_, t)| json!({
                    "name": t.name.as_str(), "init_states": t.num_init_states, "digest": t.digest.as_str(),
                    "defaults": {
                        "max_steps": t.defaults.max_steps.into_option(),
                        "wait_steps": t.defaults.wait_steps.into_option(),
                        "wait_action": t.defaults.wait_action.as_ref().into_option().map(|a| a.as_slice()),
                    },
                })).collect::<Vec<_>>(),
            })
        })
        .collect();
    let info = RunInfo {
        vlaps_host_version: env!("CARGO_PKG_VERSION"),
        plugin_api_version: vlaps_plugin_api::API_VERSION,
        git_revision: env!("VLAPS_GIT_REVISION"),
        config_path: options.config_path,
        command_line: std::env::args().collect(),
        started_unix_s: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        experiment_fingerprint: experiment_fingerprint.to_string(),
        variants,
    };
    fs::write(&path, serde_json::to_string_pretty(&info)? + "\n").with_context(|| format!("writing {}", path.display()))
}

/// Progress on stderr: a redrawn bar on a terminal, a line per episode otherwise.
struct Progress {
    total: usize,
    finished: usize,
    successes: HashMap<String, (usize, usize)>,
    terminal: bool,
    quiet: bool,
}

impl Progress {
    fn new(total: usize, finished: usize, quiet: bool) -> Self {
        Progress { total, finished, successes: HashMap::new(), terminal: std::io::stderr().is_terminal(), quiet }
    }

    fn note(&self, message: &str) {
        if !self.quiet {
            eprintln!("{message}");
        }
    }

    fn finished(&mut self, record: &EpisodeRecord) {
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
            let mut modes: Vec<String> =
                self.successes.iter().map(|(m, (s, n))| format!("{m} {s}/{n}")).collect();
            modes.sort();
            eprint!("\r[{}{}] {}/{} episodes  {}   ", "#".repeat(filled), "-".repeat(width - filled), self.finished, self.total, modes.join("  "));
        } else {
            let variant = if record.variant.is_empty() { String::new() } else { format!(" [{}]", record.variant) };
            eprintln!(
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
            );
        }
    }

    fn done(&self) {
        if self.terminal && !self.quiet {
            eprintln!();
        }
    }
}
