"""LIBERO's own environment as a vlaps world model: the child process that the
`libero-env` plugin starts (plugins/libero-env; the protocol is in docs/libero.md).

    python tools/libero/world_server.py   (frames on stdin and stdout, logs on stderr)

Each request is one frame: a little-endian u32 length, then a msgpack map packed
as openpi's msgpack_numpy packs it (numpy arrays as maps with bin keys), with
"method" and its arguments. Each answer is one frame: {"ok": value} or
{"error": traceback}. The first request is "hello" with the plugin's config.

The env is LIBERO's, set up as its evaluation scripts do and as
tools/libero/export.py exported the bundles: seeded reset, then
set_init_state; every step is env.step. Two hooks only observe it: one records
qpos before each physics substep, one notes which qpos robosuite's observables
sampled, so that the state handed to the search world holds what the policy saw.
"""

import os
import sys
import traceback

import numpy as np

# LIBERO prints on import and on reset: keep the protocol's stdout for frames.
PROTOCOL_OUT = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)

import libero_env  # noqa: E402
from export import predicate_spec  # noqa: E402
from openpi_client import msgpack_numpy  # noqa: E402

SAMPLED_OBSERVABLE = "robot0_joint_pos"
GRIP_SITE = "gripper0_grip_site"


def read_frame(stream):
    header = stream.read(4)
    if len(header) < 4:
        return None
    length = int.from_bytes(header, "little")
    return stream.read(length)


def write_frame(stream, payload):
    stream.write(len(payload).to_bytes(4, "little") + payload)
    stream.flush()


def xyzw(wxyz):
    return np.array([wxyz[1], wxyz[2], wxyz[3], wxyz[0]])


def site_pose(model, data, name):
    """A site's world position and orientation (wxyz)."""
    import mujoco

    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, data.site_xmat[site])
    return data.site_xpos[site].copy(), quat


def axis_angle(wxyz):
    """The world model's `eef_axis_angle` (plugins/mujoco, fn axis_angle)."""
    w = min(max(wxyz[0], -1.0), 1.0)
    den = np.sqrt(1.0 - w * w)
    if den < 1e-12:
        return np.zeros(3)
    return np.asarray(wxyz[1:]) * (2.0 * np.arccos(w) / den)


class World:
    def __init__(self, config):
        self.patterns = config["libero"] if isinstance(config["libero"], list) else [config["libero"]]
        self.objects = list(config.get("objects", []))
        self.goal = bool(config.get("goal", False))
        # The task's placement as the exported bundle's goal names it (see `goal`).
        self.placement = None
        self.image_size = int(config.get("image_size", 0))
        self.seed = int(config.get("seed", 0))
        self.tasks = libero_env.select(self.patterns)
        self.env = None
        self.env_task = None
        self.init_states = None
        self.obs = None
        self.pre_step_qpos = None
        self.sample_qpos = None
        self.stepped = False
        # An imported state's images come with its next step.
        self.imported = False

    def hello(self):
        tasks = []
        for suite_name, index in self.tasks:
            benchmark = libero_env.suite(suite_name)
            task = benchmark.get_task(index)
            tasks.append({
                "name": f"{suite_name}/{index}",
                "instruction": task.language,
                "num_init_states": len(benchmark.get_task_init_states(index)),
                "max_steps": libero_env.MAX_STEPS[suite_name],
                "wait_steps": libero_env.WAIT_STEPS,
                "wait_action": np.asarray(libero_env.WAIT_ACTION, np.float32),
            })
        size = self.image_size
        cameras = [{"name": f"{c}_image", "height": size, "width": size} for c in libero_env.CAMERAS] if size else []
        return {"action_dim": 7, "tasks": tasks, "cameras": cameras, "mujoco": libero_env.mujoco_version()}

    # The env and its hooks.

    def _open(self, task):
        if self.env is not None and self.env_task == task:
            self.env.seed(self.seed)
            self.env.reset()
        else:
            if self.env is not None:
                self.env.close()
            suite_name, index = self.tasks[task]
            self.env, _, self.init_states = libero_env.make(suite_name, index, cameras=bool(self.image_size),
                                                            size=self.image_size or 128, seed=self.seed)
            self.env_task = task
            self.placement = self._placement() if self.goal else None
        self._hook()

    def _placement(self):
        """The first `on` or `in` of the goal, as the mujoco world's `observation.goal` takes it."""
        for predicate, *args in self._inner.parsed_problem["goal_state"]:
            if predicate.lower() in ("on", "in"):
                try:
                    spec = predicate_spec(self.env, predicate.lower(), args)
                except SystemExit as error:
                    raise ValueError(f"goal: {error}") from None
                target = spec.get("region", spec.get("target"))
                # A target with a size is a region (a site); without, an object's body.
                return spec["object"], target, "size" in spec, spec["predicate"] == "in"
        raise ValueError("goal = true needs a goal that puts an object on or in something (an `on` or `in` predicate)")

    def _hook(self):
        """Reinstalled after every reset, which builds a new sim and new observables."""
        inner = self.env.env
        sim = inner.sim
        step = sim.step

        def recording_step():
            self.pre_step_qpos = sim.data.qpos.copy()
            step()

        sim.step = recording_step
        observable = inner._observables[SAMPLED_OBSERVABLE]
        sensor = observable._sensor

        def noting_sensor(cache):
            # Inside a step: the kinematics of the substep's start; in a forced update: now.
            self.sample_qpos = (self.pre_step_qpos if self.pre_step_qpos is not None else sim.data.qpos).copy()
            return sensor(cache)

        noting_sensor.__modality__ = sensor.__modality__
        observable._sensor = noting_sensor

    @property
    def _inner(self):
        return self.env.env

    def _model_data(self):
        sim = self._inner.sim
        return sim.model._model, sim.data._data

    # The methods.

    def reset(self, task, init_state):
        task, init_state = int(task), int(init_state)
        if not 0 <= task < len(self.tasks):
            raise ValueError(f"task index {task} out of range ({len(self.tasks)} tasks)")
        self._open(task)
        if not 0 <= init_state < len(self.init_states):
            raise ValueError(f"initial state {init_state} out of range (task has {len(self.init_states)})")
        self.pre_step_qpos = None
        self.obs = self.env.set_init_state(self.init_states[init_state])
        self.stepped, self.imported = False, False
        return {}

    def step(self, actions):
        actions = np.asarray(actions, np.float64).reshape(-1, 7)
        reward, executed = 0.0, 0
        for action in actions:
            try:
                self.obs, r, _, _ = self.env.step(action)
            except Exception as error:  # robosuite raises on an unstable or finished simulation
                return {"reward": reward, "success": False, "terminal": True, "steps_executed": executed,
                        "failure": f"LIBERO's env failed to step: {error}"}
            self.stepped, self.imported = True, False
            executed += 1
            reward += float(r)
            if self.env.check_success():
                return {"reward": reward, "success": True, "terminal": True, "steps_executed": executed}
        return {"reward": reward, "success": False, "terminal": False, "steps_executed": executed}

    def observe(self, images):
        import mujoco

        model, data = self._model_data()
        vectors = {}
        vectors["eef_pos"], quat = site_pose(model, data, GRIP_SITE)
        vectors["eef_quat"] = xyzw(quat)
        vectors["eef_axis_angle"] = axis_angle(quat)
        vectors["gripper_qpos"] = data.qpos[self._inner.robots[0]._ref_gripper_joint_pos_indexes].copy()
        for name in self.objects:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if body < 0:
                raise ValueError(f"objects: no body '{name}' in this task")
            vectors[f"object_pos/{name}"] = data.xpos[body].copy()
            vectors[f"object_quat/{name}"] = xyzw(data.xquat[body])
        if self.placement:
            vectors.update(self._goal_vectors(model, data))
        vectors.update(self._sampled_vectors())
        rendered = {}
        for name in images:
            if name not in self.obs or not name.endswith("_image"):
                known = [k for k in self.obs if k.endswith("_image")]
                raise ValueError(f"camera '{name}' is not observed (image_size = {self.image_size}; cameras: {known})")
            if self.imported:
                raise ValueError("images after import_state or restore_state come with the next step")
            rendered[name] = np.ascontiguousarray(self.obs[name], np.uint8)
        return {"vectors": vectors, "images": rendered}

    def _goal_vectors(self, model, data):
        """The mujoco world's goal/* poses (xyzw) and goal/target_inside; the
        boxes, clearance and support are that world's only."""
        import mujoco

        obj, target, is_site, inside = self.placement
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, obj)
        vectors = {"goal/object_pos": data.xpos[body].copy(), "goal/object_quat": xyzw(data.xquat[body])}
        if is_site:
            position, quat = site_pose(model, data, target)
            vectors["goal/target_pos"], vectors["goal/target_quat"] = position, xyzw(quat)
        else:
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, target)
            vectors["goal/target_pos"], vectors["goal/target_quat"] = data.xpos[body].copy(), xyzw(data.xquat[body])
        vectors["goal/target_inside"] = np.array([1.0 if inside else 0.0])
        return vectors

    def _sampled_vectors(self):
        """The float vectors of the observation robosuite's clock last took."""
        vectors = {}
        for key, value in self.obs.items():
            value = np.asarray(value)
            if not key.endswith("_image") and value.dtype.kind == "f":
                vectors[key] = value.astype(np.float64).reshape(-1)
        return vectors

    def export_state(self):
        inner = self._inner
        _, data = self._model_data()
        controller = inner.robots[0].controller
        gripper = inner.robots[0].gripper
        observable = inner._observables[SAMPLED_OBSERVABLE]
        state = {
            "time": np.array([data.time]),
            "qpos": data.qpos.copy(),
            "qvel": data.qvel.copy(),
            "act": data.act.copy(),
            "qacc_warmstart": data.qacc_warmstart.copy(),
            "controller/goal_pos": np.asarray(controller.goal_pos, np.float64).copy(),
            "controller/goal_ori": np.asarray(controller.goal_ori, np.float64).reshape(-1).copy(),
            "controller/stale": np.array([0.0 if self.stepped else 1.0]),
            "controller/gripper": np.asarray(gripper.current_action, np.float64).copy(),
            "observation/clock": np.array([observable._time_since_last_sample, float(observable._sampled)]),
            "observation/qpos": self.sample_qpos.copy(),
        }
        state.update({f"observation/{key}": value for key, value in self._sampled_vectors().items()})
        return state

    def import_state(self, state):
        inner = self._inner
        _, data = self._model_data()
        data.time = float(state["time"][0])
        for key in ("qpos", "qvel", "act", "qacc_warmstart"):
            target = getattr(data, key)
            value = np.asarray(state[key], np.float64)
            if value.shape != target.shape:
                raise ValueError(f"state field '{key}' holds {value.size} values, LIBERO's env expects {target.size}")
            target[:] = value
        controller = inner.robots[0].controller
        controller.goal_pos = np.asarray(state["controller/goal_pos"], np.float64).copy()
        controller.goal_ori = np.asarray(state["controller/goal_ori"], np.float64).reshape(3, 3).copy()
        controller.new_update = True
        inner.robots[0].gripper.current_action = np.asarray(state["controller/gripper"], np.float64).copy()
        since, sampled = state["observation/clock"]
        for observable in inner._observables.values():
            observable._time_since_last_sample = float(since)
            observable._sampled = bool(sampled)
        for key, observable in inner._observables.items():
            if f"observation/{key}" in state:
                shape = np.shape(observable._current_observed_value)
                observable._current_observed_value = np.asarray(state[f"observation/{key}"], np.float64).reshape(shape)
        self.sample_qpos = np.asarray(state["observation/qpos"], np.float64).copy()
        self.pre_step_qpos = None
        inner.sim.forward()
        self.obs = inner._get_observations()
        self.stepped = not state["controller/stale"][0]
        self.imported = True
        return {}


METHODS = ("reset", "step", "observe", "export_state", "import_state")


def serve(stdin, stdout, make_world=World):
    """Answers requests until stdin ends; `make_world(config)` is built on hello."""
    world = None
    while True:
        frame = read_frame(stdin)
        if frame is None:
            return
        try:
            request = msgpack_numpy.unpackb(frame)
            method = request.pop("method")
            if method == "hello":
                world = make_world(request["config"])
                answer = world.hello()
            elif world is None:
                raise RuntimeError("the first request must be hello")
            elif method in METHODS:
                answer = getattr(world, method)(**request)
            else:
                raise ValueError(f"unknown method '{method}'")
            reply = {"ok": answer}
        except Exception:
            reply = {"error": traceback.format_exc()}
        write_frame(stdout, msgpack_numpy.packb(reply))


if __name__ == "__main__":
    serve(sys.stdin.buffer, PROTOCOL_OUT)
