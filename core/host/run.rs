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
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use vlaps_config::{OnEpisodeError, RunOrder};
use vlaps_search::rng::Rng;
use vlaps_search::{run_episode, EpisodeOutcome, EpisodeParts, Mode, ModelWorld, SearchError};

use crate::boundary::CallWatch;
use crate::identity::{experiment_fingerprint, plan, Planned};
use crate::prepare::{Instances, Prepared};
use crate::progress::Progress;
use crate::results::{check_resumable, describe_run, summarize, Claim, EpisodeRecord, OutputDir, Summary};
use crate::shard::{Shard, ShardInfo};
use crate::video;
use crate::worker::{Ended, WorkerCommand, WorkerProcess};

/// Set by Ctrl-C or SIGTERM: no episode starts after it.
pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// How often the watchdog looks at the workers' open calls.
pub const WATCH_PERIOD: Duration = Duration::from_millis(50);
pub struct RunOptions<'a> {
    pub config_path: &'a Path,
    pub out_dir: PathBuf,
    pub quiet: bool,
    /// Resume even though a plugin library's SHA-256 differs from the one recorded.
    pub allow_changed_plugins: bool,
    /// Run only this shard's episodes (`out_dir` is then the shard's own).
    pub shard: Option<Shard>,
    /// With `experiment.isolation = "process"`: how to start a worker process.
    pub worker: Option<WorkerCommand>,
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
    out: OutputDir,
    worker: Option<WorkerCommand>,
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

    /// Records what became of `job`: its records, or the failure; the caller holds the sink.
    fn conclude(&self, sink: &mut Sink, job: usize, result: Result<EpisodeOutcome>) {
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
            let written = save_files(&self.out, &self.prepared, p, &record).and_then(|()| self.out.append(&record));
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
    let planned = plan(&prepared).map_err(RunStop::Refused)?;
    let experiment_fingerprint = experiment_fingerprint(&planned);
    let (planned, shard) = match options.shard {
        Some(shard) => {
            let mine = shard.select(&planned);
            let info = ShardInfo { shard, planned: mine.iter().map(|(at, p)| (*at, p.key.clone())).collect() };
            (mine.into_iter().map(|(_, p)| p).collect(), Some(info))
        }
        None => (planned, None),
    };
    let out = OutputDir::new(&options.out_dir);
    out.create().map_err(failed)?;
    out.check_no_links().map_err(RunStop::Refused)?;
    // Held until the run returns; the OS lets go of it however the process ends.
    let _claim = claim(&out)?;
    match out.run_info().map_err(RunStop::Refused)? {
        Some(earlier) => {
            check_resumable(&prepared, &earlier, &experiment_fingerprint, out.path(), options.allow_changed_plugins)
                .map_err(RunStop::Refused)?
        }
        None => out
            .write_run_info(&describe_run(&prepared, options.config_path, &experiment_fingerprint, shard))
            .map_err(failed)?,
    }
    let mut records = finished_records(&out, &planned)?;
    out.check_appendable().map_err(failed)?;
    let mut progress = Progress::new(planned.len(), records.len(), options.quiet);
    if !records.is_empty() {
        progress.note(&format!(
            "resuming: {} of {} episodes already in {}",
            records.len(),
            planned.len(),
            out.episodes_path().display()
        ));
    }
    let jobs = jobs_left(&prepared, &planned, &out, &mut records, &mut progress).map_err(failed)?;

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
        out,
        worker: options.worker.clone(),
    });
    let interrupted = supervise(&shared, workers);
    finish(&shared, &planned, interrupted)
}

fn claim(out: &OutputDir) -> Result<Claim, RunStop> {
    match out.claim().map_err(RunStop::Failed)? {
        Claim::Busy(holder) => Err(RunStop::Refused(anyhow!(
            "{} is in use by another vlaps-host ({holder}); wait for it to end, or stop it and run this command again \
             to resume",
            out.path().display()
        ))),
        claim => Ok(claim),
    }
}

/// The results a resume keeps: finished records of planned episodes. Records
/// of another experiment refuse the directory, whatever run.json says (it may
/// have been lost).
fn finished_records(out: &OutputDir, planned: &[Planned]) -> Result<Vec<EpisodeRecord>, RunStop> {
    let mut records = out.read_finished().map_err(RunStop::Failed)?;
    let planned_keys: HashSet<&str> = planned.iter().map(|p| p.key.as_str()).collect();
    records.retain(|r| planned_keys.contains(r.key.as_str()));
    let foreign = crate::identity::foreign(planned, &records);
    if let Some(first) = foreign.first() {
        let plans = planned.iter().find(|p| p.key == first.key).map_or("", |p| p.fingerprint.as_str());
        return Err(RunStop::Refused(anyhow!(
            "{}: {} of its records belong to another experiment (episode {} has fingerprint {}, this config plans {plans}); \
             use another --out directory",
            out.episodes_path().display(),
            foreign.len(),
            first.key,
            first.fingerprint,
        )));
    }
    // An episode that ended with an error has no result yet: it is run again.
    records.retain(|r| r.error.is_none());
    Ok(records)
}

/// The episodes still to run, grouped by fingerprint (each group runs once)
/// and in run order. A group whose outcome a finished identical episode
/// already gives is recorded at once, without running.
fn jobs_left(
    prepared: &[Prepared],
    planned: &[Planned],
    out: &OutputDir,
    records: &mut Vec<EpisodeRecord>,
    progress: &mut Progress,
) -> Result<Vec<Vec<Planned>>> {
    let done: HashSet<&str> = records.iter().map(|r| r.key.as_str()).collect();
    let mut groups: Vec<Vec<Planned>> = Vec::new();
    let mut group_of: HashMap<&str, usize> = HashMap::new();
    for p in planned.iter().filter(|p| !done.contains(p.key.as_str())) {
        let g = *group_of.entry(&p.fingerprint).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(p.clone());
    }
    let finished_by_fingerprint: HashMap<String, EpisodeOutcome> =
        records.iter().map(|r| (r.fingerprint.clone(), r.outcome.clone())).collect();
    let mut jobs = Vec::new();
    for members in groups {
        match finished_by_fingerprint.get(&members[0].fingerprint) {
            Some(outcome) => {
                for p in &members {
                    let record = to_record(prepared, p, outcome.clone(), true);
                    out.append(&record)?;
                    progress.finished(&record);
                    records.push(record);
                }
            }
            None => jobs.push(members),
        }
    }
    if crate::prepare::order(prepared) == RunOrder::Rounds {
        // Stable: within a round, the plan's order.
        jobs.sort_by_key(|members| members.iter().map(|p| p.round).min());
    }
    Ok(jobs)
}

/// After the workers: what an interruption or a failure keeps, or the summary
/// of a complete run.
fn finish(shared: &Shared, planned: &[Planned], interrupted: bool) -> Result<Summary, RunStop> {
    let mut sink = shared.sink();
    sink.progress.done();
    let kept = |sink: &Sink| {
        format!("{} finished episodes are kept in {}", sink.records.len(), shared.out.episodes_path().display())
    };
    if interrupted {
        return Err(RunStop::Interrupted(anyhow!("interrupted: {}; the same command resumes the run", kept(&sink))));
    }
    let stop_at = shared.stop_at.load(Ordering::SeqCst);
    if stop_at != usize::MAX {
        drop_after(&shared.out, &mut sink, stop_at).map_err(RunStop::Failed)?;
        let first = &shared.jobs[stop_at][0];
        let error = sink.failures.remove(&stop_at).expect("a failure is recorded for the job that stopped the run");
        return Err(RunStop::Failed(anyhow!(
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
    let prepared = &shared.prepared;
    let summary = summarize(&records, prepared.len() > 1 || !prepared[0].name.is_empty());
    shared.out.write_summary(&summary).map_err(RunStop::Failed)?;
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
            shared.conclude(&mut sink, job, Err(anyhow!("{}: {}", describe(shared, job), call.describe_timeout())));
        }
        for _ in 0..replacements {
            spawn(&mut watches);
        }
    }
}

fn work(shared: &Shared, id: usize, watch: &Arc<CallWatch>) {
    let mut runner = match shared.worker {
        None => Runner::Thread(HashMap::new()),
        Some(_) => Runner::Process(None),
    };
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
        let result =
            runner.run(shared, &shared.jobs[job][0], watch).map_err(|e| anyhow!("{}: {e:#}", describe(shared, job)));
        let mut sink = shared.sink();
        if sink.workers.get(&id) != Some(&Worker::Busy(job)) {
            return; // abandoned by the watchdog, or the run was interrupted
        }
        sink.workers.insert(id, Worker::Idle);
        shared.conclude(&mut sink, job, result);
    }
    let mut sink = shared.sink();
    if sink.workers.get(&id) == Some(&Worker::Idle) {
        sink.workers.insert(id, Worker::Done);
    }
}

/// Where a worker plays its episodes (`experiment.isolation`).
enum Runner {
    /// In the worker's thread, with the plugin objects of one variant at a time.
    Thread(HashMap<usize, Instances>),
    /// In a child process, started when first needed and again after a crash.
    Process(Option<WorkerProcess>),
}

impl Runner {
    fn run(&mut self, shared: &Shared, p: &Planned, watch: &Arc<CallWatch>) -> Result<EpisodeOutcome> {
        match self {
            Runner::Thread(instances) => play(&shared.out, &shared.prepared, p, instances, watch),
            Runner::Process(process) => {
                let command = shared.worker.as_ref().expect("process isolation has a worker command");
                let tries = if shared.prepared[p.variant].config.retry_crashed { 2 } else { 1 };
                let mut crash = None;
                for attempt in 1..=tries {
                    let worker = match process {
                        Some(worker) => worker,
                        None => process.insert(WorkerProcess::spawn(command)?),
                    };
                    match worker.run(&p.key) {
                        Ok(outcome) => return Ok(outcome),
                        Err(Ended::Failed(error)) => return Err(error),
                        Err(Ended::Crashed(error)) => {
                            *process = None;
                            let retried = if attempt > 1 { " (on the second try as on the first)" } else { "" };
                            crash = Some(anyhow!("{error:#}{retried}"));
                        }
                    }
                }
                Err(crash.expect("at least one try"))
            }
        }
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
fn drop_after(out: &OutputDir, sink: &mut Sink, stop_at: usize) -> Result<()> {
    let late: HashSet<String> =
        sink.written.iter().filter(|(job, _)| *job > stop_at).flat_map(|(_, keys)| keys.clone()).collect();
    if late.is_empty() {
        return Ok(());
    }
    out.drop_records(&late)?;
    sink.records.retain(|r| !late.contains(&r.key));
    Ok(())
}

/// Plays one planned episode with this process's plugin instances and films
/// it; the host's own panic comes back as an error (the plugins' are caught at
/// their boundary), and after any error the variant's instances are dropped.
pub(crate) fn play(
    out: &OutputDir,
    prepared: &[Prepared],
    p: &Planned,
    instances: &mut HashMap<usize, Instances>,
    watch: &Arc<CallWatch>,
) -> Result<EpisodeOutcome> {
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_planned(prepared, p, instances, watch)))
        .unwrap_or_else(|panic| Err(anyhow!("vlaps-host panicked: {}", vlaps_plugin_api::abi::panic_message(&*panic))))
        .and_then(|outcome| film(out, &prepared[p.variant], p, outcome));
    if result.is_err() {
        // The plugin objects may be in any state after an error or a panic.
        instances.remove(&p.variant);
    }
    result
}

pub(crate) fn run_planned(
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

pub(crate) fn to_record(prepared: &[Prepared], p: &Planned, outcome: EpisodeOutcome, reused: bool) -> EpisodeRecord {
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

/// Where an episode's video goes, if `experiment.videos` films it.
fn video_file(variant: &Prepared, p: &Planned, outcome: &EpisodeOutcome) -> Option<String> {
    let config = &variant.config;
    (config.episode.video_camera.is_some() && config.videos.wants(outcome.success))
        .then(|| format!("videos/{}.mp4", p.fingerprint))
}

/// Encodes the episode's frames where `video_file` says (outside the sink's
/// lock: encoding takes a while), and lets the frames go.
fn film(out: &OutputDir, variant: &Prepared, p: &Planned, mut outcome: EpisodeOutcome) -> Result<EpisodeOutcome> {
    let frames = std::mem::take(&mut outcome.frames);
    if let Some(file) = video_file(variant, p, &outcome) {
        video::write_mp4(&out.file(&file), &frames, variant.config.video_fps)?;
    }
    Ok(outcome)
}

/// Writes an episode's action and tree files where its record names them
/// (once: a file already there is kept).
pub(crate) fn save_files(out: &OutputDir, prepared: &[Prepared], p: &Planned, record: &EpisodeRecord) -> Result<()> {
    let action_dim = prepared[p.variant].chunk_shape.action_dim as usize;
    out.save_actions(record, action_dim).and_then(|()| out.save_trees(record))
}
