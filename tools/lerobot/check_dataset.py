"""Checks a LeRobotDataset written by `vlaps-host record --format lerobot`
against the HDF5 of the same recording, read through LeRobot's own loader
(`LeRobotDataset(repo_id, root=DIR)`): the episode boundaries, the task
strings, and every frame's action, state and vectors equal the HDF5's; the
video frames, decoded by LeRobot, equal the HDF5's images up to the codec's
loss. Exits 1 with the first difference.

    python tools/lerobot/check_dataset.py DATASET_DIR DEMOS.hdf5 [--pixel-tolerance 8]
"""

import argparse
import json
import sys
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from from_hdf5 import layout  # noqa: E402  (the converter's own reading of the HDF5)


def fail(message):
    sys.exit(f"check_dataset: {message}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("hdf5", type=Path)
    parser.add_argument("--pixel-tolerance", type=float, default=8.0,
                        help="largest mean absolute difference per video frame, in 0-255 levels")
    args = parser.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((args.dataset / "meta" / "info.json").read_text())
    dataset = LeRobotDataset(info.get("repo_id", f"vlaps/{args.dataset.name}"), root=args.dataset)
    provenance = [json.loads(line) for line in (args.dataset / "meta" / "vlaps_provenance.jsonl").open()]
    with h5py.File(args.hdf5, "r") as f:
        data = f["data"]
        demos = sorted(data.keys(), key=lambda k: int(k.rsplit("_", 1)[1]))
        if dataset.meta.total_episodes != len(demos):
            fail(f"{dataset.meta.total_episodes} episodes in the dataset, {len(demos)} in {args.hdf5}")
        if len(provenance) != len(demos):
            fail(f"{len(provenance)} provenance lines for {len(demos)} episodes")
        index, worst = 0, 0.0
        for episode, name in enumerate(demos):
            demo = data[name]
            features, readers = layout(demo)
            columns = {key: read(demo) for key, read in readers.items()}
            length = int(demo.attrs["num_samples"])
            meta = dataset.meta.episodes[episode]
            if meta["length"] != length:
                fail(f"episode {episode}: {meta['length']} frames, {name} has {length}")
            if provenance[episode]["episode"] != demo.attrs["episode"]:
                fail(f"episode {episode}: provenance names {provenance[episode]['episode']}, {name} is {demo.attrs['episode']}")
            for t in range(length):
                item = dataset[index]
                if int(item["episode_index"]) != episode or int(item["frame_index"]) != t:
                    fail(f"frame {index}: episode {int(item['episode_index'])} step {int(item['frame_index'])}, expected {episode} step {t}")
                if item["task"] != demo.attrs["instruction"]:
                    fail(f"frame {index}: task '{item['task']}', expected '{demo.attrs['instruction']}'")
                for key, column in columns.items():
                    got = item[key].numpy()
                    if features[key]["dtype"] == "video":
                        # LeRobot decodes to float CHW in [0, 1].
                        expected = column[t].astype(np.float32)
                        difference = np.abs(np.transpose(got, (1, 2, 0)) * 255.0 - expected).mean()
                        worst = max(worst, difference)
                        if difference > args.pixel_tolerance:
                            fail(f"frame {index} {key}: mean absolute difference {difference:.2f} levels")
                    # LeRobot hands a feature of shape (1,) back as a scalar.
                    elif not np.array_equal(got.astype(np.float32).reshape(column[t].shape), column[t]):
                        fail(f"frame {index} {key}: {got} != {column[t]}")
                index += 1
    print(f"{args.dataset}: {len(demos)} episodes and {index} frames equal {args.hdf5}'s "
          f"(video frames within {worst:.2f} levels on average)")


if __name__ == "__main__":
    main()
