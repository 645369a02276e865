#!/usr/bin/env python3
"""The value table (#39): VLAPS with a learned value against the paper's
rollouts, on the same episodes and checkpoint.

    python3 tools/libero/value_table.py results/value-object results/table1-object

The first run is configs/value-object.toml (its base and ablations: leaf
values and selection rules); the second holds the paper's row, the VLAPS cell
of the same checkpoint with rollouts and Q = 0, and the policy alone. Per row:
success with N, the episodes gained and lost against the paper's row (exact
sign test), simulated steps and value queries per episode, the paper's row's
simulated steps on the same episodes per step here, and the simulated steps
on the episodes both solved.
Read from episodes.jsonl, so a run still going shows its finished episodes,
each row on the episodes it finished.
"""
import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from table1 import (both_solved_cost, changes, episode_id, mean, number, paired, rate, read_cells,  # noqa: E402
                    step_of, variant_order)


def paper_cells(run, step):
    """The policy alone and VLAPS at checkpoint `step` of a Table I run."""
    cells, _ = read_cells(run)
    variant = next((v for v in variant_order(run) if step_of(v) == step), None)
    if variant is None:
        raise SystemExit(f"{run}: no checkpoint step_{step} among its variants")
    return cells.get((variant, "vla_only"), []), cells.get((variant, "vlaps"), [])


def row(name, leaf, selection, episodes, paper):
    wins = sum(e["success"] for e in episodes)
    gained, lost, pairs = paired(episodes, paper) if episodes is not paper else (0, 0, 0)
    steps = mean([e["sim_steps"] for e in episodes])
    # On the same episodes: a row still running is compared on those it finished.
    played = {episode_id(e) for e in episodes}
    paper_steps = mean([e["sim_steps"] for e in paper if episode_id(e) in played])
    ratio = paper_steps / steps if episodes and steps else float("nan")
    values = mean([e.get("value_calls", 0) for e in episodes])
    versus = changes(gained, lost, pairs) if pairs else "-"
    both = both_solved_cost(episodes, paper) if episodes is not paper else "-"
    return (f"| {name} | {leaf} | {selection} | {rate(wins, len(episodes))} | {versus} | {number(steps, 0)} "
            f"| {number(ratio, 1)}x | {number(values, 0)} | {both} |")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("value_run", help="a run of configs/value-object.toml")
    p.add_argument("paper_run", help="the Table I run with the paper's row (results/table1-object)")
    p.add_argument("--step", type=int, default=250, help="the checkpoint (default 250)")
    args = p.parse_args()
    alone, paper = paper_cells(args.paper_run, args.step)
    cells, _ = read_cells(args.value_run)
    print(f"Policy alone (step {args.step}): {rate(sum(e['success'] for e in alone), len(alone))}.\n")
    print("| row | leaf value | selection | VLAPS | gained / lost against the paper's row | sim steps per episode "
          "| the paper's on the same episodes, per step here | value queries per episode | sim steps where both solved, here / paper's (cheaper here) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(row("paper", "rollout", "puct-prior (Q = 0)", paper, paper))
    for variant in json.loads((Path(args.value_run) / "run.json").read_text())["variants"]:
        config = variant["config"]
        leaf = config.get("search", {}).get("leaf_value", "rollout")
        selection = config["selection"]["plugin"] + (" (Q = 0)" if config["selection"]["plugin"] == "puct-prior" else "")
        name = variant["name"].split(",")[0].removeprefix("ablation=")
        print(row(name, leaf, selection, cells.get((variant["name"], "vlaps"), []), paper))


if __name__ == "__main__":
    main()
