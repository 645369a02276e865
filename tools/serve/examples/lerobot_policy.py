#!/usr/bin/env python3
"""A LeRobot policy (ACT, diffusion, pi0, pi0.5, SmolVLA, ...) behind tools/serve,
loaded from a local checkpoint directory with LeRobot's own loading: the
policy class's `from_pretrained` and the pre- and post-processor pipelines
saved beside it (`make_pre_post_processors(..., pretrained_path=...)`), so
that normalisation, tokenisation and device moves are LeRobot's.

    .deps/lerobot-venv/bin/python tools/serve/serve.py \\
        --policy tools/serve/examples/lerobot_policy.py:make --arg path=outputs/train/act/checkpoints/last/pretrained_model
    ./target/release/vlaps-host --config configs/libero-lerobot.toml

A request holds what LeRobot's LIBERO env hands a policy after its
LiberoProcessorStep, which configs/libero-lerobot.toml makes the `remote`
plugin send: `observation.images.image` (agentview) and
`observation.images.image2` (the wrist camera), uint8 HxWx3 turned by 180
degrees; `observation.state`, float32 (8: eef_pos, the axis-angle of
eef_quat, the two gripper positions); `task`, the instruction. Images become
float CxHxW in [0, 1] as LeRobot's `preprocess_observation` makes them. The
answer's `actions` are the policy's whole chunk, (chunk_size, action_dim),
after the post-processor (unnormalised).

    .deps/lerobot-venv/bin/python tools/serve/examples/lerobot_policy.py --check DEMOS.hdf5 --arg path=CHECKPOINT

recomputes, in LeRobot directly, the chunk at every chunk start of demonstrations
recorded through the server (`vlaps-host record` with the remote VLA and the
two cameras) and compares it with the actions recorded there.
"""
import argparse
import sys

import numpy as np
import torch

IMAGE_KEYS = ["observation.images.image", "observation.images.image2"]
STATE_KEY = "observation.state"
TASK_KEY = "task"


class LeRobotPolicy:
    """openpi's policy interface (`infer`, `infer_batch`) over a LeRobot policy."""

    def __init__(self, path: str, device: str = "cpu", threads: int = 1):
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        torch.set_num_threads(threads)
        config = PreTrainedConfig.from_pretrained(path)
        config.device = device
        self.policy = get_policy_class(config.type).from_pretrained(path, config=config).eval()
        self.preprocess, self.postprocess = make_pre_post_processors(
            config, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}}
        )
        self.config = config
        self.image_keys = [k for k in IMAGE_KEYS if k in config.image_features] + [
            k for k in config.image_features if k not in IMAGE_KEYS
        ]

    def metadata(self) -> dict:
        return {
            "model": f"lerobot {self.config.type}",
            "chunk_len": int(self.chunk_size()),
            "inputs": self.image_keys + [STATE_KEY, TASK_KEY],
        }

    def chunk_size(self) -> int:
        return getattr(self.config, "chunk_size", None) or getattr(self.config, "horizon", None) or self.config.n_action_steps

    def infer(self, obs: dict) -> dict:
        batched = {k: (v[None] if isinstance(v, np.ndarray) else [v]) for k, v in obs.items()}
        return {"actions": self.infer_batch(batched)["actions"][0]}

    def infer_batch(self, obs: dict) -> dict:
        batch = {STATE_KEY: torch.from_numpy(np.asarray(obs[STATE_KEY], dtype=np.float32))}
        for key in self.image_keys:
            if key not in obs:
                raise KeyError(f"the request has no {key!r}; the policy reads {self.image_keys} (it has {sorted(obs)})")
            image = torch.from_numpy(np.ascontiguousarray(obs[key]))
            batch[key] = image.permute(0, 3, 1, 2).float() / 255.0
        batch[TASK_KEY] = list(obs.get(TASK_KEY, [""] * batch[STATE_KEY].shape[0]))
        with torch.no_grad():
            chunk = self.policy.predict_action_chunk(self.preprocess(batch))
            chunk = self.postprocess(chunk)
        return {"actions": chunk.cpu().numpy().astype(np.float32)}


def make(path: str, device: str = "cpu", threads: int = 1) -> LeRobotPolicy:
    """The factory `tools/serve/serve.py --policy ...:make --arg path=...` calls."""
    return LeRobotPolicy(path, device, int(threads))


def quat_to_axis_angle(q):
    """robosuite's quat2axisangle (xyzw), as LeRobot's LIBERO processor and the remote plugin compute it."""
    q = np.asarray(q, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    return np.zeros(3) if den < 1e-8 else q[:3] * 2.0 * np.arccos(w) / den


def check(hdf5: str, policy: LeRobotPolicy, chunk_len: int, tolerance: float) -> int:
    """Compares each recorded chunk with the policy's own answer on the recorded observation."""
    import h5py

    cameras = {"observation.images.image": "agentview_image", "observation.images.image2": "robot0_eye_in_hand_image"}
    compared, worst = 0, 0.0
    with h5py.File(hdf5, "r") as f:
        for name, demo in f["data"].items():
            obs, actions = demo["obs"], demo["actions"][()]
            for t in range(0, len(actions), chunk_len):
                state = np.concatenate(
                    [obs["robot0_eef_pos"][t], quat_to_axis_angle(obs["robot0_eef_quat"][t]), obs["robot0_gripper_qpos"][t]]
                ).astype(np.float32)
                request = {STATE_KEY: state, TASK_KEY: demo.attrs["instruction"]}
                for key in policy.image_keys:
                    request[key] = obs[cameras[key]][t][::-1, ::-1]
                expected = policy.infer(request)["actions"][: min(chunk_len, len(actions) - t)]
                got = actions[t : t + len(expected)]
                difference = float(np.abs(expected - got).max())
                worst = max(worst, difference)
                if difference > tolerance:
                    print(f"{name} step {t}: served {got.tolist()} != direct {expected.tolist()}", file=sys.stderr)
                    return 1
                compared += 1
    print(f"{hdf5}: {compared} chunks equal LeRobot's own (largest difference {worst:.2e})")
    return 0 if compared else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="check served chunks against LeRobot's own")
    parser.add_argument("--check", required=True, help="demonstrations recorded through the served policy")
    parser.add_argument("--arg", action="append", default=[], help="key=value, as for serve.py (path=CHECKPOINT)")
    parser.add_argument("--chunk-len", type=int, default=4, help="the actions the host executed per chunk")
    parser.add_argument("--tolerance", type=float, default=1e-5)
    args = parser.parse_args()
    policy = make(**dict(a.split("=", 1) for a in args.arg))
    sys.exit(check(args.check, policy, args.chunk_len, args.tolerance))
