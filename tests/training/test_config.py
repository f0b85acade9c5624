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


def test_every_setting_has_a_docstring():
    import dataclasses

    assert {f.name for f in dataclasses.fields(TrainArgs)} == set(attribute_docstrings(TrainArgs))


def test_profiles_are_partial_trainargs_and_the_user_wins():
    import dataclasses

    for name, profile in PROFILES.items():
        assert isinstance(profile, TrainArgs) and profile.profile == name
    cfg = TrainArgs(task="numberline", profile="paper", lr=1e-3, minibatch_size=32, sup_epochs=2).resolved()
    paper = PROFILES["paper"]
    assert (cfg.lr, cfg.ppo.minibatch_size, cfg.supervised.epochs) == (1e-3, 32, 2)
    assert (cfg.image_size, cfg.rollout_steps, cfg.ppo.clip) == (paper.image_size, paper.rollout_steps, paper.ppo.clip)
    # resolved settings are complete, and resolving them again changes nothing
    assert all(getattr(cfg, f.name) is not None for f in dataclasses.fields(cfg) if f.name not in ("threads", "vlm", "num_minibatches", "target_kl",
                                                                                                "stop_at_success", "stop_patience", "env_workers"))  # None: off (env_workers: one per env)
    assert cfg.resolved() == cfg


def test_the_entropy_coefficient_defaults_to_table_5s_and_the_flag_sets_ppos():
    assert TrainArgs(task="babyai-pickup").resolved().ppo.entropy_coef == 0.05
    assert TrainArgs(task="babyai-pickup", profile="paper").resolved().ppo.entropy_coef == 0.05
    cfg = TrainArgs(task="babyai-pickup", entropy_coef=0.01).resolved()
    assert cfg.ppo.entropy_coef == cfg.entropy_coef == 0.01 and cfg.to_dict()["ppo"]["entropy_coef"] == 0.01
    assert cfg.resolved() == cfg


def test_config_json_keys_are_the_settings_less_the_nested_shorthands():
    import dataclasses

    from training.config import NESTED_SHORTHANDS

    keys = list(TrainArgs(task="frozenlake-4x4").resolved().to_dict())
    assert keys == [f.name for f in dataclasses.fields(TrainArgs) if f.name not in NESTED_SHORTHANDS]
    assert {"ppo", "supervised", "dagger", "requested_method"} <= set(keys)


def test_cerl_train_options_are_the_trainargs_fields():
    """Each option of cerl-train is a TrainArgs field of the same name and default (None: the
    profile's), and each field but the listed NOT_OPTIONS is an option; the VLM options build
    ``TrainArgs.vlm``."""
    import dataclasses

    from training.cli import main
    from training.config import NOT_OPTIONS

    from cerl_deploy.tasks.env_spec import env_options

    # --env (a built-in task or an own env, with --oracle, --action-map, ...) and --frames choose TrainArgs.task
    own_env = {p.name for p in env_options(lambda **kw: None).__click_params__} | {"env", "frames_dir"}
    not_fields = {"tree_path", "quiet", "json_path", "time_breakdown", "help", "version"} | own_env  # display options
    params = {p.name: p for p in main.params if p.name not in not_fields and not p.name.startswith("vlm_")}
    fields = {f.name: f for f in dataclasses.fields(TrainArgs) if f.name not in NOT_OPTIONS and f.name != "task"}
    assert set(params) == set(fields) and not set(params) & set(NOT_OPTIONS)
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


def test_the_dagger_mixture_options_set_the_schedule_and_default_to_the_papers():
    from training.imitation import DaggerConfig

    default = TrainArgs(task="frozenlake-4x4", method="dagger").resolved()
    assert default.dagger == DaggerConfig(quota=100, beta0=1.0, alpha=0.95, repeats="keep")  # Algorithm 2's
    mine = TrainArgs(task="frozenlake-4x4", method="rl_f", init="dagger", dagger_beta0=0.25, dagger_alpha=0.8).resolved()
    assert mine.dagger == DaggerConfig(quota=100, beta0=0.25, alpha=0.8)
    assert mine.resolved() == mine  # a resolved instance resolves to itself (--resume compares them)
    assert mine.to_dict()["dagger"] == {"quota": 100, "beta0": 0.25, "alpha": 0.8, "repeats": "keep"}


def test_a_dagger_quota_near_the_budget_is_bc_then_the_learners_states():
    """--dagger-quota 2400 --dagger-alpha 0.001 on 3,000 labels: two iterations, the first the
    expert's traversal alone (beta 1), the second (600 labels) the learner's (beta 0.001)."""
    from training.imitation import dagger_beta

    args = TrainArgs(task="babyai-pickup", method="rl_f", init="dagger", dagger_quota=2400, dagger_alpha=0.001).resolved()
    assert args.budget == 3000 and args.dagger.quota == 2400 and args.to_dict()["dagger"]["quota"] == 2400
    assert args.resolved() == args
    assert [dagger_beta(args.dagger, i) for i in range(2)] == [1.0, 0.001]


@pytest.mark.parametrize("settings, message", [
    (dict(method="cerl", dagger_beta0=0.5), "apply to --method dagger or --init dagger"),
    (dict(method="bc", dagger_alpha=0.9), "apply to --method dagger or --init dagger"),
    (dict(method="dagger", dagger_beta0=1.5), "probability from 0 to 1"),
    (dict(method="dagger", dagger_alpha=0.0), "above 0 and at most 1"),
    (dict(method="rl_f", init="bc", dagger_quota=50), "apply to --method dagger or --init dagger"),
    (dict(method="dagger", dagger_quota=0), "1 or more"),
    (dict(method="cerl", dagger_repeats="once"), "apply to --method dagger or --init dagger"),
    (dict(method="dagger", dagger_repeats="twice"), "one of keep, once"),
])
def test_the_dagger_mixture_options_refuse_runs_without_dagger_and_bad_values(settings, message):
    with pytest.raises(ValueError, match=message):
        TrainArgs(task="frozenlake-4x4", **settings).resolved()
