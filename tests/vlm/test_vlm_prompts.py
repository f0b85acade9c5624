"""The paper's seven task prompts, filled with the env's context, the condition and the previous thought."""

import pytest

from cerl_deploy.tasks import TASKS, make_env
from cerl_deploy.errors import CerlError
from cerl_deploy.experts.vlm.prompts import build_prompt, load_template, uses_previous_thought
from cerl_deploy.tasks import get_task


def task_template(task):
    return get_task(task).prompt_template()


PAPER_LINES = {
    "numberline": "Game: NumberLine-v0 – Visual Number Line Game (goal: reach the target position).",
    "blackjack": "Game: Blackjack-v0 – Visual Blackjack Game (goal: get closer to 21 than the dealer).",
    "ezpoints": "Game: EZPoints-v0 – Card-Based Arithmetic Game (goal: evaluate to exactly 12).",
    "frozenlake-4x4": "Game: FrozenLake-v1 on a 4x4 grid (goal at (3,3)).",
    "frozenlake-8x8": "Game: FrozenLake-v1 on a 8x8 grid (goal at (7,7)).",
    "babyai-goto": "2. Explore the area if there are no target objects mentioned in the Scene Description.",
    "babyai-pickup": "1. An object can only be picked up if it is in the cell directly in front of the agent.",
}


def test_one_prompt_per_task():
    assert all(task_template(t).strip() for t in TASKS)  # a new registry line without its prompt fails here
    assert {t for t in TASKS if uses_previous_thought(task_template(t))} == {"numberline", "blackjack", "ezpoints"}


@pytest.mark.parametrize("task", list(TASKS))
def test_prompt_carries_context_condition_and_the_json_format(task):
    env = make_env(task, image_size=16)
    _, info = env.reset(seed=3)
    query = next(iter(env.ORACLE))
    prompt = build_prompt(task_template(task), query, info["text"], "I moved right last time.")
    assert f"'{query}'" in prompt and info["text"].strip() in prompt and PAPER_LINES.get(task, "") in prompt
    assert prompt.rstrip().endswith("```") and '"action": "<True or False>"' in prompt
    assert "{condition}" not in prompt and "{context}" not in prompt and "{previous_thought}" not in prompt
    assert ("Previous Reasoning:\nI moved right last time." in prompt) == uses_previous_thought(task_template(task))
    if task.startswith("frozenlake"):  # the paper's question line; the map is the episode's own
        assert f"Question: Based on the above, is the condition '{query}' true?" in prompt
        assert "Previous Actions:\n- none" in prompt
    else:
        assert f"Condition Under Evaluation:\n'{query}'" in prompt


def test_no_previous_thought_reads_none_and_values_are_inserted_verbatim():
    prompt = build_prompt(task_template("numberline"), "q {context}", "ctx {condition}", None)
    assert "Previous Reasoning:\nnone" in prompt
    assert "'q {context}'" in prompt and "ctx {condition}" in prompt  # never expanded twice


def test_user_template(tmp_path):
    path = tmp_path / "prompt.txt"
    path.write_text('State: {context}\nIs "{condition}" true? Answer {"thought": "...", "action": "True"}')
    prompt = build_prompt(load_template(path), "Is it?", "a state")
    assert prompt == 'State: a state\nIs "Is it?" true? Answer {"thought": "...", "action": "True"}'
    path.write_text("no placeholder")
    with pytest.raises(CerlError, match=r"needs the placeholder \{condition\}"):
        load_template(path)
    with pytest.raises(CerlError, match="cannot read"):
        load_template(tmp_path / "missing.txt")
