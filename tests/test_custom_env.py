"""Own envs for --env (cerl_deploy.tasks.custom_env), --oracle (cerl_deploy.experts.user_oracle), cerl-check --env."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cerl_deploy.cli.check import main as check_main
from cerl_deploy.cli.run import main as run_main
from cerl_deploy.tasks.custom_env import CustomEnv
from cerl_deploy.tasks.env_spec import EnvSpec, parse_action_map, resolve_env
from cerl_deploy.tasks import make_env
from cerl_deploy.errors import CerlError, UnknownQueryError
from cerl_deploy.frames import resize_image
from cerl_deploy.experts.user_oracle import OracleFailed, method_name
from tests.helpers.own_envs import QUERY, Corridor

TREE = {"type": "fallback", "name": "root", "children": [
    {"type": "sequence", "name": "go", "children": [
        {"type": "condition", "name": "right?", "function": QUERY},
        {"type": "action", "name": "right", "function": "right"}]},
    {"type": "action", "name": "left", "function": "left"}]}


@pytest.fixture
def tree(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(TREE))
    return str(path)


def own(env="tests.helpers.own_envs:Corridor", **options):
    return make_env(resolve_env(env, {"oracle": "tests.helpers.own_envs:truth", **options}), image_size=8)


def test_entry_point_env_looks_like_a_builtin_one():
    env = own(env_kwargs='{"length": 5, "side": 12}')
    obs, info = env.reset(seed=3)
    assert obs.shape == (8, 8, 3) and obs.dtype == np.uint8
    np.testing.assert_array_equal(obs, resize_image(env.game.frame(), 8))  # 12x24 -> 8x8 by area
    assert env.action_names == ("left", "right") and env.action_index("right") == 1
    assert info == {"text": env.game._info()["text"], "success": False} and env.describe() == info["text"]
    assert QUERY in env.ORACLE and env.answer(QUERY) is True
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_index("right"))
        steps += 1
        if terminated:
            break
    assert info["success"] and reward == 1.0 and not env.answer(QUERY)


def test_factory_dict_and_grey_observations():
    env = own("tests.helpers.own_envs:make_corridor", env_kwargs='{"obs": "dict"}')  # the one image entry is found
    assert env.reset(seed=0)[0].shape == (8, 8, 3)
    env = own("tests.helpers.own_envs:make_corridor", env_kwargs='{"obs": "dict"}', obs_key="frame")
    assert env.reset(seed=0)[0].shape == (8, 8, 3)
    env = own(env_kwargs='{"obs": "gray"}')
    frame = env.reset(seed=0)[0]
    assert (frame[..., 0] == frame[..., 2]).all()


def test_image_from_render():
    env = own(env_kwargs='{"obs": "vector"}', image_from="render")
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs, resize_image(env.game.frame(), 8))


@pytest.mark.parametrize("options,message", [
    (dict(env_kwargs='{"obs": "vector"}'), "the observation holds no image (got float32 (1,)"),
    (dict(env_kwargs='{"obs": "dict"}', obs_key="camera"), "--obs-key 'camera' is not in the observation"),
    (dict(obs_key="camera"), "--obs-key 'camera' needs a Dict observation"),
])
def test_observations_without_an_image_are_one_line(options, message):
    with pytest.raises(CerlError) as err:
        own(**options).reset(seed=0)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_action_mapping():
    env = own(env_kwargs='{"names": false}')
    with pytest.raises(CerlError, match="has no action_names: map the tree's action labels with --action-map right"):
        env.action_index("right")
    env = own(env_kwargs='{"names": false}', action_map="left=0,right=1")
    assert env.action_index("right") == 1
    with pytest.raises(CerlError, match="has no action 'jump'; its actions are \\['left', 'right'\\]"):
        env.action_index("jump")
    with pytest.raises(CerlError, match="right=2 is not an action of 'tests.helpers.own_envs:Corridor' \\(its actions are 0..1\\)"):
        own(action_map="right=2")


def test_action_map_file(tmp_path):
    path = tmp_path / "map.json"
    path.write_text('{"left": 0, "right": 1}')
    assert parse_action_map(str(path)) == {"left": 0, "right": 1}
    path.write_text('{"left": "zero"}')
    with pytest.raises(CerlError, match=r"map.json: \$.left: expected an integer action"):
        parse_action_map(str(path))
    with pytest.raises(CerlError, match="not label=integer"):
        parse_action_map("left=x")


def test_success_from_the_final_reward_unless_a_key_says():
    env = own(env_kwargs='{"success": false}')
    env.reset(seed=0)
    while True:
        _, _, terminated, _, info = env.step(1)
        if terminated:
            break
    assert info["success"]  # no info["success"]: a positive final reward is success
    env = own(env_kwargs='{"success": false, "reward": 0.0}')
    env.reset(seed=0)
    while not env.step(1)[2]:
        pass
    assert not env._info(True, 0.0, True)["success"]
    env = own(success_key="arrived")  # the env's info has no "arrived": the final reward decides
    env.reset(seed=0)
    assert not env.step(0)[4]["success"]


def test_time_limit_for_envs_without_one():
    env = own(env_kwargs='{"length": 50}', max_steps=3)
    env.reset(seed=0)
    assert [env.step(0)[3] for _ in range(3)] == [False, False, True]
    assert own().max_steps == 100


@pytest.mark.parametrize("env,message", [
    ("own_envs_missing:Env", "cannot import 'own_envs_missing' (ModuleNotFoundError"),
    ("tests.helpers.own_envs:Nope", "module 'tests.helpers.own_envs' has no 'Nope'"),
    ("tests.helpers.own_envs:not_an_env", "calling it with --env-kwargs {} failed (TypeError"),
    ("NoSuchEnv-v9", "not a built-in task, not a registered gymnasium id"),
])
def test_entry_points_that_do_not_work(env, message):
    with pytest.raises(CerlError) as err:
        make_env(resolve_env(env, {}))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_registered_gymnasium_id_with_render():
    pytest.importorskip("pygame")
    env = make_env(resolve_env("CartPole-v1", {"image_from": "render", "action_map": "left=0,right=1"}), image_size=16)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (16, 16, 3) and env.max_steps is None  # CartPole's own 500-step limit stays
    with pytest.raises(CerlError, match="holds no image"):
        make_env(resolve_env("CartPole-v1", {}), image_size=16).reset(seed=0)


def test_builtin_names_take_no_own_env_options():
    assert resolve_env("cerl/FrozenLake4x4-v0", {}) == "frozenlake-4x4"
    with pytest.raises(CerlError, match="--oracle is for own envs"):
        resolve_env("frozenlake-4x4", {"oracle": "x:y"})
    with pytest.raises(CerlError, match="--obs-key needs --env"):
        resolve_env(None, {"obs_key": "x"})


# --- oracles --------------------------------------------------------------------------------------
@pytest.mark.parametrize("oracle", ["tests.helpers.own_envs:truth", "tests.helpers.own_envs:MethodOracle", "tests.helpers.own_envs:DICT_ORACLE"])
def test_oracle_forms(oracle):
    env = own(oracle=oracle)
    env.reset(seed=0)
    assert env.answer(QUERY) is True and QUERY in env.ORACLE
    if oracle != "tests.helpers.own_envs:truth":
        assert "Is it raining?" not in env.ORACLE
        with pytest.raises(UnknownQueryError, match="cannot answer the query 'Is it raining\\?'"):
            env.answer("Is it raining?")


def test_method_names():
    assert method_name("Is the goal to the right?") == "is_the_goal_to_the_right"
    assert method_name("Door #2 open?!") == "door_2_open"


@pytest.mark.parametrize("oracle,message", [
    ("tests.helpers.own_envs:raising", "oracle 'tests.helpers.own_envs:raising' raised ValueError for the query 'Is the goal to the right?': no sensor"),
    ("tests.helpers.own_envs:not_bool", "oracle 'tests.helpers.own_envs:not_bool' returned 'yes' (str) for the query 'Is the goal to the right?'; "
                          "it must return a bool"),
])
def test_bad_oracles_are_one_line_naming_the_query(oracle, message):
    env = own(oracle=oracle)
    env.reset(seed=0)
    with pytest.raises(OracleFailed) as err:
        env.answer(QUERY)
    assert str(err.value) == message


def test_no_oracle_means_nothing_answerable():
    env = make_env(resolve_env("tests.helpers.own_envs:Corridor", {}), image_size=8)
    env.reset(seed=0)
    assert QUERY not in env.ORACLE
    with pytest.raises(UnknownQueryError, match="pass --oracle module:function"):
        env.answer(QUERY)


# --- the CLIs -------------------------------------------------------------------------------------
def test_cerl_check_env_checks_the_mapping_and_the_oracle(tree):
    runner = CliRunner()
    ok = runner.invoke(check_main, [tree, "--env", "tests.helpers.own_envs:Corridor", "--oracle", "tests.helpers.own_envs:truth"])
    assert ok.exit_code == 0 and "fits tests.helpers.own_envs:Corridor" in ok.output
    unmapped = runner.invoke(check_main, [tree, "--env", "tests.helpers.own_envs:Corridor", "--env-kwargs", '{"names": false}',
                                          "--action-map", "left=0", "--oracle", "tests.helpers.own_envs:truth"])
    assert unmapped.exit_code == 1 and "$.children[0].children[1].function: env 'tests.helpers.own_envs:Corridor' has no action 'right'" in unmapped.output
    bad_oracle = runner.invoke(check_main, [tree, "--env", "tests.helpers.own_envs:Corridor", "--oracle", "tests.helpers.own_envs:not_bool"])
    assert bad_oracle.exit_code == 1 and "returned 'yes' (str)" in bad_oracle.output
    no_image = runner.invoke(check_main, [tree, "--env", "tests.helpers.own_envs:Corridor", "--env-kwargs", '{"obs": "vector"}'])
    assert no_image.exit_code == 2 and "holds no image" in no_image.output and "Traceback" not in no_image.output
    bad_index = runner.invoke(check_main, [tree, "--env", "tests.helpers.own_envs:Corridor", "--action-map", "left=0,right=5"])
    assert bad_index.exit_code == 2 and "right=5 is not an action" in bad_index.output


def test_cerl_run_on_an_own_env_with_its_oracle(tree):
    result = CliRunner().invoke(run_main, ["--tree", tree, "--env", "tests.helpers.own_envs:Corridor", "--oracle", "tests.helpers.own_envs:truth",
                                           "--episodes", "5", "--image-size", "8"])
    assert result.exit_code == 0, result.output
    assert "tests.helpers.own_envs:Corridor | tree" in result.output and "success rate        100.00 %" in result.output


def test_custom_env_is_a_gymnasium_env_for_the_vector_wrappers():
    import gymnasium as gym

    name = resolve_env("tests.helpers.own_envs:Corridor", {"oracle": "tests.helpers.own_envs:truth"})
    vec = gym.vector.SyncVectorEnv([lambda: make_env(name, image_size=8) for _ in range(2)])
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (2, 8, 8, 3)
    vec.close()
    assert isinstance(make_env(name), CustomEnv) and isinstance(EnvSpec(env=name).to_dict(), dict)
    assert isinstance(Corridor(), gym.Env)
