#!/usr/bin/env python3
"""Behaviour cloning for vlaps: trains a small language-conditioned visuomotor
policy on robomimic-style demonstrations (`vlaps-host record`) and exports
TorchScript checkpoints with the contract the `torchscript` plugin reads.

    .deps/torch-venv/bin/python tools/train/train.py --demos runs/panda-demos.hdf5 \
        --out runs/policy --steps 3000 --checkpoints 1000,2000,3000

`--init CHECKPOINT_DIR` continues training from an exported checkpoint (its
weights, vocabulary, state statistics and action bounds) on the given
demonstrations; several `--demos` files are mixed (VLAPS's demonstrations
with the original ones, say), each sample drawn uniformly from all of them.

The policy: one small conv encoder per camera, the state vectors, and a
bag-of-words embedding of the instruction, into an MLP that outputs a chunk of
`chunk_len` actions in [-1, 1] (per-dimension 1st/99th-percentile normalized;
the plugin maps them back). Each checkpoint directory holds `policy.pt`,
`policy.json` (the contract) and the training log.
"""
import argparse
import hashlib
import json
import os
import subprocess
import time
from typing import Dict, List, Tuple

import h5py
import numpy as np
import torch
import torch.nn as nn


class Encoder(nn.Module):
    """uint8 [B, 3, H, W] -> [B, 64]."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten())

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net(image.float() / 255.0)


def bag_of_words(vocab: Dict[str, int], instruction: List[str]) -> Tuple[torch.Tensor, torch.Tensor]:
    """EmbeddingBag's ids and offsets for each instruction's words (0: unknown, or none)."""
    ids: List[int] = []
    offsets: List[int] = []
    for text in instruction:
        offsets.append(len(ids))
        for word in text.lower().split():
            ids.append(vocab.get(word, 0))
        if len(ids) == offsets[-1]:
            ids.append(0)
    return torch.tensor(ids, dtype=torch.long), torch.tensor(offsets, dtype=torch.long)


class Policy(nn.Module):
    vocab: Dict[str, int]
    chunk_len: int
    action_dim: int

    def __init__(self, cameras: int, state_dim: int, vocab: Dict[str, int], chunk_len: int, action_dim: int,
                 state_mean: np.ndarray, state_std: np.ndarray, varying: np.ndarray):
        super().__init__()
        self.encoders = nn.ModuleList([Encoder() for _ in range(cameras)])
        self.words = nn.EmbeddingBag(len(vocab) + 1, 32, mode="mean")
        self.vocab = vocab
        self.chunk_len = chunk_len
        self.action_dim = action_dim
        self.register_buffer("state_mean", torch.tensor(state_mean, dtype=torch.float32))
        self.register_buffer("state_std", torch.tensor(state_std, dtype=torch.float32))
        # Action dimensions the demonstrations never vary (rotation, say) are held at
        # their value exactly: a small learned offset would integrate into drift.
        self.register_buffer("varying", torch.tensor(varying, dtype=torch.float32))
        self.head = nn.Sequential(
            nn.Linear(64 * cameras + state_dim + 32, 256), nn.ReLU(),
            nn.Linear(256, 256), nn.ReLU(),
            nn.Linear(256, chunk_len * action_dim))

    def tokens(self, instruction: List[str]) -> Tuple[torch.Tensor, torch.Tensor]:
        return bag_of_words(self.vocab, instruction)

    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        features: List[torch.Tensor] = []
        for i, encoder in enumerate(self.encoders):
            features.append(encoder(images[i]))
        ids, offsets = self.tokens(instruction)
        features.append((state - self.state_mean) / self.state_std)
        features.append(self.words(ids, offsets))
        actions = torch.tanh(self.head(torch.cat(features, dim=1))).view(-1, self.chunk_len, self.action_dim)
        return actions * self.varying


def load(paths: List[str], cameras: List[str], state_keys: List[str], chunk_len: int):
    """Samples (images per camera, state, instruction, action chunk) from every demo of every file."""
    images = {c: [] for c in cameras}
    states, chunks, instructions = [], [], []
    count = 0
    for path in paths:
        with h5py.File(path, "r") as f:
            demos = sorted(f["data"].keys(), key=lambda k: int(k.split("_")[1]))
            count += len(demos)
            for name in demos:
                add_demo(f["data"][name], cameras, state_keys, chunk_len, images, states, chunks, instructions)
    return ({c: np.concatenate(v) for c, v in images.items()}, np.concatenate(states).astype(np.float32),
            instructions, np.concatenate(chunks).astype(np.float32), count)


def hdf5_key(vector: str) -> str:
    """An observation vector's dataset name in a demonstration ('/' is a group separator in HDF5)."""
    return vector.replace("/", "__")


def add_demo(demo, cameras, state_keys, chunk_len, images, states, chunks, instructions):
    """Appends one demo's samples to the lists."""
    actions = demo["actions"][()]
    steps = actions.shape[0]
    # The chunk starting at t; past the end, the last action repeats.
    padded = np.concatenate([actions, np.repeat(actions[-1:], chunk_len - 1, axis=0)])
    chunks.append(np.stack([padded[t:t + chunk_len] for t in range(steps)]))
    for c in cameras:
        images[c].append(demo["obs"][f"{c}_image"][()])
    states.append(np.concatenate([demo["obs"][hdf5_key(k)][()] for k in state_keys], axis=1))
    instructions += [demo.attrs["instruction"]] * steps


def resume(directory: str, cameras: List[str], state_keys: List[str], chunk_len: int, action_dim: int,
           state_dim: int):
    """The checkpoint in `directory` as a trainable Policy, with its action bounds and provenance."""
    with open(os.path.join(directory, "policy.json")) as f:
        contract = json.load(f)
    theirs = ([c["name"] for c in contract["cameras"]], [s["name"] for s in contract["state"]],
              contract["chunk_len"], contract["action_dim"])
    if theirs != (cameras, state_keys, chunk_len, action_dim):
        raise SystemExit(f"--init {directory}: it reads cameras {theirs[0]}, state {theirs[1]} and gives chunks of "
                         f"{theirs[2]} x {theirs[3]}; these demonstrations and flags give {cameras}, {state_keys}, "
                         f"{chunk_len} x {action_dim}")
    scripted = torch.jit.load(os.path.join(directory, "policy.pt"))
    varying = scripted.state_dict()["varying"].numpy()
    model = Policy(len(cameras), state_dim, dict(scripted.vocab), chunk_len, action_dim,
                   np.zeros(state_dim), np.ones(state_dim), varying)
    model.load_state_dict(scripted.state_dict())
    bounds = contract["action_normalization"]
    parent = dict(provenance(os.path.join(directory, "policy.pt")), training=contract.get("training"))
    return model, np.array(bounds["low"]), np.array(bounds["high"]), parent


def provenance(path: str) -> dict:
    """A file by path and SHA-256."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"path": os.path.abspath(path), "sha256": digest.hexdigest()}


def git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def export(model: Policy, directory: str, contract: dict):
    os.makedirs(directory, exist_ok=True)
    model.eval()
    torch.jit.script(model).save(os.path.join(directory, "policy.pt"))
    with open(os.path.join(directory, "policy.json"), "w") as f:
        json.dump(contract, f, indent=2)
    model.train()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", required=True, nargs="+", help="robomimic-style HDF5 from vlaps-host record (several: mixed)")
    p.add_argument("--init", help="a checkpoint directory (policy.pt, policy.json) to continue training from")
    p.add_argument("--out", required=True, help="directory for step_<n>/ checkpoints")
    p.add_argument("--cameras", default="agentview,robot0_eye_in_hand")
    p.add_argument("--state", default="eef_pos,eef_axis_angle,gripper_qpos",
                   help="observation vectors the policy reads, in order")
    p.add_argument("--chunk-len", type=int, default=4)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--checkpoints", default="", help="steps to export at (default: the last)")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()

    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    torch.set_num_threads(args.threads)
    cameras = [c for c in args.cameras.split(",") if c]
    state_keys = [k for k in args.state.split(",") if k]
    images, states, instructions, chunks, demos = load(args.demos, cameras, state_keys, args.chunk_len)
    n, action_dim = chunks.shape[0], chunks.shape[2]

    if args.init:
        model, low, high, parent = resume(args.init, cameras, state_keys, args.chunk_len, action_dim, states.shape[1])
    else:
        # Per-dimension 1st/99th percentile to [-1, 1]; a constant dimension gets a unit scale.
        flat = chunks.reshape(-1, action_dim).astype(np.float64)
        low, high = np.percentile(flat, 1, axis=0), np.percentile(flat, 99, axis=0)
        constant = high - low < 1e-6
        low, high = np.where(constant, (low + high) / 2 - 1, low), np.where(constant, (low + high) / 2 + 1, high)
        state_mean, state_std = states.mean(0), np.maximum(states.std(0), 1e-3)
        vocab = {w: i + 1 for i, w in enumerate(sorted({w for s in instructions for w in s.lower().split()}))}
        model = Policy(len(cameras), states.shape[1], vocab, args.chunk_len, action_dim, state_mean, state_std,
                       (~constant).astype(np.float32))
        parent = None
    targets = torch.tensor(2 * (chunks - low) / (high - low) - 1, dtype=torch.float32)
    if args.init:
        # The parent's bounds are its contract: an action beyond them (a library
        # chunk's, say) is taught as the nearest one the policy can give.
        outside = (targets.abs() > 1).float().mean().item()
        print(f"{100 * outside:.1f}% of the action values lie outside the parent's bounds: clipped", flush=True)
        targets = targets.clamp(-1, 1)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    checkpoints = sorted({int(s) for s in args.checkpoints.split(",") if s} | {args.steps})
    image_tensors = [torch.from_numpy(images[c]).permute(0, 3, 1, 2).contiguous() for c in cameras]
    state_tensor = torch.from_numpy(states)
    contract = {
        "format": "vlaps-torchscript-v1",
        "cameras": [{"name": c, "height": int(images[c].shape[1]), "width": int(images[c].shape[2])} for c in cameras],
        "chunk_len": args.chunk_len,
        "action_dim": int(action_dim),
        "action_normalization": {"scheme": "bounds", "low": low.tolist(), "high": high.tolist()},
        "stochastic": False,
    }
    with h5py.File(args.demos[0], "r") as f:
        first = f["data"][sorted(f["data"].keys())[0]]["obs"]
        contract["state"] = [{"name": k, "dim": int(first[hdf5_key(k)].shape[1])} for k in state_keys]
    parameters = sum(p.numel() for p in model.parameters())
    print(f"{demos} demos, {n} samples, {parameters} parameters", flush=True)

    os.makedirs(args.out, exist_ok=True)
    log = open(os.path.join(args.out, "log.csv"), "w")
    log.write("step,loss,seconds\n")
    began, running = time.time(), None
    for step in range(1, args.steps + 1):
        idx = torch.randint(0, n, (args.batch,))
        batch_instructions = [instructions[i] for i in idx.tolist()]
        prediction = model([t[idx] for t in image_tensors], state_tensor[idx], batch_instructions)
        loss = ((prediction - targets[idx]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        if step % 50 == 0 or step == 1:
            log.write(f"{step},{running:.6f},{time.time() - began:.1f}\n")
            log.flush()
        if step % 250 == 0 or step == 1:
            print(f"step {step}: loss {running:.5f} ({time.time() - began:.0f} s)", flush=True)
        if step in checkpoints:
            training = {"demos": [provenance(d) for d in args.demos], "init": parent, "step": step,
                        "loss": running, "args": vars(args), "git_revision": git_revision()}
            export(model, os.path.join(args.out, f"step_{step}"), dict(contract, training=training))
            print(f"exported {os.path.join(args.out, f'step_{step}', 'policy.pt')}", flush=True)
    log.close()


if __name__ == "__main__":
    main()
