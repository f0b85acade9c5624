"""Any gymnasium env as a CERL task: ``--env`` with a registered id or an entry point.

``--env`` takes a built-in name (``frozenlake-4x4``), a registered gymnasium id (``CartPole-v1``,
or an id a user's package registers), or an entry point ``module:Class`` / ``module:factory``
importable from the working folder or ``PYTHONPATH``, called with ``--env-kwargs JSON``.
:class:`CustomEnv` wraps the user's env so that it presents what a built-in
:class:`~cerl_deploy.tasks.base.CerlEnv` does, and training, ``cerl-run`` and ``cerl-check`` use it
unchanged:

- **Image**: from the observation (a uint8 ``[H, W, 3]`` Box; RGBA drops alpha, grey repeats), a
  ``Dict`` observation's key ``--obs-key`` (found alone when exactly one entry is an image), or
  ``render()`` with ``--image-from render`` (the env is made with ``render_mode="rgb_array"``).
  Every frame is resized to ``image_size`` x ``image_size`` by
  :func:`cerl_deploy.frames.resize_image` (area averaging), the same function that resizes
  recorded frames and camera frames at deployment.
- **Actions**: the env's action space must be ``Discrete``. A tree's action label maps to an env
  action by the env's own ``action_names`` (label ``i`` = action ``start + i``) or by
  ``--action-map left=0,right=1`` (or a JSON file ``{"left": 0, ...}``), which wins. A mapping to
  an action the env does not have fails when the env is made; a label the mapping lacks fails in
  :meth:`CustomEnv.action_index` (``cerl-check --env`` reports both).
- **Success**: ``info[SUCCESS_KEY]`` (``--success-key``, default ``success``) when the env's info
  has that key; otherwise an episode succeeds when its final step has a positive reward.
- **Oracle**: ``--oracle module:function`` (:mod:`cerl_deploy.experts.user_oracle`); without one, the
  env's own ``answer(query)`` method, if it has one.
- **Text**: ``info["text"]`` for VLM prompts: the env's ``info["text"]``, else its ``describe()``,
  else empty.
- **Time limit**: ``--max-steps`` truncates; without it, an env with no time limit of its own
  (no ``spec.max_episode_steps``) stops after 100 steps, as the built-in ones do.

The options are parsed and held by :mod:`cerl_deploy.tasks.env_spec` (gymnasium-free).
"""

from __future__ import annotations

import inspect
import json
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cerl_deploy.tasks.env_spec import DEFAULT_MAX_STEPS, EnvSpec, spec_of
from cerl_deploy.errors import CerlError, UnknownQueryError
from cerl_deploy.frames import resize_image
from cerl_deploy.experts.user_oracle import AnyQuery, UserOracle, import_object, load_oracle


def make_custom_env(name: str, image_size: int = 128, render_mode: str | None = "rgb_array", **kwargs: Any) -> "CustomEnv":
    """The adapter for ``name`` with its registered options (what ``make_env`` calls for own envs)."""
    if kwargs:
        raise CerlError(f"{name}: unexpected settings {sorted(kwargs)} (own envs take --env-kwargs)")
    return CustomEnv(spec_of(name), image_size=image_size)


# --- the adapter ---------------------------------------------------------------------------------


class CustomEnv(gym.Env):
    """A user's env seen as a CERL task (the contract is in the module docstring)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, settings: EnvSpec, image_size: int = 128):
        if image_size < 8:
            raise CerlError(f"image_size must be at least 8, got {image_size}")
        self.settings = settings
        self.name = settings.env
        self.image_size = int(image_size)
        self.render_mode = "rgb_array"
        self.inner = _construct(settings)
        self.game = getattr(self.inner, "unwrapped", self.inner)
        space = self.inner.action_space
        if not isinstance(space, spaces.Discrete):
            raise CerlError(f"env {self.name!r}: its action space is {space}; CERL trees need a Discrete one")
        self._start, self._n = int(space.start), int(space.n)
        self._actions = self._action_table(settings.action_map)
        self.action_names = tuple(self._actions)
        self.action_space = spaces.Discrete(self._n)
        self.observation_space = spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        self.oracle: UserOracle | None = load_oracle(settings.oracle) if settings.oracle else None
        self.ORACLE = self._oracle_queries()
        limit = getattr(getattr(self.inner, "spec", None), "max_episode_steps", None)
        self.max_steps = settings.max_steps or (None if limit else DEFAULT_MAX_STEPS)
        self.step_count = 0
        self.last_obs: Any = None
        self.last_info: dict = {}
        self._frame: np.ndarray | None = None

    # --- the mapping of action labels ---------------------------------------------------------
    def _action_table(self, action_map: dict[str, int] | None) -> dict[str, int]:
        if action_map is None:
            names = getattr(self.game, "action_names", None)
            if names is None:
                return {}
            action_map = {str(label): self._start + i for i, label in enumerate(names)}
        valid = range(self._start, self._start + self._n)
        for label, action in action_map.items():
            if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or action not in valid:
                raise CerlError(f"--action-map: {label}={action!r} is not an action of {self.name!r} "
                                f"(its actions are {valid.start}..{valid.stop - 1})")
        return {label: int(action) - self._start for label, action in action_map.items()}

    def action_index(self, label: str) -> int:
        """The action index (``0..n-1``) of a tree's action label."""
        if not self._actions:
            raise CerlError(f"env {self.name!r} has no action_names: map the tree's action labels with "
                            f"--action-map {label}=0,... (or a JSON file)")
        try:
            return self._actions[label]
        except KeyError:
            raise CerlError(f"env {self.name!r} has no action {label!r}; its actions are {list(self._actions)}") from None

    # --- the oracle -----------------------------------------------------------------------------
    def _oracle_queries(self):
        if self.oracle is not None:
            return self.oracle.queries
        own = getattr(self.game, "ORACLE", None)
        if own is not None:
            return own
        return AnyQuery() if callable(getattr(self.game, "answer", None)) else frozenset()

    def answer(self, query: str) -> bool:
        """The ground truth for ``query`` in the current state (``--oracle``, or the env's ``answer``)."""
        if self.oracle is not None:
            return self.oracle(self.game, self.last_obs, self.last_info, query)
        own: Callable[[str], Any] | None = getattr(self.game, "answer", None)
        if own is None:
            raise UnknownQueryError(f"env {self.name!r} has no oracle for {query!r}: pass --oracle module:function")
        return UserOracle(lambda env, obs, info, q: own(q), f"{self.name}.answer")(self.game, None, {}, query)

    def describe(self) -> str:
        text = self.last_info.get("text") if isinstance(self.last_info, dict) else None
        if isinstance(text, str):
            return text
        own = getattr(self.game, "describe", None)
        return str(own()) if callable(own) else ""

    # --- the gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.step_count = 0
        obs, info = self.inner.reset(seed=seed, options=options)
        self._remember(obs, info)
        return self._frame, self._info(False, 0.0, False)

    def step(self, action):
        if not self.action_space.contains(action):
            raise CerlError(f"{self.name}: invalid action {action!r}, expected 0..{self._n - 1}")
        obs, reward, terminated, truncated, info = self.inner.step(int(action) + self._start)
        self.step_count += 1
        truncated = bool(truncated) or (not terminated and self.max_steps is not None and self.step_count >= self.max_steps)
        self._remember(obs, info)
        done = bool(terminated) or truncated
        return self._frame, float(reward), bool(terminated), truncated, self._info(done, float(reward), True)

    def render(self) -> np.ndarray | None:
        return self._frame

    def close(self) -> None:
        self.inner.close()

    # --- helpers --------------------------------------------------------------------------------
    def _remember(self, obs: Any, info: Any) -> None:
        self.last_obs, self.last_info = obs, dict(info) if isinstance(info, dict) else {}
        raw = self.inner.render() if self.settings.image_from == "render" else obs
        self.camera_frame = self._extract_image(raw)
        """The image at the env's own size, before the resize (what a recorder saves)."""
        self._frame = resize_image(self.camera_frame, self.image_size)

    def _extract_image(self, raw: Any) -> np.ndarray:
        key = self.settings.obs_key
        source = "render()" if self.settings.image_from == "render" else "the observation"
        if self.settings.image_from == "obs" and isinstance(raw, dict):
            if key is None:
                images = [k for k, v in raw.items() if as_image(v) is not None]
                if len(images) != 1:
                    raise CerlError(f"env {self.name!r}: the observation is a dict with keys {sorted(map(str, raw))}; "
                                    f"choose the image with --obs-key KEY" + ("" if images else " (none is a uint8 [H, W, 3] array)"))
                key = images[0]
            if key not in raw:
                raise CerlError(f"env {self.name!r}: --obs-key {key!r} is not in the observation "
                                f"(its keys: {sorted(map(str, raw))})")
            raw, source = raw[key], f"observation[{key!r}]"
        elif key is not None and self.settings.image_from == "obs":
            raise CerlError(f"env {self.name!r}: --obs-key {key!r} needs a Dict observation, got {type(raw).__name__}")
        image = as_image(raw)
        if image is None:
            got = f"{raw.dtype} {raw.shape}" if isinstance(raw, np.ndarray) else type(raw).__name__
            hint = ("make the env with render_mode='rgb_array' support" if self.settings.image_from == "render"
                    else "pass --obs-key KEY for a Dict observation or --image-from render")
            raise CerlError(f"env {self.name!r}: {source} holds no image (got {got}, expected uint8 [H, W, 3]); {hint}")
        return image

    def _info(self, done: bool, reward: float, stepped: bool) -> dict[str, Any]:
        key = self.settings.success_key
        if key in self.last_info:
            success = bool(self.last_info[key])
        else:
            success = stepped and done and reward > 0
        return {"text": self.describe(), "success": success}


def as_image(value: Any) -> np.ndarray | None:
    """``value`` as uint8 ``[H, W, 3]`` (RGBA loses alpha, grey is repeated), or ``None``."""
    if not isinstance(value, np.ndarray) or value.dtype != np.uint8:
        return None
    if value.ndim == 2:
        value = value[..., None]
    if value.ndim != 3 or value.shape[2] not in (1, 3, 4) or min(value.shape[:2]) < 1:
        return None
    if value.shape[2] == 1:
        return np.repeat(value, 3, axis=2)
    return value[..., :3]


def _construct(settings: EnvSpec) -> gym.Env:
    kwargs = dict(settings.env_kwargs)
    if settings.image_from == "render":
        kwargs.setdefault("render_mode", "rgb_array")
    name = settings.env
    if name in gym.registry:
        try:
            return gym.make(name, disable_env_checker=True, **kwargs)
        except CerlError:
            raise
        except Exception as exc:
            raise CerlError(f"env {name!r}: gymnasium.make failed ({type(exc).__name__}: {exc})") from None
    if ":" not in name:
        raise CerlError(f"unknown environment {name!r}: not a built-in task, not a registered gymnasium id, and "
                        "not an entry point module:Class")
    creator = import_object(name, "--env")
    if "render_mode" in kwargs and not _accepts(creator, "render_mode"):
        kwargs.pop("render_mode")
    try:
        env = creator(**kwargs)
    except CerlError:
        raise
    except Exception as exc:
        raise CerlError(f"env {name!r}: calling it with --env-kwargs {json.dumps(settings.env_kwargs)} failed "
                        f"({type(exc).__name__}: {exc})") from None
    if not callable(getattr(env, "reset", None)) or not callable(getattr(env, "step", None)):
        raise CerlError(f"env {name!r}: made a {type(env).__name__}, not a gymnasium env (no reset/step)")
    return env


def _accepts(creator: Any, parameter: str) -> bool:
    try:
        params = inspect.signature(creator).parameters.values()
    except (TypeError, ValueError):
        return True
    return any(p.name == parameter or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


# --- options of the CLIs ---------------------------------------------------------------------------
