//! Running every planned episode in parallel workers. Each worker appends its
//! finished episode to `episodes.jsonl` itself, under a lock, before it takes
//! the next one, so that nothing finished is lost when a plugin crashes the
//! process; an interrupted run resumes where it stopped.
//!
//! A plugin error stops the run deterministically: every episode before the
//! failed one (in run order) is finished and kept, none after it is kept
//! (`experiment.on_episode_error = "continue"` records the error instead). A
//! call that outlives its plugin's `timeout_s` is abandoned by the watchdog,
//! which is the main thread.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;
use serde_json::json;
use vlaps_config::{OnEpisodeError, RunOrder};
use vlaps_search::rng::Rng;
use vlaps_search::{run_episode, EpisodeOutcome, EpisodeParts, Mode, ModelWorld, SearchError};

use crate::boundary::CallWatch;
use crate::identity::{experiment_fingerprint, plan, Planned};
use crate::plugins::PluginRecord;
use crate::prepare::{Instances, Prepared};
use crate::records::{summarize, table, EpisodeRecord, Summary};
use crate::shard::{Shard, ShardInfo};
use crate::video;

/// Set by Ctrl-C or SIGTERM: no episode starts after it.
pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// How often the watchdog looks at the workers' open calls.
const WATCH_PERIOD: Duration = Duration::from_millis(50);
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
    /// The layout of the episodes' identities that the fingerprints hash.
    identity_version: u32,
    variants: Vec<serde_json::Value>,
    /// A shard's place in the experiment (`--shard`); `merge` reads it.
    #[serde(skip_serializing_if = "Option::is_none")]
    shard: Option<ShardInfo>,
}

pub struct RunOptions<'a> {
    pub config_path: &'a Path,
    pub out_dir: PathBuf,
    pub quiet: bool,
    /// Resume even though a plugin library's SHA-256 differs from the one recorded.
    pub allow_changed_plugins: bool,
    /// Run only this shard's episodes (`out_dir` is then the shard's own).
    pub shard: Option<Shard>,
}

/// Why a run ended early; each has its own exit code.
pub enum RunStop {
    /// The output directory belongs to another experiment or other plugins (exit 2).
    Refused(anyhow::Error),
    /// A plugin failed, panicked or hung, or results could not be written (exit 1).
    Failed(anyhow::Error),
    /// Ctrl-C or SIGTERM (exit 130).
    Interrupted(anyhow::Error),
}

/// Everything the workers share.
struct Shared {
    prepared: Arc<Vec<Prepared>>,
    /// Groups of identical planned episodes still to run, in run order; the
    /// position in this list is what "before the failed one" means.
    jobs: Vec<Vec<Planned>>,
    queue: Mutex<VecDeque<usize>>,
    /// The smallest job that failed under `on_episode_error = "stop"`.
    stop_at: AtomicUsize,
    sink: Mutex<Sink>,
    out_dir: PathBuf,
    episodes_path: PathBuf,
}

/// Where finished episodes go; one lock guards the file and the bookkeeping.
struct Sink {
    records: Vec<EpisodeRecord>,
    progress: Progress,
    /// Jobs finished in this run, with their keys (dropped again on a stop).
    written: Vec<(usize, Vec<String>)>,
    /// The first error of each failed job.
    failures: BTreeMap<usize, anyhow::Error>,
    workers: HashMap<usize, Worker>,
}

/// What the watchdog knows of a worker thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Worker {
    Idle,
    Busy(usize),
    /// Its call outlived the timeout, or the run was interrupted: whatever it
    /// finishes is not written.
    Abandoned,
    Done,
}

impl Shared {
    fn sink(&self) -> MutexGuard<'_, Sink> {
        self.sink.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn on_error(&self, job: usize) -> OnEpisodeError {
        self.prepared[self.jobs[job][0].variant].config.on_episode_error
    }

    /// Records what became of `job`; the caller holds the sink.
    fn settle(&self, sink: &mut Sink, job: usize, result: Result<EpisodeOutcome>) {
        if job > self.stop_at.load(Ordering::SeqCst) {
            return;
        }
        let (outcome, error) = match result {
            Ok(outcome) => (outcome, None),
            Err(e) if self.on_error(job) == OnEpisodeError::Continue => {
                (EpisodeOutcome::default(), Some(format!("{e:#}")))
            }
            Err(e) => {
                self.stop_at.fetch_min(job, Ordering::SeqCst);
                sink.failures.entry(job).or_insert(e);
                return;
            }
        };
        let mut keys = Vec::new();
        for (i, p) in self.jobs[job].iter().enumerate() {
            let mut record = to_record(&self.prepared, p, outcome.clone(), i > 0);
            record.error = error.clone();
            let action_dim = self.prepared[p.variant].chunk_shape.action_dim as usize;
            let written = save_actions(&self.out_dir, &record, action_dim)
                .and_then(|()| save_trees(&self.out_dir, &record))
                .and_then(|()| append(&self.episodes_path, &record));
            if let Err(e) = written {
                self.stop_at.fetch_min(job, Ordering::SeqCst);
                sink.failures.entry(job).or_insert(e);
                return;
            }
            sink.progress.finished(&record);
            keys.push(record.key.clone());
            sink.records.push(record);
        }
        sink.written.push((job, keys));
    }
}

pub fn run(prepared: Arc<Vec<Prepared>>, options: &RunOptions) -> Result<Summary, RunStop> {
    let failed = RunStop::Failed;
    let planned = plan(&prepared);
    let experiment_fingerprint = experiment_fingerprint(&planned);
    let (planned, shard) = match options.shard {
        Some(shard) => {
            let mine = shard.select(&planned);
            let info = ShardInfo { shard, planned: mine.iter().map(|(at, p)| (*at, p.key.clone())).collect() };
            (mine.into_iter().map(|(_, p)| p).collect(), Some(info))
        }
        None => (planned, None),
    };
    fs::create_dir_all(&options.out_dir)
        .with_context(|| format!("creating {}", options.out_dir.display()))
        .map_err(failed)?;
    // Held until the run returns; the OS lets go of it however the process ends.
    let _claim = claim(&options.out_dir)?;
    write_run_info(&prepared, options, &experiment_fingerprint, shard)?;

    let episodes_path = options.out_dir.join("episodes.jsonl");
    let mut records = read_finished(&episodes_path).map_err(failed)?;
    let planned_keys: HashSet<&str> = planned.iter().map(|p| p.key.as_str()).collect();
    records.retain(|r| planned_keys.contains(r.key.as_str()));
    // An episode that ended with an error has no result yet: it is run again.
    let done: HashSet<String> = records.iter().filter(|r| r.error.is_none()).map(|r| r.key.clone()).collect();
    records.retain(|r| r.error.is_none());

    // Episodes still to do, grouped by fingerprint: each group is run once.
    let mut groups: Vec<Vec<Planned>> = Vec::new();
    let mut group_of: HashMap<String, usize> = HashMap::new();
    for p in planned.iter().filter(|p| !done.contains(&p.key)) {
        let g = *group_of.entry(p.fingerprint.clone()).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(p.clone());
    }
    // Opened here to fail before any episode runs; each record opens it again.
    open_for_append(&episodes_path).map_err(failed)?;
    let mut progress = Progress::new(planned.len(), records.len(), options.quiet);
    if !records.is_empty() {
        progress.note(&format!(
            "resuming: {} of {} episodes already in {}",
            records.len(),
            planned.len(),
            episodes_path.display()
        ));
    }

    // Groups whose outcome is already known from a finished identical episode.
    let finished_by_fingerprint: HashMap<String, EpisodeOutcome> =
        records.iter().map(|r| (r.fingerprint.clone(), r.outcome.clone())).collect();
    let mut jobs = Vec::new();
    for members in groups {
        match finished_by_fingerprint.get(&members[0].fingerprint) {
            Some(outcome) => {
                for p in &members {
                    let record = to_record(&prepared, p, outcome.clone(), true);
                    append(&episodes_path, &record).map_err(failed)?;
                    progress.finished(&record);
                    records.push(record);
                }
            }
            None => jobs.push(members),
        }
    }

    if crate::prepare::order(&prepared) == RunOrder::Rounds {
        // Stable: within a round, the plan's order.
        jobs.sort_by_key(|members| members.iter().map(|p| p.round).min());
    }
    let workers = crate::prepare::workers(&prepared).min(jobs.len().max(1));
    let shared = Arc::new(Shared {
        prepared: prepared.clone(),
        queue: Mutex::new((0..jobs.len()).collect()),
        jobs,
        stop_at: AtomicUsize::new(usize::MAX),
        sink: Mutex::new(Sink {
            records,
            progress,
            written: Vec::new(),
            failures: BTreeMap::new(),
            workers: HashMap::new(),
        }),
        out_dir: options.out_dir.clone(),
        episodes_path: episodes_path.clone(),
    });
    let interrupted = supervise(&shared, workers);

    let mut sink = shared.sink();
    sink.progress.done();
    let kept =
        |sink: &Sink| format!("{} finished episodes are kept in {}", sink.records.len(), episodes_path.display());
    if interrupted {
        return Err(RunStop::Interrupted(anyhow!("interrupted: {}; the same command resumes the run", kept(&sink))));
    }
    let stop_at = shared.stop_at.load(Ordering::SeqCst);
    if stop_at != usize::MAX {
        drop_after(&mut sink, stop_at, &episodes_path).map_err(failed)?;
        let first = &shared.jobs[stop_at][0];
        let error = sink.failures.remove(&stop_at).expect("a failure is recorded for the job that stopped the run");
        return Err(failed(anyhow!(
            "{error:#}\nthe run stopped at episode {} of the {} it had left to run ({} {}#{} seed {}); {}, and the same \
             command resumes it",
            stop_at + 1,
            shared.jobs.len(),
            first.mode.name(),
            first.task,
            first.init_state,
            first.seed,
            kept(&sink)
        )));
    }

    let order: HashMap<&str, usize> = planned.iter().enumerate().map(|(i, p)| (p.key.as_str(), i)).collect();
    let mut records = std::mem::take(&mut sink.records);
    records.sort_by_key(|r| order.get(r.key.as_str()).copied().unwrap_or(usize::MAX));
    let summary = summarize(&records, prepared.len() > 1 || !prepared[0].name.is_empty());
    let summary_path = options.out_dir.join("summary.json");
    let written = serde_json::to_string_pretty(&summary)
        .map_err(anyhow::Error::from)
        .and_then(|text| {
            fs::write(&summary_path, text + "\n").with_context(|| format!("writing {}", summary_path.display()))
        })
        .and_then(|()| fs::write(options.out_dir.join("table.txt"), table(&summary)).context("writing table.txt"));
    written.map_err(failed)?;
    Ok(summary)
}

/// Runs the workers and watches their calls until they are done. Returns
/// whether the run was interrupted. Abandoned workers are left running: a
/// call that never returns cannot be taken back.
fn supervise(shared: &Arc<Shared>, workers: usize) -> bool {
    let mut watches: Vec<(usize, Arc<CallWatch>)> = Vec::new();
    let spawn = |watches: &mut Vec<(usize, Arc<CallWatch>)>| {
        let (id, watch) = (watches.len(), Arc::new(CallWatch::default()));
        shared.sink().workers.insert(id, Worker::Idle);
        let (shared, worker_watch) = (shared.clone(), watch.clone());
        std::thread::spawn(move || work(&shared, id, &worker_watch));
        watches.push((id, watch));
    };
    for _ in 0..workers {
        spawn(&mut watches);
    }
    loop {
        std::thread::sleep(WATCH_PERIOD);
        if shared.sink().workers.values().all(|w| matches!(w, Worker::Done | Worker::Abandoned)) {
            // Workers that saw the interruption first stop too: the run is not complete.
            return INTERRUPTED.load(Ordering::SeqCst);
        }
        if INTERRUPTED.load(Ordering::SeqCst) {
            let mut sink = shared.sink();
            sink.workers.values_mut().filter(|w| **w != Worker::Done).for_each(|w| *w = Worker::Abandoned);
            return true;
        }
        let now = Instant::now();
        let mut replacements = 0;
        for (id, watch) in &watches {
            let Some(call) = watch.overdue(now) else { continue };
            let mut sink = shared.sink();
            let Some(&Worker::Busy(job)) = sink.workers.get(id) else { continue };
            sink.workers.insert(*id, Worker::Abandoned);
            replacements += (shared.on_error(job) == OnEpisodeError::Continue) as usize;
            shared.settle(&mut sink, job, Err(anyhow!("{}: {}", describe(shared, job), call.describe_timeout())));
        }
        for _ in 0..replacements {
            spawn(&mut watches);
        }
    }
}

fn work(shared: &Shared, id: usize, watch: &Arc<CallWatch>) {
    let mut instances: HashMap<usize, Instances> = HashMap::new();
    loop {
        if INTERRUPTED.load(Ordering::SeqCst) {
            break;
        }
        let Some(job) = shared.queue.lock().unwrap_or_else(|e| e.into_inner()).pop_front() else { break };
        if job > shared.stop_at.load(Ordering::SeqCst) {
            break; // the queue is in run order: every later job is after the failure too
        }
        {
            let mut sink = shared.sink();
            if sink.workers.get(&id) != Some(&Worker::Idle) {
                return;
            }
            sink.workers.insert(id, Worker::Busy(job));
        }
        let p = &shared.jobs[job][0];
        // The plugins' own panics come back as errors; this catches one of the host's.
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            run_planned(&shared.prepared, p, &mut instances, watch)
        }))
        .unwrap_or_else(|panic| Err(anyhow!("vlaps-host panicked: {}", vlaps_plugin_api::abi::panic_message(&*panic))))
        .and_then(|outcome| film(shared, p, outcome))
        .map_err(|e| anyhow!("{}: {e:#}", describe(shared, job)));
        if result.is_err() {
            // The plugin objects may be in any state after an error or a panic.
            instances.remove(&p.variant);
        }
        let mut sink = shared.sink();
        if sink.workers.get(&id) != Some(&Worker::Busy(job)) {
            return; // abandoned by the watchdog, or the run was interrupted
        }
        sink.workers.insert(id, Worker::Idle);
        shared.settle(&mut sink, job, result);
    }
    let mut sink = shared.sink();
    if sink.workers.get(&id) == Some(&Worker::Idle) {
        sink.workers.insert(id, Worker::Done);
    }
}

/// "episode MODE task "T" init state N seed S [of variant V]", as errors name it.
fn describe(shared: &Shared, job: usize) -> String {
    let p = &shared.jobs[job][0];
    let variant = &shared.prepared[p.variant];
    let variant_name = if variant.name.is_empty() { String::new() } else { format!(" of variant [{}]", variant.name) };
    format!("episode {} task \"{}\" init state {} seed {}{variant_name}", p.mode.name(), p.task, p.init_state, p.seed)
}

/// After a stop at `stop_at`, removes the episodes of later jobs that finished
/// first, so that what a stopped run keeps does not depend on timing.
fn drop_after(sink: &mut Sink, stop_at: usize, path: &Path) -> Result<()> {
    let late: HashSet<String> =
        sink.written.iter().filter(|(job, _)| *job > stop_at).flat_map(|(_, keys)| keys.clone()).collect();
    if late.is_empty() {
        return Ok(());
    }
    let mut text = String::new();
    for line in fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?.lines() {
        let keep =
            serde_json::from_str::<EpisodeRecord>(line).map_or(true, |r| !late.contains(&r.key) || r.error.is_some());
        if keep {
            text.push_str(line);
            text.push('\n');
        }
    }
    let partial = path.with_extension("jsonl.partial");
    fs::write(&partial, text)
        .and_then(|()| fs::rename(&partial, path))
        .with_context(|| format!("rewriting {}", path.display()))?;
    sink.records.retain(|r| !late.contains(&r.key));
    Ok(())
}

fn run_planned(
    prepared: &[Prepared],
    p: &Planned,
    cache: &mut HashMap<usize, Instances>,
    watch: &Arc<CallWatch>,
) -> Result<EpisodeOutcome> {
    let variant = &prepared[p.variant];
    // Episodes come in variant order (in rounds, in variant order within each
    // round), and a variant's plugins can hold a lot (a world with ten LIBERO
    // scenes: 3.5 GB): keep one variant's at a time.
    cache.retain(|v, _| *v == p.variant);
    let instances = match cache.entry(p.variant) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(e) => e.insert(variant.instances(watch)?),
    };
    let (distance, selection, library) = match p.mode {
        Mode::Vlaps => (instances.distance.as_deref(), instances.selection.as_deref(), variant.library.as_ref()),
        Mode::VlaOnly => (None, None, None),
    };
    let (real, model) = match instances.real_world.as_mut() {
        Some(real) => {
            let position =
                variant.tasks.iter().position(|(i, _)| *i == p.task_index).expect("planned tasks are selected tasks");
            (real.as_mut(), Some(ModelWorld { world: instances.world.as_mut(), task: variant.search_tasks[position] }))
        }
        None => (instances.world.as_mut(), None),
    };
    let parts = EpisodeParts { real, model, vla: instances.vla.as_mut(), distance, selection, library };
    // The episode's stream depends on its seed, task and initial state only, so
    // both modes face the same episodes.
    let stream = (p.task_index as u64) << 32 | p.init_state as u64;
    let seed = Rng::derive(p.seed, stream).next_u64();
    run_episode(p.mode, parts, &variant.config.search, &variant.config.episode, p.task_index, p.init_state, seed)
        .map_err(|e| {
            // Errors from a plugin call name the plugin already; the search core's own
            // checks of what a plugin returned (NaN actions, shapes) name it here.
            let plugin = match &e {
                SearchError::World(_) => Some(&variant.world.record),
                SearchError::Vla(_) => Some(&variant.vla.record),
                SearchError::Distance(_) => variant.distance.as_ref().map(|d| &d.record),
                SearchError::Selection(_) => variant.selection.as_ref().map(|s| &s.record),
                SearchError::Setup(_) => None,
            };
            let message = e.to_string();
            match plugin {
                Some(record) if !message.contains(&record.path.display().to_string()) => {
                    anyhow!("{message} ({})", record.describe())
                }
                _ => anyhow!(message),
            }
        })
}

fn to_record(prepared: &[Prepared], p: &Planned, outcome: EpisodeOutcome, reused: bool) -> EpisodeRecord {
    let variant = &prepared[p.variant];
    let actions_file =
        (variant.config.save_actions && !outcome.actions.is_empty()).then(|| format!("actions/{}.npy", p.fingerprint));
    let video_file = video_file(variant, p, &outcome);
    let tree_files =
        outcome.trees.iter().map(|t| format!("trees/{}/decision-{}.json", p.fingerprint, t.decision)).collect();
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
        tree_files,
        video_file,
        error: None,
        git_revision: env!("VLAPS_GIT_REVISION").into(),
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

/// Where an episode's video goes, if `experiment.videos` films it.
fn video_file(variant: &Prepared, p: &Planned, outcome: &EpisodeOutcome) -> Option<String> {
    let config = &variant.config;
    (config.episode.video_camera.is_some() && config.videos.wants(outcome.success))
        .then(|| format!("videos/{}.mp4", p.fingerprint))
}

/// Encodes the episode's frames where `video_file` says (outside the sink's
/// lock: encoding takes a while), and lets the frames go.
fn film(shared: &Shared, p: &Planned, mut outcome: EpisodeOutcome) -> Result<EpisodeOutcome> {
    let frames = std::mem::take(&mut outcome.frames);
    let variant = &shared.prepared[p.variant];
    if let Some(file) = video_file(variant, p, &outcome) {
        video::write_mp4(&shared.out_dir.join(file), &frames, variant.config.video_fps)?;
    }
    Ok(outcome)
}

/// Writes an episode's dumped trees where its record says.
fn save_trees(out_dir: &Path, record: &EpisodeRecord) -> Result<()> {
    for (file, tree) in record.tree_files.iter().zip(&record.outcome.trees) {
        let path = out_dir.join(file);
        if path.exists() {
            continue;
        }
        fs::create_dir_all(path.parent().expect("trees/ has a parent"))?;
        let dump = json!({"episode": &record.key, "fingerprint": &record.fingerprint, "decision": tree.decision, "step": tree.step, "tree": &tree.tree});
        fs::write(&path, serde_json::to_string(&dump)?)
            .with_context(|| format!("{}: cannot write it", path.display()))?;
    }
    Ok(())
}

/// The lock file a running host holds in its output directory.
pub const LOCK_FILE: &str = ".vlaps-host.lock";

/// Locks `out_dir` for this process: a second host on the same directory would
/// run the same remaining episodes and append them twice. The file is left in
/// place (deleting it would let a third host lock a fresh one beside a holder).
fn claim(out_dir: &Path) -> Result<Option<File>, RunStop> {
    let path = out_dir.join(LOCK_FILE);
    let mut file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))
        .map_err(RunStop::Failed)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(fs::TryLockError::WouldBlock) => {
            let holder = fs::read_to_string(&path).unwrap_or_default();
            return Err(RunStop::Refused(anyhow!(
                "{} is in use by another vlaps-host ({}); wait for it to end, or stop it and run this command again \
                 to resume",
                out_dir.display(),
                holder.trim()
            )));
        }
        Err(fs::TryLockError::Error(e)) => {
            // Some network file systems have no locks: run unguarded rather than not at all.
            eprintln!("warning: cannot lock {} ({e}); nothing stops a second host on this directory", path.display());
            return Ok(None);
        }
    }
    let holder = format!("pid {} on {}", std::process::id(), hostname());
    let written = file.set_len(0).and_then(|()| file.write_all(holder.as_bytes()));
    written.with_context(|| format!("writing {}", path.display())).map_err(RunStop::Failed)?;
    Ok(Some(file))
}

/// Who holds `out_dir`'s lock, if a host is running on it now.
pub fn running_host(out_dir: &Path) -> Option<String> {
    let path = out_dir.join(LOCK_FILE);
    let file = File::open(&path).ok()?;
    match file.try_lock_shared() {
        Err(fs::TryLockError::WouldBlock) => Some(fs::read_to_string(&path).unwrap_or_default().trim().to_string()),
        _ => None,
    }
}

fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname").map_or_else(|_| "this machine".into(), |h| h.trim().to_string())
}

fn open_for_append(path: &Path) -> Result<File> {
    OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("opening {}", path.display()))
}

/// Appends through a fresh handle each time, so that a record still lands in
/// the file if something replaced it during the run (a `git checkout` or
/// `git stash` of committed results does): a handle kept open would go on
/// writing to the replaced file, which nothing can read any more.
fn append(path: &Path, record: &EpisodeRecord) -> Result<()> {
    let line = serde_json::to_string(record)? + "\n";
    open_for_append(path)?.write_all(line.as_bytes()).with_context(|| format!("appending to {}", path.display()))
}

/// Finished episodes from an earlier, interrupted run, the last line of each
/// key winning (a retried episode is appended again). A torn last line (the
/// process died mid-write) is cut off so appending continues cleanly.
pub fn read_finished(path: &Path) -> Result<Vec<EpisodeRecord>> {
    let finished = parse_finished(path)?;
    if let Some((good_bytes, error)) = finished.torn {
        eprintln!("warning: {}: dropping an incomplete last line ({error})", path.display());
        OpenOptions::new().write(true).open(path)?.set_len(good_bytes)?;
    }
    Ok(finished.records)
}

/// What an episodes.jsonl holds, read without changing it.
pub struct Finished {
    /// The last record of each key.
    pub records: Vec<EpisodeRecord>,
    /// An unreadable last line (being written, or torn): the bytes before it and why.
    pub torn: Option<(u64, String)>,
}

pub fn parse_finished(path: &Path) -> Result<Finished> {
    let Ok(file) = File::open(path) else { return Ok(Finished { records: Vec::new(), torn: None }) };
    let mut records = Vec::new();
    let mut good_bytes = 0u64;
    let mut torn = None;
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
                    torn = Some((good_bytes, e.to_string()));
                    break;
                }
                bail!("{}: line {} is not an episode record: {e}", path.display(), i + 1);
            }
        }
    }
    let mut last: HashMap<String, usize> = HashMap::new();
    for (i, r) in records.iter().enumerate() {
        last.insert(r.key.clone(), i);
    }
    let records = records.into_iter().enumerate().filter(|(i, r)| last[&r.key] == *i).map(|(_, r)| r).collect();
    Ok(Finished { records, torn })
}

fn write_run_info(
    prepared: &[Prepared],
    options: &RunOptions,
    experiment_fingerprint: &str,
    shard: Option<ShardInfo>,
) -> Result<(), RunStop> {
    let path = options.out_dir.join("run.json");
    if let Ok(text) = fs::read_to_string(&path) {
        let earlier: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not valid JSON", path.display()))
            .map_err(RunStop::Refused)?;
        if earlier["experiment_fingerprint"] != experiment_fingerprint {
            return Err(RunStop::Refused(anyhow!(
                "{} holds results of a different experiment (config, seeds or plugin versions changed); \
                 use another --out directory or remove it",
                options.out_dir.display()
            )));
        }
        return check_plugins_unchanged(prepared, &earlier, options)
            .and_then(|()| check_inputs_unchanged(prepared, &earlier, options))
            .map_err(RunStop::Refused);
    }
    let variants = prepared
        .iter()
        .map(|p| {
            json!({
                "name": p.name,
                "config": p.resolved,
                "plugins": p.plugin_records(),
                "vla_digest": p.vla_digest,
                "library": p.library.as_ref().map(|l| json!({
                    "path": l.source, "sha256": p.library_sha256, "chunks": l.len(), "steps": l.shape.steps, "action_dim": l.shape.action_dim,
                    "normalization": l.normalization,
                })),
                "seeds": p.config.seeds,
                "tasks": p.tasks.iter().map(|(_, t)| json!({
                    "name": t.name.as_str(), "init_states": t.num_init_states, "digest": t.digest.as_str(),
                    "defaults": {
                        "max_steps": t.defaults.max_steps,
                        "wait_steps": t.defaults.wait_steps,
                        "wait_action": t.defaults.wait_action,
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
        identity_version: crate::identity::IDENTITY_VERSION,
        variants,
        shard,
    };
    let text = serde_json::to_string_pretty(&info).map_err(|e| RunStop::Failed(e.into()))? + "\n";
    fs::write(&path, text).with_context(|| format!("writing {}", path.display())).map_err(RunStop::Failed)
}

/// Refuses to resume with a plugin library whose content changed since the run
/// started: results of the old and the new build would be mixed.
fn check_plugins_unchanged(prepared: &[Prepared], earlier: &serde_json::Value, options: &RunOptions) -> Result<()> {
    let recorded: Vec<PluginRecord> = earlier["variants"]
        .as_array()
        .into_iter()
        .flatten()
        .flat_map(|v| v["plugins"].as_array().cloned().unwrap_or_default())
        .filter_map(|p| serde_json::from_value(p).ok())
        .collect();
    // Variants usually share their plugins: each library is checked and warned about once.
    let mut checked = HashSet::new();
    for now in prepared.iter().flat_map(Prepared::plugin_records) {
        if !checked.insert((now.section.clone(), now.path.clone())) {
            continue;
        }
        let before = recorded.iter().find(|r| r.section == now.section && r.name == now.name);
        let Some(before) = before.filter(|r| r.sha256 != now.sha256) else { continue };
        if options.allow_changed_plugins {
            eprintln!("warning: resuming with a changed {} (--allow-changed-plugins)", now.describe());
            continue;
        }
        bail!(
            "{}: {} changed since this run started (SHA-256 {} now, {} in run.json), so old and new results would be mixed; \
             use another --out directory, or pass --allow-changed-plugins to resume anyway",
            options.out_dir.display(),
            now.describe(),
            short(&now.sha256),
            short(&before.sha256)
        );
    }
    Ok(())
}

/// Refuses to resume with another VLA model or chunk library under the same
/// names: unlike a rebuilt plugin, changed weights or prototypes change results,
/// so no flag overrides it. A run.json that predates these records has nothing
/// to compare.
fn check_inputs_unchanged(prepared: &[Prepared], earlier: &serde_json::Value, options: &RunOptions) -> Result<()> {
    let earlier_variants = earlier["variants"].as_array().map_or(&[][..], Vec::as_slice);
    for p in prepared {
        let Some(before) = earlier_variants.iter().find(|v| v["name"].as_str() == Some(p.name.as_str())) else {
            continue;
        };
        let library = p.library.as_ref().map(|l| format!("the chunk library {}", l.source.display()));
        let inputs = [
            (format!("the model of [vla] ({})", p.vla.record.name), Some(p.vla_digest.as_str()), &before["vla_digest"]),
            (library.unwrap_or_default(), p.library_sha256.as_deref(), &before["library"]["sha256"]),
        ];
        for (what, now, recorded) in inputs {
            let (Some(now), Some(recorded)) = (now, recorded.as_str()) else { continue };
            if !recorded.is_empty() && now != recorded {
                bail!(
                    "{}: {what} changed since this run started (digest {} now, {} in run.json), so old and new results \
                     would be mixed; use another --out directory",
                    options.out_dir.display(),
                    short(now),
                    short(recorded)
                );
            }
        }
    }
    Ok(())
}

fn short(hash: &str) -> &str {
    &hash[..hash.len().min(12)]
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
            let mut modes: Vec<String> = self.successes.iter().map(|(m, (s, n))| format!("{m} {s}/{n}")).collect();
            modes.sort();
            eprint!(
                "\r[{}{}] {}/{} episodes  {}   ",
                "#".repeat(filled),
                "-".repeat(width - filled),
                self.finished,
                self.total,
                modes.join("  ")
            );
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
