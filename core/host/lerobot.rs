//! `record --format lerobot`: the demonstrations, recorded as HDF5 first, become
//! a LeRobotDataset (v3) written by LeRobot's own writer
//! (tools/lerobot/from_hdf5.py, run by the lerobot venv's Python), so that the
//! format is LeRobot's, never a copy of it.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};

/// The converter, carried in the binary so that the host finds it anywhere.
const CONVERTER: &str = include_str!("../../tools/lerobot/from_hdf5.py");
const PYTHON_ENV: &str = "VLAPS_LEROBOT_PYTHON";
const VENV_PYTHON: &str = ".deps/lerobot-venv/bin/python";

/// The Python that has `lerobot`: `$VLAPS_LEROBOT_PYTHON`, else
/// .deps/lerobot-venv in the config's folder, one above it, or the current one.
/// Checked before anything is recorded, so that a missing install costs no run.
pub fn python(config_dir: &Path) -> Result<PathBuf> {
    let python = match std::env::var_os(PYTHON_ENV) {
        Some(path) => PathBuf::from(path),
        None => {
            let mut places = vec![config_dir.to_path_buf()];
            places.extend(config_dir.parent().map(Path::to_path_buf));
            places.push(PathBuf::from("."));
            match places.iter().map(|dir| dir.join(VENV_PYTHON)).find(|p| p.is_file()) {
                Some(found) => found,
                None => bail!(
                    "--format lerobot needs LeRobot's Python: no {VENV_PYTHON} in {} or above it, or here \
                     (install it with `tools/setup lerobot`, or name one with {PYTHON_ENV})",
                    config_dir.display()
                ),
            }
        }
    };
    let probe = Command::new(&python)
        .args(["-c", "import lerobot.datasets.lerobot_dataset, h5py"])
        .output()
        .with_context(|| format!("cannot start {} ({PYTHON_ENV} or {VENV_PYTHON})", python.display()))?;
    if !probe.status.success() {
        let stderr = String::from_utf8_lossy(&probe.stderr);
        bail!(
            "{} cannot import lerobot and h5py (install them with `tools/setup lerobot`): {}",
            python.display(),
            stderr.trim().lines().last().unwrap_or("no message")
        );
    }
    Ok(python)
}

/// Where the HDF5 goes while the dataset is written: beside `out`.
pub fn staging(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".vlaps.hdf5");
    out.with_file_name(name)
}

/// Writes the dataset `out` from `hdf5`, then removes `hdf5`. On failure the
/// HDF5 stays, and the error says how to convert it by hand.
pub fn convert(python: &Path, hdf5: &Path, out: &Path, fps: u32) -> Result<()> {
    let status = Command::new(python)
        .arg("-c")
        .arg(CONVERTER)
        .arg(hdf5)
        .arg(out)
        .args(["--fps", &fps.to_string()])
        .status()
        .with_context(|| format!("cannot start {}", python.display()))?;
    if !status.success() {
        bail!(
            "LeRobot's writer failed ({status}); the demonstrations are kept in {}: \
             convert them with `{} tools/lerobot/from_hdf5.py {} DIR`",
            hdf5.display(),
            python.display(),
            hdf5.display()
        );
    }
    std::fs::remove_file(hdf5).with_context(|| format!("removing {}", hdf5.display()))
}
