#!/usr/bin/env python3
"""The rounds table of a distillation (tools/libero/distill): per round, the
policy alone and with VLAPS on the evaluation episodes, the simulated steps
per VLAPS episode, and the demonstrations the round's search taught the next
round with. Prints it as Markdown and writes it to OUT/table.md.

    python3 tools/libero/distill_table.py results/distill-object
"""
import json
import os
import sys


def records(path):
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [r for r in map(json.loads, f) if not r.get("error")]


def rate(episodes):
    wins = sum(r["success"] for r in episodes)
    return f"{100 * wins / len(episodes):.0f}% ({wins}/{len(episodes)})" if episodes else "-"


def main():
    out = sys.argv[1]
    rounds = sorted((d for d in os.listdir(out) if d.startswith("round_")), key=lambda d: int(d.split("_")[1]))
    lines = ["| round | policy alone | VLAPS | simulated steps per VLAPS episode | demonstrations taught (of VLAPS training episodes) |",
             "|---|---|---|---|---|"]
    for name in rounds:
        directory = os.path.join(out, name)
        evaluated = records(os.path.join(directory, "eval", "episodes.jsonl"))
        alone = [r for r in evaluated if r["mode"] == "vla_only"]
        vlaps = [r for r in evaluated if r["mode"] == "vlaps"]
        steps = f"{sum(r['sim_steps'] for r in vlaps) / len(vlaps):,.0f}" if vlaps else "-"
        searched = records(os.path.join(directory, "search", "episodes.jsonl"))
        taught = f"{sum(r['success'] for r in searched)} (of {len(searched)})" if searched else "-"
        lines.append(f"| {name.split('_')[1]} | {rate(alone)} | {rate(vlaps)} | {steps} | {taught} |")
    table = "\n".join(lines) + "\n"
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write(table)
    print(table, end="")


if __name__ == "__main__":
    main()
