"""Checks the Rust world model step by step against LIBERO's own simulator.

For each task, the same initial state and the same action sequences go through
LIBERO's env (robosuite's OSC controller and LIBERO's predicates, the oracle)
and through `vlaps-host replay` on the exported bundle; the script reports the
largest end-effector position and qpos differences and whether the success
flags agree at every step.

    python tools/libero/fidelity.py libero_spatial/0 libero_object/0 ... [--steps 200]

Action sequences (each starts with LIBERO's 10 wait steps):
    random     smooth random actions (seeded), the gripper toggling now and then
    scripted   a closed-loop pick-and-place on the goal's first object, computed
               in LIBERO's env from its privileged state and replayed open loop
    expert     the goal-reading expert's executed actions in the Rust world
               (configs/libero-expert.toml: drawers, knobs, two-part goals),
               replayed in both (--sequences expert; as long as its episode)
Exit status 1 if any task misses the targets: identical flags, and eef within
EEF_TARGET_M of LIBERO's (0.01 mm for random actions, which touch nothing and
agree to 1e-4 mm; 3 mm for the scripted pick, which pushes through contact,
where the two drift apart at a rate that depends on the machine: 0.02-0.68 mm
on the Intel machines of earlier checks, 1.16 mm on libero_goal/0 on an AMD
EPYC, docs/libero.md).
"""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import libero_env
import rust_world

# The expert's episodes run through contact for up to 520 steps, where the two
# simulators drift apart (docs/libero.md): for it, the flags are the target.
EEF_TARGET_M = {"random": 1e-5, "scripted": 3e-3, "expert": float("inf")}


def random_actions(steps, seed):
    rng = np.random.default_rng(seed)
    actions = np.zeros((steps, 7))
    velocity = np.zeros(6)
    gripper = -1.0
    for t in range(steps):
        velocity = 0.8 * velocity + 0.2 * rng.normal(0.0, 0.8, 6)
        if rng.random() < 0.05:
            gripper = -gripper
        actions[t, :6] = np.clip(velocity, -1, 1)
        actions[t, 6] = gripper
    return actions


class ScriptedPick:
    """Top-down pick of the goal's first movable object, carried over its target
    (goals without one, like opening a drawer: the first object of interest, lifted)."""

    def __init__(self, env):
        inner = env.env
        self.inner = inner
        pairs = [(p[1], p[2] if len(p) > 2 else None) for p in inner.parsed_problem["goal_state"] if p[1] in inner.objects_dict]
        interest = [o for o in inner.parsed_problem.get("obj_of_interest", []) if o in inner.objects_dict]
        name, self.target = pairs[0] if pairs else ((interest or list(inner.objects_dict))[0], None)
        self.object = inner.obj_body_id[name]
        self.phase, self.timer = 0, 0

    def target_pos(self):
        inner = self.inner
        if self.target is None:
            return self.lift
        if self.target in inner.obj_body_id:
            return inner.sim.data.body_xpos[inner.obj_body_id[self.target]].copy()
        return inner.sim.data.get_site_xpos(self.target).copy()

    def __call__(self):
        data = self.inner.sim.data
        eef = data.get_site_xpos("gripper0_grip_site").copy()
        obj = data.body_xpos[self.object].copy()
        if self.phase < 3:
            self.lift = obj + [0, 0, 0.20]  # fixed once grasped: the object moves with the hand
        goal = [obj + [0, 0, 0.12], obj + [0, 0, 0.005], obj, self.lift, None, None][self.phase]
        if self.phase == 4:
            goal = self.target_pos() + [0, 0, 0.20]
        if self.phase == 5:
            goal = self.target_pos() + [0, 0, 0.03]
        delta = goal - eef
        action = np.zeros(7)
        action[:3] = np.clip(12.0 * delta, -1, 1)
        action[6] = 1.0 if self.phase in (2, 3, 4) else -1.0
        if self.phase == 5:
            action[6] = 1.0 if self.timer < 15 else -1.0
        self.timer += 1
        reached = np.linalg.norm(delta) < 0.01
        if (self.phase in (0, 1, 3, 4) and reached) or (self.phase == 2 and self.timer > 15):
            self.phase, self.timer = self.phase + 1, 0
        return action


def expert_actions(host, task, init_state, workdir):
    """The goal-reading expert's executed actions in the Rust world, after LIBERO's wait steps."""
    out = workdir / "expert"
    subprocess.run([
        str(host), "--config", str(rust_world.ROOT / "configs/libero-expert.toml"), "--out", str(out), "--quiet",
        "--set", f'world.config.libero="{task}"', "--set", f"experiment.init_states=[{init_state}]",
        "--set", "experiment.save_actions=true",
    ], check=True, stdout=subprocess.DEVNULL)
    record = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])
    actions = np.load(out / record["actions_file"])
    shutil.rmtree(out)
    wait = np.tile(np.asarray(libero_env.WAIT_ACTION, np.float64), (libero_env.WAIT_STEPS, 1))
    return np.concatenate([wait, actions])


def oracle(suite, index, init_state, steps, sequence, seed, planned=None):
    """Runs a sequence in LIBERO's env (`planned` actions, if given); returns the
    actions, eef positions, qpos and flags."""
    env, _, init_states = libero_env.make(suite, index, cameras=False, seed=seed)
    env.set_init_state(init_states[init_state])
    data = env.env.sim.data
    if sequence == "random":
        planned = random_actions(steps, seed)
    policy = ScriptedPick(env) if sequence == "scripted" else None
    actions, eef, qpos, success = [], [data.get_site_xpos("gripper0_grip_site").copy()], [data.qpos.copy()], [False]
    seconds = 0.0
    for t in range(steps):
        if t < libero_env.WAIT_STEPS:
            action = np.array(libero_env.WAIT_ACTION)
        elif planned is not None:
            action = planned[t]
        else:
            action = policy()
        # The world model's actions are float32: both simulators get the same numbers.
        action = np.asarray(action, dtype=np.float32).astype(np.float64)
        start = time.perf_counter()
        _, _, done, _ = env.step(action)
        seconds += time.perf_counter() - start
        actions.append(action)
        eef.append(data.get_site_xpos("gripper0_grip_site").copy())
        qpos.append(data.qpos.copy())
        success.append(bool(done))
    env.close()
    return np.array(actions), np.array(eef), np.array(qpos), np.array(success), seconds / steps


def rust(suite, index, init_state, actions, host, workdir):
    path = workdir / "actions.npy"
    np.save(path, actions)
    trace = workdir / "trace.jsonl"
    rust_world.replay(host, f"{suite}/{index}", path, trace, "--init-state", str(init_state))
    rows = [json.loads(line) for line in trace.read_text().splitlines()]
    eef = np.array([r["vectors"]["eef_pos"] for r in rows])
    qpos = np.array([r["vectors"]["qpos"] for r in rows])
    success = np.array([r["success"] for r in rows])
    return eef, qpos, success, float(np.mean([r["step_s"] for r in rows[1:]]))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tasks", nargs="*", default=[f"{s}/0" for s in libero_env.SUITES])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--init-state", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--host", type=Path, default=rust_world.HOST)
    parser.add_argument("--json", type=Path, help="also write the rows here")
    parser.add_argument("--sequences", default="random,scripted", help="comma-separated: random, scripted, expert")
    args = parser.parse_args()
    rows = []
    header = f"{'task':<18} {'actions':<9} {'eef max (mm)':>12} {'qpos max':>10} {'flags agree':>12} {'successes L/R':>14} {'step ms L/R':>14}"
    print(header)
    with tempfile.TemporaryDirectory() as tmp:
        for suite, index in libero_env.select(args.tasks):
            for sequence in args.sequences.split(","):
                planned = None
                if sequence == "expert":
                    planned = expert_actions(args.host, f"{suite}/{index}", args.init_state, Path(tmp))
                steps = args.steps if planned is None else len(planned)
                actions, eef, qpos, success, oracle_s = oracle(
                    suite, index, args.init_state, steps, sequence, args.seed, planned)
                r_eef, r_qpos, r_success, rust_s = rust(suite, index, args.init_state, actions, args.host, Path(tmp))
                row = {
                    "task": f"{suite}/{index}",
                    "actions": sequence,
                    "steps": steps,
                    "eef_max_mm": 1e3 * float(np.max(np.abs(eef - r_eef))),
                    "qpos_max": float(np.max(np.abs(qpos - r_qpos))),
                    "flags_agree": int(np.sum(success == r_success)),
                    "libero_successes": int(success.sum()),
                    "rust_successes": int(r_success.sum()),
                    "libero_step_ms": 1e3 * oracle_s,
                    "rust_step_ms": 1e3 * rust_s,
                }
                rows.append(row)
                print(
                    f"{row['task']:<18} {sequence:<9} {row['eef_max_mm']:>12.4f} {row['qpos_max']:>10.2e} "
                    f"{row['flags_agree']:>7}/{len(success):<4} {row['libero_successes']:>6}/{row['rust_successes']:<7} "
                    f"{row['libero_step_ms']:>6.1f}/{row['rust_step_ms']:<6.2f}",
                    flush=True,
                )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    failed = [r for r in rows if r["eef_max_mm"] >= 1e3 * EEF_TARGET_M[r["actions"]] or r["flags_agree"] != r["steps"] + 1]
    for r in failed:
        print(f"MISSED: {r['task']} {r['actions']}: eef {r['eef_max_mm']:.3f} mm, flags agree {r['flags_agree']}/{r['steps'] + 1}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
