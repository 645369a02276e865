"""Compares the Rust world model's camera images with LIBERO's own renders (both
on mujoco 3.17.0) for the same task and initial state.

    python tools/libero/render_check.py [libero_object/0 ...] [--size 128]

LIBERO's observations are bottom row first (OpenGL order); they are flipped
before the comparison. The world model renders with robosuite's settings
(shadows, multisampling) unless --fast-render. Reports, per camera, the share of identical pixels and
the mean absolute difference (0-255).
"""

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

import libero_env
import rust_world

def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tasks", nargs="*", default=[f"{s}/0" for s in libero_env.SUITES])
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--fast-render", action="store_true", help="the world model's default: no shadows, no multisampling")
    parser.add_argument("--host", type=Path, default=rust_world.HOST)
    args = parser.parse_args()
    print("| task | camera | identical pixels | mean abs difference |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        np.save(tmp / "none.npy", np.zeros((0, 7)))
        for suite, index in libero_env.select(args.tasks):
            env, _, init_states = libero_env.make(suite, index, cameras=True, size=args.size)
            observation = env.set_init_state(init_states[0])
            env.close()
            rust_world.replay(
                args.host, f"{suite}/{index}", tmp / "none.npy", tmp / "trace.jsonl",
                *rust_world.camera_options(args.size), *rust_world.fast_render_option(args.fast_render),
                "--images", str(tmp / "images"),
            )
            for camera in libero_env.CAMERAS:
                theirs = observation[f"{camera}_image"][::-1].astype(np.int16)
                ours = np.load(tmp / "images" / f"0_{camera}.npy").astype(np.int16)
                same = np.mean(np.all(theirs == ours, axis=2))
                print(f"| {suite}/{index} | {camera} | {100 * same:.1f}% | {np.mean(np.abs(theirs - ours)):.2f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
