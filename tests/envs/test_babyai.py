"""BabyAIOneObjectEnv: the levels, the frame, the oracle in hand-placed rooms, plans and text.

The generic checks (env checker, determinism, trees, observation space, registration, the
oracle-driven trees' success rates) run over both missions in test_registry.py.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from minigrid.core.actions import Actions
from minigrid.minigrid_env import MiniGridEnv

from cerl_deploy.tasks.babyai.env import (
    EXPLORE_FORWARD,
    EXPLORE_LEFT,
    EXPLORE_RIGHT,
    FRONT_CLEAR,
    TARGET_AHEAD,
    TARGET_IN_FRONT,
    TARGET_LEFT,
    TARGET_RIGHT,
    BabyAIOneObjectEnv,
)
from cerl_deploy.errors import CerlError

EAST, SOUTH, WEST, NORTH = range(4)
QUERIES = {"ahead": TARGET_AHEAD, "clear": FRONT_CLEAR, "left": TARGET_LEFT, "right": TARGET_RIGHT,
           "in_front": TARGET_IN_FRONT, "explore_left": EXPLORE_LEFT, "explore_right": EXPLORE_RIGHT,
           "explore_forward": EXPLORE_FORWARD}


def placed(mission: str, agent: tuple[int, int], direction: int, target: tuple[int, int],
           max_steps: int = 64) -> BabyAIOneObjectEnv:
    """A reset env with the agent and the target moved by hand (the verifier re-anchored)."""
    env = BabyAIOneObjectEnv(mission, max_steps=max_steps)
    env.reset(seed=0)
    level, obj = env.level, env.level.target
    level.grid.set(*obj.cur_pos, None)
    level.put_obj(obj, *target)
    level.agent_pos, level.agent_dir = agent, direction
    level.instrs.reset_verifier(level)
    return env


def true_answers(env: BabyAIOneObjectEnv) -> set[str]:
    return {name for name, query in QUERIES.items() if env.answer(query)}


def shortest_plan_length(level, start) -> int | None:
    """Fewest actions from ``start`` to facing the target, by BFS through minigrid's own dynamics."""
    target = tuple(int(v) for v in level.target.cur_pos)
    seen, queue = {start}, deque([(start, 0)])
    while queue:
        state, n = queue.popleft()
        dx, dy = ((1, 0), (0, 1), (-1, 0), (0, -1))[state[2]]
        if (state[0] + dx, state[1] + dy) == target:
            return n
        for action in (Actions.left, Actions.right, Actions.forward):
            nxt = _simulate(level, state, action)
            if nxt not in seen:
                seen.add(nxt)
                queue.append((nxt, n + 1))
    return None


def _simulate(level, state, action):
    level.agent_pos, level.agent_dir, level.step_count = state[:2], state[2], 0
    MiniGridEnv.step(level, action)  # the movement rules only, without BabyAI's verifier
    return (int(level.agent_pos[0]), int(level.agent_pos[1]), int(level.agent_dir))


def test_action_labels_are_minigrids_indices():
    assert [int(a) for a in Actions][:6] == list(range(6))
    assert BabyAIOneObjectEnv.action_index("pick up") == Actions.pickup


def test_frame_is_the_full_room_render():
    env = BabyAIOneObjectEnv("goto", image_size=128)
    obs, _ = env.reset(seed=2)
    assert np.array_equal(obs, env.level.get_frame(highlight=False, tile_size=16))


@pytest.mark.parametrize("mission", ["goto", "pickup"])
def test_frames_and_the_once_per_state_view_match_minigrids_own_over_random_play(mission):
    env = BabyAIOneObjectEnv(mission, image_size=64)
    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(0)
    episodes = 0
    for _ in range(600):  # every action, pick up / drop / toggle included
        level = env.level
        grid, mask = level.gen_obs_grid()
        fresh_grid, fresh_mask = MiniGridEnv.gen_obs_grid(level)  # minigrid's, computed again
        assert np.array_equal(grid.encode(mask), fresh_grid.encode(fresh_mask)) and np.array_equal(mask, fresh_mask)
        assert np.array_equal(obs, level.get_frame(highlight=False, tile_size=8))
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(0, 6)))
        if terminated or truncated:
            episodes += 1
            obs, _ = env.reset(seed=int(rng.integers(1_000_000)))
    assert episodes >= 5


def test_levels_vary_with_the_seed():
    env = BabyAIOneObjectEnv("pickup")
    missions = {env.reset(seed=s)[1]["text"].splitlines()[0] for s in range(30)}
    assert len(missions) > 5 and all(m.startswith("Mission: pick up the ") for m in missions)
    objects = [obj for obj in env.level.grid.grid if obj is not None and obj.type != "wall"]
    assert objects == [env.level.target]


def test_oracle_target_ahead_and_to_the_left():
    env = placed("goto", agent=(3, 3), direction=EAST, target=(5, 2))  # f=2, r=-1
    assert env.target_offset() == (2, -1)
    # Shortest plan: forward, forward, turn left (then facing it from below).
    assert true_answers(env) == {"ahead", "clear", "left", "explore_forward"}


def test_oracle_sideways_targets():
    env = placed("goto", agent=(3, 3), direction=EAST, target=(3, 1))  # straight to the left
    assert env.target_offset() == (0, -2)
    assert {"left"} <= true_answers(env) and "ahead" not in true_answers(env)
    env = placed("goto", agent=(3, 3), direction=NORTH, target=(5, 3))  # right of a north-facing agent
    assert env.target_offset() == (0, 2)
    assert {"right"} <= true_answers(env) and not true_answers(env) & {"left", "ahead"}
    env = placed("goto", agent=(3, 3), direction=SOUTH, target=(4, 5))  # south-facing: east is left
    assert env.target_offset() == (2, -1) and "left" in true_answers(env)


def test_oracle_target_behind_needs_a_turn_either_way():
    env = placed("goto", agent=(3, 3), direction=EAST, target=(1, 3))
    assert env.target_offset() == (-2, 0)
    # Turn around (two turns, either way), then one step: both first turns start a shortest plan.
    assert true_answers(env) == {"clear", "explore_left", "explore_right"}


def test_oracle_target_in_the_cell_ahead():
    env = placed("pickup", agent=(3, 3), direction=EAST, target=(4, 3))
    assert true_answers(env) == {"ahead", "in_front"}  # blocked, and already facing: no plan needed
    _, reward, terminated, _, info = env.step(Actions.pickup)
    assert terminated and info["success"] and reward == pytest.approx(1 - 0.9 / 64)
    assert true_answers(env) == {"clear"}  # the carried target has no position


def test_the_last_allowed_step_is_truncated_even_when_it_succeeds_as_in_minigrid():
    env = placed("pickup", agent=(3, 3), direction=EAST, target=(4, 3), max_steps=1)
    assert env.step(Actions.left)[2:4] == (False, True)
    env = placed("pickup", agent=(3, 3), direction=EAST, target=(4, 3), max_steps=1)
    _, reward, terminated, truncated, info = env.step(Actions.pickup)
    assert (terminated, truncated, info["success"]) == (True, True, True) and reward == pytest.approx(0.1)


def test_oracle_wall_ahead_is_not_clear():
    env = placed("goto", agent=(6, 3), direction=EAST, target=(2, 5))
    # The only 7-action plan: right, 2 x forward (south), right, 3 x forward (west).
    assert true_answers(env) == {"explore_right"}


def test_plan_queries_agree_with_minigrids_dynamics():
    rng = np.random.default_rng(0)
    for _ in range(4):
        agent = tuple(int(v) for v in rng.integers(1, 7, 2))
        target = tuple(int(v) for v in rng.integers(1, 7, 2))
        if abs(agent[0] - target[0]) + abs(agent[1] - target[1]) < 2:
            continue
        env = placed("goto", agent=agent, direction=int(rng.integers(4)), target=target)
        start = (*agent, env.level.agent_dir)
        best = shortest_plan_length(env.level, start)
        expected = {a for a in (Actions.left, Actions.right, Actions.forward)
                    if (n := shortest_plan_length(env.level, _simulate(env.level, start, a))) is not None
                    and n == best - 1}
        env.level.agent_pos, env.level.agent_dir = agent, start[2]
        assert env.steps_to_face_target()[start] == best
        assert env.first_plan_actions() == expected


def test_following_the_plan_reaches_the_target():
    for seed in range(5):
        env = BabyAIOneObjectEnv("goto")
        env.reset(seed=seed)
        steps = env.steps_to_face_target()[(*env.agent_pos(), env.level.agent_dir)]
        for _ in range(steps):
            _, reward, terminated, _, info = env.step(min(env.first_plan_actions()))
        assert terminated and info["success"] and reward > 0


def test_text_lists_mission_pose_objects_and_walls():
    env = placed("goto", agent=(3, 3), direction=EAST, target=(5, 2))
    color, kind = env.level.target.color, env.level.target.type
    text = env.describe()
    assert text.splitlines()[0] == f"Mission: go to the {color} {kind}"
    assert "Agent Position: (3, 3), Facing: East" in text
    assert f"- {color} {kind} at (2, 5)" in text
    assert f"- a {color} {kind} 1 step left and 2 steps forward" in text
    assert "- a wall 4 steps forward" in text and "- a wall 3 steps left" in text
    assert "steps right" not in text  # the south wall is 4 steps away, beyond the 7x7 view
    assert "Possible Actions: turn left, turn right, go forward, pick up, drop, toggle" in text


def test_text_respects_the_view():
    env = placed("goto", agent=(3, 3), direction=EAST, target=(1, 3))  # behind the agent
    assert "Visible Objects:\n- none" in env.describe()
    env = placed("goto", agent=(3, 3), direction=EAST, target=(5, 3))  # hides the wall behind it
    lines = env.scene_description()
    assert f"a {env.level.target.color} {env.level.target.type} 2 steps forward" in lines
    assert not any(line.startswith("a wall") and line.endswith("forward") for line in lines)


def test_invalid_mission_is_rejected():
    with pytest.raises(CerlError):
        BabyAIOneObjectEnv("open")
