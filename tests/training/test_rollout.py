import gymnasium as gym
import numpy as np

from cerl_deploy.tree import TreeSpec
from training.rollout import EpisodeStats, RolloutRunner, make_vector_env
from training.train import default_tree


def test_reward_normalization_matches_gymnasiums_normalize_reward_and_keeps_raw_statistics():
    # EZPoints: -1 / 0 / +10 rewards, episodes end by termination and by the length limit.
    spec = TreeSpec.load(default_tree("ezpoints"))
    runner = RolloutRunner(make_vector_env("ezpoints", 3, 16), spec, seed=7, gamma=0.99, normalize_rewards=True)
    reference = gym.wrappers.vector.NormalizeReward(make_vector_env("ezpoints", 3, 16), gamma=0.99, epsilon=1e-8)
    reference.reset(seed=7)
    raw = RolloutRunner(make_vector_env("ezpoints", 3, 16), spec, seed=7, gamma=0.99)
    rng = np.random.default_rng(0)
    stats, raw_stats, n_actions = EpisodeStats(), EpisodeStats(), runner.vec.single_action_space.n
    scaled_all, raw_all = [], []
    for _ in range(60):
        actions = rng.integers(0, n_actions, 3)
        scaled, done, _, _ = runner._step_envs(actions, stats)
        _, expected, *_ = reference.step(actions)
        unscaled, *_ = raw._step_envs(actions, raw_stats)
        np.testing.assert_allclose(scaled, expected, rtol=1e-6)
        scaled_all.append(scaled)
        raw_all.append(unscaled)
    scaled_all, raw_all = np.concatenate(scaled_all), np.concatenate(raw_all)
    nonzero = raw_all != 0
    assert nonzero.sum() > 10 and not np.allclose(scaled_all[nonzero], raw_all[nonzero])
    assert stats.returns == raw_stats.returns and len(stats.returns) > 5  # statistics in the env's units
    assert runner.state()["reward_rms"][2] > 60 and raw.state() == {}


def test_reward_scale_state_round_trips_for_resume():
    spec = TreeSpec.load(default_tree("ezpoints"))
    first = RolloutRunner(make_vector_env("ezpoints", 2, 16), spec, seed=3, gamma=0.99, normalize_rewards=True)
    rng = np.random.default_rng(1)
    for _ in range(20):
        first._step_envs(rng.integers(0, first.vec.single_action_space.n, 2), EpisodeStats())
    resumed = RolloutRunner(make_vector_env("ezpoints", 2, 16), spec, seed=3, gamma=0.99, normalize_rewards=True)
    resumed.load_state(first.state())
    assert resumed.state() == first.state() and first.state()["reward_rms"][1] != 1.0  # moved off its initial var
    reward, done = np.array([10.0, -1.0]), np.array([True, True])
    np.testing.assert_allclose(resumed._scaled(reward, done, done), first._scaled(reward, done, done))


def test_rl_env_seeds_never_reach_the_evaluation_episodes():
    from cerl_deploy.tasks.episodes import EVAL_SEED_BASE
    from training.train import rl_env_seed

    eval_seeds = range(EVAL_SEED_BASE, EVAL_SEED_BASE + 10**6)
    starts = {(seed, it): rl_env_seed(seed, it, 16) for seed in range(8) for it in range(0, 600, 7)}
    for start in starts.values():
        assert start + 15 < eval_seeds.start or start >= eval_seeds.stop
    assert rl_env_seed(0, 0, 16) == 0 and rl_env_seed(2, 5, 16) == 2_000_011  # runs outside it are unchanged
    assert len(set(starts.values())) == len(starts)


def _plus_presses(runner, presses):
    plus = runner.vec.envs[0].unwrapped.action_names.index("+")
    return [runner._step_envs(np.array([plus]), EpisodeStats())[1:3] for _ in range(presses)]


def test_only_the_step_limit_is_bootstrapped_not_ezpoints_length_limit():
    spec = TreeSpec.load(default_tree("ezpoints"))
    # '+' is always appended; the 7th press finds 6 tokens and GymCards' length limit truncates
    outcomes = _plus_presses(RolloutRunner(make_vector_env("ezpoints", 1, 16), spec, seed=0, gamma=0.99), 7)
    assert [bool(done[0]) for done, _ in outcomes] == [False] * 6 + [True]
    assert not outcomes[-1][1][0]  # a dead end of the game: no bootstrap
    vec = make_vector_env("ezpoints", 1, 16)
    vec.envs[0].unwrapped.max_steps = 3
    outcomes = _plus_presses(RolloutRunner(vec, spec, seed=0, gamma=0.99), 3)
    assert [bool(done[0]) for done, _ in outcomes] == [False, False, True]
    assert outcomes[-1][1][0]  # the step limit: bootstrapped with V(final obs)


def test_the_forward_cache_encodes_each_distinct_frame_once_per_rollout():
    import torch

    from training.model import ClassifierConfig, ConditionClassifier
    from training.rollout import ForwardCache

    torch.manual_seed(0)
    model = ConditionClassifier(ClassifierConfig(vocab_size=3, image_size=16)).eval()
    encoded = []

    def forward(images):
        encoded.append(len(images))
        return model.logits_and_value(images)

    cache = ForwardCache(forward, torch.device("cpu"))
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (4, 16, 16, 3), dtype=np.uint8)
    with torch.inference_mode():
        for step in range(6):
            obs = frames[rng.integers(0, 4, 5)]
            logits, values = cache(obs)
            plain_logits, plain_values = model.logits_and_value(torch.from_numpy(obs))
            torch.testing.assert_close(logits, plain_logits)
            torch.testing.assert_close(values, plain_values)
    assert sum(encoded) == 4  # every frame once, however often it came back


def _frame_revisits(frames):
    """Which step of an episode led back to a frame it had shown: the answer found by comparing arrays."""
    return [any(np.array_equal(frame, seen) for seen in frames[:t]) for t, frame in enumerate(frames)][1:]


def test_revisit_penalty_charges_exactly_the_steps_back_onto_a_frame_and_keeps_the_tasks_return():
    # FrozenLake 4x4 (deterministic): random moves bump into the edges and walk back and forth.
    spec = TreeSpec.load(default_tree("frozenlake-4x4"))
    shaped = RolloutRunner(make_vector_env("frozenlake-4x4", 2, 16), spec, seed=5, gamma=0.99, revisit_penalty=0.25)
    plain = RolloutRunner(make_vector_env("frozenlake-4x4", 2, 16), spec, seed=5, gamma=0.99)
    infos, env_step = [], shaped.vec.step

    def recording_step(actions):  # keeps the final frames of the episodes that end
        out = env_step(actions)
        infos.append(out[4])
        return out

    shaped.vec.step = recording_step
    rng = np.random.default_rng(3)
    episodes, shaped_stats, plain_stats = [[obs] for obs in shaped.obs], EpisodeStats(), EpisodeStats()
    expected, charged, per_episode = [], [], []
    for _ in range(80):
        actions = rng.integers(0, 4, 2)
        rewards, done, _, _ = shaped._step_envs(actions, shaped_stats)
        plain_rewards, *_ = plain._step_envs(actions, plain_stats)
        for i in range(2):
            episodes[i].append(infos[-1]["final_obs"][i] if done[i] else shaped.obs[i])
            expected.append(_frame_revisits(episodes[i])[-1])
            charged.append(bool(np.isclose(plain_rewards[i] - rewards[i], 0.25)))
            assert np.isclose(plain_rewards[i] - rewards[i], 0.25 * expected[-1])
            if done[i]:
                per_episode.append(sum(_frame_revisits(episodes[i])))
                episodes[i] = [shaped.obs[i]]
    assert charged == expected and 10 < sum(expected) < len(expected)
    assert sorted(shaped_stats.revisits) == sorted(per_episode) and len(per_episode) >= 4
    assert shaped_stats.returns == plain_stats.returns  # the task's units
    assert shaped_stats.revisits == plain_stats.revisits  # counted with or without the penalty
    assert shaped_stats.summary()["rollout/revisits"] == np.mean(per_episode)


def test_an_episode_stuck_at_an_edge_until_the_step_limit_is_charged_at_every_step_including_the_last():
    spec = TreeSpec.load(default_tree("frozenlake-4x4"))
    vec = make_vector_env("frozenlake-4x4", 1, 16)
    vec.envs[0].unwrapped.max_steps = 6
    runner = RolloutRunner(vec, spec, seed=0, gamma=0.99, revisit_penalty=0.5)
    stats, left = EpisodeStats(), vec.envs[0].unwrapped.action_names.index("LEFT")
    steps = [runner._step_envs(np.array([left]), stats) for _ in range(6)]  # the start is the top-left corner
    assert [bool(done[0]) for _, done, _, _ in steps] == [False] * 5 + [True]
    assert all(rewards[0] == -0.5 for rewards, *_ in steps) and steps[-1][2][0]  # the last one: the time limit
    assert stats.revisits == [6] and stats.returns == [0.0]
