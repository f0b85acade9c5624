"""BabyAI GoTo and PickUp with one object in one room: the paper's BabyAIText tasks, on upstream minigrid.

The paper ran BALROG's BabyAI-Text: ``BabyAI-MixedTrainLocal-v0`` with ``num_dists=0``, its goto
and pickup missions, from a minigrid fork with text observations (BALROG's
``balrog/environments/babyai_text/babyai_env.py`` and ``balrog/config/config.yaml``; the level is
``Level_MixedTrainLocal`` in BartekCupial/Minigrid's ``minigrid/envs/babyai/mixed_seq_levels.py``).
Here that level is rebuilt in the project on top of minigrid 3.x's BabyAI core (``RoomGridLevel``
and its instruction verifier), with the fork's random draws in the fork's order, so a level seed
gives the same room as BALROG's; the text observation is rebuilt in BabyAI-Text's wording, and
the oracle answers the trees' queries from the level's privileged state.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from minigrid.core.actions import Actions
from minigrid.core.constants import DIR_TO_VEC
from minigrid.core.world_object import WorldObj
from minigrid.envs.babyai.core.roomgrid_level import RoomGridLevel
from minigrid.envs.babyai.core.verifier import GoToInstr, ObjDesc, PickupInstr

from cerl_deploy.tasks.base import CerlEnv, oracle_query
from cerl_deploy.errors import CerlError

MISSIONS = ("goto", "pickup")
# MixedTrainLocal holds these (color, type) pairs out of its training missions, for BabyAI-Text's
# test of generalisation (its other held-out phrases, "red door" and "grey door", name doors).
HELD_OUT = (("yellow", "box"), ("red", "key"), ("green", "ball"))
ROOM_SIZE = 8  # walls included: a 6x6 floor
DIRECTION_NAMES = ("East", "South", "West", "North")  # minigrid's agent_dir 0..3
VIEW = 7  # minigrid's egocentric view: VIEW x VIEW cells, the agent at (VIEW // 2, VIEW - 1)
PLAN_ACTIONS = (Actions.left, Actions.right, Actions.forward)
DIR_VECS = tuple((int(dx), int(dy)) for dx, dy in DIR_TO_VEC)  # (dx, dy) of agent_dir 0..3, as ints
View = dict[tuple[int, int], WorldObj | None]  # (steps right, steps forward) -> a visible cell

TARGET_AHEAD = (
    "Is the target object located somewhere in front of the agent (not 0 steps forward), possibly with a few "
    "steps left or right relative to its facing direction? (e.g., x steps left/right and y steps forward)?")
FRONT_CLEAR = ("Is the cell one step ahead of the agent clear (i.e., no object listed at that position in "
               "'Visible Objects')?")
TARGET_LEFT = ("Is the target object located to the agent's left side (0~90 degrees counterclockwise) from its "
               "current facing direction?")
TARGET_RIGHT = ("Is the target object located to the agent's right side (0~90 degrees clockwise) from its "
                "current facing direction?")
TARGET_IN_FRONT = "Is the target object located in the cell directly in front of the agent?"
EXPLORE_LEFT = ("Is turning left (90 degrees counterclockwise, possibly multiple times) required among the "
                "possible actions to reach the target object?")
EXPLORE_RIGHT = ("Is turning right (90 degrees clockwise, possibly multiple times) required among the possible "
                 "actions to reach the target object?")
EXPLORE_FORWARD = "Is going forward required among the possible actions to reach the target object?"


class OneObjectLevel(RoomGridLevel):
    """One 8x8 room holding one key, ball or box; the mission is to go to it or to pick it up.

    BALROG's ``MixedTrainLocal`` goto/pickup level at ``num_dists=0``: the agent is placed first,
    then one object of a random color and type (``add_distractors``: never next to the agent), and
    a room whose object is a held-out pair (`HELD_OUT`) is drawn again from scratch, as the
    fork's rejection loop does. ``target`` is the object of the mission.
    """

    def __init__(self, mission: str = "goto", max_steps: int = 64, **kwargs):
        self.mission_kind = mission
        self.target: WorldObj | None = None
        self._views: dict = {}
        super().__init__(num_rows=1, num_cols=1, room_size=ROOM_SIZE, max_steps=max_steps, **kwargs)

    # minigrid computes the egocentric view (a grid slice turned by the heading, then occlusion)
    # three times per step: for its own observation, for the frame's highlight mask and for the
    # text description. It is kept for the state it was computed in: the agent's pose, what it
    # carries and which object is in which cell (objects here have no state of their own: no doors).
    def gen_obs_grid(self, agent_view_size=None):
        key = (agent_view_size, tuple(self.agent_pos), self.agent_dir, id(self.carrying), tuple(map(id, self.grid.grid)))
        if key not in self._views:
            self._views = {key: super().gen_obs_grid(agent_view_size)}
        return self._views[key]

    def gen_mission(self) -> None:
        while True:
            self.place_agent()
            (self.target,) = self.add_distractors(num_distractors=1, all_unique=False)
            if (self.target.color, self.target.type) not in HELD_OUT:
                break
            # Empty the room again (the fork's _regen_grid); the next draws then match the fork's.
            self.grid.set(*self.target.cur_pos, None)
            self.get_room(0, 0).objs.clear()
        desc = ObjDesc(self.target.type, self.target.color)
        self.instrs = GoToInstr(desc) if self.mission_kind == "goto" else PickupInstr(desc)


class BabyAIOneObjectEnv(CerlEnv):
    """
    ## Description

    A BabyAI level on upstream minigrid: one 8x8 room (a 6x6 floor inside walls), exactly one
    object (a key, ball or box in one of minigrid's six colours) and the agent at a random position
    and direction. The mission is `"go to the <color> <type>"` (`mission="goto"`) or
    `"pick up the <color> <type>"` (`mission="pickup"`), checked by BabyAI's own verifier.
    All randomness comes from a seed drawn from the env's `np_random` at each reset.

    The missions are BALROG's (its training level `BabyAI-MixedTrainLocal-v0`, `num_dists=0`):
    15 of the 18 color/type pairs, never a yellow box, a red key or a green ball, which
    BabyAI-Text holds out for testing. For a level seed the room, the agent and the mission are
    the ones the fork's level draws (checked in `tests/envs/test_babyai_balrog.py`).

    ## Action Space

    `Discrete(6)`, minigrid's actions 0..5 (BabyAI's unused `done` is left out):

    | Num | Label        | Action                                   |
    |-----|--------------|------------------------------------------|
    | 0   | `turn left`  | Turn 90 degrees counterclockwise         |
    | 1   | `turn right` | Turn 90 degrees clockwise                |
    | 2   | `go forward` | Move one cell forward (if it is free)    |
    | 3   | `pick up`    | Pick up the object in the cell ahead     |
    | 4   | `drop`       | Drop the carried object in the cell ahead|
    | 5   | `toggle`     | Toggle the object in the cell ahead      |

    ## Observation

    `Box(0, 255, (image_size, image_size, 3), uint8)`: the whole room as minigrid draws it
    (`get_frame(highlight=False)`, tiles of `ceil(image_size / 8)` pixels, shrunk with a box filter
    when that overshoots).

    This is not the image BALROG gives a VLM. BALROG sends `get_pov_render(tile_size=16)`: the
    agent's 7x7 egocentric view (112x112, rotated so that the agent sits at the bottom centre
    facing up; the cells it sees highlighted, those behind walls drawn empty; nothing behind it,
    more than 3 cells to a side or more than 6 ahead). The frame here is top-down and
    world-aligned: all 8x8 cells, always, the agent a red triangle pointing its way, no shading of
    its field of view. So the object is in every frame (in BALROG's view it is missing whenever it
    is behind the agent), and "left", "right" and "ahead" in the trees' queries must be read from
    the triangle's direction rather than from the image's axes.

    `info["text"]` follows the paper's prompt: the mission, the agent's
    (row, column) and facing direction, what it carries, the visible objects with their positions,
    BabyAI-Text's scene description of the 7x7 egocentric view (only cells minigrid's visibility
    mask shows, e.g. `a wall 3 steps forward`, `a red ball 2 steps left and 1 step forward`) and the
    possible actions.

    ## Rewards

    BabyAI's: `1 - 0.9 * step_count / max_steps` on success, 0 otherwise.

    ## Starting State

    A new room: the agent anywhere on the floor with a random direction, then the object anywhere
    not next to the agent (minigrid's `place_agent` and `add_object`).

    ## Episode End

    - Termination: BabyAI's verifier reports success (GoTo: the agent faces the object, i.e. the
      object is in the cell ahead; PickUp: the agent picked the object up) or failure.
    - Truncation: `max_steps` steps (default 64, also the level's `max_steps` that the reward uses,
      and the limit BALROG's level sets itself for one room and one instruction). As in minigrid,
      the step that reaches it is truncated even when it also ends the mission.

    ## Oracle

    `(f, r)` is the target's offset in the agent's frame: `f` cells forward along its facing
    direction (`dir_vec`), `r` cells to its right (`right_vec`); minigrid's `agent_dir` is
    0 = east, 1 = south, 2 = west, 3 = north.

    - `"Is the target object located somewhere in front of the agent (not 0 steps forward) ...?"`:
      `f > 0`.
    - `"Is the cell one step ahead of the agent clear ...?"`: the cell ahead (`front_pos`) is empty
      (or can be walked onto): neither a wall nor an object.
    - `"Is the target object located to the agent's left side (0~90 degrees counterclockwise) ...?"`:
      `f >= 0 and r < 0`; the right side: `f >= 0 and r > 0`.
    - `"Is the target object located in the cell directly in front of the agent?"`: `front_pos` is
      the target's cell.
    - `"Is turning left (...) required among the possible actions to reach the target object?"`, the
      right-turn one and `"Is going forward required ...?"`: that action begins a shortest plan
      (breadth-first search over (cell, direction) states with turn left, turn right and go forward
      through empty cells) that ends facing the target. When several shortest plans exist, each of
      their first actions counts as required; when the agent already faces the target, or cannot
      reach it, no action is.

    Once the target is carried (PickUp; the episode then ends) it has no position, and every query
    about it answers False.
    """

    action_names = ("turn left", "turn right", "go forward", "pick up", "drop", "toggle")
    truncate_terminal_step = True  # minigrid's step: truncated once step_count reaches max_steps
    # The room mirrored left to right (agent, heading, object) swaps the agent's left and right:
    # a query's answer there is its partner's here; the others keep theirs. Used by the supervised
    # fit's mirror augmentation (tests/training/test_bc_options.py checks it against the oracle).
    MIRROR_QUERIES = {TARGET_LEFT: TARGET_RIGHT, TARGET_RIGHT: TARGET_LEFT,
                      EXPLORE_LEFT: EXPLORE_RIGHT, EXPLORE_RIGHT: EXPLORE_LEFT,
                      TARGET_AHEAD: TARGET_AHEAD, FRONT_CLEAR: FRONT_CLEAR, TARGET_IN_FRONT: TARGET_IN_FRONT,
                      EXPLORE_FORWARD: EXPLORE_FORWARD}

    def __init__(self, mission: str = "goto", image_size: int = 128, max_steps: int = 64,
                 render_mode: str | None = "rgb_array"):
        if mission not in MISSIONS:
            raise CerlError(f"BabyAI mission must be one of {MISSIONS}, got {mission!r}")
        super().__init__(image_size=image_size, max_steps=max_steps, render_mode=render_mode)
        self.mission = mission
        self.level = OneObjectLevel(mission, max_steps=self.max_steps)
        self.tile_size = -(-self.image_size // ROOM_SIZE)  # ceil: never render below image_size
        self._plans: tuple[tuple[int, int] | None, dict] = (None, {})

    # --- the game ------------------------------------------------------------------------------
    def _reset_game(self) -> None:
        self.level.reset(seed=int(self.np_random.integers(2**31)))
        self._plans = (None, {})

    def _step_game(self, action: int) -> tuple[float, bool]:
        # The level's own truncation is ignored: the base class truncates at the same max_steps,
        # with the same rule (truncate_terminal_step).
        _, reward, terminated, _, _ = self.level.step(action)
        return float(reward), bool(terminated)

    def _draw(self) -> np.ndarray:
        # get_frame(highlight=False): minigrid's full render without the highlight mask it would
        # compute and then not use
        level = self.level
        return level.grid.render(self.tile_size, level.agent_pos, level.agent_dir, highlight_mask=None)

    def is_success(self) -> bool:
        # The state the verifier's success is about (GoTo: facing the target; PickUp: carrying it).
        if self.mission == "goto":
            return self.target_in_front()
        return self.level.carrying is not None and self.level.carrying is self.level.target

    # --- state ---------------------------------------------------------------------------------
    def agent_pos(self) -> tuple[int, int]:
        x, y = self.level.agent_pos
        return int(x), int(y)

    def front_pos(self) -> tuple[int, int]:
        x, y = self.level.front_pos
        return int(x), int(y)

    def target_pos(self) -> tuple[int, int] | None:
        """The target's (x, y) cell; None while it is carried."""
        target = self.level.target
        if target is None or target is self.level.carrying or target.cur_pos is None:
            return None
        x, y = target.cur_pos
        return (int(x), int(y)) if x >= 0 else None

    def target_offset(self) -> tuple[int, int] | None:
        """``(f, r)``: steps forward and steps to the right from the agent to the target."""
        pos = self.target_pos()
        if pos is None:
            return None
        delta = np.subtract(pos, self.agent_pos())
        return int(delta @ self.level.dir_vec), int(delta @ self.level.right_vec)

    def passable(self, x: int, y: int) -> bool:
        """Whether the agent can step onto cell (x, y)."""
        cell = self.level.grid.get(x, y)
        return cell is None or cell.can_overlap()

    # --- oracle --------------------------------------------------------------------------------
    @oracle_query(TARGET_AHEAD)
    def target_ahead(self) -> bool:
        offset = self.target_offset()
        return offset is not None and offset[0] > 0

    @oracle_query(FRONT_CLEAR)
    def front_clear(self) -> bool:
        return self.passable(*self.front_pos())

    @oracle_query(TARGET_LEFT)
    def target_on_left(self) -> bool:
        offset = self.target_offset()
        return offset is not None and offset[0] >= 0 and offset[1] < 0

    @oracle_query(TARGET_RIGHT)
    def target_on_right(self) -> bool:
        offset = self.target_offset()
        return offset is not None and offset[0] >= 0 and offset[1] > 0

    @oracle_query(TARGET_IN_FRONT)
    def target_in_front(self) -> bool:
        pos = self.target_pos()
        return pos is not None and pos == self.front_pos()

    @oracle_query(EXPLORE_LEFT)
    def left_required(self) -> bool:
        return Actions.left in self.first_plan_actions()

    @oracle_query(EXPLORE_RIGHT)
    def right_required(self) -> bool:
        return Actions.right in self.first_plan_actions()

    @oracle_query(EXPLORE_FORWARD)
    def forward_required(self) -> bool:
        return Actions.forward in self.first_plan_actions()

    # --- planning ------------------------------------------------------------------------------
    def first_plan_actions(self) -> set[Actions]:
        """The first actions of all shortest turn/forward plans that end facing the target."""
        steps = self.steps_to_face_target()
        state = (*self.agent_pos(), int(self.level.agent_dir))
        remaining = steps.get(state)
        if not remaining:  # already facing it (0) or cannot reach it (None)
            return set()
        return {a for a in PLAN_ACTIONS if steps.get(self._successor(state, a)) == remaining - 1}

    def steps_to_face_target(self) -> dict[tuple[int, int, int], int]:
        """Fewest actions from each (x, y, dir) state to one that faces the target (BFS backwards).

        Cached per target cell: the target is the only thing in the room that can move.
        """
        pos = self.target_pos()
        if pos is None:
            return {}
        if self._plans[0] != pos:
            self._plans = (pos, self._backward_bfs(pos))
        return self._plans[1]

    def _backward_bfs(self, target: tuple[int, int]) -> dict[tuple[int, int, int], int]:
        steps: dict[tuple[int, int, int], int] = {}
        queue: deque[tuple[int, int, int]] = deque()
        for d, (dx, dy) in enumerate(DIR_VECS):
            x, y = target[0] - dx, target[1] - dy
            if self._on_grid(x, y) and self.passable(x, y):
                steps[(x, y, d)] = 0
                queue.append((x, y, d))
        while queue:
            state = queue.popleft()
            for before in self._predecessors(state):
                if before not in steps:
                    steps[before] = steps[state] + 1
                    queue.append(before)
        return steps

    def _predecessors(self, state: tuple[int, int, int]) -> list[tuple[int, int, int]]:
        """States one plan action before ``state``: a turn in place, or a step from behind."""
        x, y, d = state
        dx, dy = DIR_VECS[d]
        before = [(x, y, (d + 1) % 4), (x, y, (d - 1) % 4)]  # turned left / turned right
        if self._on_grid(x - dx, y - dy) and self.passable(x - dx, y - dy):
            before.append((x - dx, y - dy, d))
        return before

    def _successor(self, state: tuple[int, int, int], action: Actions) -> tuple[int, int, int]:
        x, y, d = state
        if action == Actions.left:
            return x, y, (d - 1) % 4
        if action == Actions.right:
            return x, y, (d + 1) % 4
        dx, dy = DIR_VECS[d]
        return (x + dx, y + dy, d) if self.passable(x + dx, y + dy) else state

    def _on_grid(self, x: int, y: int) -> bool:
        return 0 <= x < self.level.width and 0 <= y < self.level.height

    # --- text ----------------------------------------------------------------------------------
    def describe(self) -> str:
        level = self.level
        x, y = self.agent_pos()
        view = self.view()  # gen_obs_grid once: it is most of this method's cost
        carrying = f"a {level.carrying.color} {level.carrying.type}" if level.carrying else "nothing"
        objects = [f"- {obj.color} {obj.type} at ({oy}, {ox})" for (ox, oy), obj in self.visible_objects(view)]
        return "\n".join([
            f"Mission: {level.mission}",
            "Coordinate System: (0, 0) is top-left. Format is (row, column).",
            "Row increases ↓, Column increases →.",
            f"Agent Position: ({y}, {x}), Facing: {DIRECTION_NAMES[level.agent_dir]}",
            f"Carrying: {carrying}",
            "Visible Objects:",
            *(objects or ["- none"]),
            "Scene Description:",
            *(f"- {line}" for line in self.scene_description(view)),
            f"Possible Actions: {', '.join(self.action_names)}",
        ])

    def view(self) -> View:
        """The cells of the 7x7 egocentric view that minigrid's visibility mask shows, keyed by
        (r, f): steps right (negative: left) and steps forward. ``None`` is an empty cell."""
        grid, visible = self.level.gen_obs_grid()
        agent_i, agent_j = VIEW // 2, VIEW - 1
        return {(i - agent_i, agent_j - j): grid.get(i, j)
                for j in range(VIEW) for i in range(VIEW)
                if visible[i, j] and (i, j) != (agent_i, agent_j)}

    def visible_objects(self, view: View | None = None) -> list[tuple[tuple[int, int], WorldObj]]:
        """Non-wall objects in view, with their (x, y) cells."""
        view = self.view() if view is None else view
        ax, ay = self.agent_pos()
        fx, fy = self.level.dir_vec
        rx, ry = self.level.right_vec
        return [((int(ax + f * fx + r * rx), int(ay + f * fy + r * ry)), obj)
                for (r, f), obj in sorted(view.items()) if obj is not None and obj.type != "wall"]

    def scene_description(self, view: View | None = None) -> list[str]:
        """BabyAI-Text's observation sentences (as BALROG shows them, without "You see ")."""
        view = self.view() if view is None else view
        lines = [f"You carry a {self.level.carrying.color} {self.level.carrying.type}"] if self.level.carrying else []
        for name, (dr, df) in (("forward", (0, 1)), ("left", (-1, 0)), ("right", (1, 0))):
            wall = _first_wall(view, dr, df)
            if wall:
                lines.append(f"a wall {_steps(wall)} {name}")
        for (r, f), obj in sorted(view.items()):
            if obj is not None and obj.type != "wall":
                lines.append(f"a {obj.color} {obj.type} {_where(r, f)}")
        return lines


def _first_wall(view: View, dr: int, df: int) -> int:
    """Distance to a wall along a straight line of the view, when nothing else comes first
    (BabyAI-Text describes a wall only if no object stands between it and the agent); 0 if none."""
    for n in range(1, VIEW):
        cell = (dr * n, df * n)
        if cell not in view or view[cell] is None:  # unseen or empty: look further
            continue
        return n if view[cell].type == "wall" else 0
    return 0


def _steps(n: int) -> str:
    return f"{n} step" if n == 1 else f"{n} steps"


def _where(r: int, f: int) -> str:
    """BabyAI-Text's relative position: sideways part first, e.g. '2 steps left and 1 step forward'."""
    side = f"{_steps(abs(r))} {'right' if r > 0 else 'left'}"
    if r == 0:
        return f"{_steps(f)} forward"
    return side if f == 0 else f"{side} and {_steps(f)} forward"
