#!/usr/bin/env python3
"""An example of serving your own PyTorch model: a small two-camera network
behind openpi's LIBERO request layout, the one openpi's `examples/libero/main.py`
sends (`observation/image` and `observation/wrist_image`, uint8 224x224x3 after
openpi's rotation and resize_with_pad; `observation/state`, 8 float64:
eef_pos, axis-angle of eef_quat, gripper_qpos; `prompt`). It answers
`actions` of shape (horizon, 7), as pi0.5 does for LIBERO (horizon 10).

The weights are initialised from a seed, not trained: the model stands in for a
served VLA to exercise the protocol, the preprocessing and the timings.

    .deps/torch-venv/bin/python tools/serve/serve.py --policy tools/serve/examples/openpi_libero.py:make --batch-max 32
    .deps/torch-venv/bin/python tools/serve/examples/openpi_libero.py --export DIR   # the same net as TorchScript + contract
"""
import argparse
import json
import os
from typing import List

import numpy as np
import torch
import torch.nn as nn

IMAGE_KEYS = ["observation/image", "observation/wrist_image"]
CAMERAS = ["agentview", "robot0_eye_in_hand"]


class TwoCameraNet(nn.Module):
    """Both images through a shared conv encoder, with the state, to a chunk in [-1, 1]."""

    def __init__(self, horizon: int, state_dim: int = 8, action_dim: int = 7):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 16, 8, stride=4), nn.ReLU(), nn.Conv2d(16, 32, 4, stride=2), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.head = nn.Sequential(nn.Linear(2 * 32 + state_dim, 128), nn.ReLU(), nn.Linear(128, horizon * action_dim))

    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        features = [self.encoder(image.float() / 255.0) for image in images]
        x = torch.cat(features + [state.float()], dim=1)
        return torch.tanh(self.head(x)).view(-1, self.horizon, self.action_dim)


class Policy:
    """openpi's policy interface (`infer`), plus `infer_batch` for the batch extension."""

    def __init__(self, net: TwoCameraNet):
        self.net = net.eval()

    def metadata(self) -> dict:
        return {"model": "openpi_libero example (untrained)", "action_horizon": self.net.horizon}

    def infer(self, obs: dict) -> dict:
        batched = {k: (v[None] if isinstance(v, np.ndarray) else [v]) for k, v in obs.items()}
        return {"actions": self.infer_batch(batched)["actions"][0]}

    def infer_batch(self, obs: dict) -> dict:
        images = [torch.from_numpy(np.ascontiguousarray(obs[k])).permute(0, 3, 1, 2) for k in IMAGE_KEYS]
        state = torch.from_numpy(np.asarray(obs["observation/state"], dtype=np.float32))
        with torch.no_grad():
            actions = self.net(images, state, list(obs.get("prompt", [])))
        return {"actions": actions.numpy()}


def build(seed: int = 0, horizon: int = 10) -> TwoCameraNet:
    torch.manual_seed(seed)
    return TwoCameraNet(horizon)


def make(seed: int = 0, horizon: int = 10, threads: int = 1) -> Policy:
    """The factory `tools/serve/serve.py --policy ...:make` calls."""
    torch.set_num_threads(threads)
    return Policy(build(seed, horizon))


def export(directory: str, seed: int = 0, horizon: int = 10):
    """The same network as a TorchScript policy with its contract, for the in-process plugin."""
    os.makedirs(directory, exist_ok=True)
    torch.jit.script(build(seed, horizon).eval()).save(os.path.join(directory, "policy.pt"))
    contract = {
        "format": "vlaps-torchscript-v1",
        "cameras": [{"name": c, "height": 224, "width": 224} for c in CAMERAS],
        "state": [{"name": "robot0_eef_pos", "dim": 3}, {"name": "eef_axis_angle", "dim": 3}, {"name": "robot0_gripper_qpos", "dim": 2}],
        "chunk_len": horizon,
        "action_dim": 7,
        "action_normalization": None,
        "stochastic": False,
    }
    with open(os.path.join(directory, "policy.json"), "w") as f:
        json.dump(contract, f, indent=1)


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--export", required=True, help="write policy.pt and policy.json here")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=10)
    args = parser.parse_args()
    export(args.export, args.seed, args.horizon)
