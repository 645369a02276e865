//! `vlaps-host slurm`: an sbatch array script (one array task per shard) and
//! a merge job that waits for it.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};

pub struct SlurmOptions {
    pub shards: usize,
    pub partition: Option<String>,
    pub time: Option<String>,
    /// CPUs per array task; default `experiment.workers`.
    pub cpus: Option<usize>,
    pub mem: Option<String>,
    pub submit: bool,
}

pub struct Scripts {
    pub array: PathBuf,
    pub merge: PathBuf,
}

/// Single-quoted for the shell.
fn quoted(text: &str) -> String {
    format!("'{}'", text.replace('\'', r"'\''"))
}

fn absolute(path: &Path) -> Result<PathBuf> {
    std::path::absolute(path).with_context(|| format!("{}: cannot make it absolute", path.display()))
}

/// Writes `out/slurm/array.sbatch` and `out/slurm/merge.sbatch`. The array
/// tasks run `host` on `config` with `overrides`, each its shard (Slurm's
/// array variables pick it), into `out/shard-I-of-N`; a requeued or rerun
/// task resumes its shard. The merge job writes the merged run into `out`.
pub fn write_scripts(
    host: &Path,
    config: &Path,
    overrides: &[String],
    out: &Path,
    name: &str,
    workers: usize,
    options: &SlurmOptions,
) -> Result<Scripts> {
    if options.shards == 0 {
        bail!("--shards must be at least 1");
    }
    let (host, config, out) = (absolute(host)?, absolute(config)?, absolute(out)?);
    let dir = out.join("slurm");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut common = Vec::new();
    if let Some(p) = &options.partition {
        common.push(format!("#SBATCH --partition={p}"));
    }
    if let Some(t) = &options.time {
        common.push(format!("#SBATCH --time={t}"));
    }
    let cpus = options.cpus.unwrap_or(workers).max(1);
    let mut run = vec![
        quoted(&host.display().to_string()),
        "run".into(),
        "--config".into(),
        quoted(&config.display().to_string()),
    ];
    run.extend(["--out".into(), quoted(&out.display().to_string()), "--quiet".into()]);
    for set in overrides {
        run.extend(["--set".into(), quoted(set)]);
    }
    let mut array = vec![
        "#!/bin/bash".to_string(),
        format!("#SBATCH --job-name=vlaps-{name}"),
        format!("#SBATCH --array=0-{}", options.shards - 1),
        format!("#SBATCH --cpus-per-task={cpus}"),
        "#SBATCH --requeue".into(),
        "#SBATCH --open-mode=append".into(),
        format!("#SBATCH --output={}/shard-%a.log", dir.display()),
    ];
    if let Some(m) = &options.mem {
        array.push(format!("#SBATCH --mem={m}"));
    }
    array.extend(common.iter().cloned());
    array.extend([
        "# Each array task runs one shard (SLURM_ARRAY_TASK_ID of SLURM_ARRAY_TASK_COUNT) into".into(),
        format!(
            "# {}/shard-I-of-{}; run again (requeued), it resumes where it stopped.",
            out.display(),
            options.shards
        ),
        "set -euo pipefail".into(),
        format!("exec {}", run.join(" ")),
    ]);
    let shard_dirs: Vec<String> =
        (0..options.shards).map(|i| quoted(&format!("{}/shard-{i}-of-{}", out.display(), options.shards))).collect();
    let mut merge = vec![
        "#!/bin/bash".to_string(),
        format!("#SBATCH --job-name=vlaps-{name}-merge"),
        "#SBATCH --cpus-per-task=1".into(),
        format!("#SBATCH --output={}/merge.log", dir.display()),
    ];
    merge.extend(common);
    merge.extend([
        "set -euo pipefail".into(),
        format!(
            "exec {} merge {} {}",
            quoted(&host.display().to_string()),
            quoted(&out.display().to_string()),
            shard_dirs.join(" ")
        ),
    ]);
    let scripts = Scripts { array: dir.join("array.sbatch"), merge: dir.join("merge.sbatch") };
    for (path, lines) in [(&scripts.array, array), (&scripts.merge, merge)] {
        std::fs::write(path, lines.join("\n") + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(scripts)
}

/// The command that submits the array and the merge after it.
pub fn submit_command(scripts: &Scripts) -> String {
    format!(
        "jobid=$(sbatch --parsable {}) && sbatch --dependency=afterok:\"${{jobid%%;*}}\" {}",
        quoted(&scripts.array.display().to_string()),
        quoted(&scripts.merge.display().to_string())
    )
}

/// Submits the array, then the merge depending on it; returns both job ids.
pub fn submit(scripts: &Scripts) -> Result<(String, String)> {
    let sbatch = |args: &[&str]| -> Result<String> {
        let output =
            Command::new("sbatch").args(args).output().context("cannot run sbatch (is Slurm installed here?)")?;
        if !output.status.success() {
            bail!("sbatch {}: {}", args.join(" "), String::from_utf8_lossy(&output.stderr).trim());
        }
        let text = String::from_utf8_lossy(&output.stdout);
        // --parsable prints "id" or "id;cluster".
        Ok(text.trim().split(';').next().unwrap_or_default().to_string())
    };
    let array = sbatch(&["--parsable", &scripts.array.display().to_string()])?;
    let merge =
        sbatch(&["--parsable", &format!("--dependency=afterok:{array}"), &scripts.merge.display().to_string()])?;
    Ok((array, merge))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_array_runs_every_shard_and_the_merge_waits_for_it() {
        let out = std::env::temp_dir().join(format!("vlaps-slurm-{}", std::process::id()));
        let options = SlurmOptions {
            shards: 3,
            partition: Some("cpu".into()),
            time: Some("02:00:00".into()),
            cpus: None,
            mem: Some("8G".into()),
            submit: false,
        };
        let sets = vec!["search.iterations=300".to_string(), "experiment.tasks=[\"it's\"]".to_string()];
        let scripts =
            write_scripts(Path::new("/opt/vlaps-host"), Path::new("/exp.toml"), &sets, &out, "toy", 4, &options)
                .unwrap();
        let array = std::fs::read_to_string(&scripts.array).unwrap();
        for line in [
            "#SBATCH --array=0-2",
            "#SBATCH --cpus-per-task=4",
            "#SBATCH --requeue",
            "#SBATCH --partition=cpu",
            "#SBATCH --time=02:00:00",
            "#SBATCH --mem=8G",
        ] {
            assert!(array.lines().any(|l| l == line), "{line} in\n{array}");
        }
        assert!(array.contains("'/opt/vlaps-host' run --config '/exp.toml'"), "{array}");
        assert!(array.contains(r#"--set 'experiment.tasks=["it'\''s"]'"#), "{array}");
        let merge = std::fs::read_to_string(&scripts.merge).unwrap();
        let shard = |i: usize| format!("'{}/shard-{i}-of-3'", out.display());
        assert!(
            merge.contains(&format!("merge '{}' {} {} {}", out.display(), shard(0), shard(1), shard(2))),
            "{merge}"
        );
        assert!(submit_command(&scripts).contains("--dependency=afterok:"));
        std::fs::remove_dir_all(&out).unwrap();
    }
}
