#!/usr/bin/env python3
"""Learns V(s), the chance of success from a state, from the returns VLAPS's
searches already computed, and exports it with a policy as one TorchScript
model whose contract says `"value": true` (`search.leaf_value = "model"` or
`"mixed"` read it).

    .deps/torch-venv/bin/python tools/train/train_value.py \
        --trees runs/searched --policy runs/policy/step_250 --out runs/valued/step_250

Two sources, either or both:
- `--trees` names run directories made with `search.dump_trees = "all"`:
  every node of every dumped tree is one sample, its state vectors (the
  policy's contract names which) and instruction the input, and the mean
  return its visits backed up from its own state the target, with the
  search's discount: `(value_sum / visits - edge_reward) / gamma^edge_steps`,
  clipped to [0, 1] (with the sparse success reward it is in [0, 1] already).
  A node is weighted by its visits.
- `--episodes` names HDF5 files from `vlaps-host record --all` (the policy
  alone, failures kept): every step of every episode is one sample, its
  target the episode's outcome discounted to the end, `success *
  gamma^(steps after it)`: the policy's own rollout from that state.
One tree in ten, or episode in ten (by a hash of its name), is held out, and
the log says how much better than the constant mean the value predicts them.

The value is a separate small network, not a head on the policy: the
policy's weights and chunks stay exactly as they were, so a run with the
value differs from one without only in how leaves are valued, and the value
trains in seconds from search data without touching the policy's training.
"""
import argparse
import glob
import hashlib
import json
import os
import time
from typing import Dict, List

import h5py
import numpy as np
import torch
import torch.nn as nn

from train import bag_of_words, git_revision, hdf5_key, provenance


class Critic(nn.Module):
    """State vectors and the instruction's words -> V in [0, 1]."""
    vocab: Dict[str, int]

    def __init__(self, state_dim: int, vocab: Dict[str, int], state_mean: np.ndarray, state_std: np.ndarray):
        super().__init__()
        self.vocab = vocab
        self.words = nn.EmbeddingBag(len(vocab) + 1, 16, mode="mean")
        self.register_buffer("state_mean", torch.tensor(state_mean, dtype=torch.float32))
        self.register_buffer("state_std", torch.tensor(state_std, dtype=torch.float32))
        self.net = nn.Sequential(nn.Linear(state_dim + 16, 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(),
                                 nn.Linear(128, 1))

    def logits(self, state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        ids, offsets = bag_of_words(self.vocab, instruction)
        x = torch.cat([(state - self.state_mean) / self.state_std, self.words(ids, offsets)], dim=1)
        return self.net(x).squeeze(1)

    def forward(self, state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        return torch.sigmoid(self.logits(state, instruction))


class WithValue(nn.Module):
    """The policy's chunks, unchanged, and the critic's value on the same inputs."""

    def __init__(self, policy: torch.jit.ScriptModule, critic: Critic):
        super().__init__()
        self.policy = policy
        self.critic = critic

    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]):
        return self.policy(images, state, instruction)

    @torch.jit.export
    def value(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        return self.critic(state, instruction)


def held_out(name: str) -> bool:
    return int(hashlib.sha256(name.encode()).hexdigest(), 16) % 10 == 0


class Samples:
    def __init__(self):
        self.rows, self.instructions, self.targets, self.weights, self.held_out, self.files = [], [], [], [], [], []

    def add(self, row: np.ndarray, instruction: str, target: float, weight: float, test: bool):
        self.rows.append(row)
        self.instructions.append(instruction)
        self.targets.append(min(max(target, 0.0), 1.0))
        self.weights.append(weight)
        self.held_out.append(test)


def episode_samples(paths: List[str], state: List[dict], gamma: float, out: Samples):
    """Every step of every recorded episode, valued by the episode's discounted outcome."""
    for path in paths:
        out.files.append(path)
        with h5py.File(path, "r") as f:
            for name, demo in f["data"].items():
                obs = demo["obs"]
                missing = [s["name"] for s in state if hdf5_key(s["name"]) not in obs]
                if missing:
                    raise SystemExit(f"{path}: {name} has no {missing} (it has {sorted(obs)})")
                rows = np.concatenate([obs[hdf5_key(s["name"])][()] for s in state], axis=1)
                steps, success = rows.shape[0], bool(demo.attrs["success"])
                test = held_out(f"{os.path.basename(path)}/{demo.attrs['episode']}")
                for t in range(steps):
                    target = gamma ** (steps - 1 - t) if success else 0.0
                    out.add(rows[t], demo.attrs["instruction"], target, 1.0, test)


def tree_samples(run_dirs: List[str], state: List[dict], out: Samples):
    """Every visited node of every dumped tree, valued by its mean backed-up return."""
    for run in run_dirs:
        found = sorted(glob.glob(os.path.join(run, "trees", "*", "decision-*.json")))
        if not found:
            raise SystemExit(f"--trees {run}: no trees/*/decision-*.json (run it with search.dump_trees = \"all\")")
        for path in found:
            out.files.append(path)
            with open(path) as f:
                tree = json.load(f)["tree"]
            gamma, a = tree["gamma"], tree["action_dim"]
            test = held_out(os.path.relpath(path, run))
            for node in tree["nodes"]:
                observed = node.get("observation", {})
                if node["visits"] == 0 or not observed:
                    continue
                missing = [s["name"] for s in state if s["name"] not in observed]
                if missing:
                    raise SystemExit(f"{path}: node {node['id']} has no {missing} (it has {sorted(observed)})")
                steps = len(node["edge_actions"]) // a
                mean = (node["value_sum"] / node["visits"] - node["edge_reward"]) / gamma ** steps
                out.add(np.concatenate([observed[s["name"]] for s in state]), tree["instruction"], mean,
                        node["visits"], test)


def files_digest(files: List[str]) -> str:
    """SHA-256 over every sample file's name and contents, in order."""
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.encode())
        with open(path, "rb") as f:
            digest.update(hashlib.sha256(f.read()).digest())
    return digest.hexdigest()


def weighted_bce(p: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> float:
    p = p.clamp(1e-6, 1 - 1e-6)
    return float((-(y * p.log() + (1 - y) * (1 - p).log()) * w).sum() / w.sum())


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trees", nargs="*", default=[], help="run directories with dumped trees")
    p.add_argument("--episodes", nargs="*", default=[], help="HDF5 from `vlaps-host record --all`")
    p.add_argument("--gamma", type=float, default=1.0, help="the discount per step for --episodes (the search's)")
    p.add_argument("--policy", required=True, help="the checkpoint directory (policy.pt, policy.json) to add it to")
    p.add_argument("--out", required=True, help="directory for policy.pt and policy.json with the value")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)

    with open(os.path.join(args.policy, "policy.json")) as f:
        contract = json.load(f)
    if contract.get("value"):
        raise SystemExit(f"--policy {args.policy}: it has a value already; give the policy without one")
    found = Samples()
    tree_samples(args.trees, contract["state"], found)
    episode_samples(args.episodes, contract["state"], args.gamma, found)
    if not found.rows:
        raise SystemExit("no samples: give --trees (dumped with observations) or --episodes")
    rows, instructions, files = np.array(found.rows, dtype=np.float32), found.instructions, found.files
    targets, weights = np.array(found.targets, dtype=np.float32), np.array(found.weights, dtype=np.float32)
    held = np.array(found.held_out)
    train, test = np.flatnonzero(~held), np.flatnonzero(held)
    if len(train) == 0:
        raise SystemExit("every sample is held out: dump more decisions")
    vocab = {w: i + 1 for i, w in enumerate(sorted({w for s in instructions for w in s.lower().split()}))}
    critic = Critic(rows.shape[1], vocab, rows[train].mean(0), np.maximum(rows[train].std(0), 1e-3))
    x, y, w = torch.from_numpy(rows), torch.from_numpy(targets), torch.from_numpy(weights)
    print(f"{len(files)} files, {len(train)} training and {len(test)} held-out samples, "
          f"mean target {float((y[train] * w[train]).sum() / w[train].sum()):.3f}", flush=True)

    optimizer = torch.optim.Adam(critic.parameters(), lr=args.lr)
    # Sampled by visits: a node backed up often has the better estimate.
    draw = torch.distributions.Categorical(probs=w[train] / w[train].sum())
    began = time.time()
    for step in range(1, args.steps + 1):
        idx = torch.from_numpy(train)[draw.sample((args.batch,))]
        logits = critic.logits(x[idx], [instructions[i] for i in idx.tolist()])
        loss = nn.functional.binary_cross_entropy_with_logits(logits, y[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 500 == 0 or step == 1:
            print(f"step {step}: loss {loss.item():.4f} ({time.time() - began:.0f} s)", flush=True)

    critic.eval()
    report = {}
    with torch.no_grad():
        for name, idx in [("train", train), ("held_out", test)]:
            if len(idx) == 0:
                continue
            t = torch.from_numpy(idx)
            mean = float((y[t] * w[t]).sum() / w[t].sum())
            predicted = critic(x[t], [instructions[i] for i in idx.tolist()])
            report[name] = {"samples": len(idx), "bce": weighted_bce(predicted, y[t], w[t]),
                            "bce_of_the_mean": weighted_bce(torch.full_like(y[t], mean), y[t], w[t])}
    print(json.dumps(report), flush=True)

    os.makedirs(args.out, exist_ok=True)
    policy = torch.jit.load(os.path.join(args.policy, "policy.pt"))
    torch.jit.script(WithValue(policy, critic)).save(os.path.join(args.out, "policy.pt"))
    value = {"trees": [os.path.abspath(t) for t in args.trees], "episodes": [provenance(e) for e in args.episodes],
             "files": len(files), "files_sha256": files_digest(files), "fit": report, "args": vars(args),
             "git_revision": git_revision()}
    training = {"policy": dict(provenance(os.path.join(args.policy, "policy.pt")), training=contract.get("training")),
                "value": value}
    with open(os.path.join(args.out, "policy.json"), "w") as f:
        json.dump(dict(contract, value=True, training=training), f, indent=2)
    print(f"exported {os.path.join(args.out, 'policy.pt')}", flush=True)


if __name__ == "__main__":
    main()
