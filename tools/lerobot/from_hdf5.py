"""Writes a LeRobotDataset (v3) from vlaps demonstrations (the robomimic-style
HDF5 of `vlaps-host record`), through LeRobot's own writer
(`LeRobotDataset.create`, `add_frame`, `save_episode`, `finalize`).

    python tools/lerobot/from_hdf5.py DEMOS.hdf5 OUT_DIR [--repo-id vlaps/NAME] [--fps 20]

`vlaps-host record --format lerobot` runs this in .deps/lerobot-venv (tools/setup
lerobot). The features follow LeRobot's LIBERO conventions, so that a policy
trained with `lerobot-train` on the dataset runs in LeRobot's LIBERO env:
- `action`: the executed actions as recorded;
- `observation.state`: the 8-D state LeRobot's LiberoProcessorStep builds
  (robot0_eef_pos, the axis-angle of robot0_eef_quat, robot0_gripper_qpos),
  where the demonstrations hold those vectors;
- `observation.images.image` (agentview) and `observation.images.image2` (the
  wrist camera), other cameras by their own names: videos, turned by 180
  degrees from LIBERO's render as LeRobot's LIBERO datasets store them;
- every other recorded vector as `observation.<name>` (the goal observation,
  object poses), so that nothing the demonstrations hold is lost;
- the instruction as the frame's task.
Each episode's provenance (its vlaps episode key, task, initial state, seed,
success, the VLA and the run's git revision and config) goes to
meta/vlaps_provenance.jsonl, one line per episode_index.
"""

import argparse
import json
import sys
from pathlib import Path

import h5py
import numpy as np

# LeRobot's LIBERO env names the two cameras so (lerobot/envs/libero.py).
CAMERA_KEYS = {"agentview": "image", "robot0_eye_in_hand": "image2"}
STATE_PARTS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
ACTION_NAMES_7 = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]


def quat_to_axis_angle(quat_xyzw):
    """robosuite's quat2axisangle, the conversion LeRobot's LIBERO processor uses."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    w = np.clip(q[..., 3], -1.0, 1.0)
    den = np.sqrt(1.0 - w * w)
    angle = 2.0 * np.arccos(w)
    safe = np.where(den > 1e-8, den, 1.0)[..., None]
    return np.where(den[..., None] > 1e-8, q[..., :3] * angle[..., None] / safe, 0.0)


def camera_feature(image_name):
    camera = image_name.removesuffix("_image")
    return "observation.images." + CAMERA_KEYS.get(camera, camera)


def layout(demo):
    """The features of one demonstration's arrays, and how each frame is read."""
    obs = demo["obs"]
    features, readers = {}, {}
    actions = demo["actions"]
    features["action"] = {
        "dtype": "float32",
        "shape": (actions.shape[1],),
        "names": ACTION_NAMES_7 if actions.shape[1] == 7 else None,
    }
    readers["action"] = lambda d: np.asarray(d["actions"], dtype=np.float32)
    if all(part in obs for part in STATE_PARTS):
        features["observation.state"] = {
            "dtype": "float32",
            "shape": (8,),
            "names": ["x", "y", "z", "axis_angle_x", "axis_angle_y", "axis_angle_z", "gripper_left", "gripper_right"],
        }
        readers["observation.state"] = lambda d: np.concatenate(
            [d["obs/robot0_eef_pos"][:], quat_to_axis_angle(d["obs/robot0_eef_quat"][:]), d["obs/robot0_gripper_qpos"][:]],
            axis=1,
        ).astype(np.float32)
    for name, array in obs.items():
        if array.dtype == np.uint8 and array.ndim == 4:
            key = camera_feature(name)
            features[key] = {"dtype": "video", "shape": array.shape[1:], "names": ["height", "width", "channels"]}
            # LIBERO renders upside down; LeRobot's LIBERO datasets hold the turned image.
            readers[key] = lambda d, name=name: d["obs"][name][()][:, ::-1, ::-1]
        else:
            key = "observation." + name
            features[key] = {"dtype": "float32", "shape": (array.shape[1],), "names": None}
            readers[key] = lambda d, name=name: np.asarray(d["obs"][name], dtype=np.float32)
    return features, readers


def provenance(data, demo, index):
    attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in demo.attrs.items()}
    run = {k: (v.item() if hasattr(v, "item") else v) for k, v in data.attrs.items()}
    return {
        "episode_index": index,
        "episode": attrs.get("episode"),
        "task": attrs.get("task"),
        "instruction": attrs.get("instruction"),
        "init_state": attrs.get("init_state"),
        "seed": attrs.get("seed"),
        "success": bool(attrs.get("success", 0)),
        **{k: attrs[k] for k in ("decisions", "solved_decisions") if k in attrs},
        "mode": run.get("mode"),
        "execution_noise": run.get("execution_noise"),
        "vla": run.get("vla"),
        "vla_digest": run.get("vla_digest"),
        "git_revision": run.get("git_revision"),
        "config": run.get("env_args"),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("hdf5", type=Path)
    parser.add_argument("out", type=Path, help="the dataset's root (must not exist)")
    parser.add_argument("--repo-id", default=None, help="default: vlaps/<the out folder's name>")
    parser.add_argument("--fps", type=int, default=20, help="control rate (LIBERO's: 20)")
    parser.add_argument("--vcodec", default="libsvtav1", help="LeRobot's video codec (its default: libsvtav1)")
    args = parser.parse_args()
    if args.out.exists():
        sys.exit(f"{args.out}: already exists; LeRobotDataset.create writes a new dataset")

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with h5py.File(args.hdf5, "r") as f:
        data = f["data"]
        demos = sorted(data.keys(), key=lambda k: int(k.rsplit("_", 1)[1]))
        if not demos:
            sys.exit(f"{args.hdf5}: holds no demonstrations")
        features, readers = layout(data[demos[0]])
        robot = "panda" if "observation.state" in features else None
        dataset = LeRobotDataset.create(
            repo_id=args.repo_id or f"vlaps/{args.out.name}",
            fps=args.fps,
            features=features,
            root=args.out,
            robot_type=robot,
            use_videos=True,
            vcodec=args.vcodec,
        )
        lines, frames = [], 0
        for index, name in enumerate(demos):
            demo = data[name]
            got, _ = layout(demo)
            if got.keys() != features.keys():
                sys.exit(f"{args.hdf5}: {name} holds {sorted(got)} but {demos[0]} holds {sorted(features)}")
            columns = {key: read(demo) for key, read in readers.items()}
            task = demo.attrs["instruction"]
            for t in range(int(demo.attrs["num_samples"])):
                frame = {key: column[t] for key, column in columns.items()}
                frame["task"] = task
                dataset.add_frame(frame)
            dataset.save_episode()
            frames += int(demo.attrs["num_samples"])
            lines.append(provenance(data, demo, index))
        dataset.finalize()
    with open(args.out / "meta" / "vlaps_provenance.jsonl", "w") as out:
        for line in lines:
            out.write(json.dumps(line) + "\n")
    print(f"{args.out}: a LeRobotDataset of {len(demos)} episodes, {frames} frames", file=sys.stderr)


if __name__ == "__main__":
    main()
