//! The command line: parsed into [`Args`] here, resolved into an experiment by `main`.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

pub const USAGE: &str = "\
vlaps-host: test-time search for VLA policies with a world model (VLAPS)

USAGE:
    vlaps-host [run] --config FILE [--out DIR] [--set KEY=VALUE]... [--quiet] [--allow-changed-plugins] [--shard I/N]
    vlaps-host check --config FILE [--out DIR] [--probe] [--set KEY=VALUE]...
    vlaps-host record --config FILE --out DEMOS.hdf5 [--mode vla_only|vlaps [--from RUN_DIR]] [--cameras A,B] [--all]
                      [--execution-noise SIGMA [--noise-dims A..B]] [--format hdf5|lerobot] [--set KEY=VALUE]...
    vlaps-host replay --config FILE --actions A.npy --out TRACE.jsonl [--task NAME] [--init-state N] [--video OUT.mp4]
                      [--cameras A,B] [--images DIR] [--set KEY=VALUE]...
    vlaps-host report RUN_DIR... [--out DIR]
    vlaps-host merge OUT SHARD_DIR...
    vlaps-host slurm --config FILE --shards N [--out DIR] [--partition P] [--time T] [--cpus C] [--mem M]
                     [--set KEY=VALUE]... [--submit]

COMMANDS:
    run      run every episode of the experiment (the default)
    check    validate the config, load every plugin and the library, run nothing;
             if the run's output directory holds results, say per variant and
             mode how many episodes are finished and about how long the rest take;
             --probe also tests the plugins' contract: 200 random steps, each
             replayed from its restored state and compared byte for byte, forks,
             observations after restores, the VLA's chunks (exit 1 if broken)
    record   run the VLA alone (e.g. a scripted expert; --mode vla_only, the default)
             or VLAPS (--mode vlaps: its executed actions, replayed to record what
             the policy saw) and write the successful episodes as robomimic-style
             HDF5 demonstrations, each with its episode key and provenance;
             --from RUN_DIR replays the VLAPS episodes a run of the same config
             played (with experiment.save_actions = true) instead; --format lerobot
             writes a LeRobotDataset (v3) folder through LeRobot's own writer
    replay   step the world model (no VLA needed) through the actions of a .npy file
             and write what it observes after each step, with timings, as JSON lines
    report   one self-contained HTML page with figures (SVG beside it) from run
             directories; several runs (checkpoints, say) side by side. --out
             defaults to RUN_DIR/report for one run, else report/
    merge    put the shards of one experiment (--shard) together in OUT as one
             machine would have written the run; refuses shards of other
             experiments and names missing or duplicated episodes
    slurm    write an sbatch array script (one task per shard, each into
             OUT/shard-I-of-N) and a merge job after it into OUT/slurm/, and print
             the sbatch command; --submit runs it

OPTIONS:
    --config FILE      the experiment (TOML)
    --out DIR          where results go (default: experiment.out, else runs/<name>)
    --set KEY=VALUE    override a config key, e.g. --set search.iterations=50; a relative
                       library.path, library.stats or plugin path is relative to the
                       current directory, one inside a plugin's table (vla.config.model)
                       to the directory of the config file that sets that section
    --cameras A,B      (record) cameras to store with every step; (replay) to render
    --actions A.npy    (replay) float actions, shape (T, action_dim)
    --task NAME        (replay) default: experiment.tasks' first, else the world's first
    --init-state N     (replay) default 0
    --images DIR       (replay) write every rendered image as DIR/<step>_<camera>.npy (H, W, 3)
    --video OUT.mp4    (replay) film it (experiment.video_camera, else --cameras' first, else the world's first)
    --all              (record) keep failed episodes too
    --execution-noise SIGMA
                       (record) DART: execute each action plus Gaussian noise of this standard
                       deviation, record the VLA's own action
    --noise-dims A..B  (record) the action dimensions the noise goes on (default: all)
    --format F         (record) hdf5 (the default) or lerobot: --out DIR becomes a LeRobotDataset,
                       written by .deps/lerobot-venv's Python (tools/setup lerobot; another
                       with VLAPS_LEROBOT_PYTHON)
    --quiet            no progress output
    --allow-changed-plugins
                       resume although a plugin library changed since the run started
    --shard I/N        (run) only shard I (from 0) of N, into OUT/shard-I-of-N; default from
                       SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT when set
    --shards N         (slurm) array tasks; --partition, --time, --mem are passed to sbatch,
                       --cpus (default experiment.workers) as --cpus-per-task
    --verbose          show abi_stable's full layout report for a mismatched plugin
    -h, --help         this text
    -V, --version      the version and interface version

An interrupted run resumes with the same command and --out.

EXIT CODES:
    0    every episode ran
    1    a plugin failed (an error, a panic or a hang), or results could not be written;
         finished episodes are kept and the same command resumes the run
    2    bad input: config, plugin library, model or library file, or an --out
         directory that holds another experiment or was made with other plugins
    130  interrupted (Ctrl-C or SIGTERM); finished episodes are kept
    A plugin that crashes (a segfault, an abort or an out-of-memory kill in
    native code) or hangs ends only its worker process: the episode fails with
    the signal or the timeout named (exit 1). With experiment.isolation =
    \"thread\" a crash ends the host with the signal's status (134, 139);
    finished episodes are kept either way.";

#[derive(Debug, Default, PartialEq)]
pub enum Command {
    #[default]
    Run,
    Check,
    Record,
    Replay,
    Report,
    Merge,
    Slurm,
    /// One worker process of a run with `experiment.isolation = "process"`,
    /// started by the run itself.
    Worker,
}

#[derive(Debug, Default)]
pub struct Args {
    pub command: Command,
    pub cameras: Vec<String>,
    pub all: bool,
    pub execution_noise: Option<f32>,
    pub noise_dims: Option<std::ops::Range<usize>>,
    pub actions: Option<PathBuf>,
    pub images: Option<PathBuf>,
    pub video: Option<PathBuf>,
    pub task: Option<String>,
    pub init_state: u32,
    pub config: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub overrides: Vec<String>,
    pub quiet: bool,
    pub allow_changed_plugins: bool,
    /// (report) the run directories; (merge) OUT, then the shards.
    pub runs: Vec<PathBuf>,
    pub shard: Option<String>,
    pub shards: Option<usize>,
    pub partition: Option<String>,
    pub time: Option<String>,
    pub cpus: Option<usize>,
    pub mem: Option<String>,
    pub submit: bool,
    pub probe: bool,
    /// (record) whose episodes: the VLA alone, or VLAPS.
    pub mode: Option<vlaps_search::Mode>,
    /// (record) a run directory whose VLAPS episodes are replayed.
    pub from: Option<PathBuf>,
    /// (record) what `--out` becomes.
    pub format: DemoFormat,
}

/// What `record` writes.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub enum DemoFormat {
    /// robomimic-style HDF5, one file.
    #[default]
    Hdf5,
    /// A LeRobotDataset (v3) folder, converted from the HDF5 by LeRobot's writer.
    LeRobot,
}

pub enum Parsed {
    Run(Box<Args>),
    Exit(&'static str),
}

pub fn parse(mut raw: impl Iterator<Item = String>) -> Result<Parsed> {
    let mut args = Args::default();
    let mut first = true;
    while let Some(arg) = raw.next() {
        let mut value = |name: &str| raw.next().with_context(|| format!("{name} needs a value"));
        match arg.as_str() {
            "run" if first => {}
            "check" if first => args.command = Command::Check,
            "record" if first => args.command = Command::Record,
            "replay" if first => args.command = Command::Replay,
            "report" if first => args.command = Command::Report,
            "merge" if first => args.command = Command::Merge,
            "slurm" if first => args.command = Command::Slurm,
            "worker" if first => args.command = Command::Worker,
            "--shard" => args.shard = Some(value("--shard")?),
            "--shards" => {
                let text = value("--shards")?;
                args.shards = Some(text.parse().with_context(|| format!("--shards: '{text}' is not a number"))?);
            }
            "--cpus" => {
                let text = value("--cpus")?;
                args.cpus = Some(text.parse().with_context(|| format!("--cpus: '{text}' is not a number"))?);
            }
            "--partition" => args.partition = Some(value("--partition")?),
            "--time" => args.time = Some(value("--time")?),
            "--mem" => args.mem = Some(value("--mem")?),
            "--submit" => args.submit = true,
            "--probe" => args.probe = true,
            "--from" => args.from = Some(PathBuf::from(value("--from")?)),
            "--mode" => {
                args.mode = Some(match value("--mode")?.as_str() {
                    "vla_only" => vlaps_search::Mode::VlaOnly,
                    "vlaps" => vlaps_search::Mode::Vlaps,
                    other => bail!("--mode: '{other}' is not a mode (vla_only or vlaps)"),
                })
            }
            "--actions" => args.actions = Some(PathBuf::from(value("--actions")?)),
            "--images" => args.images = Some(PathBuf::from(value("--images")?)),
            "--video" => args.video = Some(PathBuf::from(value("--video")?)),
            "--task" => args.task = Some(value("--task")?),
            "--init-state" => {
                let text = value("--init-state")?;
                args.init_state =
                    text.parse().with_context(|| format!("--init-state: '{text}' is not a state index"))?;
            }
            "--cameras" => {
                args.cameras =
                    value("--cameras")?.split(',').map(|c| c.trim().to_string()).filter(|c| !c.is_empty()).collect()
            }
            "--all" => args.all = true,
            "--format" => {
                args.format = match value("--format")?.as_str() {
                    "hdf5" => DemoFormat::Hdf5,
                    "lerobot" => DemoFormat::LeRobot,
                    other => bail!("--format: '{other}' is not a demonstration format (hdf5 or lerobot)"),
                }
            }
            "--execution-noise" => {
                let text = value("--execution-noise")?;
                match text.parse::<f32>() {
                    Ok(sigma) if sigma.is_finite() && sigma >= 0.0 => args.execution_noise = Some(sigma),
                    _ => bail!("--execution-noise: '{text}' is not a standard deviation (a number >= 0)"),
                }
            }
            "--noise-dims" => {
                let text = value("--noise-dims")?;
                let range =
                    text.split_once("..").and_then(|(a, b)| Some(a.trim().parse().ok()?..b.trim().parse().ok()?));
                match range {
                    Some(range) if range.start < range.end => args.noise_dims = Some(range),
                    _ => bail!("--noise-dims: '{text}' is not a range of action dimensions like 0..3"),
                }
            }
            "--config" | "-c" => args.config = Some(PathBuf::from(value("--config")?)),
            "--out" | "-o" => args.out = Some(PathBuf::from(value("--out")?)),
            "--set" => args.overrides.push(value("--set")?),
            "--quiet" | "-q" => args.quiet = true,
            "--allow-changed-plugins" => args.allow_changed_plugins = true,
            "--verbose" | "-v" => crate::plugins::VERBOSE.store(true, std::sync::atomic::Ordering::Relaxed),
            "-h" | "--help" => return Ok(Parsed::Exit(USAGE)),
            "-V" | "--version" => {
                return Ok(Parsed::Exit(concat!(
                    "vlaps-host ",
                    env!("CARGO_PKG_VERSION"),
                    " (git ",
                    env!("VLAPS_GIT_REVISION"),
                    ")"
                )))
            }
            run if matches!(args.command, Command::Report | Command::Merge) && !run.starts_with('-') => {
                args.runs.push(PathBuf::from(run))
            }
            other => bail!("unexpected argument `{other}`\n\n{USAGE}"),
        }
        first = false;
    }
    Ok(Parsed::Run(Box::new(args)))
}
