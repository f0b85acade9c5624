import numpy as np
import pytest

from training.buffers import DecisionBuffer, compute_gae


def test_gae_matches_hand_computed_values():
    # One env, three steps, no episode end: deltas then the lambda-discounted sums, by hand.
    gamma, lam = 0.9, 0.8
    rewards = np.array([[1.0], [0.0], [2.0]])
    values = np.array([[0.5], [1.0], [1.5]])
    last = np.array([2.0])
    d2 = 2.0 + 0.9 * 2.0 - 1.5  # 2.3
    d1 = 0.0 + 0.9 * 1.5 - 1.0  # 0.35
    d0 = 1.0 + 0.9 * 1.0 - 0.5  # 1.4
    a2 = d2
    a1 = d1 + 0.72 * a2
    a0 = d0 + 0.72 * a1
    adv, ret = compute_gae(rewards, values, np.zeros((3, 1), bool), last, gamma, lam)
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [a0 + 0.5, a1 + 1.0, a2 + 1.5], rtol=1e-6)


def test_gae_cuts_at_episode_ends_and_uses_paper_defaults():
    rewards = np.array([[0.0, 1.0], [1.0, 0.0]])
    values = np.array([[0.2, 0.4], [0.3, 0.6]])
    dones = np.array([[False, True], [True, False]])
    adv, _ = compute_gae(rewards, values, dones, np.array([9.0, 0.5]), 0.99, 0.95)
    # env 0: step 1 ends the episode, so the last value 9.0 is never used.
    a01 = 1.0 - 0.3
    a00 = 0.0 + 0.99 * 0.3 - 0.2 + 0.99 * 0.95 * a01
    # env 1: step 0 ends its episode; step 1 bootstraps from 0.5.
    a11 = 0.0 + 0.99 * 0.5 - 0.6
    a10 = 1.0 - 0.4
    np.testing.assert_allclose(adv, [[a00, a10], [a01, a11]], rtol=1e-6)


def test_expanded_buffer_puts_reward_on_the_last_decision_of_a_step():
    buf = DecisionBuffer(num_envs=1)
    image = np.zeros((4, 4, 3), np.uint8)
    for q in range(3):  # one env step with three decisions
        buf.add(0, image, q, True, -0.1, 0.0)
    buf.end_step(0, reward=1.0, done=True)
    batch = buf.finish(np.array([0.0]), gamma=0.5, lam=1.0)
    # values are 0: advantage of decision i is gamma^(n - 1 - i) * reward (credit attenuation).
    np.testing.assert_allclose(batch.advantages, [0.25, 0.5, 1.0])
    assert batch.query_ids.tolist() == [0, 1, 2]


@pytest.mark.parametrize("n", [3, 10, 101])
def test_split_811(n):
    from training.supervised import split_811

    train, val, test = split_811(n, np.random.default_rng(0))
    assert len(val) == len(test) == n // 10 if n >= 10 else len(val) == len(test) == 1
    assert sorted(np.concatenate([train, val, test]).tolist()) == list(range(n))


def test_frame_ids_number_byte_equal_images_by_first_appearance():
    from training.buffers import frame_ids

    a, b, c = (np.full((4, 4, 3), v, np.uint8) for v in (1, 2, 3))
    b_again = b.copy()
    b_again.flags.writeable = False  # equal bytes, another array
    images = np.stack([b, a, b_again, c, a, b])
    assert frame_ids(images).tolist() == [0, 1, 0, 2, 1, 0]
    one_pixel_off = b.copy()
    one_pixel_off[3, 3, 2] += 1
    assert frame_ids(np.stack([b, one_pixel_off])).tolist() == [0, 1]
    assert frame_ids(np.zeros((0, 4, 4, 3), np.uint8)).tolist() == []
