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
from export import goal_spec, preconditions_spec  # noqa: E402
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


# The one-hot order of goal/subgoal (plugins/mujoco/src/goal.rs).
KINDS = ["on", "in", "open", "close", "turn_on", "turn_off"]
# goal.rs's ranks: what opens or switches, then placements, then what closes.
RANKS = {"open": 0, "turn_on": 0, "turn_off": 0, "on": 1, "in": 1, "close": 2}
# articulation.rs: a moving part within this of its hinge is a knob.
KNOB_REACH = 0.1


class Subgoals:
    """The mujoco world's `observation.goal` (plugins/mujoco/src/goal.rs), from
    LIBERO's env: the current subgoal, how many are left, its placement's
    poses and its joint's handle and state. Whether a goal predicate holds is
    LIBERO's own verdict; a precondition's is its joint threshold."""

    def __init__(self, env):
        import mujoco

        self.inner = env.env
        try:
            goal = goal_spec(env)
            preconditions = preconditions_spec(env, goal)
        except SystemExit as error:
            raise ValueError(f"goal: {error}") from None
        model = self.inner.sim.model._model
        self.goal_states = self.inner.parsed_problem["goal_state"]
        entries = []
        for index, spec in enumerate(preconditions):
            moved = [model.jnt_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in spec["joints"]]
            serves = [i for i, g in enumerate(goal) if self._target_body(model, g) is not None
                      and any(self._below(model, self._target_body(model, g), m) for m in moved)]
            # A precondition comes first: it opens what a placement goes into.
            entries.append((0, len(entries), spec, ("pre", index, serves or list(range(len(goal))))))
        for index, spec in enumerate(goal):
            if spec["predicate"] != "up":
                entries.append((RANKS[spec["predicate"]], len(entries), spec, ("goal", index, None)))
        if not entries:
            raise ValueError("goal: the goal has no predicate to observe (only `up`)")
        self.subgoals = [(spec, source) for _, _, spec, source in sorted(entries, key=lambda e: (e[0], e[1]))]
        self.handles = {}

    @staticmethod
    def _below(model, body, top):
        while True:
            if body == top:
                return True
            if body == 0:
                return False
            body = model.body_parentid[body]

    @staticmethod
    def _target_body(model, spec):
        import mujoco

        target = spec.get("region", spec.get("target"))
        if target is None:
            return None
        if "size" in spec:
            return model.site_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, target)]
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, target)

    @staticmethod
    def _passed(spec, q):
        if "threshold" in spec:
            return q >= spec["threshold"] if spec["predicate"] == "turn_on" else q < spec["threshold"]
        return q > spec["above"] if "above" in spec else q < spec["below"]

    def _holds(self, model, data, spec, source):
        import mujoco

        kind, index, _ = source
        if kind == "goal":
            return bool(self.inner._eval_predicate(self.goal_states[index]))
        qs = [data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)]] for j in spec["joints"]]
        return any(self._passed(spec, q) for q in qs)

    def current(self, model, data):
        holds = [self._holds(model, data, spec, source) for spec, source in self.subgoals]
        goal_holds = {s[1]: h for (_, s), h in zip(self.subgoals, holds) if s[0] == "goal"}
        pending = []
        for n, ((spec, (kind, index, serves)), held) in enumerate(zip(self.subgoals, holds)):
            if held:
                continue
            if kind == "pre" and all(goal_holds.get(i, False) for i in serves):
                continue
            pending.append(n)
        return (pending[0] if pending else len(self.subgoals) - 1), len(pending)

    def vectors(self, model, data):
        import mujoco

        current, left = self.current(model, data)
        spec, _ = self.subgoals[current]
        vectors = {name: np.zeros(size) for name, size in PLACEMENT_VECTORS + ARTICULATION_VECTORS}
        if spec["predicate"] in ("on", "in"):
            body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, spec["object"])
            vectors["goal/object_pos"], vectors["goal/object_quat"] = data.xpos[body].copy(), xyzw(data.xquat[body])
            target = spec.get("region", spec.get("target"))
            if "size" in spec:
                vectors["goal/target_pos"], quat = site_pose(model, data, target)
                vectors["goal/target_quat"] = xyzw(quat)
            else:
                body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, target)
                vectors["goal/target_pos"], vectors["goal/target_quat"] = data.xpos[body].copy(), xyzw(data.xquat[body])
            vectors["goal/target_inside"] = np.array([1.0 if spec["predicate"] == "in" else 0.0])
        else:
            vectors.update(self._joint_vectors(model, data, spec))
        vectors["goal/subgoal"] = np.array([1.0 if k == spec["predicate"] else 0.0 for k in KINDS])
        vectors["goal/subgoals_left"] = np.array([float(left)])
        # The world model's boxes, clearance and support are that world's only.
        for name in ("goal/object_box", "goal/target_box", "goal/object_clearance", "goal/object_support"):
            del vectors[name]
        return vectors

    def _joint_vectors(self, model, data, spec):
        import mujoco

        joints = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in spec["joints"]]
        rising = spec["predicate"] == "turn_on" or "above" in spec
        goal = spec.get("threshold", spec.get("above", spec.get("below")))
        joint = joints[0]
        if spec["predicate"] in ("close", "turn_off"):
            joint = next((j for j in joints if not self._passed(spec, data.qpos[model.jnt_qposadr[j]])), joints[0])
        if joint not in self.handles:
            opening = (not rising) if spec["predicate"] in ("close", "turn_off") else rising
            self.handles[joint] = handle_geom(model, joint, opening)
        geom = self.handles[joint]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, data.geom_xmat[geom])
        return {
            "goal/handle_pos": geom_center(model, data, geom),
            "goal/handle_quat": xyzw(quat),
            "goal/handle_box": np.concatenate([np.zeros(3), model.geom_aabb[geom][3:6]]),
            "goal/joint_anchor": data.xanchor[joint].copy(),
            "goal/joint_axis": data.xaxis[joint].copy(),
            "goal/joint_hinge": np.array([1.0 if model.jnt_type[joint] == mujoco.mjtJoint.mjJNT_HINGE else 0.0]),
            "goal/joint_pos": np.array([data.qpos[model.jnt_qposadr[joint]]]),
            "goal/joint_goal": np.array([goal]),
            "goal/joint_sense": np.array([1.0 if rising else -1.0]),
        }


PLACEMENT_VECTORS = [("goal/object_pos", 3), ("goal/object_quat", 4), ("goal/object_box", 6), ("goal/target_pos", 3),
                     ("goal/target_quat", 4), ("goal/target_box", 6), ("goal/target_inside", 1),
                     ("goal/object_clearance", 16), ("goal/object_support", 1)]
ARTICULATION_VECTORS = [("goal/handle_pos", 3), ("goal/handle_quat", 4), ("goal/handle_box", 6),
                        ("goal/joint_anchor", 3), ("goal/joint_axis", 3), ("goal/joint_hinge", 1),
                        ("goal/joint_pos", 1), ("goal/joint_goal", 1), ("goal/joint_sense", 1)]


def geom_center(model, data, geom):
    """The centre of a geom's bounding box, in the world."""
    return data.geom_xpos[geom] + data.geom_xmat[geom].reshape(3, 3) @ model.geom_aabb[geom][:3]


def handle_geom(model, joint, opening):
    """articulation.rs's `handle`: from the model at qpos0 (as the world model compiles it)."""
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    part = model.jnt_bodyid[joint]
    geoms = [g for g in range(model.ngeom) if (model.geom_contype[g] or model.geom_conaffinity[g])
             and Subgoals._below(model, model.geom_bodyid[g], part)]
    axis, anchor = data.xaxis[joint], data.xanchor[joint]

    def from_axis(g):
        d = geom_center(model, data, g) - anchor
        return np.linalg.norm(d - np.dot(d, axis) * axis)

    if model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_HINGE:
        score = lambda g: np.dot(geom_center(model, data, g), axis) * (1.0 if opening else -1.0)  # noqa: E731
    elif all(from_axis(g) < KNOB_REACH for g in geoms):
        score = lambda g: geom_center(model, data, g)[2] + np.abs(data.geom_xmat[g].reshape(3, 3)[2]) @ model.geom_aabb[g][3:6]  # noqa: E731
    else:
        score = from_axis
    if not geoms:
        raise ValueError(f"goal: joint {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, joint)} moves no collision geom")
    return max(reversed(geoms), key=score)  # of equals the last, as Rust's max_by


class World:
    def __init__(self, config):
        self.patterns = config["libero"] if isinstance(config["libero"], list) else [config["libero"]]
        self.objects = list(config.get("objects", []))
        self.goal = bool(config.get("goal", False))
        # The task's subgoals as the exported bundle's goal names them (see `goal`).
        self.subgoals = None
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
            self.subgoals = Subgoals(self.env) if self.goal else None
        self._hook()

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
        if self.subgoals:
            vectors.update(self.subgoals.vectors(model, data))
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
