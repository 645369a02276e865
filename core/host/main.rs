//! `vlaps-host`: runs VLAPS experiments described by a TOML config.

mod boundary;
mod demonstrations;
mod identity;
mod plugins;
mod prepare;
mod probe;
mod progress;
mod replay;
mod results;
mod run;
mod shard;
mod slurm;
mod status;
mod video;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};

const USAGE: &str = "\
vlaps-host: test-time search for VLA policies with a world model (VLAPS)

USAGE:
    vlaps-host [run] --config FILE [--out DIR] [--set KEY=VALUE]... [--quiet] [--allow-changed-plugins] [--shard I/N]
    vlaps-host check --config FILE [--out DIR] [--probe] [--set KEY=VALUE]...
    vlaps-host record --config FILE --out DEMOS.hdf5 [--cameras A,B] [--all] [--execution-noise SIGMA [--noise-dims A..B]]
                      [--set KEY=VALUE]...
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
    record   run the VLA alone (e.g. a scripted expert) and write its successful
             episodes as robomimic-style HDF5 demonstrations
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
    A plugin that crashes the process (a segfault or abort in native code)
    ends it with the signal's status (134, 139); finished episodes are kept.";

#[derive(Debug, Default, PartialEq)]
enum Command {
    #[default]
    Run,
    Check,
    Record,
    Replay,
    Report,
    Merge,
    Slurm,
}

#[derive(Debug, Default)]
struct Args {
    command: Command,
    cameras: Vec<String>,
    all: bool,
    execution_noise: Option<f32>,
    noise_dims: Option<std::ops::Range<usize>>,
    actions: Option<PathBuf>,
    images: Option<PathBuf>,
    video: Option<PathBuf>,
    task: Option<String>,
    init_state: u32,
    config: Option<PathBuf>,
    out: Option<PathBuf>,
    overrides: Vec<String>,
    quiet: bool,
    allow_changed_plugins: bool,
    /// (report) the run directories; (merge) OUT, then the shards.
    runs: Vec<PathBuf>,
    shard: Option<String>,
    shards: Option<usize>,
    partition: Option<String>,
    time: Option<String>,
    cpus: Option<usize>,
    mem: Option<String>,
    submit: bool,
    probe: bool,
}

enum Parsed {
    Run(Box<Args>),
    Exit(&'static str),
}

fn parse_args(mut raw: impl Iterator<Item = String>) -> Result<Parsed> {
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
            "--verbose" | "-v" => plugins::VERBOSE.store(true, std::sync::atomic::Ordering::Relaxed),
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

fn report(dirs: &[PathBuf], out: Option<PathBuf>) -> Result<(), Failure> {
    if dirs.is_empty() {
        return Err(bad_input(anyhow::anyhow!("report needs at least one run directory\n\n{USAGE}")));
    }
    let summarize = |episodes: &[serde_json::Value], swept: bool| -> Result<serde_json::Value> {
        let records = episodes
            .iter()
            .map(|e| {
                serde_json::from_value::<results::EpisodeRecord>(e.clone())
                    .context("an episode record this host cannot read")
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(serde_json::to_value(results::summarize(&records, swept))?)
    };
    let runs = vlaps_report::Run::load_all(dirs, &summarize).map_err(bad_input)?;
    let out = out.unwrap_or_else(|| if let [one] = dirs { one.join("report") } else { PathBuf::from("report") });
    let written = vlaps_report::write(&runs, &out).map_err(|error| Failure { code: 1, error })?;
    println!("{} ({} figures)", written.page.display(), written.figures.len());
    Ok(())
}

/// Exit codes: see USAGE.
fn main() -> ExitCode {
    let args = match parse_args(std::env::args().skip(1)) {
        Ok(Parsed::Run(args)) => *args,
        Ok(Parsed::Exit(text)) => {
            println!("{text}");
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(2);
        }
    };
    match execute(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(failure) => {
            eprintln!("error: {:#}", failure.error);
            if failure.code == 130 {
                // Workers may still be inside a plugin's call (an interrupted run
                // does not wait for episodes in progress). Exiting normally runs
                // the C++ static destructors of libtorch and MuJoCo under their
                // feet, a segfault; everything finished is already on disk.
                use std::io::Write;
                let _ = (std::io::stdout().flush(), std::io::stderr().flush());
                // SAFETY: _exit ends the process at once; nothing after it runs.
                unsafe { libc::_exit(130) }
            }
            ExitCode::from(failure.code)
        }
    }
}

struct Failure {
    code: u8,
    error: anyhow::Error,
}

fn bad_input(error: impl Into<anyhow::Error>) -> Failure {
    Failure { code: 2, error: error.into() }
}

fn merge(dirs: &[PathBuf]) -> Result<(), Failure> {
    let [out, shards @ ..] = dirs else {
        return Err(bad_input(anyhow::anyhow!(
            "merge needs OUT and the shards' directories

{USAGE}"
        )));
    };
    let merged = shard::merge(out, shards).map_err(bad_input)?;
    print!("{}", results::table(&merged.summary));
    println!("merged {} episodes of {} shards: {}", merged.episodes, shards.len(), out.display());
    Ok(())
}

fn execute(args: Args) -> Result<(), Failure> {
    match args.command {
        Command::Report => return report(&args.runs, args.out),
        Command::Merge => return merge(&args.runs),
        _ => {}
    }
    let config_path = args.config.ok_or_else(|| bad_input(anyhow::anyhow!("--config FILE is required\n\n{USAGE}")))?;
    let experiment = vlaps_config::load(&config_path, &args.overrides).map_err(bad_input)?;
    if args.command == Command::Replay {
        let usage = || bad_input(anyhow::anyhow!("replay needs --actions A.npy and --out TRACE.jsonl\n\n{USAGE}"));
        let options = replay::ReplayOptions {
            task: args.task,
            init_state: args.init_state,
            actions: args.actions.ok_or_else(usage)?,
            out: args.out.ok_or_else(usage)?,
            cameras: args.cameras,
            images: args.images,
            video: args.video,
        };
        let summary = replay::replay(&experiment.variants[0].config, &options).map_err(|e| match e {
            replay::ReplayError::Input(error) => bad_input(error),
            replay::ReplayError::Run(error) => Failure { code: 1, error },
        })?;
        let per_step = |total: f64| 1e3 * total / summary.steps.max(1) as f64;
        println!(
            "{}: {} steps, first success at {}, {:.3} ms per control step, {:.3} ms per observation",
            options.out.display(),
            summary.steps,
            summary.first_success.map_or("none".to_string(), |s| format!("step {s}")),
            per_step(summary.step_s),
            per_step(summary.observe_s)
        );
        return Ok(());
    }
    let prepared = experiment
        .variants
        .iter()
        .map(prepare::prepare)
        .collect::<Result<Vec<_>>>()
        .map_err(|e| bad_input(e.context(config_path.display().to_string())))?;
    let plan = identity::plan(&prepared);
    let planned = plan.len();
    let first = &prepared[0].config;
    let out_dir =
        args.out.clone().or_else(|| first.out.clone()).unwrap_or_else(|| PathBuf::from("runs").join(&first.name));
    if args.command == Command::Record {
        let out = args.out.ok_or_else(|| bad_input(anyhow::anyhow!("record needs --out DEMOS.hdf5")))?;
        let action_dim = prepared[0].chunk_shape.action_dim as usize;
        let execution_noise = match (args.execution_noise, args.noise_dims) {
            (None, Some(_)) => return Err(bad_input(anyhow::anyhow!("--noise-dims needs --execution-noise"))),
            (None, None) => None,
            (Some(_), Some(dims)) if dims.end > action_dim => {
                return Err(bad_input(anyhow::anyhow!(
                    "--noise-dims {}..{}: the VLA's actions have {action_dim} dimensions",
                    dims.start,
                    dims.end
                )))
            }
            (Some(sigma), dims) => Some(vlaps_search::ExecutionNoise { sigma, dims: dims.unwrap_or(0..action_dim) }),
        };
        let settings = vlaps_search::RecordSettings { cameras: args.cameras, execution_noise };
        let options = demonstrations::RecordOptions { out: &out, settings, all: args.all, quiet: args.quiet };
        let (kept, tried) =
            demonstrations::record(&prepared[0], &options).map_err(|error| Failure { code: 1, error })?;
        println!("{}: {kept} demonstrations of {tried} episodes", out.display());
        return Ok(());
    }
    if args.command == Command::Check {
        let names: Vec<String> = prepared
            .iter()
            .flat_map(|p| p.plugin_records())
            .map(|r| format!("{} {} {}", r.kind, r.name, r.version))
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        println!(
            "{}: ok: {} variant(s), {planned} episodes; plugins: {}",
            config_path.display(),
            prepared.len(),
            names.join(", ")
        );
        if let Some(text) = status::status(&prepared, &plan, &out_dir).map_err(bad_input)? {
            print!("{text}");
        }
        if args.probe {
            for variant in &prepared {
                print!("{}", probe::probe(variant).map_err(|error| Failure { code: 1, error })?);
            }
        }
        return Ok(());
    }
    if args.command == Command::Slurm {
        let shards = args.shards.ok_or_else(|| {
            bad_input(anyhow::anyhow!(
                "slurm needs --shards N

{USAGE}"
            ))
        })?;
        let options = slurm::SlurmOptions {
            shards,
            partition: args.partition,
            time: args.time,
            cpus: args.cpus,
            mem: args.mem,
            submit: args.submit,
        };
        let host = std::env::current_exe().map_err(|e| Failure { code: 1, error: e.into() })?;
        let workers = prepare::workers(&prepared);
        let scripts =
            slurm::write_scripts(&host, &config_path, &args.overrides, &out_dir, &first.name, workers, &options)
                .map_err(|error| Failure { code: 1, error })?;
        println!(
            "{}
{}",
            scripts.array.display(),
            scripts.merge.display()
        );
        if options.submit {
            let (array, merge) = slurm::submit(&scripts).map_err(|error| Failure { code: 1, error })?;
            println!(
                "submitted: array job {array} ({planned} episodes in {shards} shards), merge job {merge} after it"
            );
        } else {
            println!("submit with:\n{}", slurm::submit_command(&scripts));
        }
        return Ok(());
    }
    let shard = match &args.shard {
        Some(text) => Some(shard::Shard::parse(text).map_err(bad_input)?),
        None => shard::Shard::from_slurm(|name| std::env::var(name).ok()).map_err(bad_input)?,
    };
    let out_dir = shard.map_or(out_dir.clone(), |s| s.dir(&out_dir));
    let options = run::RunOptions {
        config_path: &config_path,
        out_dir: out_dir.clone(),
        quiet: args.quiet,
        allow_changed_plugins: args.allow_changed_plugins,
        shard,
    };
    // A second Ctrl-C while the handler is set cannot be caught twice; the first stops the run.
    ctrlc::set_handler(|| run::INTERRUPTED.store(true, std::sync::atomic::Ordering::SeqCst))
        .map_err(|e| Failure { code: 1, error: anyhow::anyhow!("installing the Ctrl-C handler: {e}") })?;
    let summary = run::run(std::sync::Arc::new(prepared), &options).map_err(|stop| match stop {
        run::RunStop::Refused(error) => bad_input(error),
        run::RunStop::Failed(error) => Failure { code: 1, error },
        run::RunStop::Interrupted(error) => Failure { code: 130, error },
    })?;
    print!("{}", results::table(&summary));
    println!("results: {}", out_dir.display());
    let errors: usize = summary.modes.values().map(|m| m.errors).sum();
    if errors > 0 {
        return Err(Failure {
            code: 1,
            error: anyhow::anyhow!(
                "{errors} episodes ended with a plugin error (their `error` is in episodes.jsonl); the same command retries them"
            ),
        });
    }
    Ok(())
}
