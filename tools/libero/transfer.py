"""Replays a run's executed actions open loop in LIBERO's own env and reports
whether each episode's outcome holds there: the transfer rate.

    .deps/libero-venv/bin/python tools/libero/transfer.py RUN_DIR [RUN_DIR ...]

The run must have saved its actions (`experiment.save_actions = true`) on
exported LIBERO tasks. Each episode is replayed as LIBERO's evaluation runs
one: seeded reset, its initial state, the wait steps, then the actions; it
succeeds if LIBERO's goal holds after any action. Writes RUN_DIR/transfer.json
and prints, per mode, how many of the run's successes also succeeded in
LIBERO's env (the transfer rate) and how many outcomes agree.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import libero_env


def replay(env, init_state, limits, actions):
    """LIBERO's success and the step it came at (None without success)."""
    env.seed(0)
    env.reset()
    env.set_init_state(init_state)
    for _ in range(limits["wait_steps"]):
        env.step(np.asarray(limits["wait_action"], np.float64))
    for t, action in enumerate(actions):
        env.step(action.astype(np.float64))
        if env.check_success():
            return True, t + 1
    return False, None


def transfer(run_dir):
    records = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    records = [r for r in records if r.get("error") is None]
    missing = [r["key"] for r in records if not r.get("actions_file")]
    if missing:
        raise SystemExit(f"{run_dir}: {len(missing)} episodes have no saved actions (run with experiment.save_actions = true)")
    rows, envs = [], {}
    for record in sorted(records, key=lambda r: (r["task"], r["init_state"], r["mode"])):
        suite_name, _, index = record["task"].partition("/")
        if record["task"] not in envs:
            for env, _ in envs.values():
                env.close()
            envs = {record["task"]: libero_env.make(suite_name, int(index), cameras=False)[::2]}
        env, init_states = envs[record["task"]]
        actions = np.load(run_dir / record["actions_file"])
        success, step = replay(env, init_states[record["init_state"]], record["limits"], actions)
        rows.append({"key": record["key"], "mode": record["mode"], "task": record["task"], "init_state": record["init_state"],
                     "run_success": record["success"], "libero_success": success, "libero_step": step,
                     "run_steps": record["steps"]})
        flag = "agrees" if success == record["success"] else "DIFFERS"
        print(f"{record['mode']:<9} {record['task']} #{record['init_state']:<3} run {'success' if record['success'] else 'failure':<8}"
              f" LIBERO {'success' if success else 'failure':<8} {flag}", flush=True)
    summary = {}
    for mode in sorted({r["mode"] for r in rows}):
        of_mode = [r for r in rows if r["mode"] == mode]
        successes = [r for r in of_mode if r["run_success"]]
        held = [r for r in successes if r["libero_success"]]
        summary[mode] = {
            "episodes": len(of_mode),
            "run_successes": len(successes),
            "libero_successes": sum(r["libero_success"] for r in of_mode),
            "held": len(held),
            "transfer_rate": len(held) / len(successes) if successes else None,
            "agreeing": sum(r["libero_success"] == r["run_success"] for r in of_mode),
        }
    (run_dir / "transfer.json").write_text(json.dumps({"summary": summary, "episodes": rows}, indent=1) + "\n")
    return summary


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    args = parser.parse_args()
    for run_dir in args.runs:
        summary = transfer(run_dir)
        print(f"\n{run_dir}:")
        for mode, s in summary.items():
            rate = "-" if s["transfer_rate"] is None else f"{100 * s['transfer_rate']:.1f}%"
            print(f"  {mode:<9} run {s['run_successes']}/{s['episodes']}, LIBERO {s['libero_successes']}/{s['episodes']}, "
                  f"transfer {rate} ({s['held']}/{s['run_successes']}), outcomes agree {s['agreeing']}/{s['episodes']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
