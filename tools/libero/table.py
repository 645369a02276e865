"""The exported tasks' sizes, and a check that the Rust world model loads each.

    python tools/libero/table.py --bundles .deps/libero [--load] [--markdown]

With --load every task is loaded by `vlaps-host replay` (one wait step from
initial state 0); the row says how long that took and whether the world's qpos
has the exported nq values.
"""

import argparse
import collections
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

import rust_world

ROOT = Path(__file__).resolve().parents[2]


def load(task, host, bundles, tmp):
    work = Path(tmp) / task.replace("/", "_")
    work.mkdir()
    np.save(work / "a.npy", np.array([[0, 0, 0, 0, 0, 0, -1.0]]))
    start = time.time()
    result = rust_world.replay(
        host, task, work / "a.npy", work / "t.jsonl", "--set", f'world.config.libero_dir="{bundles.resolve()}"', check=False
    )
    if result.returncode != 0:
        return None, time.time() - start, result.stderr.strip()
    first = json.loads((work / "t.jsonl").read_text().splitlines()[0])
    return len(first["vectors"]["qpos"]), time.time() - start, ""


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundles", type=Path, default=ROOT / ".deps/libero")
    parser.add_argument("--load", action="store_true")
    parser.add_argument("--host", type=Path, default=rust_world.HOST)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    manifest = json.loads((args.bundles / "manifest.json").read_text())
    tasks = manifest["tasks"]
    loaded = {}
    if args.load:
        with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(args.workers) as pool:
            futures = {t["task"]: pool.submit(load, t["task"], args.host, args.bundles, tmp) for t in tasks}
            loaded = {name: f.result() for name, f in futures.items()}
    by_suite = collections.defaultdict(list)
    for t in tasks:
        by_suite[t["task"].split("/")[0]].append(t)
    print("| suite | tasks | nq | nv | geoms | meshes | assets per task | task folder (MB) | assets used (MB) |" + (" loads in Rust | load s |" if loaded else ""))
    print("|---|---|---|---|---|---|---|---|---|" + ("---|---|" if loaded else ""))
    failures = []
    for suite, rows in by_suite.items():
        span = lambda key: f"{min(r[key] for r in rows)}-{max(r[key] for r in rows)}"
        line = (
            f"| {suite} | {len(rows)} | {span('nq')} | {span('nv')} | {span('geoms')} | {span('meshes')} | {span('assets')} "
            f"| {np.mean([r['own_bytes'] for r in rows]) / 1e6:.2f} | {np.mean([r['asset_bytes'] for r in rows]) / 1e6:.1f} |"
        )
        if loaded:
            ok = [r for r in rows if loaded[r["task"]][0] == r["nq"]]
            failures += [(r["task"], loaded[r["task"]][2]) for r in rows if r not in ok]
            seconds = [loaded[r["task"]][1] for r in rows]
            line += f" {len(ok)}/{len(rows)} | {np.mean(seconds):.1f} |"
        print(line)
    print(f"\n{len(tasks)} tasks; assets stored once: {manifest['asset_files']} files, {manifest['asset_bytes'] / 1e6:.0f} MB")
    for task, error in failures:
        print(f"FAILED to load {task}: {error}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
