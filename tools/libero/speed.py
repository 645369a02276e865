"""One LIBERO control step in the Rust world model against LIBERO's `env.step`,
measured in the same run on the same task, initial state and actions.

    python tools/libero/speed.py [libero_object/0] [--steps 100]

Three settings: no rendering; both cameras (agentview, robot0_eye_in_hand) at
128x128; both at 256x256. LIBERO's time is `env.step` (25 physics substeps,
its observables and, with cameras, the renders); the Rust time is
`vlaps-host replay`'s step plus observation (vectors and, with cameras, the
same two renders), with the world model's default `fast_render` (no shadows,
no multisampling) and with robosuite's settings (pixel-identical to LIBERO's
images, see render_check.py). Means over the steps after LIBERO's 10 wait steps.
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import fidelity
import libero_env
import rust_world

def libero_ms(suite, index, actions, size):
    env, _, init_states = libero_env.make(suite, index, cameras=size is not None, size=size or 128)
    env.set_init_state(init_states[0])
    times = []
    for t, action in enumerate(actions):
        start = time.perf_counter()
        env.step(action)
        if t >= libero_env.WAIT_STEPS:
            times.append(time.perf_counter() - start)
    env.close()
    return 1e3 * float(np.mean(times))


def rust_ms(task, actions, size, host, tmp, fast_render=True):
    np.save(Path(tmp) / "a.npy", actions)
    options = rust_world.fast_render_option(fast_render) + ([] if size is None else rust_world.camera_options(size))
    rust_world.replay(host, task, Path(tmp) / "a.npy", Path(tmp) / "t.jsonl", *options)
    rows = [json.loads(line) for line in (Path(tmp) / "t.jsonl").read_text().splitlines()][1 + libero_env.WAIT_STEPS:]
    return 1e3 * float(np.mean([r["step_s"] + r["observe_s"] for r in rows]))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", nargs="?", default="libero_object/0")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--host", type=Path, default=rust_world.HOST)
    args = parser.parse_args()
    [(suite, index)] = libero_env.select([args.task])
    actions = fidelity.random_actions(args.steps + libero_env.WAIT_STEPS, seed=0)
    actions[: libero_env.WAIT_STEPS] = libero_env.WAIT_ACTION
    actions = actions.astype(np.float32).astype(np.float64)
    print(f"{args.task}, {args.steps} steps: mean ms per control step")
    print("| rendering | LIBERO env.step (ms) | Rust, fast_render (ms) | ratio | Rust, robosuite's render settings (ms) | ratio |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for size in (None, 128, 256):
            libero = libero_ms(suite, index, actions, size)
            fast = rust_ms(args.task, actions, size, args.host, tmp)
            label = "none" if size is None else f"both cameras {size}x{size}"
            row = f"| {label} | {libero:.2f} | {fast:.2f} | {libero / fast:.2f}x |"
            if size is None:
                row += " (same) | |"
            else:
                exact = rust_ms(args.task, actions, size, args.host, tmp, fast_render=False)
                row += f" {exact:.2f} | {libero / exact:.2f}x |"
            print(row, flush=True)


if __name__ == "__main__":
    sys.exit(main())
