"""LIBERO's own environment, as its evaluation scripts set it up (shared by the
exporter and the fidelity checker)."""

import contextlib
import io
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

SUITES = ["libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"]
# LIBERO's evaluation limits per suite (after the wait steps).
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
WAIT_STEPS = 10
WAIT_ACTION = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
CAMERAS = ["agentview", "robot0_eye_in_hand"]


def _benchmark():
    with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints its task order on import
        from libero.libero import benchmark
    return benchmark.get_benchmark_dict()


def suite(name):
    benchmarks = _benchmark()
    if name not in benchmarks or name not in SUITES:
        raise SystemExit(f"unknown LIBERO suite '{name}' (expected one of {', '.join(SUITES)})")
    with contextlib.redirect_stdout(io.StringIO()):
        return benchmarks[name]()


def select(patterns):
    """`suite/index` and `suite/*` -> [(suite, index)], in order, without repeats."""
    selected = []
    for pattern in patterns:
        name, _, index = pattern.partition("/")
        count = suite(name).n_tasks
        if index in ("*", ""):
            indices = range(count)
        elif index.isdigit() and int(index) < count:
            indices = [int(index)]
        else:
            raise SystemExit(f"'{pattern}': {name} has tasks 0..{count - 1}")
        selected += [(name, i) for i in indices if (name, i) not in selected]
    return selected


def make(suite_name, index, cameras=False, size=128, seed=0):
    """LIBERO's env for a task after a seeded reset, its task record and initial states."""
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv
    from libero.libero.envs.env_wrapper import ControlEnv

    benchmark = suite(suite_name)
    task = benchmark.get_task(index)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    if cameras:
        env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=size, camera_widths=size)
    else:
        env = ControlEnv(bddl_file_name=bddl, has_offscreen_renderer=False, use_camera_obs=False)
    env.seed(seed)
    env.reset()
    return env, task, benchmark.get_task_init_states(index)


def mujoco_version():
    import mujoco

    return mujoco.__version__
