"""The paper's Table I from one or more runs of configs/table1-<suite>.toml:

    python3 tools/libero/table1.py results/table1-object [results/table1-spatial ...]

Per run (suite) and checkpoint: the policy alone against VLAPS, as success
rate with N, the gain, the episodes VLAPS solved that the policy alone did
not and the reverse (with the exact sign test's p: how often a split at
least this uneven comes by chance if neither is better), and VLAPS's cost
per success (wall time, and the machine-independent work: simulated steps
and VLA chunks), and the successes per task of each checkpoint and mode.
Then the paper's three findings, each stated as held or not on these
numbers. A run of configs/table1-object-ablations.toml (variants
named `ablation=...`) gives the ablation table instead: VLAPS per ablation
against the base config, with the episodes each ablation solved that base
did not and the reverse (every variant runs the same episodes) and its
simulated steps on the episodes both solved, then the episodes the
ablations disagree on, solved or not per ablation. A run with several seeds
also lists, per episode, the seeds that solved it. A run
with a [real_world] (configs/table1-object-libero.toml) adds the transfer: of
the VLAPS episodes the search world judged successful, how many were in the
real world. Below the table, VLAPS's success under per-episode budgets of
simulated actions (`episode.max_sim_steps`), read off the same episodes:
under a budget B an episode whose search simulated at most B actions is
unchanged, and any other fails (tests/parallel.rs checks this against runs
made with the budget), so one run without a budget gives the curve of
success against search effort that the paper's 600 s per task samples at
one machine-dependent point (below the run's own budget if it has one; for
a run whose spent budget hands the episode to the policy,
configs/table1-object-budget.toml, its success with the policy finishing
and, read off the same episodes, with the budget ending them). With `--compare RUN`, every cell is paired with the same checkpoint and
mode of RUN on the episodes both finished (the LIBERO-executed Object table
against the model-only one: which successes held when executed there). With `--against ABLATIONS_RUN`, every run's VLAPS episodes are
also paired with that ablation run's base (configs/table1-object-seeds.toml,
base's other seeds, against configs/table1-object-ablations.toml).
Read from episodes.jsonl, so a run still going shows its finished episodes:
a checkpoint whose two cells have not finished the same episodes is read on
those both have (the same tasks, initial states and seeds on each side), and
the table says so."""

import argparse
import json
import math
import re
import sys
from collections import defaultdict
from pathlib import Path


def step_of(variant):
    found = re.search(r"step_(\d+)", variant)
    return int(found.group(1)) if found else -1


def checkpoint_name(variant):
    """"step 250" for a checkpoint sweep's variant, else the variant's own name."""
    return f"step {step_of(variant)}" if step_of(variant) >= 0 else (variant or "-")


def mode_name(mode):
    return "alone" if mode == "vla_only" else "VLAPS"


def rate(wins, n):
    return f"{100 * wins / n:.0f}% ({wins}/{n})" if n else "-"


def mean(values):
    return sum(values) / len(values) if values else float("nan")


def number(x, digits):
    return "-" if x != x else f"{x:.{digits}f}"  # NaN: no episodes yet


def vlaps_cost(vlaps):
    """Mean wall time per success, simulated steps and VLA chunks per episode."""
    return (mean([e["wall_time_s"] for e in vlaps if e["success"]]),
            mean([e["sim_steps"] for e in vlaps]), mean([e["vla_chunks"] for e in vlaps]))


def cost_cells(cost):
    runtime, sim, chunks = cost
    return f"| {number(runtime, 1)} | {number(sim, 0)} | {number(chunks, 0)} |"


def variant_order(run):
    """The variants in the config's order, as run.json records them."""
    return [v["name"] for v in json.loads((Path(run) / "run.json").read_text())["variants"]]


def episode_id(episode):
    return episode["task"], episode["init_state"], episode["seed"]


def in_task_order(episode):
    """Sorts libero_object/10 after libero_object/9."""
    suite, _, number = episode[0].rpartition("/")
    return (suite, int(number) if number.isdigit() else -1, number, *episode[1:])


def read_cells(run):
    """Finished episodes per (variant, mode), and all of them."""
    episodes = [json.loads(line) for line in (Path(run) / "episodes.jsonl").read_text().splitlines()]
    cells = defaultdict(list)
    for e in episodes:
        if e.get("error") is None:
            cells[(e["variant"], e["mode"])].append(e)
    return cells, episodes


def base_of(run, cells):
    """An ablation run's base VLAPS episodes (its first variant)."""
    return cells.get((variant_order(run)[0], "vlaps"), [])


def success_pairs(episodes, others):
    """(success here, success there) for every episode of `episodes` that
    `others` also finished (the same task, initial state and seed)."""
    there = {episode_id(e): e["success"] for e in others}
    return [(e["success"], there[episode_id(e)]) for e in episodes if episode_id(e) in there]


def paired(vlaps, base):
    """Episodes solved here and not in `base`, the reverse, and how many pair up."""
    pairs = success_pairs(vlaps, base)
    return sum(v and not b for v, b in pairs), sum(b and not v for v, b in pairs), len(pairs)


def on_common_episodes(alone, vlaps):
    """Both cells cut to the episodes both finished, when both have some."""
    if not alone or not vlaps:
        return alone, vlaps
    both = {episode_id(e) for e in alone} & {episode_id(e) for e in vlaps}
    return [e for e in alone if episode_id(e) in both], [e for e in vlaps if episode_id(e) in both]


BUDGETS = (10_000, 30_000, 100_000, 300_000)


def own_budget(run):
    """The run's `episode.max_sim_steps` and `on_budget_spent`, as run.json
    records each variant's config: (None, "fail") without a budget."""
    budgets = {(e.get("max_sim_steps"), e.get("on_budget_spent", "fail"))
               for e in (v.get("config", {}).get("episode", {})
                         for v in json.loads((Path(run) / "run.json").read_text())["variants"])}
    if len(budgets) > 1:
        sys.exit(f"{run}: its variants run under different budgets {sorted(budgets, key=str)}; read them one by one")
    return budgets.pop() if budgets else (None, "fail")


def under_budgets(rows, budget):
    """VLAPS success per checkpoint under each of BUDGETS below the run's own
    `budget`, and under that."""
    rows = [(name, vlaps) for name, vlaps in rows if vlaps]
    if not rows:
        return
    budgets = [b for b in BUDGETS if budget is None or b < budget]
    print("VLAPS under a budget of simulated actions per episode (`episode.max_sim_steps`):\n")
    print("| checkpoint | " + " | ".join(f"{b:,}" for b in budgets)
          + (" | no budget |" if budget is None else f" | {budget:,} (the run's) |"))
    print("|---|" + "---|" * (len(budgets) + 1))
    for name, vlaps in rows:
        within = [sum(e["success"] and e["sim_steps"] <= b for e in vlaps) for b in budgets]
        cells = [rate(w, len(vlaps)) for w in within] + [rate(sum(e["success"] for e in vlaps), len(vlaps))]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print()


def handovers(rows, budget):
    """With `on_budget_spent = "follow_policy"`: per checkpoint, VLAPS's
    success with the policy finishing and, from the same episodes, with the
    budget ending them (tests/parallel.rs: the two run the same search up to
    the handover, and "fail" refuses a success that overran the budget)."""
    rows = [(name, vlaps) for name, vlaps in rows if vlaps]
    if not rows:
        return
    # A time limit alone: a success past it cannot be told from the records.
    spent = (f"a budget of {budget:,} simulated actions per episode (`episode.max_sim_steps`)" if budget
             else "its time limit alone (`episode.time_limit_s`; \"fail\" read as if every success came within it)")
    print(f"VLAPS under {spent}, when it is spent (`episode.on_budget_spent`):\n")
    print("| checkpoint | the episode fails (\"fail\") | the policy finishes it (\"follow_policy\") "
          "| handed to the policy | at control step (mean) | of those, successes |")
    print("|---|---|---|---|---|---|")
    for name, vlaps in rows:
        handed = [e for e in vlaps if e.get("policy_from_step") is not None]
        failing = sum(e["success"] and e.get("policy_from_step") is None and e["sim_steps"] <= (budget or math.inf)
                      for e in vlaps)
        at = number(mean([e["policy_from_step"] for e in handed]), 1)
        print(f"| {name} | {rate(failing, len(vlaps))} | {rate(sum(e['success'] for e in vlaps), len(vlaps))} "
              f"| {rate(len(handed), len(vlaps))} | {at} | {rate(sum(e['success'] for e in handed), len(handed))} |")
    print()


def sign_test(gained, lost):
    """Two-sided exact sign test (McNemar's) on the pairs that differ."""
    n = gained + lost
    tail = sum(math.comb(n, i) for i in range(min(gained, lost) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def p_value(gained, lost):
    p = sign_test(gained, lost)
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def changes(gained, lost, pairs):
    return f"{gained} / {lost} of {pairs} ({p_value(gained, lost)})"


def both_solved_cost(vlaps, base):
    """Simulated steps on the episodes both solved: the search's cost apart from
    its failures, which run to the step limit and dominate the means."""
    base_steps = {episode_id(e): e["sim_steps"] for e in base if e["success"]}
    both = [(e["sim_steps"], base_steps[episode_id(e)]) for e in vlaps if e["success"] and episode_id(e) in base_steps]
    if not both:
        return "-"
    cheaper = sum(here < there for here, there in both)
    return (f"{mean([h for h, _ in both]):.0f} / {mean([t for _, t in both]):.0f} "
            f"({cheaper} of {len(both)})")


def ablation_table(run, cells):
    """One row per ablation, in the config's order, against `base`."""
    order = variant_order(run)
    ablation = lambda variant: variant.split(",")[0].removeprefix("ablation=")
    base = base_of(run, cells)
    print(f"### {run} (ablations)\n")
    print("| ablation | VLAPS | against base (points) | episodes gained / lost against base "
          "| s per success | sim steps per episode | VLA chunks per episode "
          "| sim steps where both solved, here / base (cheaper here) |")
    print("|---|---|---|---|---|---|---|---|")
    for variant in order:
        vlaps = cells.get((variant, "vlaps"), [])
        wins = sum(e["success"] for e in vlaps)
        # Every variant runs the same episodes, so each one pairs with base's;
        # a variant still running is compared on those it finished.
        gained, lost, pairs = paired(vlaps, base)
        versus = variant != order[0] and pairs
        points = f"{100 * (gained - lost) / pairs:+.0f}" if versus else "-"
        print(f"| {ablation(variant)} | {rate(wins, len(vlaps))} | {points} "
              f"| {changes(gained, lost, pairs) if versus else '-'} {cost_cells(vlaps_cost(vlaps))} "
              f"{both_solved_cost(vlaps, base) if versus else '-'} |")
    print()
    disputed_episodes(order, cells, ablation)


def disputed_episodes(order, cells, name):
    """Which episodes the ablations disagree on, solved (S) or not (.) per ablation:
    a gain that several ablations share shows up as the same columns."""
    solved = {v: {episode_id(e): e["success"] for e in cells.get((v, "vlaps"), [])} for v in order}
    ids = sorted({i for outcomes in solved.values() for i in outcomes}, key=in_task_order)
    verdicts = {i: {outcomes[i] for outcomes in solved.values() if i in outcomes} for i in ids}
    disputed = [i for i in ids if len(verdicts[i]) > 1]
    always, never = sum(verdicts[i] == {True} for i in ids), sum(verdicts[i] == {False} for i in ids)
    print(f"Episodes (task/initial state/seed) the ablations disagree on; of the other {len(ids) - len(disputed)}, "
          f"{always} solved and {never} failed by every ablation that ran them:\n")
    if not disputed:
        return
    label = lambda i: f"{i[0].split('/')[-1]}/{i[1]}/{i[2]}"
    print("| ablation | " + " | ".join(label(i) for i in disputed) + " |")
    print("|---|" + "---|" * len(disputed))
    for v in order:
        marks = [{True: "S", False: "."}.get(solved[v].get(i), " ") for i in disputed]
        print(f"| {name(v)} | " + " | ".join(marks) + " |")
    print()


def against_base(cells, ablations, base):
    """The run's VLAPS episodes paired with `base`, the ablation run's."""
    vlaps = [e for (_, mode), group in cells.items() if mode == "vlaps" for e in group]
    gained, lost, pairs = paired(vlaps, base)
    both = {episode_id(e) for e in vlaps} & {episode_id(b) for b in base}
    if not both:
        print(f"No episode (task, initial state, seed) in common with the base of {ablations}.\n")
        return
    mine = [e for e in vlaps if episode_id(e) in both]
    theirs = [b for b in base if episode_id(b) in both]
    print(f"Against the base of {ablations}, on the {pairs} episodes both ran: "
          f"{rate(sum(e['success'] for e in mine), len(mine))} here, {rate(sum(e['success'] for e in theirs), len(theirs))} there; "
          f"{gained} gained, {lost} lost ({p_value(gained, lost)}); sim steps per episode {number(mean([e['sim_steps'] for e in mine]), 0)} here, "
          f"{number(mean([e['sim_steps'] for e in theirs]), 0)} there.\n")


def compared(cells, other):
    """Each cell paired with the same variant and mode of the run `other`, on
    the episodes both finished: a run executed in LIBERO's env against the
    model-only run it extends, say."""
    theirs = read_cells(other)[0]
    rows = []
    for (variant, mode), mine in sorted(cells.items(), key=lambda c: (step_of(c[0][0]), c[0][1])):
        pairs = success_pairs(mine, theirs.get((variant, mode), []))
        if pairs:
            rows.append((variant, mode, pairs))
    if not rows:
        print(f"No cell shares an episode (checkpoint, mode, task, initial state, seed) with {other}.\n")
        return
    print(f"Against {other}, per cell on the episodes both finished:\n")
    print("| checkpoint | mode | episodes | here | there | solved in both | here only | there only |")
    print("|---|---|---|---|---|---|---|---|")
    for variant, mode, pairs in rows:
        name = checkpoint_name(variant)
        here, there = sum(h for h, _ in pairs), sum(t for _, t in pairs)
        print(f"| {name} | {mode_name(mode)} | {len(pairs)} | {rate(here, len(pairs))} "
              f"| {rate(there, len(pairs))} | {sum(h and t for h, t in pairs)} | {sum(h and not t for h, t in pairs)} "
              f"| {sum(t and not h for h, t in pairs)} |")
    print()


def over_seeds(cells, base=None, ablations=None):
    """With several seeds: per cell and episode, the seeds that solved it, so
    that the search's own spread on one task and initial state shows. With
    `base` (the VLAPS episodes of `ablations`' base), its seeds of the same
    episodes are listed too."""
    for (variant, mode), group in sorted(cells.items(), key=lambda c: (step_of(c[0][0]), c[0][1])):
        by_episode = defaultdict(dict)
        for e in group:
            by_episode[(e["task"], e["init_state"])][e["seed"]] = e["success"]
        borrowed = set()
        for b in (base or []) if mode == "vlaps" else []:
            seeds = by_episode.get((b["task"], b["init_state"]))
            if seeds is not None and b["seed"] not in seeds:
                seeds[b["seed"]] = b["success"]
                borrowed.add(b["seed"])
        if all(len(seeds) < 2 for seeds in by_episode.values()):
            continue
        source = f"; seed {', '.join(map(str, sorted(borrowed)))} from the base of {ablations}" if borrowed else ""
        print(f"Over seeds, {variant or '-'} {mode} (task/initial state: solved of seeds run, S/. per seed in order{source}):\n")
        for (task, init), seeds in sorted(by_episode.items(), key=lambda item: in_task_order(item[0])):
            marks = "".join("S" if seeds[s] else "." for s in sorted(seeds))
            listed = f"seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, sorted(seeds)))}"
            print(f"- {task.split('/')[-1]}/{init}: {sum(seeds.values())} of {len(seeds)} ({listed}: {marks})")
        print()


def per_task(named_cells):
    """Successes per task and (checkpoint, mode), of the initial states each finished."""
    tasks = sorted({e["task"] for _, _, es in named_cells for e in es}, key=lambda t: in_task_order((t,)))
    counts = [(name, mode, [[e["success"] for e in es if e["task"] == t] for t in tasks]) for name, mode, es in named_cells]
    sizes = {len(c) for _, _, row in counts for c in row}
    of = f" of {sizes.pop()}" if len(sizes) == 1 else ""
    print(f"Successes per task{of} (tasks by number):\n")
    print("| checkpoint | mode | " + " | ".join(t.rpartition("/")[2] for t in tasks) + " |")
    print("|---|---|" + "---|" * len(tasks))
    for name, mode, row in counts:
        cells = [f"{sum(c)}" if of else f"{sum(c)}/{len(c)}" for c in row]
        print(f"| {name} | {mode_name(mode)} | " + " | ".join(cells) + " |")
    print()


def main(runs, ablations=None, other=None):
    base = base_of(ablations, read_cells(ablations)[0]) if ablations else None
    for run in runs:
        cells, episodes = read_cells(run)
        if ablations:
            against_base(cells, ablations, base)
        if any(variant.startswith("ablation=") for variant, _ in cells):
            ablation_table(run, cells)
            continue
        # Checkpoints in training order; other variants in the config's.
        seen = {v for v, _ in cells}
        variants = sorted((v for v in variant_order(run) if v in seen), key=step_of)
        tasks = len({e["task"] for e in episodes})
        # A run with a [real_world]: success is that world's, the model's verdict is beside it.
        real = any("model_success" in e for e in episodes)
        print(f"### {run} ({tasks} task{'s' if tasks != 1 else ''}{', executed in the real world' if real else ''})\n")
        print("| checkpoint | policy alone | VLAPS | gain (points) | episodes gained / lost | VLAPS s per success | sim steps per VLAPS episode | VLA chunks per VLAPS episode |"
              + (" VLAPS transfer (model successes that held) |" if real else ""))
        print("|---|---|---|---|---|---|---|---|" + ("---|" if real else ""))
        rows = []
        cut = []
        budgeted = []
        by_task = []
        for v in variants:
            name = checkpoint_name(v)
            finished = cells.get((v, "vla_only"), []), cells.get((v, "vlaps"), [])
            alone, vlaps = on_common_episodes(*finished)
            if (len(alone), len(vlaps)) != tuple(map(len, finished)):
                cut.append(name)
            a, s = sum(e["success"] for e in alone), sum(e["success"] for e in vlaps)
            ra = a / len(alone) if alone else None
            rs = s / len(vlaps) if vlaps else None
            gain = 100 * (rs - ra) if alone and vlaps else None
            gained, lost, pairs = paired(vlaps, alone)
            cost = vlaps_cost(vlaps)
            rows.append((v, ra, rs, gain, *cost[:2], sign_test(gained, lost)))
            budgeted.append((name, vlaps))
            by_task += [(name, "vla_only", alone), (name, "vlaps", vlaps)]
            believed = [e for e in vlaps if e.get("model_success")]
            transfer = f" {rate(sum(e['success'] for e in believed), len(believed))} |" if real else ""
            print(f"| {name} | {rate(a, len(alone))} | {rate(s, len(vlaps))} | {'-' if gain is None else f'{gain:+.0f}'} "
                  f"| {changes(gained, lost, pairs) if pairs else '-'} {cost_cells(cost)}{transfer}")
        done = [r for r in rows if r[3] is not None]
        print()
        if cut:
            print(f"Still running: {', '.join(cut)} read on the episodes both modes have finished.\n")
        budget, when_spent = own_budget(run)
        if when_spent == "follow_policy":
            # Under a budget the VLA finishes, no smaller one can be read off.
            handovers(budgeted, budget)
        else:
            under_budgets(budgeted, budget)
        per_task(by_task)
        if other:
            compared(cells, other)
        over_seeds(cells, base, ablations)
        if len(done) < 2:
            print("Findings: fewer than two checkpoints with both modes so far.\n")
            continue
        improves = all(r[3] > 0 for r in done)
        print(f"- Search improves every checkpoint: {'held' if improves else 'did not hold'} "
              f"(gains {', '.join(f'{r[3]:+.0f}' for r in done)} points; "
              f"{sum(r[6] < 0.05 for r in done)} of {len(done)} at p < 0.05 by the sign test).")
        by_strength = sorted(done, key=lambda r: r[1])
        weakest_largest = by_strength[0][3] == max(r[3] for r in done)
        print(f"- The gain is largest for the weakest policy: {'held' if weakest_largest else 'did not hold'} "
              f"(weakest alone {100 * by_strength[0][1]:.0f}%: {by_strength[0][3]:+.0f}; largest gain {max(r[3] for r in done):+.0f}).")
        falls = by_strength[-1][5] < by_strength[0][5]
        print(f"- Search work falls as the policy improves: {'held' if falls else 'did not hold'} "
              f"(simulated steps per VLAPS episode {by_strength[0][5]:.0f} for the weakest, {by_strength[-1][5]:.0f} for the strongest; "
              f"wall time per success {by_strength[0][4]:.1f} s and {by_strength[-1][4]:.1f} s).\n")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="a vlaps-host output directory")
    parser.add_argument("--against", metavar="ABLATIONS_RUN", help="pair every run's VLAPS episodes with this run's base")
    parser.add_argument("--compare", metavar="RUN",
                        help="pair every cell with the same checkpoint and mode of RUN (a LIBERO-executed run against its model-only one)")
    args = parser.parse_args()
    for run in args.runs + [r for r in (args.against, args.compare) if r]:
        if not (Path(run) / "episodes.jsonl").is_file():
            parser.error(f"{run}: no episodes.jsonl there (expected a vlaps-host --out directory)")
    main(args.runs, args.against, args.compare)
