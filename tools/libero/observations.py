"""Checks the world's LIBERO-named observation vectors against LIBERO's own
env's observation dict at the same states.

A policy trained on LIBERO's datasets reads robosuite's keys (`robot0_eef_pos`,
`robot0_eef_quat` of the hand body, `robot0_gripper_qpos`, `robot0_joint_pos`,
and each object's `<name>_pos` / `<name>_quat`). For each task, the same
initial state and actions (LIBERO's wait steps, then smooth random actions) go
through LIBERO's env and through `vlaps-host replay`, and the observation dict
LIBERO's env returns after each step is compared key by key with the world's
vectors after the same step, and LIBERO's images (`agentview_image`,
`robot0_eye_in_hand_image`, bottom row first) with the world's cameras of those
names. robosuite's observables sample on their own clock, one substep before
the end of a step for LIBERO, which the world reproduces
(`observation.robosuite_sampling`), so this also checks when they are taken.

    python tools/libero/observations.py libero_object/0 libero_goal/0 ... [--steps 60]

Exit status 1 if a key is missing on either side, differs by more than
--tolerance (float32 rounding; reading the state after the last substep
instead would differ by ~2e-4), or more than --image-share of an image's
pixels differ by more than --image-levels of 255 (states that agree to 1e-7
still move an edge across a pixel centre now and then).
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

import fidelity
import libero_env
import rust_world

ROBOT_KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "robot0_joint_pos"]


def check(suite, index, init_state, steps, seed, size, image_levels, host, workdir):
    """Largest difference per key over the steps (images: the largest share
    of pixels off by more than `image_levels` of 255), and the keys only one side has."""
    actions = fidelity.random_actions(steps, seed)
    actions[: libero_env.WAIT_STEPS] = libero_env.WAIT_ACTION
    actions = actions.astype(np.float32)
    path = workdir / "actions.npy"
    np.save(path, actions)
    trace = workdir / "trace.jsonl"
    cameras = [f"{c}_image" for c in libero_env.CAMERAS]
    sizes = "{ " + ", ".join(f"{c} = [{size}, {size}]" for c in libero_env.CAMERAS) + " }"
    images = workdir / "images"
    rust_world.replay(host, f"{suite}/{index}", path, trace, "--init-state", str(init_state), "--cameras", ",".join(cameras),
                      "--set", f"world.config.observation.cameras={sizes}", *rust_world.fast_render_option(False),
                      "--images", str(images))
    rows = [json.loads(line) for line in trace.read_text().splitlines()]

    env, _, init_states = libero_env.make(suite, index, cameras=True, size=size, seed=seed)
    observations = [env.set_init_state(init_states[init_state])]
    for action in actions:
        observations.append(env.step(action.astype(np.float64))[0])
    object_keys = [f"{o.name}_{part}" for o in env.env.objects for part in ("pos", "quat")]
    env.close()
    keys = ROBOT_KEYS + object_keys
    rust_objects = {k for k in rows[0]["vectors"] if k.endswith(("_pos", "_quat")) and not k.startswith(("robot0_", "object_", "eef_"))}
    missing = sorted(set(object_keys) ^ rust_objects) + [k for k in ROBOT_KEYS if k not in rows[0]["vectors"]]
    worst = {k: 0.0 for k in keys + cameras}
    for t, (observation, row) in enumerate(zip(observations, rows)):
        for camera in cameras:
            ours = np.load(images / f"{t}_{camera}.npy")
            off = np.max(np.abs(observation[camera].astype(np.int16) - ours), axis=2) > image_levels
            worst[camera] = max(worst[camera], float(np.mean(off)))
        for key in keys:
            if key in row["vectors"] and key in observation:
                theirs, ours = np.asarray(observation[key], np.float64), np.asarray(row["vectors"][key], np.float64)
                if key.endswith("quat") and np.dot(theirs, ours) < 0:
                    ours = -ours  # q and -q are the same rotation
                worst[key] = max(worst[key], float(np.max(np.abs(theirs - ours))))
    return worst, missing


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tasks", nargs="*", default=[f"{s}/0" for s in libero_env.SUITES])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--init-state", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tolerance", type=float, default=1e-6)
    parser.add_argument("--image-levels", type=int, default=2)
    parser.add_argument("--image-share", type=float, default=0.02)
    parser.add_argument("--size", type=int, default=128, help="camera images, size x size (LIBERO's default)")
    parser.add_argument("--host", type=Path, default=rust_world.HOST)
    args = parser.parse_args()
    failed = False
    print(f"{'task':<18} {'key':<34} {'max |LIBERO - world|':>20}   (images: share of pixels off by > --image-levels)")
    with tempfile.TemporaryDirectory() as tmp:
        for suite, index in libero_env.select(args.tasks):
            worst, missing = check(suite, index, args.init_state, args.steps, args.seed, args.size, args.image_levels, args.host, Path(tmp))
            for key, difference in worst.items():
                limit = args.image_share if key.endswith("_image") else args.tolerance
                flag = "" if difference <= limit else "  MISSED"
                failed |= bool(flag)
                print(f"{suite + '/' + str(index):<18} {key:<34} {difference:>20.2e}{flag}", flush=True)
            for key in missing:
                failed = True
                print(f"{suite + '/' + str(index):<18} {key:<34} {'only on one side':>20}  MISSED", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
