import pytest

from cerl_deploy.tasks import TASKS
from training.config import PROFILES, TrainArgs

TABLE_5 = {  # task: (budget, DAgger quota, PPO iterations), the paper's Table 5
    "numberline": (1000, 100, 200), "blackjack": (10000, 1000, 200), "ezpoints": (10000, 1000, 500),
    "frozenlake-4x4": (1000, 100, 500), "frozenlake-8x8": (10000, 1000, 500),
    "babyai-goto": (10000, 1000, 500), "babyai-pickup": (10000, 1000, 500),
}


@pytest.mark.parametrize("task", list(TABLE_5))
def test_paper_profile_is_table_5(task):
    args = TrainArgs(task=task, profile="paper").resolved()
    assert (args.budget, args.dagger.quota, args.iterations) == TABLE_5[task]


@pytest.mark.parametrize("task", list(TASKS))
def test_every_registered_task_has_values_for_every_profile(task):
    for profile in PROFILES:
        values = TASKS[task].values(profile)
        assert min(values.budget, values.dagger_quota, values.rl_iterations) >= 1


def test_the_cpu_profile_values_and_the_flag_wins():
    assert TrainArgs(task="frozenlake-4x4").resolved().iterations == 160
    assert TrainArgs(task="frozenlake-4x4", iterations=3).resolved().iterations == 3
    assert TrainArgs(task="frozenlake-8x8").resolved().iterations == 80
    assert TrainArgs(task="numberline").resolved().iterations == 60
    assert TrainArgs(task="ezpoints").resolved().budget == 3000


def attribute_docstrings(cls) -> dict[str, str]:
    """``field: type`` followed by a string, as CleanRL's ``Args`` documents its fields."""
    import ast
    import inspect
    import textwrap

    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
            docs[node.target.id] = after.value.value
    return docs


@pytest.mark.parametrize("cls", ["Profile", "TrainArgs"])
def test_every_setting_has_a_docstring(cls):
    import dataclasses

    import training.config

    cls = getattr(training.config, cls)
    assert {f.name for f in dataclasses.fields(cls)} == set(attribute_docstrings(cls))


def test_cerl_train_options_are_the_trainargs_fields():
    """Each option of cerl-train is a TrainArgs field of the same name and default (None: the
    profile's), and each field is an option; the VLM options build ``TrainArgs.vlm``."""
    import dataclasses

    from training.cli import main

    from cerl_deploy.tasks.env_spec import env_options

    # an own env's options (--env, --oracle, --action-map, ...) and --frames choose what TrainArgs.task is
    own_env = {p.name for p in env_options(lambda **kw: None).__click_params__} | {"env", "frames_dir"}
    not_fields = {"tree_path", "quiet", "time_breakdown", "help", "version"} | own_env  # display options
    params = {p.name: p for p in main.params if p.name not in not_fields and not p.name.startswith("vlm_")}
    fields = {f.name: f for f in dataclasses.fields(TrainArgs) if f.name != "vlm"}
    assert set(params) == set(fields)
    for name, param in params.items():
        default = fields[name].default
        if default is dataclasses.MISSING or param.multiple or param.required:
            continue
        if getattr(param, "is_flag", False) and default is False:
            continue  # a flag's default is off (click keeps an UNSET sentinel for it)
        assert param.default in (None, default), (name, param.default, default)


def test_the_vlm_options_are_generated_from_vlmconfig():
    import dataclasses

    from cerl_deploy.experts.vlm.config import VLMConfig
    from training.cli import main

    vlm_fields = {f.name: f for f in dataclasses.fields(VLMConfig)}
    params = [p for p in main.params if p.name.startswith("vlm_")]
    assert len(params) >= 10
    for param in params:
        field = vlm_fields[param.name.removeprefix("vlm_")]
        assert param.default == (None if field.default is dataclasses.MISSING else field.default), param.name
