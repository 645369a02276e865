"""The Rust side of the LIBERO checks: `vlaps-host replay` on an exported task
(configs/libero-world.toml with the task selected)."""

import subprocess
from pathlib import Path

import libero_env

ROOT = Path(__file__).resolve().parents[2]
HOST = ROOT / "target/release/vlaps-host"


def replay(host, task, actions, out, *options, check=True):
    """Replays the `.npy` of `actions` on `task` ("suite/index"), writing the trace
    to `out`. With check, a failure raises (its message on stderr); without, the
    result carries stderr."""
    command = [
        str(host), "replay", "--config", str(ROOT / "configs/libero-world.toml"),
        "--set", f'world.config.libero="{task}"', "--actions", str(actions), "--out", str(out), *options,
    ]
    if check:
        return subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return subprocess.run(command, capture_output=True, text=True)


def camera_options(size):
    """Both LIBERO cameras rendered at size x size."""
    sizes = "{ " + ", ".join(f"{c} = [{size}, {size}]" for c in libero_env.CAMERAS) + " }"
    return ["--cameras", ",".join(libero_env.CAMERAS), "--set", f"world.config.observation.cameras={sizes}"]


def fast_render_option(fast):
    return ["--set", f"world.config.fast_render={'true' if fast else 'false'}"]
