import copy

import numpy as np
import torch

from training.buffers import FactorizedBatch
from training.model import ClassifierConfig, ConditionClassifier
from training.buffers import frame_ids
from training.ppo import (PPOConfig, clipped_surrogate, distinct_rows, factorized_log_prob, node_entropy,
                          update_factorized)
from training.supervised import LabeledPairs, pair_cross_entropy


def _model(vocab=4, size=16, seed=0):
    torch.manual_seed(seed)
    model = ConditionClassifier(ClassifierConfig(vocab_size=vocab, image_size=size))
    with torch.no_grad():
        model.actor[-1].weight.mul_(100)  # away from p = 0.5 so the terms are not degenerate
    return model


def test_tick_log_prob_sums_exactly_the_visited_nodes():
    logits = torch.randn(2, 4, 2)
    decisions = torch.tensor([[1, 0, 1, 1], [0, 0, 1, 0]], dtype=torch.bool)
    visited = torch.tensor([[1, 1, 0, 0], [0, 1, 1, 1]], dtype=torch.float)
    log_p = torch.log_softmax(logits, -1)
    expected = [log_p[0, 0, 1] + log_p[0, 1, 0], log_p[1, 1, 0] + log_p[1, 2, 1] + log_p[1, 3, 0]]
    torch.testing.assert_close(factorized_log_prob(logits, decisions, visited), torch.stack(expected))


def test_ppo_ratio_is_the_product_over_visited_nodes():
    old, new = torch.randn(1, 5, 2), torch.randn(1, 5, 2)
    decisions = torch.tensor([[1, 0, 1, 0, 1]], dtype=torch.bool)
    visited = torch.tensor([[1, 0, 1, 1, 0]], dtype=torch.float)
    ratio = (factorized_log_prob(new, decisions, visited) - factorized_log_prob(old, decisions, visited)).exp()
    p_new, p_old = torch.softmax(new, -1), torch.softmax(old, -1)
    product = 1.0
    for i in (0, 2, 3):
        y = int(decisions[0, i])
        product *= p_new[0, i, y] / p_old[0, i, y]
    torch.testing.assert_close(ratio[0], product)


def test_clipped_surrogate_clips_both_sides():
    adv = torch.tensor([1.0, -1.0])
    loss, _, clipfrac = clipped_surrogate(torch.log(torch.tensor([2.0, 0.5])), torch.zeros(2), adv, 0.2)
    # positive advantage: min(2 * 1, 1.2 * 1) = 1.2; negative: min(0.5 * -1, 0.8 * -1) = -0.8
    torch.testing.assert_close(loss, -(1.2 - 0.8) / 2 * torch.ones(()))
    assert clipfrac == 1.0


def test_entropy_averages_over_visited_nodes_only():
    logits = torch.zeros(1, 3, 2)
    logits[0, 2] = torch.tensor([0.0, 50.0])  # certain, entropy ~0
    visited = torch.tensor([[1.0, 0.0, 1.0]])
    torch.testing.assert_close(node_entropy(logits, visited), torch.tensor(np.log(2) / 2, dtype=torch.float32))


def _batch(n=8, vocab=4, size=16, seed=1):
    rng = np.random.default_rng(seed)
    return FactorizedBatch(
        images=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        decisions=rng.random((n, vocab)) < 0.5, visited=rng.random((n, vocab)) < 0.7,
        log_probs=rng.normal(-1.5, 0.1, n).astype(np.float32), values=np.zeros(n, np.float32),
        advantages=rng.normal(size=n).astype(np.float32), returns=rng.normal(size=n).astype(np.float32))


def test_er_term_adds_lambda_times_the_expert_cross_entropy_gradient():
    lam, lr = 0.7, 1e-3
    batch = _batch()
    rng = np.random.default_rng(5)
    expert = LabeledPairs(rng.integers(0, 256, (32, 16, 16, 3), dtype=np.uint8), rng.integers(0, 4, 32),
                          rng.random(32) < 0.5)
    cfg = PPOConfig(epochs=1, minibatch_size=len(batch), max_grad_norm=1e9, er_batch_size=64)
    base = _model()

    def one_step(er_coef):
        model = copy.deepcopy(base)
        update_factorized(model, torch.optim.SGD(model.parameters(), lr=lr), batch,
                          PPOConfig(**{**vars(cfg), "er_coef": er_coef}), np.random.default_rng(3), "fp32", expert)
        return torch.cat([p.detach().flatten() for p in model.parameters()])

    with_er, without = one_step(lam), one_step(0.0)
    # Expected: the same draw of expert rows (the rng draws the permutation first), one SGD step.
    draw = np.random.default_rng(3)
    draw.permutation(len(batch))
    index = draw.integers(0, len(expert), size=min(64, len(expert)))
    model = copy.deepcopy(base)
    pair_cross_entropy(model, expert.take(index)).backward()
    grad = torch.cat([p.grad.flatten() if p.grad is not None else torch.zeros(p.numel()) for p in model.parameters()])
    torch.testing.assert_close(with_er - without, -lr * lam * grad, atol=1e-6, rtol=1e-3)


def test_critic_warmup_moves_the_critic_alone_by_the_value_loss_gradient():
    lr, value_coef = 1e-2, 0.5
    batch = _batch()
    rng = np.random.default_rng(5)
    expert = LabeledPairs(rng.integers(0, 256, (32, 16, 16, 3), dtype=np.uint8), rng.integers(0, 4, 32),
                          rng.random(32) < 0.5)
    cfg = PPOConfig(epochs=1, minibatch_size=len(batch), max_grad_norm=1e9, er_coef=1.0, value_coef=value_coef)
    base = _model()
    model = copy.deepcopy(base)
    logs = update_factorized(model, torch.optim.SGD(model.parameters(), lr=lr), batch, cfg, np.random.default_rng(3),
                             "fp32", expert, critic_only=True)
    # Expected: one SGD step on value_coef * the value loss, in the critic's weights only.
    reference = copy.deepcopy(base)
    _, values = reference.logits_and_value(torch.from_numpy(batch.images))
    (value_coef * 0.5 * (values - torch.from_numpy(batch.returns)).pow(2).mean()).backward()
    for (name, before), after, ref in zip(base.named_parameters(), model.parameters(), reference.parameters()):
        if name.startswith("critic."):
            torch.testing.assert_close(after.detach(), before.detach() - lr * ref.grad, atol=1e-6, rtol=1e-4)
        else:
            assert torch.equal(after, before), name  # encoder, queries and classifier: as imitation left them
    assert all(p.requires_grad for p in model.parameters())
    assert logs["loss/er"] > 0 and logs["ppo/gradient_steps"] == 1  # still computed and logged


def test_target_kl_stops_the_updates_before_the_minibatch_that_passes_it():
    model = _model()
    batch = _batch(n=8)
    with torch.no_grad():  # the rollout policy is the model itself: the first minibatch has KL 0
        logits, _ = model.logits_and_value(torch.from_numpy(batch.images))
        batch.log_probs[:] = factorized_log_prob(logits, torch.from_numpy(batch.decisions),
                                                 torch.from_numpy(batch.visited).float()).numpy()

    def run(target_kl):
        m = copy.deepcopy(model)
        cfg = PPOConfig(epochs=2, minibatch_size=4, target_kl=target_kl)
        out = update_factorized(m, torch.optim.Adam(m.parameters(), lr=1e-2), batch, cfg, np.random.default_rng(0), "fp32")
        return out["ppo/gradient_steps"], out["ppo/early_stop"]

    assert run(None) == (4, 0.0)
    assert run(1e-9) == (1, 1.0)  # one step from the rollout policy, then any change exceeds 1.5e-9
    assert run(1e3) == (4, 0.0)


def test_huber_value_loss_is_the_mse_below_one_and_bounds_the_gradient_beyond():
    from training.ppo import _value_loss

    returns = torch.tensor([0.0, 0.0, 0.0])
    small = torch.tensor([0.3, -0.5, 0.9], requires_grad=True)
    torch.testing.assert_close(_value_loss(small, returns, "huber"), _value_loss(small, returns, "mse"))
    big = torch.tensor([10.0, -4.0, 0.5], requires_grad=True)
    _value_loss(big, returns, "huber").backward()
    torch.testing.assert_close(big.grad, torch.tensor([1.0, -1.0, 0.5]) / 3)  # mse's would be [10, -4, 0.5] / 3


def test_num_minibatches_splits_every_rollout_into_that_many_whatever_its_length():
    from training.ppo import minibatch_indices

    rng = np.random.default_rng(0)
    for rows in (1024, 2970, 7):  # an RL_f rollout, an RL_b rollout of ~2.9 decisions per step, a tiny one
        parts = minibatch_indices(rows, PPOConfig(num_minibatches=4), rng)
        assert len(parts) == min(4, rows)
        assert sorted(np.concatenate(parts).tolist()) == list(range(rows))  # each row exactly once
        assert max(map(len, parts)) - min(map(len, parts)) <= 1
    by_size = minibatch_indices(2970, PPOConfig(minibatch_size=256), rng)
    assert [len(p) for p in by_size] == [256] * 11 + [154]


def test_num_minibatches_sets_the_optimizer_steps_per_epoch():
    model = _model()
    cfg = PPOConfig(epochs=3, minibatch_size=2, num_minibatches=2)
    out = update_factorized(model, torch.optim.Adam(model.parameters(), lr=1e-3), _batch(n=10), cfg,
                            np.random.default_rng(0), "fp32")
    assert out["ppo/gradient_steps"] == 6  # minibatch_size 2 alone would give 3 x 5


def test_the_ratio_starts_at_one_under_bf16_autocast():
    # The rollout samples in fp32; the updates run under bf16 autocast. With lr 0 the policy never
    # moves, so every minibatch must see ratio 1: the old log-probs are recomputed in bf16.
    model = _model(vocab=6, size=32)
    batch = _batch(n=64, vocab=6, size=32)
    with torch.no_grad():
        logits, _ = model.logits_and_value(torch.from_numpy(batch.images))
        batch.log_probs[:] = factorized_log_prob(logits, torch.from_numpy(batch.decisions),
                                                 torch.from_numpy(batch.visited).float()).numpy()
    cfg = PPOConfig(epochs=2, minibatch_size=16)
    for precision in ("fp32", "bf16"):
        m = copy.deepcopy(model)
        out = update_factorized(m, torch.optim.SGD(m.parameters(), lr=0.0), batch, cfg, np.random.default_rng(0), precision)
        assert abs(out["ppo/approx_kl"]) < 1e-9, (precision, out["ppo/approx_kl"])
        assert out["ppo/clipfrac"] == 0.0


def test_encoding_each_distinct_frame_once_gives_the_same_outputs_and_gradients():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (5, 16, 16, 3), dtype=np.uint8)
    images = frames[rng.integers(0, 5, 40)]  # a rollout that revisits five states
    mb = rng.permutation(40)[:24]
    encode, rows = distinct_rows(mb, frame_ids(images))
    assert len(encode) == len(set(frame_ids(images)[mb].tolist())) <= 5
    np.testing.assert_array_equal(images[encode][rows], images[mb])

    def loss_and_grads(model, use_rows):
        model.zero_grad()
        if use_rows:
            logits, values = model.logits_and_value(torch.from_numpy(images[encode]), torch.from_numpy(rows))
        else:
            logits, values = model.logits_and_value(torch.from_numpy(images[mb]))
        loss = torch.log_softmax(logits, -1)[..., 1].mean() + values.square().mean()
        loss.backward()
        return logits.detach(), values.detach(), [p.grad.clone() for p in model.parameters()]

    model = _model()
    once, every = loss_and_grads(model, True), loss_and_grads(model, False)
    torch.testing.assert_close(once[0], every[0])
    torch.testing.assert_close(once[1], every[1])
    for g_once, g_every in zip(once[2], every[2]):
        torch.testing.assert_close(g_once, g_every, rtol=1e-4, atol=1e-6)
