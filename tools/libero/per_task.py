"""Per-task success of a run as a Markdown table, from its episodes.jsonl:

    python3 tools/libero/per_task.py RUN_DIR

One row per (mode, task) in suite order: N initial states, successes, the
initial states that failed, mean steps. The instruction comes from the task's
bundle in .deps/libero when it is there."""

import json
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def instruction(task):
    bundle = ROOT / ".deps/libero" / task / "task.toml"
    if not bundle.exists():
        return ""
    for line in bundle.read_text().splitlines():
        if line.startswith("instruction = "):
            return json.loads(line.split("=", 1)[1])
    return ""


def main(run):
    episodes = [json.loads(line) for line in (Path(run) / "episodes.jsonl").read_text().splitlines()]
    groups = defaultdict(list)
    for e in episodes:
        groups[(e["mode"], e["task"])].append(e)
    order = lambda key: (key[0], key[1].split("/")[0], int(key[1].split("/")[-1]) if key[1].split("/")[-1].isdigit() else key[1])
    print("| mode | task | instruction | N | success | failed initial states | mean steps |")
    print("|---|---|---|---|---|---|---|")
    for mode, task in sorted(groups, key=order):
        es = groups[(mode, task)]
        wins = sum(bool(e["success"]) for e in es)
        failed = sorted(e["init_state"] for e in es if not e["success"])
        shown = ", ".join(map(str, failed)) if len(failed) < len(es) else "all"
        steps = sum(e["steps"] for e in es) / len(es)
        print(f"| {mode} | {task} | {instruction(task)} | {len(es)} | {100 * wins / len(es):.0f}% ({wins}/{len(es)}) | {shown or '-'} | {steps:.0f} |")
    wins = sum(bool(e["success"]) for e in episodes)
    print(f"\nAll: {100 * wins / len(episodes):.1f}% ({wins}/{len(episodes)}), N = {len(groups)} tasks x {len(episodes) // max(len(groups), 1)} initial states.")


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] in ("-h", "--help"):
        sys.exit(__doc__)
    if not (Path(sys.argv[1]) / "episodes.jsonl").is_file():
        sys.exit(f"{sys.argv[1]}: no episodes.jsonl there (expected a vlaps-host --out directory)")
    main(sys.argv[1])
