from training.config import PROFILES, SHORT_TASKS, TrainArgs


def test_paper_profile_iterations_are_table_5():
    for task in ("numberline", "blackjack", "frozenlake-4x4", "frozenlake-8x8", "babyai-pickup"):
        assert TrainArgs(task=task, profile="paper").resolved().iterations == (200 if task in SHORT_TASKS else 500)


def test_a_per_task_override_applies_to_its_task_only_and_the_flag_wins():
    cpu = PROFILES["cpu"]
    override = dict(cpu.rl_iterations_per_task)
    assert override, "the CPU profile sets FrozenLake 4x4's iterations"
    for task, iterations in override.items():
        assert TrainArgs(task=task).resolved().iterations == iterations
        assert TrainArgs(task=task, iterations=3).resolved().iterations == 3
    assert TrainArgs(task="frozenlake-8x8").resolved().iterations == cpu.rl_iterations_long
    assert TrainArgs(task="numberline").resolved().iterations == cpu.rl_iterations_short
