"""A TEST FIXTURE for the libero-env plugin: a child that speaks its protocol
(tools/libero/world_server.py) over a point that moves like toy-world's, and
misbehaves on request. The mode comes as the config's `libero` value:

    well         behaves
    die          exits with status 3 on the first step of initial state 1
    hang         stops answering on the first step of initial state 1
    raise        answers that step with a Python error
"""

import os
import sys
import time
from pathlib import Path

import numpy as np

# The real child's framing and loop; importing it keeps stdout for frames.
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools/libero"))
import world_server  # noqa: E402


class Point:
    def __init__(self, config):
        self.mode = config["libero"][0]
        self.state = None

    def hello(self):
        task = {"name": "corridor", "instruction": "walk down the corridor to the goal", "num_init_states": 20,
                "max_steps": 40, "wait_steps": 0, "wait_action": np.zeros(2, np.float32)}
        return {"action_dim": 2, "tasks": [task], "cameras": [], "mujoco": "none"}

    def reset(self, task, init_state):
        self.init_state = init_state
        self.state = {"position": np.array([0.1, 0.5]), "goal": np.array([0.9, 0.5]), "steps": np.array([0.0]),
                      "task": np.array([float(task)])}
        return {}

    def step(self, actions):
        if self.init_state == 1:
            if self.mode == "die":
                print("misbehaving_world: dying on purpose", file=sys.stderr, flush=True)
                os._exit(3)
            if self.mode == "hang":
                time.sleep(3600)
            if self.mode == "raise":
                raise ValueError("a deliberate error in step")
        executed = 0
        for action in np.asarray(actions).reshape(-1, 2):
            self.state["position"] = self.state["position"] + 0.03 * np.clip(action, -1, 1)
            self.state["steps"] = self.state["steps"] + 1
            executed += 1
            if np.linalg.norm(self.state["position"] - self.state["goal"]) < 0.05:
                return {"reward": 1.0, "success": True, "terminal": True, "steps_executed": executed}
        return {"reward": 0.0, "success": False, "terminal": False, "steps_executed": executed}

    def observe(self, images):
        vectors = {"agent_pos": self.state["position"], "goal_pos": self.state["goal"],
                   "episode:corridor": np.array([float(self.init_state)])}
        return {"vectors": vectors, "images": {}}

    def export_state(self):
        return dict(self.state)

    def import_state(self, state):
        self.state = {k: np.asarray(v, np.float64) for k, v in state.items()}
        return {}



if __name__ == "__main__":
    world_server.serve(sys.stdin.buffer, world_server.PROTOCOL_OUT, Point)
