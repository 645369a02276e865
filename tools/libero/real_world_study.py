"""The study of plans executed in LIBERO's own env (docs/real-world.md): the
quickstart's policy and library on libero_object/0, initial states 0-19, under
an iteration budget (no wall-clock limit), one run per setting.

    python3 tools/libero/real_world_study.py run [--allow-changed-plugins] [NAME ...]
                                                   run (or resume) the runs, in order
    python3 tools/libero/real_world_study.py table   the table, from the runs' results

Runs go to results/real-world-study/NAME, which is committed: the study takes
hours on a small machine, so a later checkout resumes it where it stopped
(vlaps-host resumes a run cut short; a rebuilt plugin needs
--allow-changed-plugins, recorded in each episode's fingerprint).
$VLAPS_HOST names the vlaps-host to run (its plugins lie beside it).
`model` is today's setup (search and execution in the exported MuJoCo scene);
its executed actions are then replayed open loop in LIBERO's env
(tools/libero/transfer.py) for the transfer rate. Every other run executes in
LIBERO's env through configs/libero-real.toml.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# $VLAPS_HOST: a copy of the host and its plugins elsewhere, so that rebuilding
# target/release while the study runs does not change the plugins it resumes with.
HOST = Path(os.environ.get("VLAPS_HOST", ROOT / "target/release/vlaps-host"))
OUT = ROOT / "results/real-world-study"
COMMON = ["experiment.init_states=\"0..20\"", "episode.time_limit_s=inf", "experiment.save_actions=true"]
VLAPS = ["experiment.modes=[\"vlaps\"]"]

# name -> (config, settings, what it measures)
RUNS = {
    "model": ("quickstart.toml", [], "search and execution in the model (today's defaults)"),
    "whole-plan": ("libero-real.toml", [], "executed in LIBERO, whole plan"),
    "replan-20": ("libero-real.toml", VLAPS + ["episode.replan_steps=20"], "replan every 20 steps"),
    "verify-k4": ("libero-real.toml", VLAPS + ["search.verify={ copies = 4, qpos = 1e-4, qvel = 1e-3 }"],
                  "verify: 4 of 4 copies, qpos 1e-4, qvel 1e-3"),
    "verify-k2": ("libero-real.toml", VLAPS + ["search.verify={ copies = 2, qpos = 1e-4, qvel = 1e-3 }"],
                  "verify: 2 of 2 copies, qpos 1e-4, qvel 1e-3"),
    "replan-8": ("libero-real.toml", VLAPS + ["episode.replan_steps=8"], "replan every 8 steps"),
    "replan-50": ("libero-real.toml", VLAPS + ["episode.replan_steps=50"], "replan every 50 steps"),
    "mismatch-10": ("libero-real.toml", VLAPS + ["world.config.physics_scale={ friction = 1.1, mass = 1.1 }"],
                    "search world's friction and masses +10%"),
    "mismatch-20": ("libero-real.toml", VLAPS + ["world.config.physics_scale={ friction = 1.2, mass = 1.2 }"],
                    "search world's friction and masses +20%"),
    "verify-k4-physics": ("libero-real.toml",
                          VLAPS + ["search.verify={ copies = 4, min_successes = 3, qpos = 1e-3, qvel = 1e-2, friction = 0.1, mass = 0.1 }"],
                          "verify: 3 of 4 copies, qpos 1e-3, qvel 1e-2, friction and masses +-10%"),
}


def run(names, host_flags):
    for name in names or RUNS:
        config, settings, _ = RUNS[name]
        command = [str(HOST), "--config", str(ROOT / "configs" / config), "--out", str(OUT / name), "--quiet", *host_flags]
        for setting in COMMON + settings:
            command += ["--set", setting]
        print("$", " ".join(command), flush=True)
        subprocess.run(command, check=True)
        if name == "model":
            subprocess.run([str(ROOT / ".deps/libero-venv/bin/python"), "-W", "ignore", "transfer.py", str(OUT / name)],
                           cwd=ROOT / "tools/libero", check=True, stdout=subprocess.DEVNULL)


def rate(successes, episodes):
    return f"{100 * successes / episodes:.0f}% ({successes}/{episodes})" if episodes else "-"


def table():
    """From each run's episodes.jsonl, so that a run still going shows its finished episodes."""
    header = ["run", "mode", "N", "LIBERO's env", "search world", "transfer", "mean time (s)", "decisions", "setting"]
    rows = [header]
    for name, (_, _, what) in RUNS.items():
        episodes = OUT / name / "episodes.jsonl"
        if not episodes.exists():
            continue
        records = [json.loads(l) for l in episodes.read_text().splitlines()]
        records = [r for r in records if r.get("error") is None]
        replayed = {}
        if (OUT / name / "transfer.json").exists():
            replayed = {e["key"]: e["libero_success"] for e in json.loads((OUT / name / "transfer.json").read_text())["episodes"]}
        for mode in sorted({r["mode"] for r in records}, key=lambda m: m != "vla_only"):
            of_mode = [r for r in records if r["mode"] == mode]
            n = len(of_mode)
            if name == "model":
                # Search and execution in the model; LIBERO's verdict is the open-loop replay's.
                of_mode = [r for r in of_mode if r["key"] in replayed]
                n = len(of_mode)
                real = [replayed[r["key"]] for r in of_mode]
                model = [r["success"] for r in of_mode]
                real_cell = rate(sum(real), n) + " replayed"
            else:
                real = [r["success"] for r in of_mode]
                model = [bool(r.get("model_success")) for r in of_mode]
                real_cell = rate(sum(real), n)
            claimed = sum(model)
            held = sum(m and r for m, r in zip(model, real))
            transfer = f"{100 * held / claimed:.0f}% ({held}/{claimed})" if claimed else "-"
            wall = sum(r["wall_time_s"] for r in of_mode) / max(1, n)
            decisions = sum(r["decisions"] for r in of_mode) / max(1, n)
            rows.append([name, mode, str(n), real_cell, rate(claimed, n), transfer, f"{wall:.0f}", f"{decisions:.1f}", what])
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    for i, row in enumerate(rows):
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))


def main():
    if len(sys.argv) < 2 or sys.argv[1] not in ("run", "table"):
        print(__doc__)
        return 2
    if sys.argv[1] == "run":
        flags = [a for a in sys.argv[2:] if a.startswith("--")]
        names = [a for a in sys.argv[2:] if not a.startswith("--")]
        unknown = [n for n in names if n not in RUNS] + [f for f in flags if f != "--allow-changed-plugins"]
        if unknown:
            print(f"unknown runs or flags {unknown}; runs: {', '.join(RUNS)}; flag: --allow-changed-plugins")
            return 2
        run(names, flags)
    else:
        table()
    return 0


if __name__ == "__main__":
    sys.exit(main())
