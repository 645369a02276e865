#!/usr/bin/env python3
"""Writes tiny TorchScript models for the torchscript plugin's tests: a good
one (tensor output and dict output), a stochastic one, one with a value output, and ones that
break the contract in each way the plugin must report (NaN actions, wrong output shape, wrong
inputs, a file that is not TorchScript, a value of the wrong shape or none at all).

    .deps/torch-venv/bin/python tools/train/make_fixtures.py DIR
"""
import json
import os
import sys
from typing import Dict, List

import torch
import torch.nn as nn

CONTRACT = {
    "format": "vlaps-torchscript-v1",
    "cameras": [{"name": "agentview", "height": 8, "width": 8}],
    "state": [{"name": "eef_pos", "dim": 3}],
    "chunk_len": 4,
    "action_dim": 7,
    "action_normalization": {"scheme": "bounds", "low": [-2.0] * 7, "high": [2.0] * 7},
    "stochastic": False,
}


class Good(nn.Module):
    """Actions that depend on the image, the state and the instruction's length."""

    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(5, 28)

    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        return self.actions(images, state, instruction)

    def actions(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        brightness = images[0].float().mean(dim=(1, 2, 3)).unsqueeze(1) / 255.0
        words = torch.tensor([float(len(s.split())) for s in instruction]).unsqueeze(1)
        x = torch.cat([state, brightness, words * 0.1], dim=1)
        return torch.tanh(self.linear(x)).view(-1, 4, 7)


class DictOut(Good):
    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> Dict[str, torch.Tensor]:
        actions = self.actions(images, state, instruction)
        return {"actions": actions, "value": actions.sum(dim=(1, 2))}


class Nan(Good):
    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        return self.actions(images, state, instruction) * float("nan")


class Stochastic(Good):
    """Adds noise from libtorch's generator, which the plugin seeds per call."""

    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        actions = self.actions(images, state, instruction)
        return torch.clamp(actions + 0.1 * torch.randn_like(actions), -1.0, 1.0)


class Valued(Good):
    """A value in [0, 1] from the state and the image, as `search.leaf_value` reads it."""

    def __init__(self):
        super().__init__()
        self.critic = nn.Linear(4, 1)

    @torch.jit.export
    def value(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        brightness = images[0].float().mean(dim=(1, 2, 3)).unsqueeze(1) / 255.0
        return torch.sigmoid(self.critic(torch.cat([state, brightness], dim=1))).squeeze(1)


class ValueWrongShape(Good):
    @torch.jit.export
    def value(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        return torch.zeros(state.shape[0], 1)


class WrongShape(nn.Module):
    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        return torch.zeros(state.shape[0], 3, 7)


class WrongInputs(nn.Module):
    """Expects a second camera the contract does not list."""

    def forward(self, images: List[torch.Tensor], state: torch.Tensor, instruction: List[str]) -> torch.Tensor:
        return (images[0].float() + images[1].float()).mean() * torch.zeros(state.shape[0], 4, 7)


def save(directory: str, name: str, model: nn.Module, value: bool = False):
    torch.manual_seed(0)
    torch.jit.script(model.eval()).save(os.path.join(directory, f"{name}.pt"))
    with open(os.path.join(directory, f"{name}.json"), "w") as f:
        json.dump(dict(CONTRACT, stochastic=isinstance(model, Stochastic), value=value), f)


def main():
    directory = sys.argv[1]
    os.makedirs(directory, exist_ok=True)
    torch.manual_seed(0)
    for name, model in [("good", Good()), ("dict", DictOut()), ("nan", Nan()), ("wrong_shape", WrongShape()),
                        ("wrong_inputs", WrongInputs()), ("stochastic", Stochastic())]:
        save(directory, name, model)
    # "value": true on a model without a value method is a contract breach too.
    for name, model in [("valued", Valued()), ("value_wrong_shape", ValueWrongShape()), ("value_missing", Good())]:
        save(directory, name, model, value=True)
    with open(os.path.join(directory, "corrupt.pt"), "wb") as f:
        f.write(b"PK\x03\x04 this is not a TorchScript archive")
    with open(os.path.join(directory, "corrupt.json"), "w") as f:
        json.dump(CONTRACT, f)


if __name__ == "__main__":
    main()
