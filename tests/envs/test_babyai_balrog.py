"""BabyAIOneObjectEnv against BALROG's BabyAI-Text level: a port of it, thousands of seeds.

BALROG (balrog-ai/BALROG at af7d1f17e0deec3a7a0e334beae5f11b7a21371b) plays
``BabyAI-MixedTrainLocal-v0`` with ``num_dists: 0`` (``balrog/config/config.yaml``), making the
level until its action kind is the task's (``balrog/environments/babyai_text/babyai_env.py``).
The level is ``Level_MixedTrainLocal`` from BALROG's minigrid fork, BartekCupial/Minigrid at
cf73dd148e51276bd675a37e3bfb0bf2b42329b2, ``minigrid/envs/babyai/mixed_seq_levels.py``.
``MixedTrainLocal`` below is that class with its goto and pickup branches kept line for line (the
other branches need doors or two objects), on upstream minigrid's ``LevelGen``: the fork's
``LevelGen``, ``RoomGrid`` and verifier do the same for these missions (its changes are text
descriptions and fixes to PutNext and sequences).

Each level seed gives the same room, agent pose and mission on both sides, and random actions
the same states, rewards and episode ends: the rule is ported exactly, not only in distribution.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from gymnasium.utils import seeding
from minigrid.envs.babyai.core.levelgen import LevelGen
from minigrid.envs.babyai.core.verifier import GoToInstr, ObjDesc, PickupInstr

from cerl_deploy.tasks.babyai.env import HELD_OUT, BabyAIOneObjectEnv, OneObjectLevel

MISSIONS = ("goto", "pickup")
# Resets are what the mission rule changes, so they get the many seeds; the episodes run upstream
# minigrid's step on both sides and check the env's wrapping of it (rewards, ends, success).
LEVEL_SEEDS = 600
EPISODES = 15
FRAME = np.zeros((8, 8, 3), dtype=np.uint8)


class MixedTrainLocal(LevelGen):
    """The fork's Level_MixedTrainLocal, its action fixed as BALROG's make loop ends up with."""

    def __init__(self, action, room_size=8, num_rows=1, num_cols=1, num_dists=0,
                 instr_kinds=["action", "seq1"], locations=False, unblocking=False, implicit_unlock=False,
                 **kwargs):
        super().__init__(room_size=room_size, num_rows=num_rows, num_cols=num_cols, num_dists=num_dists,
                         action_kinds=[action], instr_kinds=instr_kinds, locations=locations,
                         unblocking=unblocking, implicit_unlock=implicit_unlock, **kwargs)

    def gen_mission(self):
        action = self._rand_elem(self.action_kinds)
        mission_accepted = False
        all_objects_reachable = False
        if action == "goto":
            self.num_cols = 1
            self.num_rows = 1
            while not mission_accepted or not all_objects_reachable:
                self._regen_grid()
                self.place_agent()
                objs = self.add_distractors(num_distractors=self.num_dists + 1, all_unique=False)
                all_objects_reachable = self.check_objs_reachable(raise_exc=False)
                obj = self._rand_elem(objs)
                self.instrs = GoToInstr(ObjDesc(obj.type, obj.color))
                mission_accepted = not (self.exclude_substrings())
        elif action == "pickup":
            self.num_cols = 1
            self.num_rows = 1
            while not mission_accepted or not all_objects_reachable:
                self._regen_grid()
                self.place_agent()
                objs = self.add_distractors(num_distractors=self.num_dists + 1, all_unique=False)
                all_objects_reachable = self.check_objs_reachable(raise_exc=False)
                obj = self._rand_elem(objs)
                while str(obj.type) == "door":
                    obj = self._rand_elem(objs)
                self.instrs = PickupInstr(ObjDesc(obj.type, obj.color))
                mission_accepted = not (self.exclude_substrings())

    def exclude_substrings(self):
        list_exclude_combinaison = ["yellow box", "red key", "red door", "green ball", "grey door"]
        for sub_str in list_exclude_combinaison:
            if sub_str in self.instrs.surface(self):
                return True
        return False

    def _regen_grid(self):
        self.grid.grid = [None] * self.width * self.height
        for j in range(0, self.num_rows):
            row = []
            for i in range(0, self.num_cols):
                room = self.get_room(i, j)
                room.doors = [None] * 4
                room.door_pos = [None] * 4
                room.neighbors = [None] * 4
                room.locked = False
                room.objs = []
                row.append(room)
                self.grid.wall_rect(*room.top, *room.size)
            self.room_grid.append(row)
        for j in range(0, self.num_rows):
            for i in range(0, self.num_cols):
                room = self.room_grid[j][i]
                x_l, y_l = (room.top[0] + 1, room.top[1] + 1)
                x_m, y_m = (room.top[0] + room.size[0] - 1, room.top[1] + room.size[1] - 1)
                if i < self.num_cols - 1:
                    room.neighbors[0] = self.room_grid[j][i + 1]
                    room.door_pos[0] = (x_m, self._rand_int(y_l, y_m))
                if j < self.num_rows - 1:
                    room.neighbors[1] = self.room_grid[j + 1][i]
                    room.door_pos[1] = (self._rand_int(x_l, x_m), y_m)
                if i > 0:
                    room.neighbors[2] = self.room_grid[j][i - 1]
                    room.door_pos[2] = room.neighbors[2].door_pos[0]
                if j > 0:
                    room.neighbors[3] = self.room_grid[j - 1][i]
                    room.door_pos[3] = room.neighbors[3].door_pos[1]
        self.agent_pos = ((self.num_cols // 2) * (self.room_size - 1) + (self.room_size // 2),
                          (self.num_rows // 2) * (self.room_size - 1) + (self.room_size // 2))
        self.agent_dir = 0


def pose(level) -> tuple:
    """The state an action can change in a one-object room."""
    carrying = level.carrying and (level.carrying.type, level.carrying.color)
    return tuple(int(v) for v in level.agent_pos), int(level.agent_dir), carrying


def layout(level) -> tuple:
    """What a reset decides: the grid, the agent's pose, the mission and the step limit."""
    return (level.grid.encode().tobytes(), tuple(int(v) for v in level.agent_pos), int(level.agent_dir),
            level.mission, level.max_steps)


@pytest.mark.parametrize("mission", MISSIONS)
def test_levels_are_balrogs_seed_for_seed(mission):
    ours, reference = OneObjectLevel(mission), MixedTrainLocal(mission)
    pairs = Counter()
    for seed in range(LEVEL_SEEDS):
        ours.reset(seed=seed)
        reference.reset(seed=seed)
        assert layout(ours) == layout(reference), f"seed {seed}"
        pairs[ours.target.color, ours.target.type] += 1
    assert not set(pairs) & set(HELD_OUT)
    assert len(pairs) == 15  # every other pair occurs, about equally often
    assert min(pairs.values()) > LEVEL_SEEDS / 15 / 2


@pytest.mark.parametrize("mission", MISSIONS)
def test_random_action_episodes_match_balrogs_level(mission):
    env = BabyAIOneObjectEnv(mission, image_size=8)
    # Frames differ by design (see the env's docstring) and the text is not BALROG's code: only the
    # rules are compared, so neither is drawn (they are most of a step's cost).
    env._draw, env.describe = lambda: FRAME, lambda: ""
    reference = MixedTrainLocal(mission)
    ends = Counter()
    for seed in range(EPISODES):
        env.reset(seed=seed)
        level_seed = int(seeding.np_random(seed)[0].integers(2**31))  # what the env's reset drew
        obs, _ = reference.reset(seed=level_seed)
        assert np.array_equal(env.level.gen_obs()["image"], obs["image"])
        actions = np.random.default_rng(seed).integers(0, len(env.action_names), size=env.max_steps)
        for step, action in enumerate(actions, 1):
            _, reward, terminated, truncated, info = env.step(int(action))
            _, ref_reward, ref_terminated, ref_truncated, _ = reference.step(int(action))
            assert pose(env.level) == pose(reference), (seed, step)
            assert (reward, terminated, truncated) == (pytest.approx(ref_reward), ref_terminated, ref_truncated)
            assert info["success"] == (ref_reward > 0)
            if terminated or truncated:
                ends[terminated, truncated] += 1
                break
        assert layout(env.level) == layout(reference)
    assert ends[True, False] > 0 and ends[False, True] > 0  # both kinds of episode end were compared
