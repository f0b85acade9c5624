"""The shared shape of the built-in tasks: image observations, named actions, a text view of the
state and a ground-truth oracle that answers the tree's condition queries from privileged state.

Every built-in env subclasses :class:`CerlEnv` and wraps the original game (composition, not
inheritance, so gymnasium's and minigrid's own classes stay untouched):

- ``observation_space``: ``Box(0, 255, (image_size, image_size, 3), uint8)``, the rendered frame.
- ``action_space``: ``Discrete(len(action_names))``; ``action_names[i]`` is the label that the
  trees' action nodes use for action ``i``.
- ``info["text"]``: a textual description of the state (what a VLM prompt gets as game context).
- ``info["success"]``: whether the mission was accomplished (False until it is).
- ``answer(query)``: the oracle's verdict for a condition query, from the privileged state.
- Episodes stop themselves after ``max_steps`` steps (``truncated=True``), so a direct
  instantiation behaves like ``gymnasium.make``. Whether the last allowed step is also truncated
  when it terminates follows each env's reference (``truncate_terminal_step``): gymnasium's
  ``TimeLimit`` and minigrid say yes, GymCards' own envs say no.

Oracle predicates are declared with :func:`oracle_query` on methods; the class collects them into
``ORACLE`` (query text -> predicate), so the set of answerable queries is data that ``cerl-check
--env`` can read without running the env.
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar, TypeVar

from cerl_deploy.extras import require

require("tasks", "cerl_deploy.tasks.base")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from PIL import Image  # noqa: E402

from cerl_deploy import MAX_IMAGE_SIZE  # noqa: E402
from cerl_deploy.errors import CerlError, UnknownQueryError  # noqa: E402

Predicate = Callable[[Any], bool]
F = TypeVar("F", bound=Predicate)


def oracle_query(*queries: str) -> Callable[[F], F]:
    """Mark a method ``(self) -> bool`` as the oracle's predicate for one or more query texts."""

    def mark(fn: F) -> F:
        fn._oracle_queries = queries  # type: ignore[attr-defined]
        return fn

    return mark


class CerlEnv(gym.Env[np.ndarray, np.int64]):
    """Base class of the built-in tasks (see the module docstring for the contract)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 4}
    action_names: ClassVar[tuple[str, ...]] = ()
    ORACLE: ClassVar[dict[str, Predicate]] = {}
    # True: the step that reaches max_steps is truncated even when it terminates too (gymnasium's
    # TimeLimit, minigrid); False: only when it does not terminate (GymCards' NumberLine).
    truncate_terminal_step: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        oracle: dict[str, Predicate] = {}
        for klass in reversed(cls.__mro__):
            for attr in vars(klass).values():
                for query in getattr(attr, "_oracle_queries", ()):
                    oracle[query] = attr
        cls.ORACLE = oracle

    def __init__(self, image_size: int = 128, max_steps: int = 100, render_mode: str | None = "rgb_array"):
        if not 8 <= image_size <= MAX_IMAGE_SIZE:
            raise CerlError(f"image_size must be from 8 to {MAX_IMAGE_SIZE}, got {image_size}")
        if render_mode not in (None, "rgb_array"):
            raise CerlError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.image_size = int(image_size)
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        self.action_space = spaces.Discrete(len(self.action_names))
        self.step_count = 0
        self._frame: np.ndarray | None = None

    # --- what subclasses implement -------------------------------------------------------------
    def _reset_game(self) -> None:
        """Start a new game, drawing all randomness from ``self.np_random``."""
        raise NotImplementedError

    def _step_game(self, action: int) -> tuple[float, bool]:
        """Apply ``action``; return ``(reward, terminated)``."""
        raise NotImplementedError

    def _draw(self) -> np.ndarray:
        """The current frame as HxWx3 uint8 at the game's native resolution."""
        raise NotImplementedError

    def describe(self) -> str:
        """A textual description of the state, in the spirit of the paper's expert prompts."""
        raise NotImplementedError

    def is_success(self) -> bool:
        """Whether the mission has been accomplished."""
        raise NotImplementedError

    # --- the gymnasium API ---------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.step_count = 0
        self._reset_game()
        return self._observe(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise CerlError(f"{type(self).__name__}: invalid action {action!r}, expected 0..{self.action_space.n - 1}")
        reward, terminated = self._step_game(int(action))
        self.step_count += 1
        truncated = self.step_count >= self.max_steps and (self.truncate_terminal_step or not terminated)
        return self._observe(), float(reward), bool(terminated), bool(truncated), self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        if self._frame is None:
            self._observe()
        return self._frame

    # --- oracle and labels ---------------------------------------------------------------------
    def answer(self, query: str) -> bool:
        """The oracle's verdict for ``query`` in the current state."""
        try:
            predicate = self.ORACLE[query]
        except KeyError:
            raise UnknownQueryError(f"{type(self).__name__}'s oracle cannot answer the query {query!r}") from None
        return bool(predicate(self))

    @classmethod
    def action_index(cls, label: str) -> int:
        """The action index of a tree's action label."""
        try:
            return cls.action_names.index(label)
        except ValueError:
            raise CerlError(f"{cls.__name__} has no action {label!r}; its actions are {list(cls.action_names)}") from None

    # --- helpers -------------------------------------------------------------------------------
    def _observe(self) -> np.ndarray:
        self._frame = resize_frame(self._draw(), self.image_size)
        return self._frame

    def _info(self) -> dict[str, Any]:
        return {"text": self.describe(), "success": self.is_success()}


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """Resize an HxWx3 uint8 frame to ``size`` x ``size`` (box filter: area-averaging downscale)."""
    if frame.shape[0] == size and frame.shape[1] == size:
        return np.ascontiguousarray(frame, dtype=np.uint8)
    image = Image.fromarray(frame).resize((size, size), Image.Resampling.BOX)
    return np.array(image, dtype=np.uint8)
