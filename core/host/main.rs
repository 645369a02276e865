//! `vlaps-host`: runs VLAPS experiments described by a TOML config. `main`
//! parses the command line (args.rs) and hands it to one short function per
//! subcommand.

mod args;
mod boundary;
mod demonstrations;
mod identity;
mod lerobot;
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
mod worker;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{anyhow, Context, Result};

use args::{Args, Command, Parsed, USAGE};
use identity::Planned;
use prepare::Prepared;

/// Exit codes: see USAGE.
fn main() -> ExitCode {
    let args = match args::parse(std::env::args().skip(1)) {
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
    let result = match args.command {
        Command::Run => run(args),
        Command::Check => check(args),
        Command::Record => record(args),
        Command::Replay => replay(args),
        Command::Report => report(&args.runs, args.out),
        Command::Merge => merge(&args.runs),
        Command::Slurm => slurm(args),
        Command::Worker => worker(args),
    };
    match result {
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

/// Exit 2: the config, a plugin, a model or library file, or an --out directory.
fn bad_input(error: impl Into<anyhow::Error>) -> Failure {
    Failure { code: 2, error: error.into() }
}

/// Exit 1: a plugin failed, or results could not be written.
fn failed(error: anyhow::Error) -> Failure {
    Failure { code: 1, error }
}

/// The command line resolved: the config loaded, its plugins and library
/// prepared, its episodes planned.
struct Experiment {
    config_path: PathBuf,
    prepared: Vec<Prepared>,
    plan: Vec<Planned>,
    /// `--out`, else `experiment.out`, else `runs/<name>`.
    out_dir: PathBuf,
}

fn resolve(args: &Args) -> Result<Experiment, Failure> {
    let config_path = config_path(args)?;
    let experiment = vlaps_config::load(&config_path, &args.overrides).map_err(bad_input)?;
    let prepared = experiment
        .variants
        .iter()
        .map(prepare::prepare)
        .collect::<Result<Vec<_>>>()
        .map_err(|e| bad_input(e.context(config_path.display().to_string())))?;
    let plan = identity::plan(&prepared).map_err(|e| bad_input(e.context(config_path.display().to_string())))?;
    let first = &prepared[0].config;
    let out_dir =
        args.out.clone().or_else(|| first.out.clone()).unwrap_or_else(|| PathBuf::from("runs").join(&first.name));
    Ok(Experiment { config_path, prepared, plan, out_dir })
}

fn config_path(args: &Args) -> Result<PathBuf, Failure> {
    args.config.clone().ok_or_else(|| bad_input(anyhow!("--config FILE is required\n\n{USAGE}")))
}

fn run(args: Args) -> Result<(), Failure> {
    let experiment = resolve(&args)?;
    let shard = match &args.shard {
        Some(text) => Some(shard::Shard::parse(text).map_err(bad_input)?),
        None => shard::Shard::from_slurm(|name| std::env::var(name).ok()).map_err(bad_input)?,
    };
    let out_dir = shard.map_or(experiment.out_dir.clone(), |s| s.dir(&experiment.out_dir));
    let isolation = experiment.prepared[0].config.isolation;
    let worker = match isolation {
        vlaps_config::Isolation::Thread => None,
        vlaps_config::Isolation::Process => Some(worker_command(&args, &experiment.config_path, &out_dir)?),
    };
    let options = run::RunOptions {
        config_path: &experiment.config_path,
        out_dir: out_dir.clone(),
        quiet: args.quiet,
        allow_changed_plugins: args.allow_changed_plugins,
        shard,
        worker,
    };
    // A second Ctrl-C while the handler is set cannot be caught twice; the first stops the run.
    ctrlc::set_handler(|| run::INTERRUPTED.store(true, std::sync::atomic::Ordering::SeqCst))
        .map_err(|e| failed(anyhow!("installing the Ctrl-C handler: {e}")))?;
    let summary = run::run(std::sync::Arc::new(experiment.prepared), &options).map_err(|stop| match stop {
        run::RunStop::Refused(error) => bad_input(error),
        run::RunStop::Failed(error) => failed(error),
        run::RunStop::Interrupted(error) => Failure { code: 130, error },
    })?;
    print!("{}", results::table(&summary));
    println!("results: {}", out_dir.display());
    let errors: usize = summary.modes.values().map(|m| m.errors).sum();
    if errors > 0 {
        return Err(failed(anyhow!(
            "{errors} episodes ended with a plugin error (their `error` is in episodes.jsonl); the same command retries them"
        )));
    }
    Ok(())
}

/// The command line of a run's worker process: the run's config, overrides and
/// output directory.
fn worker_command(
    args: &Args,
    config_path: &std::path::Path,
    out_dir: &std::path::Path,
) -> Result<worker::WorkerCommand, Failure> {
    // The running binary itself, even if a build has replaced the file since.
    let exe = PathBuf::from("/proc/self/exe");
    if !exe.exists() {
        return Err(failed(anyhow!("experiment.isolation = \"process\" needs /proc/self/exe (Linux)")));
    }
    let mut worker_args = vec!["worker".to_string(), "--config".into(), config_path.display().to_string()];
    worker_args.extend(["--out".into(), out_dir.display().to_string()]);
    worker_args.extend(args.overrides.iter().flat_map(|o| ["--set".to_string(), o.clone()]));
    if args.allow_changed_plugins {
        worker_args.push("--allow-changed-plugins".into());
    }
    Ok(worker::WorkerCommand { exe, args: worker_args })
}

/// A run's worker process: loads what the run loaded, checks that it is what
/// run.json records (a worker started after a crash must not load a library
/// replaced since), then plays the episodes the run sends it.
fn worker(args: Args) -> Result<(), Failure> {
    let Experiment { prepared, plan, out_dir, .. } = resolve(&args)?;
    let out = results::OutputDir::new(&out_dir);
    let earlier = out.run_info().map_err(bad_input)?.ok_or_else(|| {
        bad_input(anyhow!("{}: no run.json; a worker serves a run that wrote one", out_dir.display()))
    })?;
    let fingerprint = identity::experiment_fingerprint(&plan);
    results::check_resumable(&prepared, &earlier, &fingerprint, &out_dir, args.allow_changed_plugins)
        .map_err(bad_input)?;
    worker::serve(&prepared, &plan, &out).map_err(failed)
}

fn check(args: Args) -> Result<(), Failure> {
    let Experiment { config_path, prepared, plan, out_dir } = resolve(&args)?;
    let names: Vec<String> = prepared
        .iter()
        .flat_map(|p| p.plugin_records())
        .map(|r| format!("{} {} {}", r.kind, r.name, r.version))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    println!(
        "{}: ok: {} variant(s), {} episodes; plugins: {}",
        config_path.display(),
        prepared.len(),
        plan.len(),
        names.join(", ")
    );
    if let Some(text) = status::status(&prepared, &plan, &out_dir).map_err(bad_input)? {
        print!("{text}");
    }
    if args.probe {
        for variant in &prepared {
            print!("{}", probe::probe(variant).map_err(failed)?);
        }
    }
    Ok(())
}

fn record(mut args: Args) -> Result<(), Failure> {
    let out = args.out.clone().ok_or_else(|| bad_input(anyhow!("record needs --out DEMOS.hdf5")))?;
    let lerobot_python = match args.format {
        args::DemoFormat::Hdf5 => None,
        args::DemoFormat::LeRobot => {
            if out.exists() {
                return Err(bad_input(anyhow!(
                    "--format lerobot: {} already exists (LeRobot writes a new dataset folder)",
                    out.display()
                )));
            }
            let config = config_path(&args)?;
            Some(lerobot::python(config.parent().unwrap_or(std::path::Path::new("."))).map_err(bad_input)?)
        }
    };
    let mode = args.mode.unwrap_or(vlaps_search::Mode::VlaOnly);
    if args.from.is_some() && mode != vlaps_search::Mode::Vlaps {
        return Err(bad_input(anyhow!("--from RUN_DIR replays a run's VLAPS episodes: it needs --mode vlaps")));
    }
    if mode == vlaps_search::Mode::Vlaps {
        if args.execution_noise.is_some() {
            return Err(bad_input(anyhow!("--execution-noise is for the VLA's own episodes (--mode vla_only)")));
        }
        // What VLAPS plays is what `run` plans for mode vlaps.
        args.overrides.push("experiment.modes=[\"vlaps\"]".into());
    }
    let experiment = resolve(&args)?;
    let prepared = &experiment.prepared[0];
    let action_dim = prepared.chunk_shape.action_dim as usize;
    let execution_noise = match (args.execution_noise, args.noise_dims) {
        (None, Some(_)) => return Err(bad_input(anyhow!("--noise-dims needs --execution-noise"))),
        (None, None) => None,
        (Some(_), Some(dims)) if dims.end > action_dim => {
            return Err(bad_input(anyhow!(
                "--noise-dims {}..{}: the VLA's actions have {action_dim} dimensions",
                dims.start,
                dims.end
            )))
        }
        (Some(sigma), dims) => Some(vlaps_search::ExecutionNoise { sigma, dims: dims.unwrap_or(0..action_dim) }),
    };
    let settings = vlaps_search::RecordSettings { cameras: args.cameras, execution_noise };
    let hdf5 = if lerobot_python.is_some() { lerobot::staging(&out) } else { out.clone() };
    let options = demonstrations::RecordOptions {
        out: &hdf5,
        settings,
        mode,
        from: args.from.as_deref(),
        all: args.all,
        quiet: args.quiet,
    };
    let (kept, tried) = demonstrations::record(prepared, &options).map_err(failed)?;
    if let Some(python) = &lerobot_python {
        lerobot::convert(python, &hdf5, &out, prepared.config.video_fps).map_err(failed)?;
    }
    println!("{}: {kept} demonstrations of {tried} episodes", out.display());
    Ok(())
}

fn replay(args: Args) -> Result<(), Failure> {
    let config_path = config_path(&args)?;
    let experiment = vlaps_config::load(&config_path, &args.overrides).map_err(bad_input)?;
    let usage = || bad_input(anyhow!("replay needs --actions A.npy and --out TRACE.jsonl\n\n{USAGE}"));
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
        replay::ReplayError::Run(error) => failed(error),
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
    Ok(())
}

fn report(dirs: &[PathBuf], out: Option<PathBuf>) -> Result<(), Failure> {
    if dirs.is_empty() {
        return Err(bad_input(anyhow!("report needs at least one run directory\n\n{USAGE}")));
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
    let written = vlaps_report::write(&runs, &out).map_err(failed)?;
    println!("{} ({} figures)", written.page.display(), written.figures.len());
    Ok(())
}

fn merge(dirs: &[PathBuf]) -> Result<(), Failure> {
    let [out, shards @ ..] = dirs else {
        return Err(bad_input(anyhow!("merge needs OUT and the shards' directories\n\n{USAGE}")));
    };
    let merged = shard::merge(out, shards).map_err(bad_input)?;
    print!("{}", results::table(&merged.summary));
    println!("merged {} episodes of {} shards: {}", merged.episodes, shards.len(), out.display());
    Ok(())
}

fn slurm(args: Args) -> Result<(), Failure> {
    let shards = args.shards.ok_or_else(|| bad_input(anyhow!("slurm needs --shards N\n\n{USAGE}")))?;
    let experiment = resolve(&args)?;
    let options = slurm::SlurmOptions {
        shards,
        partition: args.partition,
        time: args.time,
        cpus: args.cpus,
        mem: args.mem,
        submit: args.submit,
    };
    let host = std::env::current_exe().map_err(|e| failed(e.into()))?;
    let workers = prepare::workers(&experiment.prepared);
    let name = &experiment.prepared[0].config.name;
    let scripts = slurm::write_scripts(
        &host,
        &experiment.config_path,
        &args.overrides,
        &experiment.out_dir,
        name,
        workers,
        &options,
    )
    .map_err(failed)?;
    println!("{}\n{}", scripts.array.display(), scripts.merge.display());
    if options.submit {
        let (array, merge) = slurm::submit(&scripts).map_err(failed)?;
        println!(
            "submitted: array job {array} ({} episodes in {shards} shards), merge job {merge} after it",
            experiment.plan.len()
        );
    } else {
        println!("submit with:\n{}", slurm::submit_command(&scripts));
    }
    Ok(())
}
