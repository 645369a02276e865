#!/usr/bin/env python3
"""Benchmarks of the batched search, through the real host and plugins.

    tools/bench/search.py threads   # search.threads = 1 against 2 at B = 2 (quickstart, initial states 0 and 2)
    tools/bench/search.py latency   # a GPU-like VLA (30 ms + 1 ms per item) at B = 1 / 4 / 16 (toy, equal work)
    tools/bench/search.py success   # success at equal iterations, B = 1 / 2 / 4 (quickstart)
    tools/bench/search.py reuse     # search.reuse_tree off against on (quickstart)

Each variant is one `vlaps-host` run (release build) into target/bench/<name>/,
with one worker so that runs do not share cores; `--set KEY=VALUE` adds
settings to every variant. Times are wall-clock on this machine, one run each:
compare ratios within a table, not across machines. Success rates come with N.
"""

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HOST = REPO / "target" / "release" / "vlaps-host"
QUICKSTART = REPO / "configs" / "quickstart.toml"
TOY = REPO / "configs" / "toy.toml"

# Fixed work per decision (no early stop at a solution, 4 decisions of 4
# steps), so that wall time per decision compares equal work.
FIXED_WORK = ["search.stop_on_success=false", "episode.max_steps=16", "episode.time_limit_s=inf"]

BENCHES = {
    "threads": (QUICKSTART, ['experiment.modes=["vlaps"]', 'experiment.init_states=[0, 2]', "episode.time_limit_s=inf", "search.parallel_leaves=2"],
                [("threads=1", ["search.threads=1"]), ("threads=2", ["search.threads=2"])]),
    "latency": (TOY, ['experiment.modes=["vlaps"]', 'experiment.init_states="0..3"', *FIXED_WORK,
                      "vla.config.latency={ per_call_ms = 30, per_item_ms = 1 }"],
                [(f"B={b}", [f"search.parallel_leaves={b}"]) for b in (1, 4, 16)]),
    # The quickstart's own budgets, its 300 s per episode included: without it a
    # miss runs to the step limit, an hour on this machine.
    "success": (QUICKSTART, ['experiment.modes=["vlaps"]'],
                [(f"B={b}", [f"search.parallel_leaves={b}"]) for b in (1, 2, 4)]),
    "reuse": (QUICKSTART, ['experiment.modes=["vlaps"]'],
              [("reuse_tree=false", ["search.reuse_tree=false"]), ("reuse_tree=true", ["search.reuse_tree=true"])]),
}


def run(name, config, sets, workers, tabulate_only=False):
    out = REPO / "target" / "bench" / name
    if tabulate_only:
        return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    shutil.rmtree(out, ignore_errors=True)  # a fresh run, never a resume
    args = [str(HOST), "--config", str(config), "--out", str(out), "--quiet", "--set", f"experiment.workers={workers}"]
    for s in sets:
        args += ["--set", s]
    print("$", " ".join(a if " " not in a else repr(a) for a in args), flush=True)
    subprocess.run(args, check=True, stdout=subprocess.DEVNULL)
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def row(label, records):
    n = len(records)
    wins = sum(r["success"] for r in records)
    decisions = sum(r["decisions"] for r in records)
    wall = sum(r["wall_time_s"] for r in records)
    search = sum(r["search_time_s"] for r in records)
    calls = sum(r["vla_calls"] for r in records)
    items = sum(size * count for r in records for size, count in r["profile"]["vla_batch_sizes"])
    iterations = sum(r.get("iterations", 0) for r in records)
    return {
        "variant": label,
        "success": f"{100 * wins / n:.0f}% ({wins}/{n})",
        "wall s / episode": f"{wall / n:.2f}",
        "search s / decision": f"{search / max(decisions, 1):.3f}",
        "VLA calls / episode": f"{calls / n:.0f}",
        "items / VLA call": f"{items / max(calls, 1):.1f}",
        "sim steps / episode": f"{sum(r['sim_steps'] for r in records) / n:.0f}",
        "reused visits / episode": f"{sum(r.get('reused_visits', 0) for r in records) / n:.0f}",
        "time-limit misses": str(sum(r.get("failure") == "episode time limit reached" for r in records)),
        "iterations / episode": f"{iterations / n:.0f}",
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bench", choices=sorted(BENCHES))
    parser.add_argument("--set", action="append", default=[], help="KEY=VALUE for every variant")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--tabulate", action="store_true", help="print the table of the last run without running")
    args = parser.parse_args()
    if not HOST.exists():
        sys.exit(f"{HOST} is missing: cargo build --release --workspace")
    config, common, variants = BENCHES[args.bench]
    rows = [row(label, run(f"{args.bench}-{label}", config, common + sets + args.set, args.workers, args.tabulate)) for label, sets in variants]
    columns = list(rows[0])
    widths = [max(len(c), *(len(r[c]) for r in rows)) for c in columns]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)).rstrip())
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(r[c].ljust(w) for c, w in zip(columns, widths)).rstrip())
    base = float(rows[0]["wall s / episode"])
    for r in rows[1:]:
        print(f"{r['variant']}: {base / float(r['wall s / episode']):.2f}x faster per episode than {rows[0]['variant']}, "
              f"{float(rows[0]['search s / decision']) / float(r['search s / decision']):.2f}x per decision")


if __name__ == "__main__":
    main()
