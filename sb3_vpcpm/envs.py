"""DeepMind Control pixel environments with the paper's observation settings.

The observation is a stack of ``frame_stack`` RGB frames, channels first (``3 * frame_stack, H, W``,
``uint8``), the newest frame last. ``info["state"]`` holds the flattened proprioceptive vector of
dm_control (what state-based SAC sees) and ``info["env_steps"]`` counts environment steps in the
episode, action repeat included.
"""

from __future__ import annotations

import ctypes.util
import os
import warnings
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_vpcpm.errors import InvalidArgumentError, RenderingError
from sb3_vpcpm.settings import default_action_repeat

#: The six DMC tasks of the paper (PlaNet benchmark), ``(domain, task)``.
PAPER_TASKS: tuple[tuple[str, str], ...] = (
    ("cartpole", "swingup"),
    ("reacher", "easy"),
    ("cheetah", "run"),
    ("finger", "spin"),
    ("walker", "walk"),
    ("ball_in_cup", "catch"),
)
#: Unseen tasks of the same domains used for transfer (Table 3 of the paper).
TRANSFER_TASKS: tuple[tuple[str, str], ...] = (
    ("cartpole", "balance"),
    ("cartpole", "balance_sparse"),
    ("cartpole", "swingup_sparse"),
    ("walker", "stand"),
    ("reacher", "hard"),
)
#: Every task of ``dm_control.suite`` (checked against ``suite.ALL_TASKS`` by the tests). Kept here so
#: that ``import sb3_vpcpm`` can register gymnasium ids without importing dm_control and OpenGL.
SUITE_TASKS: tuple[tuple[str, str], ...] = (
    ("acrobot", "swingup"), ("acrobot", "swingup_sparse"), ("ball_in_cup", "catch"),
    ("cartpole", "balance"), ("cartpole", "balance_sparse"), ("cartpole", "swingup"),
    ("cartpole", "swingup_sparse"), ("cartpole", "three_poles"), ("cartpole", "two_poles"),
    ("cheetah", "run"), ("dog", "fetch"), ("dog", "run"), ("dog", "stand"), ("dog", "trot"),
    ("dog", "walk"), ("finger", "spin"), ("finger", "turn_easy"), ("finger", "turn_hard"),
    ("fish", "swim"), ("fish", "upright"), ("hopper", "hop"), ("hopper", "stand"),
    ("humanoid", "run"), ("humanoid", "run_pure_state"), ("humanoid", "stand"), ("humanoid", "walk"),
    ("humanoid_CMU", "run"), ("humanoid_CMU", "stand"), ("humanoid_CMU", "walk"),
    ("lqr", "lqr_2_1"), ("lqr", "lqr_6_2"), ("manipulator", "bring_ball"), ("manipulator", "bring_peg"),
    ("manipulator", "insert_ball"), ("manipulator", "insert_peg"), ("pendulum", "swingup"),
    ("point_mass", "easy"), ("point_mass", "hard"), ("quadruped", "escape"), ("quadruped", "fetch"),
    ("quadruped", "run"), ("quadruped", "walk"), ("reacher", "easy"), ("reacher", "hard"),
    ("stacker", "stack_2"), ("stacker", "stack_4"), ("swimmer", "swimmer15"), ("swimmer", "swimmer6"),
    ("walker", "run"), ("walker", "stand"), ("walker", "walk"),
)

#: Camera 0 for the paper's domains; quadruped's useful view is camera 2.
_CAMERA_ID = {"quadruped": 2}
RENDER_PROFILES = ("paper", "fast")
#: Largest rendered frame accepted (the paper renders 84 and 100; 1024 px frames are already 3 MB each).
MAX_IMAGE_SIZE = 1024

_GL_PACKAGES = (
    "No OpenGL backend could render. Install one and/or set MUJOCO_GL:\n"
    "  EGL (recommended, GPU or Mesa software):  apt-get install libegl1 libgl1 libgles2   -> MUJOCO_GL=egl\n"
    "  OSMesa (pure software):                   apt-get install libosmesa6               -> MUJOCO_GL=osmesa\n"
    "On Ubuntu/Debian the Mesa packages are libegl-mesa0 / libosmesa6."
)


def default_camera_id(domain: str) -> int:
    """Camera used to render a domain: 0, except 2 for quadruped."""
    return _CAMERA_ID.get(domain, 0)


def env_id(domain: str, task: str) -> str:
    """Gymnasium id registered for a task, e.g. ``VPCPM/cartpole-swingup-v0``."""
    return f"VPCPM/{domain}-{task}-v0"


def parse_task(name: str) -> tuple[str, str]:
    """Split ``"ball_in_cup-catch"`` (or ``"ball_in_cup_catch"``) into ``("ball_in_cup", "catch")``.

    :raises ValueError: when the name matches no dm_control suite task.
    """
    for domain, task in SUITE_TASKS:
        if name in (f"{domain}-{task}", f"{domain}_{task}", env_id(domain, task)):
            return domain, task
    valid = ", ".join(f"{d}-{t}" for d, t in SUITE_TASKS)
    raise InvalidArgumentError(f"Unknown task {name!r}. Valid tasks are 'DOMAIN-TASK' with one of: {valid}")


@dataclass(frozen=True)
class PixelSpec:
    """Everything that determines what a pixel observation looks like.

    Datasets and encoder artifacts record it so that a mismatch can be refused later.
    """

    domain: str
    task: str
    image_size: int
    frame_stack: int
    action_repeat: int
    camera_id: int
    render_profile: str

    @property
    def observation_shape(self) -> tuple[int, int, int]:
        return (3 * self.frame_stack, self.image_size, self.image_size)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def pixel_spec_of(env: Any) -> PixelSpec | None:
    """The :class:`PixelSpec` of a DMC pixel env, a wrapped one or an SB3 ``VecEnv`` of them (None otherwise)."""
    from stable_baselines3.common.vec_env import VecEnv

    if isinstance(env, VecEnv):
        try:
            spec = env.get_attr("pixel_spec", indices=[0])[0]
        except AttributeError:
            return None
    else:
        spec = getattr(getattr(env, "unwrapped", env), "pixel_spec", None)
    return spec if isinstance(spec, PixelSpec) else None


def check_env_spec(env: Any, wanted: Mapping[str, Any], what: str) -> None:
    """Refuse an env that renders or steps otherwise than ``wanted`` (a :class:`PixelSpec`'s fields, all or some):
    the same spaces, but another action repeat, image size, frame stack, camera or render profile. Another task
    (or domain) only warns: it may be meant. Envs without a pixel spec are not checked.

    :param env: the env (gymnasium or SB3 ``VecEnv``)
    :param wanted: the fields to match, e.g. an agent's recorded ``pixel_spec``
    :param what: what wants them, for the message (e.g. "the agent at models/agents/...")
    :raises ValueError: naming the fields that differ and the ``make_dmc_env(...)`` call that makes the right env
    """
    spec = pixel_spec_of(env) if env is not None else None
    if spec is None:
        return
    differ = {key: value for key, value in spec.to_dict().items() if key in wanted and wanted[key] != value}
    if differ.keys() - {"domain", "task"}:
        domain, task = wanted.get("domain", spec.domain), wanted.get("task", spec.task)
        options = ", ".join(f"{key}={wanted[key]!r}" for key in ("image_size", "frame_stack", "action_repeat",
                                                                 "camera_id", "render_profile") if key in wanted)
        raise InvalidArgumentError(
            "The env has " + ", ".join(f"{key}={value!r} ({what} has {wanted[key]!r})" for key, value in differ.items()
                                       if key not in ("domain", "task"))
            + f": it renders or steps otherwise. Make the env with sb3_vpcpm.make_dmc_env({domain!r}, {task!r}, "
            f"{options}).")
    if differ:
        warnings.warn(f"{what[:1].upper()}{what[1:]} was trained on {wanted.get('domain', spec.domain)}-"
                      f"{wanted.get('task', spec.task)}, the env is {spec.domain}-{spec.task}: it continues on another "
                      "task.", UserWarning, stacklevel=3)


def select_gl_backend() -> None:
    """Pick an OpenGL backend for MuJoCo when ``MUJOCO_GL`` is unset: EGL, then OSMesa.

    dm_control reads ``MUJOCO_GL`` once, when it is first imported, so this runs before that import.
    """
    if os.environ.get("MUJOCO_GL"):
        return
    for backend, library in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(library) is not None:
            os.environ["MUJOCO_GL"] = backend
            if backend == "osmesa":
                os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
            return
    raise RenderingError(_GL_PACKAGES)


def _validate(domain: str, task: str, image_size: int, frame_stack: int, action_repeat: int | None,
              render_profile: str) -> None:
    domains = sorted({d for d, _ in SUITE_TASKS})
    if domain not in domains:
        raise InvalidArgumentError(f"Unknown dm_control domain {domain!r}. Valid domains: {', '.join(domains)}")
    tasks = [t for d, t in SUITE_TASKS if d == domain]
    if task not in tasks:
        raise InvalidArgumentError(f"Unknown task {task!r} for domain {domain!r}. Valid tasks: {', '.join(tasks)}")
    if not isinstance(image_size, (int, np.integer)) or not 16 <= image_size <= MAX_IMAGE_SIZE:
        raise InvalidArgumentError(f"image_size must be an integer in [16, {MAX_IMAGE_SIZE}], got {image_size!r}")
    if not isinstance(frame_stack, (int, np.integer)) or frame_stack < 1:
        raise InvalidArgumentError(f"frame_stack must be an integer >= 1, got {frame_stack!r}")
    if action_repeat is not None and (not isinstance(action_repeat, (int, np.integer)) or action_repeat < 1):
        raise InvalidArgumentError(
            f"action_repeat must be an integer >= 1 or None (paper default), got {action_repeat!r}")
    if render_profile not in RENDER_PROFILES:
        raise InvalidArgumentError(f"render_profile must be one of {RENDER_PROFILES}, got {render_profile!r}")


class DMCPixelEnv(gym.Env):
    """A dm_control suite task seen through stacked pixel frames.

    Built on shimmy's ``DmControlCompatibilityV0`` (dm_env -> gymnasium conversion and seeding), with
    action repeat, rendering and frame stacking done here so that only the last of the repeated
    physics steps is rendered.

    :param domain: dm_control domain, e.g. ``"cartpole"``
    :param task: task of that domain, e.g. ``"swingup"``
    :param seed: seed of the task's random state (initial states); ``reset(seed=...)`` overrides it
    :param image_size: height and width of each rendered frame
    :param frame_stack: number of stacked RGB frames
    :param action_repeat: physics control steps per agent step; None for the paper's per-domain default
    :param camera_id: dm_control camera; None for the domain's default (0, quadruped 2)
    :param render_profile: ``"paper"`` for dm_control's default rendering, ``"fast"`` for shadows,
        reflections and multisampling off and an offscreen buffer the size of the image
    :param render_mode: ``"rgb_array"`` to let ``render()`` return the newest frame (H, W, 3)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        domain: str,
        task: str,
        *,
        seed: int | None = None,
        image_size: int = 84,
        frame_stack: int = 3,
        action_repeat: int | None = None,
        camera_id: int | None = None,
        render_profile: str = "paper",
        render_mode: str | None = None,
    ) -> None:
        _validate(domain, task, image_size, frame_stack, action_repeat, render_profile)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidArgumentError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.pixel_spec = PixelSpec(
            domain=domain,
            task=task,
            image_size=int(image_size),
            frame_stack=int(frame_stack),
            action_repeat=int(action_repeat or default_action_repeat(domain)),
            camera_id=int(default_camera_id(domain) if camera_id is None else camera_id),
            render_profile=render_profile,
        )
        self.render_mode = render_mode
        self._dmc = _make_shimmy_env(domain, task, seed)
        self._configure_rendering()
        self.metadata = {**self.metadata, "render_fps": round(1.0 / (self._dmc.dt * self.pixel_spec.action_repeat))}

        spec = self.pixel_spec
        self.observation_space = spaces.Box(0, 255, spec.observation_shape, dtype=np.uint8)
        n_actions = self._dmc.action_space.shape[0]
        self.action_space = spaces.Box(-1.0, 1.0, (n_actions,), dtype=np.float32)
        self._frames: deque[np.ndarray] = deque(maxlen=spec.frame_stack)
        self._env_steps = 0
        self._pending_seed = seed

    # ------------------------------------------------------------------ rendering
    def _configure_rendering(self) -> None:
        spec = self.pixel_spec
        self._render_flags: dict[str, bool] = {}
        self._camera: tuple[Any, Any] | None = None  # (physics, its dm_control Camera), made at the first render
        if spec.render_profile == "fast":
            # Must happen before the first render: the offscreen buffer is allocated with the context.
            vis = self._dmc.physics.model.vis
            vis.global_.offwidth = spec.image_size
            vis.global_.offheight = spec.image_size
            vis.quality.offsamples = 0
            self._render_flags = {"shadow": False, "reflection": False}

    def _render_camera(self) -> Any:
        """One dm_control ``Camera`` for every frame (``physics.render`` builds and frees one, with its scene, each
        call: 60% of a fast-profile frame's render time, docs/performance.md). A physics object replaced under the
        env gets a new one."""
        physics = self._dmc.physics
        if self._camera is None or self._camera[0] is not physics:
            from dm_control.mujoco import Camera

            self._free_camera()
            spec = self.pixel_spec
            self._camera = (physics, Camera(physics, height=spec.image_size, width=spec.image_size,
                                            camera_id=spec.camera_id))
        return self._camera[1]

    def _free_camera(self) -> None:
        if self._camera is not None:
            self._camera[1]._scene.free()  # as physics.render does with its own
            self._camera = None

    def _render_frame(self) -> np.ndarray:
        try:
            frame = self._render_camera().render(render_flag_overrides=dict(self._render_flags))
        except Exception as exc:  # the GL loaders raise a zoo of types
            if "gl" in type(exc).__module__.lower() or "context" in str(exc).lower():
                raise RenderingError(f"{_GL_PACKAGES}\nMUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {exc}") from exc
            raise
        # a copy: the camera renders every frame into the same buffer, and frame is a view of it
        return np.array(frame.transpose(2, 0, 1), order="C", copy=True)

    def _observation(self) -> np.ndarray:
        return np.concatenate(self._frames, axis=0)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if not self._frames:
            raise gym.error.ResetNeeded("Call reset() before render().")
        return self._frames[-1].transpose(1, 2, 0).copy()

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        else:
            self._pending_seed = None
        state, _ = self._dmc.reset(seed=seed)
        if seed is not None:
            self.action_space.seed(seed)
        self._env_steps = 0
        frame = self._render_frame()
        self._frames.clear()
        for _ in range(self.pixel_spec.frame_stack):
            self._frames.append(frame)
        return self._observation(), self._info(state)

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise InvalidArgumentError(f"Expected an action of shape {self.action_space.shape}, got {action.shape}")
        total_reward = 0.0
        terminated = truncated = False
        for _ in range(self.pixel_spec.action_repeat):
            state, reward, terminated, truncated, _ = self._dmc.step(action)
            total_reward += float(reward)
            self._env_steps += 1
            if terminated or truncated:
                break
        self._frames.append(self._render_frame())
        return self._observation(), total_reward, terminated, truncated, self._info(state)

    def _info(self, state: dict[str, np.ndarray]) -> dict[str, Any]:
        flat = np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in state.values()])
        return {"state": flat, "env_steps": self._env_steps}

    def close(self) -> None:
        if getattr(self, "_dmc", None) is not None:
            self._free_camera()
            self._dmc.close()
            self._dmc = None


def _make_shimmy_env(domain: str, task: str, seed: int | None):
    select_gl_backend()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # glfw complains about DISPLAY when imported headless
        from dm_control import suite
        from shimmy.dm_control_compatibility import DmControlCompatibilityV0

    return DmControlCompatibilityV0(suite.load(domain, task, task_kwargs={"random": seed}))


def make_dmc_env(
    domain: str,
    task: str,
    *,
    seed: int | None = None,
    image_size: int = 84,
    frame_stack: int = 3,
    action_repeat: int | None = None,
    camera_id: int | None = None,
    render_profile: str = "paper",
    render_mode: str | None = None,
) -> gym.Env:
    """Create a DMC pixel environment (see :class:`DMCPixelEnv` for the arguments).

    The env comes from ``gymnasium.make`` (order enforcing and passive checker wrappers); the
    :class:`DMCPixelEnv` and its ``pixel_spec`` are at ``env.unwrapped``.
    ``make_dmc_env("cartpole", "swingup")`` gives 9x84x84 uint8 observations, action repeat 8, episodes of
    125 agent steps (1000 environment steps) that end with ``truncated=True``.
    """
    _validate(domain, task, image_size, frame_stack, action_repeat, render_profile)
    register_envs()
    # Through gymnasium.make so the env has a spec (its kwargs record every observation setting).
    return gym.make(
        env_id(domain, task),
        seed=seed,
        image_size=image_size,
        frame_stack=frame_stack,
        action_repeat=action_repeat,
        camera_id=camera_id,
        render_profile=render_profile,
        render_mode=render_mode,
    )


def make_dmc_vec_env(
    domain: str,
    task: str,
    n_envs: int = 1,
    *,
    seed: int = 0,
    vec_env_cls: type | None = None,
    monitor_dir: str | None = None,
    **env_kwargs: Any,
):
    """Create ``n_envs`` DMC pixel environments in an SB3 ``VecEnv``, each wrapped in a ``Monitor``.

    Env ``i`` is seeded with ``seed + i``. ``vec_env_cls`` is ``DummyVecEnv`` by default; pass
    ``SubprocVecEnv`` for parallel rendering. ``env_kwargs`` go to :func:`make_dmc_env`.
    """
    from stable_baselines3.common.env_util import make_vec_env

    if n_envs < 1:
        raise InvalidArgumentError(f"n_envs must be >= 1, got {n_envs}")
    _validate(domain, task, env_kwargs.get("image_size", 84), env_kwargs.get("frame_stack", 3),
              env_kwargs.get("action_repeat"), env_kwargs.get("render_profile", "paper"))
    select_gl_backend()  # so subprocesses inherit the choice
    return make_vec_env(
        _EnvFactory(domain, task, env_kwargs),
        n_envs=n_envs,
        seed=seed,
        vec_env_cls=vec_env_cls,
        monitor_dir=monitor_dir,
    )


class _EnvFactory:
    """A picklable env constructor (SubprocVecEnv with ``spawn`` cannot pickle lambdas)."""

    def __init__(self, domain: str, task: str, env_kwargs: dict[str, Any]) -> None:
        self.domain, self.task, self.env_kwargs = domain, task, dict(env_kwargs)

    def __call__(self) -> gym.Env:
        return make_dmc_env(self.domain, self.task, **self.env_kwargs)


def register_envs() -> None:
    """Register ``VPCPM/<domain>-<task>-v0`` for every dm_control suite task (idempotent)."""
    for domain, task in SUITE_TASKS:
        name = env_id(domain, task)
        if name in gym.registry:
            continue
        gym.register(
            id=name,
            entry_point="sb3_vpcpm.envs:DMCPixelEnv",
            kwargs={"domain": domain, "task": task},
            # DMCPixelEnv ends episodes itself (dm_control's time limit), so no TimeLimit wrapper.
            max_episode_steps=None,
            disable_env_checker=False,
        )


def check_env(task: str, steps: int = 200, *, image_size: int = 84, render_profile: str = "fast",
              seed: int = 0) -> dict[str, Any]:
    """Smoke-test a DMC pixel env (``sb3-vpcpm check-env``): random actions, speed, episode returns.

    :param task: ``DOMAIN-TASK``
    :param steps: agent steps with uniform random actions
    :param image_size: rendered size
    :param render_profile: ``"paper"`` or ``"fast"``
    :param seed: seed of the env and of the actions
    :return: ``{"observation": last observation, "pixel_spec": dict, "steps_per_s": float, "returns": [...]}``
    """
    import time

    domain, task_name = parse_task(task)
    env = make_dmc_env(domain, task_name, seed=seed, image_size=image_size, render_profile=render_profile)
    try:
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        returns, total, start = [], 0.0, time.perf_counter()
        for _ in range(steps):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            if terminated or truncated:
                returns.append(total)
                total = 0.0
                obs, _ = env.reset()
        elapsed = time.perf_counter() - start
        return {"observation": obs, "pixel_spec": env.unwrapped.pixel_spec.to_dict(),
                "action_shape": env.action_space.shape, "steps_per_s": steps / elapsed if elapsed else 0.0,
                "returns": returns}
    finally:
        env.close()
