"""Rollout storage and advantage estimation for PPO over behavior-tree decisions.

Two layouts, one per RL method of the paper:

- :class:`FactorizedBuffer` (RL_f): one transition per env step. It stores the image, the
  decisions sampled for *every* query (only the visited ones matter: ``visited`` masks them), the
  summed log-probability of the visited decisions, V(s), the reward and episode flags.
- :class:`DecisionBuffer` (RL_b): one transition per condition decision, with state
  (image, query), the env reward on the last decision of its step and zero on the others.

Time limits: an episode cut by the step limit is not in a terminal state, so its last reward is
bootstrapped with the value of the final observation (``reward += gamma * V(final_obs)``, done by
``training.rollout``) and the GAE recursion is then cut there like at a terminal step. Terminated
episodes get no bootstrap, nor does EZPoints' formula-length truncation (a dead end of the game).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np


def frame_key(image: np.ndarray) -> bytes:
    """A 16-byte digest of an image's bytes: equal for byte-equal images (BLAKE2b; a collision
    is as likely as 2^-64 over 2^32 frames), and small enough to keep one per frame of a rollout."""
    return hashlib.blake2b(np.ascontiguousarray(image).data, digest_size=16).digest()


def frame_ids(images: np.ndarray) -> np.ndarray:
    """``int64 [M]``: the same id for byte-equal images, numbered by first appearance.

    The PPO update encodes each distinct frame of a minibatch once (a FrozenLake or NumberLine
    rollout revisits states, and RL_b's rows repeat the image of a step once per decision).
    """
    ids: dict[bytes, int] = {}
    return np.fromiter((ids.setdefault(frame_key(image), len(ids)) for image in images),
                       dtype=np.int64, count=len(images))


def compute_gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_values: np.ndarray,
                gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """GAE(gamma, lambda) over a ``[T, N]`` rollout; returns ``(advantages, returns)``.

    ``dones[t]`` is true when the episode ended at step ``t`` (terminated or truncated; truncation
    bootstrap must already be folded into ``rewards``). ``last_values`` is V of the observation
    after the last step, used where the rollout stops mid-episode.
    """
    steps = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in reversed(range(steps)):
        next_value = last_values if t == steps - 1 else values[t + 1]
        not_done = 1.0 - dones[t].astype(np.float64)
        delta = rewards[t] + gamma * next_value * not_done - values[t]
        running = delta + gamma * lam * not_done * running
        advantages[t] = running
    return advantages.astype(np.float32), (advantages + values).astype(np.float32)


@dataclass
class FactorizedBatch:
    """Flattened RL_f rollout, ready for minibatches (all arrays share the first axis)."""

    images: np.ndarray  # uint8 [M, H, W, 3]
    decisions: np.ndarray  # bool [M, V]
    visited: np.ndarray  # bool [M, V]
    log_probs: np.ndarray  # float32 [M], sum over visited nodes under the rollout policy
    values: np.ndarray  # float32 [M]
    advantages: np.ndarray  # float32 [M]
    returns: np.ndarray  # float32 [M]

    def __len__(self) -> int:
        return len(self.images)


class FactorizedBuffer:
    """``[T, N]`` storage of one RL_f rollout (T vector steps of N envs)."""

    def __init__(self, steps: int, num_envs: int, image_shape: tuple[int, ...], vocab_size: int):
        self.images = np.zeros((steps, num_envs, *image_shape), dtype=np.uint8)
        self.decisions = np.zeros((steps, num_envs, vocab_size), dtype=bool)
        self.visited = np.zeros((steps, num_envs, vocab_size), dtype=bool)
        self.log_probs = np.zeros((steps, num_envs), dtype=np.float32)
        self.values = np.zeros((steps, num_envs), dtype=np.float32)
        self.rewards = np.zeros((steps, num_envs), dtype=np.float32)
        self.dones = np.zeros((steps, num_envs), dtype=bool)

    def finish(self, last_values: np.ndarray, gamma: float, lam: float) -> FactorizedBatch:
        advantages, returns = compute_gae(self.rewards, self.values, self.dones, last_values, gamma, lam)
        flat = lambda a: a.reshape(-1, *a.shape[2:])  # noqa: E731 - [T, N, ...] -> [T*N, ...]
        return FactorizedBatch(flat(self.images), flat(self.decisions), flat(self.visited), flat(self.log_probs),
                               flat(self.values), flat(advantages), flat(returns))


@dataclass
class DecisionBatch:
    """Flattened RL_b rollout: one row per condition decision."""

    images: np.ndarray  # uint8 [K, H, W, 3]
    query_ids: np.ndarray  # int64 [K]
    decisions: np.ndarray  # bool [K]
    log_probs: np.ndarray  # float32 [K]
    values: np.ndarray  # float32 [K]
    advantages: np.ndarray  # float32 [K]
    returns: np.ndarray  # float32 [K]

    def __len__(self) -> int:
        return len(self.images)


class DecisionBuffer:
    """Per-env sequences of RL_b decision transitions (their lengths differ between envs)."""

    def __init__(self, num_envs: int):
        self.rows: list[list[tuple]] = [[] for _ in range(num_envs)]

    def add(self, env: int, image: np.ndarray, query_id: int, decision: bool, log_prob: float, value: float) -> None:
        self.rows[env].append([image, query_id, decision, log_prob, value, 0.0, False])

    def end_step(self, env: int, reward: float, done: bool) -> None:
        """The env reward lands on the last decision of the step; the episode flag too."""
        last = self.rows[env][-1]
        last[5] += reward
        last[6] = done

    def finish(self, last_values: np.ndarray, gamma: float, lam: float) -> DecisionBatch:
        parts = []
        for env, rows in enumerate(self.rows):
            if not rows:
                continue
            rewards = np.array([[r[5]] for r in rows], dtype=np.float32)
            values = np.array([[r[4]] for r in rows], dtype=np.float32)
            dones = np.array([[r[6]] for r in rows], dtype=bool)
            adv, ret = compute_gae(rewards, values, dones, np.array([last_values[env]]), gamma, lam)
            parts.append((rows, adv[:, 0], ret[:, 0]))
        rows = [r for p in parts for r in p[0]]
        return DecisionBatch(
            images=np.stack([r[0] for r in rows]),
            query_ids=np.array([r[1] for r in rows], dtype=np.int64),
            decisions=np.array([r[2] for r in rows], dtype=bool),
            log_probs=np.array([r[3] for r in rows], dtype=np.float32),
            values=np.array([r[4] for r in rows], dtype=np.float32),
            advantages=np.concatenate([p[1] for p in parts]),
            returns=np.concatenate([p[2] for p in parts]),
        )
