"""PPO updates for the two RL methods of the paper, with optional expert regularization (ER).

RL_f (factorized, Theorem 1): one transition per env step. The step's log-probability is the
sum over the visited condition nodes of log q(y_i | s, q_i), so the PPO ratio is
``exp(sum_i new_i - sum_i old_i) = prod_i q_new / q_old`` and every visited node shares the one
advantage A_t. Entropy is that of the node-level Bernoullis, averaged over visited nodes.

RL_b (expanded baseline): one transition per decision, ratio per node, critic V(s, q).

ER: each minibatch update adds ``er_coef`` times the mean cross-entropy on a minibatch drawn from
the expert dataset D_sup (with ``--loop-labels``, a share of it from the loop rounds' pairs:
:class:`~training.supervised.SharedPairs`).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch

from training.buffers import DecisionBatch, FactorizedBatch, frame_ids
from training.device import device_of
from training.model import ConditionClassifier
from training.precision import autocast
from training.supervised import LabeledPairs, SharedPairs, pair_cross_entropy
from training.timing import PhaseTimer


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (Table 5 defaults)."""

    epochs: int = 4
    """Passes over each rollout."""
    minibatch_size: int = 256
    """Transitions per gradient step."""
    num_minibatches: int | None = None
    """Split every rollout into this many equal minibatches per epoch instead (CleanRL's
    ``num_minibatches``). RL_b's rollout holds one row per decision, about n_t per env step, so the
    same minibatch *size* gives it n_t times RL_f's optimizer steps; the same count gives both the
    same. None: use ``minibatch_size``."""
    clip: float = 0.2
    """Clip range of the probability ratio."""
    value_coef: float = 0.5
    """Weight of the value loss."""
    entropy_coef: float = 0.05
    """Weight of the node-level entropy bonus."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip (CleanRL's default)."""
    er_coef: float = 0.0
    """lambda_ER: weight of the expert cross-entropy term (0 disables ER)."""
    er_batch_size: int = 64
    """Expert pairs drawn per minibatch for the ER term."""
    value_loss: str = "mse"
    """``mse``: 0.5 * (V - R)^2; ``huber``: the same for errors below 1, linear beyond, so that
    large returns cannot swamp the image encoder that the critic shares with the classifier."""
    target_kl: float | None = None
    """Stop an iteration's remaining minibatches once a minibatch's approx-KL from the rollout policy
    exceeds 1.5x this (Stable-Baselines3's rule; that minibatch is not applied). None: never."""


def factorized_log_prob(logits: torch.Tensor, decisions: torch.Tensor, visited: torch.Tensor) -> torch.Tensor:
    """Sum over visited nodes of log q(y_i): ``logits [B, V, 2]``, ``decisions``/``visited [B, V]`` -> ``[B]``."""
    log_p = torch.log_softmax(logits.float(), dim=-1)
    node = log_p.gather(-1, decisions.long().unsqueeze(-1)).squeeze(-1)
    return (node * visited).sum(-1)


def node_entropy(logits: torch.Tensor, visited: torch.Tensor) -> torch.Tensor:
    """Mean Bernoulli entropy over the visited nodes (``visited`` may be all-ones for RL_b rows)."""
    log_p = torch.log_softmax(logits.float(), dim=-1)
    entropy = -(log_p.exp() * log_p).sum(-1)
    return (entropy * visited).sum() / visited.sum().clamp(min=1)


def clipped_surrogate(new_log_p: torch.Tensor, old_log_p: torch.Tensor, advantages: torch.Tensor, clip: float):
    """PPO's clipped policy loss, plus approx-KL and the clipped fraction for logging."""
    log_ratio = new_log_p - old_log_p
    ratio = log_ratio.exp()
    loss = -torch.min(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean().item()
        clipfrac = ((ratio - 1).abs() > clip).float().mean().item()
    return loss, approx_kl, clipfrac


def _normalize(adv: torch.Tensor) -> torch.Tensor:
    return (adv - adv.mean()) / (adv.std() + 1e-8) if adv.numel() > 1 else adv


def _value_loss(values: torch.Tensor, returns: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "huber":  # smooth L1 with beta 1 is 0.5 * err^2 for |err| < 1
        return torch.nn.functional.smooth_l1_loss(values, returns, beta=1.0)
    return 0.5 * (values - returns).pow(2).mean()


def _er_term(model, expert: LabeledPairs | SharedPairs | None, cfg: PPOConfig, rng: np.random.Generator) -> torch.Tensor:
    if expert is None or cfg.er_coef == 0 or len(expert) == 0:
        return torch.zeros((), device=device_of(model))
    return pair_cross_entropy(model, expert.draw(rng, min(cfg.er_batch_size, len(expert))))


def _step(model, optimizer, loss: torch.Tensor, cfg: PPOConfig) -> None:
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.max_grad_norm)
    optimizer.step()


def minibatch_indices(rows: int, cfg: PPOConfig, rng: np.random.Generator) -> list[np.ndarray]:
    """One epoch's shuffled minibatches of row indices, per ``minibatch_size`` or ``num_minibatches``."""
    order = rng.permutation(rows)
    if cfg.num_minibatches is not None:
        return np.array_split(order, min(cfg.num_minibatches, rows))
    return [order[start:start + cfg.minibatch_size] for start in range(0, rows, cfg.minibatch_size)]


def distinct_rows(mb: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For minibatch rows ``mb`` with frame ``ids`` (:func:`training.buffers.frame_ids`): one row
    per distinct frame to encode, and for each row of ``mb`` the index of its frame among them.
    The loss is the same as encoding every row; only the float summation order differs."""
    _, first, inverse = np.unique(ids[mb], return_index=True, return_inverse=True)
    return mb[first], inverse.ravel()


def _old_log_probs(batch, cfg: PPOConfig, precision: str, forward, device: torch.device) -> torch.Tensor:
    """The rollout policy's log-probs, as the updates will compute them.

    The rollout samples in fp32; under bf16 autocast the same weights give log-probs that differ
    by up to about 0.1 (bf16 logits), so the ratio would be off 1 before any step. Recomputing them
    once under the update's precision makes the first minibatch's ratio 1 (approx-KL 0).
    """
    if precision == "fp32":
        return torch.from_numpy(batch.log_probs).to(device)
    rows = np.arange(len(batch))
    with torch.no_grad(), autocast(precision, device.type):
        return torch.cat([forward(chunk)[0].float() for chunk in np.array_split(
            rows, max(1, -(-len(rows) // cfg.minibatch_size)))])


@contextlib.contextmanager
def _critic_alone(model: ConditionClassifier):
    """Inside the block only the critic's weights take gradients (Adam leaves the others, and
    their moments, as they are)."""
    others = [p for name, p in model.named_parameters() if not name.startswith("critic.") and p.requires_grad]
    for p in others:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in others:
            p.requires_grad_(True)


def _run_epochs(model, optimizer, batch, cfg: PPOConfig, rng: np.random.Generator, precision: str,
                expert: LabeledPairs | SharedPairs | None, forward, timer: PhaseTimer | None, critic_only: bool = False) -> dict[str, float]:
    """The PPO epochs shared by both methods. ``forward(mb) -> (new_log_p, entropy, values)``;
    ``timer`` gets the ER batches' forward time as ``time/er_s``. ``critic_only`` (the critic's
    warm-up): the loss is the value loss alone, and only the critic's weights move; every loss is
    still computed and logged, and the random draws are the same."""
    with _critic_alone(model) if critic_only else contextlib.nullcontext():
        return _epochs(model, optimizer, batch, cfg, rng, precision, expert, forward, timer, critic_only)


def _epochs(model, optimizer, batch, cfg: PPOConfig, rng, precision, expert, forward, timer, critic_only):
    timer = timer or PhaseTimer()
    model.train()
    device = device_of(model)
    old_log_p = _old_log_probs(batch, cfg, precision, forward, device)
    logs: dict[str, list[float]] = {k: [] for k in METRICS}
    steps, stopped = 0, False
    for _ in range(cfg.epochs):
        for mb in minibatch_indices(len(batch), cfg, rng):
            with autocast(precision, device.type):
                new_log_p, entropy, values = forward(mb)
                with timer.phase("time/er_s"):
                    er = _er_term(model, expert, cfg, rng).float()
            pg, kl, clipfrac = clipped_surrogate(new_log_p, old_log_p[mb],
                                                 _normalize(torch.from_numpy(batch.advantages[mb]).to(device)), cfg.clip)
            v_loss = _value_loss(values.float(), torch.from_numpy(batch.returns[mb]).to(device), cfg.value_loss)
            for key, value in zip(METRICS, (pg.item(), v_loss.item(), entropy.item(), er.item(), kl, clipfrac)):
                logs[key].append(value)
            stopped = cfg.target_kl is not None and kl > 1.5 * cfg.target_kl
            if stopped:
                break
            if critic_only:
                loss = cfg.value_coef * v_loss
            else:
                loss = pg + cfg.value_coef * v_loss - cfg.entropy_coef * entropy + cfg.er_coef * er
            _step(model, optimizer, loss, cfg)
            steps += 1
        if stopped:
            break
    summary = {key: float(np.mean(values)) for key, values in logs.items()}
    summary["ppo/gradient_steps"] = steps  # RL_b takes about n_t times RL_f's
    summary["ppo/early_stop"] = float(stopped)
    return summary


METRICS = ("loss/policy", "loss/value", "loss/entropy", "loss/er", "ppo/approx_kl", "ppo/clipfrac")


def update_factorized(model: ConditionClassifier, optimizer: torch.optim.Optimizer, batch: FactorizedBatch,
                      cfg: PPOConfig, rng: np.random.Generator, precision: str,
                      expert: LabeledPairs | SharedPairs | None = None, timer: PhaseTimer | None = None,
                      critic_only: bool = False) -> dict[str, float]:
    """RL_f: one rollout, ``cfg.epochs`` passes; the ratio is over the visited nodes of each step.
    ``critic_only``: fit the critic alone (:func:`_run_epochs`)."""

    device = device_of(model)
    images = torch.from_numpy(batch.images).to(device)  # the rollout's images cross to the device once
    ids = frame_ids(batch.images)

    def forward(mb):
        visited = torch.from_numpy(batch.visited[mb]).to(device).float()
        encode, rows = distinct_rows(mb, ids)
        logits, values = model.logits_and_value(images[torch.from_numpy(encode).to(device)], torch.from_numpy(rows).to(device))
        new_log_p = factorized_log_prob(logits, torch.from_numpy(batch.decisions[mb]).to(device), visited)
        return new_log_p, node_entropy(logits, visited), values

    return _run_epochs(model, optimizer, batch, cfg, rng, precision, expert, forward, timer, critic_only)


def update_expanded(model: ConditionClassifier, optimizer: torch.optim.Optimizer, batch: DecisionBatch,
                    cfg: PPOConfig, rng: np.random.Generator, precision: str,
                    expert: LabeledPairs | SharedPairs | None = None, timer: PhaseTimer | None = None,
                    critic_only: bool = False) -> dict[str, float]:
    """RL_b: the same loss with one row per decision and the critic V(s, q)."""

    device = device_of(model)
    images = torch.from_numpy(batch.images).to(device)  # the rollout's images cross to the device once
    ids = frame_ids(batch.images)  # a step's decisions share its image

    def forward(mb):
        encode, rows = distinct_rows(mb, ids)
        logits, values = model.pair_logits_and_value(images[torch.from_numpy(encode).to(device)],
                                                     torch.from_numpy(batch.query_ids[mb]).to(device),
                                                     torch.from_numpy(rows).to(device))
        logits = logits.unsqueeze(1)  # one "node" per row
        decisions = torch.from_numpy(batch.decisions[mb]).to(device).unsqueeze(1)
        ones = torch.ones(decisions.shape, device=device)
        return factorized_log_prob(logits, decisions, ones), node_entropy(logits, ones), values

    return _run_epochs(model, optimizer, batch, cfg, rng, precision, expert, forward, timer, critic_only)
