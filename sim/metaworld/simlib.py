"""Shared Meta-World plumbing for wog: task list, layouts, rendering, visual shifts.

Used by gen_demos.py (demonstrations), eval.py (closed-loop evaluation) and random_server.py.

Conventions (one place, so demos and evaluation cannot drift apart):
- Layouts: `metaworld.MT1(task, seed=S).train_tasks` gives 50 object/goal layouts per seed.
  Training demos use seed 0 (TRAIN_SEED), evaluation uses seed 1 (EVAL_SEED); the two sets differ.
- Camera: `corner4`, 128x128 RGB, rotated 180 degrees (img[::-1, ::-1]) because Meta-World's
  corner cameras render upside down. The view (VIEWS) is the part of the camera's frame that becomes
  the 128 px image: `full`, or `workspace`, a square window over where hands, objects and goals of the
  ten tasks appear (rendered larger and cut, so it stays pixel-exact: no resampling). Shadows, reflections and MSAA are off (~7 ms/frame on
  llvmpipe instead of 150+ ms with the 4096^2 shadow map and 4x MSAA).
- State: `observation.state` is the 4-D proprioceptive vector obs[:4] = hand xyz + gripper
  opening (what LeRobot's Meta-World env calls agent_pos); the full 39-D Meta-World observation
  (object poses, previous frame, goal) is privileged and kept only as `observation.environment_state`.
- Action: 4-D (xyz end-effector delta, gripper effort) in [-1, 1]; the env runs at 80 Hz
  (metadata render_fps) with a 500-step cap (max_path_length).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pickle  # noqa: E402
import tomllib  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from functools import lru_cache  # noqa: E402
from pathlib import Path  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
TASKS_TOML = HERE / "tasks.toml"

TRAIN_SEED = 0
EVAL_SEED = 1
CAMERA = "corner4"
# The second camera of a two-camera recording (`--wrist`): Meta-World's behindGripper, fixed to the hand 0.5 m behind
# the gripper and looking past it, so the gripper and what lies ahead of it share the frame (a wrist camera's role;
# dataset key observation.images.wrist, served as openpi's observation/wrist_image). Renders upright, full frame.
WRIST_CAMERA = "behindGripper"
WRIST_KEY = "observation.images.wrist"
IMAGE_SIZE = 128
DEFAULT_VIEW = "full"
FPS = 80
STATE_DIM = 4
ENV_STATE_DIM = 39
ACTION_DIM = 4


class SimError(Exception):
    """One clear line about a bad task name, file or input."""


def load_task_table(path: Path = TASKS_TOML) -> dict[str, dict]:
    """Reads tasks.toml: {task_name: {"instruction": str, "default": bool}}."""
    try:
        with open(path, "rb") as f:
            table = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise SimError(f"{path}: cannot read task table ({e})") from e
    tasks = table.get("tasks")
    if not isinstance(tasks, dict) or not tasks:
        raise SimError(f"{path}: expected a [tasks.\"name-v3\"] table with instruction = \"...\"")
    for name, entry in tasks.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("instruction"), str):
            raise SimError(f"{path}: task {name!r} has no string `instruction`")
    return tasks


def resolve_tasks(spec: str | None, path: Path = TASKS_TOML) -> list[tuple[str, str]]:
    """`spec` is a comma-separated task list ("reach-v3,push-v3"), "all", or None for the default suite.

    Returns [(task_name, instruction)] in the order given (tasks.toml order for None/"all").
    """
    table = load_task_table(path)
    if spec is None or spec == "default":
        names = [n for n, e in table.items() if e.get("default")]
    elif spec == "all":
        names = list(table)
    else:
        names = [s.strip() for s in spec.split(",") if s.strip()]
    import metaworld

    out = []
    for n in names:
        if n not in table:
            raise SimError(f"task {n!r}: not in {path} (known: {', '.join(table)})")
        if n not in metaworld.MT1.ENV_NAMES:
            raise SimError(f"task {n!r}: not a Meta-World v3 environment")
        out.append((n, table[n]["instruction"]))
    if not out:
        raise SimError(f"--tasks {spec!r}: no task selected")
    return out


@lru_cache(maxsize=None)
def layouts(task: str, seed: int) -> tuple:
    """The 50 MT1 layouts (metaworld Task objects) of `task` for benchmark seed `seed`."""
    import metaworld

    return tuple(metaworld.MT1(task, seed=seed).train_tasks)


def layout_vec(task_obj) -> np.ndarray:
    """The random vector (object/goal positions) that defines a layout."""
    return np.asarray(pickle.loads(task_obj.data)["rand_vec"], dtype=np.float64)


# reach / push / pick-place draw layouts until object and goal are this far apart in xy (reset_model's loop, which
# never ends on a frozen rand_vec that breaks it): a recombined layout must keep to it too.
MIN_OBJECT_GOAL_XY = 0.15


def recombined(task_obj, obj: np.ndarray, goal: np.ndarray):
    """A metaworld Task like `task_obj` (a goal task's: rand_vec = [object xyz, goal xyz]) whose rand_vec is
    [obj, goal]."""
    from metaworld.types import Task

    data = pickle.loads(task_obj.data)
    if np.asarray(data["rand_vec"]).shape != (6,):
        raise SimError(f"{task_obj.env_name}: its layouts are not [object xyz, goal xyz]")
    data["rand_vec"] = np.concatenate([obj, goal]).astype(np.float64)
    return Task(env_name=task_obj.env_name, data=pickle.dumps(data))


def drawable(obj: np.ndarray, goal: np.ndarray) -> bool:
    """Whether MT1 could draw this object beside this goal (MIN_OBJECT_GOAL_XY apart in xy)."""
    return bool(np.linalg.norm(obj[:2] - goal[:2]) >= MIN_OBJECT_GOAL_XY + 1e-6)


def make_env(task: str):
    """A fresh Meta-World v3 env of `task` (goal-observable MT1 flavour once a layout is set)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    if task not in ALL_V3_ENVIRONMENTS:
        raise SimError(f"task {task!r}: not a Meta-World v3 environment")
    return ALL_V3_ENVIRONMENTS[task]()


def expert_policy(task: str):
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        raise SimError(f"task {task!r}: Meta-World has no scripted expert for it")
    return ENV_POLICY_MAP[task]()


def proprio(obs: np.ndarray) -> np.ndarray:
    """[4] float32: hand xyz + gripper opening (obs[:4])."""
    return np.asarray(obs[:STATE_DIM], dtype=np.float32)


# ---------------------------------------------------------------------------------------------
# Visual shifts: the analogue of the paper's out-of-distribution setup. Each edits the mujoco
# model in place; apply_visual_shift first restores the values save_visuals took.


@dataclass(frozen=True)
class VisualShift:
    lighting: bool = False
    table_color: bool = False
    camera: bool = False

    @property
    def name(self) -> str:
        parts = [n for n, on in (("lighting", self.lighting), ("table", self.table_color), ("camera", self.camera)) if on]
        return "+".join(parts) if parts else "none"

    @staticmethod
    def parse(name: str) -> "VisualShift":
        """"none", "lighting", "table", "camera", or a "+"-joined combination."""
        if name in ("", "none", "id"):
            return VisualShift()
        flags = {"lighting": False, "table": False, "camera": False}
        for p in name.split("+"):
            if p not in flags:
                raise SimError(f"visual shift {p!r}: expected none, lighting, table, camera (or a + combination)")
            flags[p] = True
        return VisualShift(lighting=flags["lighting"], table_color=flags["table"], camera=flags["camera"])


# Shift magnitudes (documented in bench/results/sim.md):
LIGHT_DIFFUSE = np.array([0.80, 0.55, 0.25])  # key lights: warm orange, brighter than the default 0.3 grey
HEADLIGHT_DIFFUSE = np.array([0.10, 0.10, 0.16])  # default 0.4 grey: dim bluish fill
HEADLIGHT_AMBIENT = np.array([0.12, 0.12, 0.18])  # default 0.4 grey
LIGHT_DIR_TILT = np.array([0.35, 0.0, 0.0])  # key lights swing sideways (direction re-normalised)
TABLE_RGBA = np.array([0.45, 0.62, 0.95, 1.0])  # multiplies the wood texture: blue-tinted table
FLOOR_RGBA = np.array([0.55, 0.85, 0.55, 1.0])  # green-tinted floor/background
WALL_RGBA = np.array([0.9, 0.7, 0.6, 1.0])
CAMERA_DPOS = np.array([0.03, -0.03, 0.02])  # metres, in the world frame
CAMERA_YAW_DEG = 3.0  # extra rotation about the world z axis


def save_visuals(model) -> dict:
    """The model's visual parameters that the shifts edit (taken once, before any shift)."""
    return {
        "light_diffuse": model.light_diffuse.copy(),
        "light_dir": model.light_dir.copy(),
        "headlight": model.vis.headlight.diffuse.copy(),
        "headlight_ambient": model.vis.headlight.ambient.copy(),
        "mat_rgba": model.mat_rgba.copy(),
        "cam_pos": model.cam_pos.copy(),
        "cam_quat": model.cam_quat.copy(),
    }


def _mat_id(model, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)


def apply_visual_shift(model, shift: VisualShift, defaults: dict, camera: str = CAMERA) -> None:
    """Sets the model's lights/materials/camera to `defaults` (save_visuals of this model), then applies `shift`."""
    s = defaults
    if s["mat_rgba"].shape != model.mat_rgba.shape or s["cam_pos"].shape != model.cam_pos.shape:
        raise SimError("apply_visual_shift: `defaults` were saved from another model")
    model.light_diffuse[:] = s["light_diffuse"]
    model.light_dir[:] = s["light_dir"]
    model.vis.headlight.diffuse[:] = s["headlight"]
    model.vis.headlight.ambient[:] = s["headlight_ambient"]
    model.mat_rgba[:] = s["mat_rgba"]
    model.cam_pos[:] = s["cam_pos"]
    model.cam_quat[:] = s["cam_quat"]
    if shift.lighting:
        model.light_diffuse[:] = LIGHT_DIFFUSE
        d = model.light_dir + LIGHT_DIR_TILT
        model.light_dir[:] = d / np.linalg.norm(d, axis=1, keepdims=True)
        model.vis.headlight.diffuse[:] = HEADLIGHT_DIFFUSE
        model.vis.headlight.ambient[:] = HEADLIGHT_AMBIENT
    if shift.table_color:
        for name, rgba in (("table_wood", TABLE_RGBA), ("basic_floor", FLOOR_RGBA), ("wall_metal", WALL_RGBA)):
            i = _mat_id(model, name)
            if i >= 0:
                model.mat_rgba[i] = rgba
    if shift.camera:
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0:
            raise SimError(f"camera {camera!r}: not in the model")
        model.cam_pos[cid] = s["cam_pos"][cid] + CAMERA_DPOS
        half = np.deg2rad(CAMERA_YAW_DEG) / 2
        yaw = np.array([np.cos(half), 0.0, 0.0, np.sin(half)])
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, yaw, s["cam_quat"][cid])
        model.cam_quat[cid] = q


# ---------------------------------------------------------------------------------------------
# Rendering


@dataclass(frozen=True)
class View:
    """The square window of the (rotated) camera frame that becomes the image, in fractions of the frame."""

    name: str
    x0: float
    y0: float
    side: float


# `workspace`: the projections of hand, object and goal positions over expert episodes of all ten tasks on
# train and eval layouts (4 each) fall in u 0.30-0.83, v 0.28-0.70 of the corner4 frame; the window adds a
# margin of >= 0.06 each side. The image then spans 1.52x fewer metres a pixel: a 4 px puck becomes 6 px.
VIEWS = {
    "full": View("full", 0.0, 0.0, 1.0),
    "workspace": View("workspace", 0.238, 0.160, 0.656),
}


def view(name: str) -> View:
    try:
        return VIEWS[name]
    except KeyError:
        raise SimError(f"view {name!r}: expected one of {', '.join(VIEWS)}") from None


class CameraRenderer:
    """Fast offscreen renderer of one camera: no shadows, no reflections, no MSAA.

    render(data) -> [size, size, 3] uint8, rotated 180 degrees (the corner cameras render upside down). A view other
    than `full` renders the frame at size / view.side and cuts the view's window out of it.
    """

    def __init__(self, model, camera: str = CAMERA, size: int = IMAGE_SIZE, rotate: bool = True,
                 view_name: str = DEFAULT_VIEW):
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise SimError(f"camera {camera!r}: not in the model")
        # MSAA and the shadow map are allocated when the GL context is made: set them first.
        model.vis.quality.offsamples = 0
        model.vis.quality.shadowsize = 0
        self.camera = camera
        self.rotate = rotate
        self.size = size
        v = view(view_name)
        full = size if v.side == 1.0 else int(round(size / v.side))
        self._x0, self._y0 = int(round(v.x0 * full)), int(round(v.y0 * full))
        if self._x0 + size > full or self._y0 + size > full:
            raise SimError(f"view {v.name!r}: window leaves the frame")
        # The offscreen buffer must hold the larger frame (Meta-World's model asks for 640 x 480 at most).
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, full)
        model.vis.global_.offheight = max(model.vis.global_.offheight, full)
        self._r = mujoco.Renderer(model, height=full, width=full)

    @property
    def scene_flags(self):
        return self._r.scene.flags

    def render(self, data) -> np.ndarray:
        self._r.update_scene(data, camera=self.camera)
        flags = self._r.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        img = self._r.render()
        if self.rotate:
            img = img[::-1, ::-1]
        img = img[self._y0:self._y0 + self.size, self._x0:self._x0 + self.size]
        return np.ascontiguousarray(img)

    def close(self) -> None:
        self._r.close()


class EpisodeEnv:
    """One task's env + renderer; reset(layout) gives the first (image, obs)."""

    def __init__(self, task: str, size: int = IMAGE_SIZE, shift: VisualShift = VisualShift(),
                 view_name: str = DEFAULT_VIEW, wrist: bool = False):
        self.task = task
        self.env = make_env(task)
        self.shift = shift
        self.max_steps = int(self.env.max_path_length)
        self.renderer = CameraRenderer(self.env.model, size=size, view_name=view_name)
        # The second camera (WRIST_CAMERA), when asked for: render_wrist().
        self.wrist = CameraRenderer(self.env.model, camera=WRIST_CAMERA, size=size, rotate=False) if wrist else None
        self._visual_defaults = save_visuals(self.env.model)

    def reset(self, layout_task) -> tuple[np.ndarray, np.ndarray]:
        self.env.set_task(layout_task)
        apply_visual_shift(self.env.model, self.shift, self._visual_defaults)
        obs, _ = self.env.reset()
        return self.renderer.render(self.env.data), obs

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(np.clip(action, -1.0, 1.0).astype(np.float32))
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray:
        return self.renderer.render(self.env.data)

    def render_wrist(self) -> np.ndarray:
        """The second camera's frame now ([size, size, 3] uint8); the env must be made with wrist=True."""
        if self.wrist is None:
            raise SimError("render_wrist: this env was made without the second camera (wrist=True)")
        return self.wrist.render(self.env.data)

    def close(self) -> None:
        self.renderer.close()
        if self.wrist is not None:
            self.wrist.close()
        self.env.close()


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0/n and n/n the bound is exactly 0 or 1 (in floats it lands a hair inside, under or over the rate itself).
    lo = 0.0 if successes == 0 else max(0.0, float(centre - half))
    hi = 1.0 if successes == n else min(1.0, float(centre + half))
    return (lo, hi)


def write_mp4(path: Path, frames: list[np.ndarray] | np.ndarray, fps: int = FPS, crf: int = 23) -> None:
    """A plain h264 mp4 (for evaluation videos)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as c:
        st = c.add_stream("libx264", rate=fps)
        h, w = frames[0].shape[:2]
        st.width, st.height, st.pix_fmt = w, h, "yuv420p"
        st.options = {"crf": str(crf)}
        for img in frames:
            for pkt in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                c.mux(pkt)
        for pkt in st.encode(None):
            c.mux(pkt)
