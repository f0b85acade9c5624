"""Rollouts of the tree policy on a vector of envs: one batched model call per vector step.

Rollouts run in fp32; bf16 autocast is kept for the large-batch gradient steps (measurements:
docs/results.md).

At each step the classifier gives p(true) for every vocabulary query of every env in one forward
pass; all decisions are sampled up front and each env's executor reads only the ones its
traversal visits. That is the same distribution as sampling lazily, since node decisions are
independent given the state (the paper's Eq. 4), and it keeps model calls out of the tree loop.

The weights do not change during a rollout, so each distinct frame goes through the model once
per rollout (:class:`ForwardCache`): a state revisited (NumberLine has 30) reuses its logits and
value, and only new frames are encoded, in one batch per step.

With ``normalize_rewards`` the buffers get rewards divided by the running std of the discounted
return (gymnasium's ``NormalizeReward``, done here so that the episode statistics stay in the
env's own units). It is off by default (why: docs/results.md).

With ``revisit_penalty`` a step onto a frame already seen in the episode costs that much reward
(:class:`RevisitTracker`); the statistics keep the task's return and count the revisits.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import gymnasium as gym
from gymnasium.wrappers.utils import RunningMeanStd
import numpy as np
import torch

from cerl_deploy.tasks import make_env
from cerl_deploy.executor import Executor, TickResult
from cerl_deploy.tree import TreeSpec
from training.buffers import DecisionBuffer, FactorizedBuffer, frame_key
from training.device import device_of
from training.env_workers import WorkerVectorEnv
from training.model import ConditionClassifier
from training.precision import inference_threads
from training.timing import PhaseTimer


VECTOR_ENVS = ("sync", "async")
"""How the training envs run: ``sync`` in this process, one after another (gymnasium's SyncVectorEnv);
``async`` in worker processes: one per env (gymnasium's AsyncVectorEnv) or ``workers`` of them, each
stepping a group of envs (:class:`~training.env_workers.WorkerVectorEnv`). Same seeds, same results."""


def make_vector_env(task: str, num_envs: int, image_size: int, mode: str = "sync",
                    workers: int | None = None) -> gym.vector.VectorEnv:
    """SAME_STEP autoreset: a finished episode's last observation arrives in ``info["final_obs"]``.

    Env ``i`` is reset with ``seed + i`` in every mode, so the mode never changes the episodes."""
    if mode not in VECTOR_ENVS:
        raise ValueError(f"vector env must be one of {VECTOR_ENVS}, got {mode!r}")
    env_fns = [partial(make_env, task, image_size=image_size) for _ in range(num_envs)]
    if mode == "sync":
        return gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    # forkserver: the workers do not inherit the trainer's torch threads (fork after threads can hang)
    if workers is not None and workers != num_envs:
        return WorkerVectorEnv(env_fns, workers, context="forkserver")
    return gym.vector.AsyncVectorEnv(env_fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def _local_env(vec: gym.vector.VectorEnv) -> gym.Env:
    """An env of ``vec`` in this process, for its constants (step limit, action names)."""
    if isinstance(vec, gym.vector.SyncVectorEnv):
        return vec.envs[0]
    env = vec.env_fns[0]()  # the async workers' envs live in other processes: build one here
    env.close()
    return env


class TreeDriver:
    """The tree's executor and the label -> action index map; ticks all envs from a decision matrix."""

    def __init__(self, spec: TreeSpec, env: gym.Env, num_envs: int):
        self.spec = spec
        self.executor = Executor(spec)  # the tree keeps no state between ticks: one serves every env
        self.action_index = {label: env.unwrapped.action_index(label) for label in spec.actions}
        # The first leaf is ticked first on every tick: RL_b bootstraps truncations with V(s, q_first).
        first_leaf = next(n for n in spec.nodes if not n.children)
        self.first_query = first_leaf.query_id if first_leaf.type == "condition" else 0

    def tick_all(self, decisions: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[TickResult]]:
        """``decisions [N, V] bool`` -> actions ``[N]``, visited mask ``[N, V]`` and the tick results."""
        results = self.executor.tick_rows(decisions.tolist())
        visited = np.zeros(decisions.shape, dtype=bool)
        for i, result in enumerate(results):
            for v in result.visits:
                visited[i, v.query_id] = True
        actions = np.array([self.action_index[r.action] for r in results], dtype=np.int64)
        return actions, visited, results


@dataclass
class EpisodeStats:
    """Episodes that ended during a rollout."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    revisits: list[int] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        if not self.returns:
            return {"rollout/episodes": 0}
        return {"rollout/episodes": len(self.returns), "rollout/return": float(np.mean(self.returns)),
                "rollout/length": float(np.mean(self.lengths)), "rollout/success_rate": float(np.mean(self.successes)),
                "rollout/revisits": float(np.mean(self.revisits))}


class RevisitTracker:
    """The frames each env's episode has shown, to find the steps that return to one.

    Why it is worth a penalty (``--revisit-penalty``): the deployed policy is greedy and memoryless
    and the built-in envs are deterministic, so a frame it meets twice in an episode starts a loop
    that lasts until the step limit. The sampled training policy leaves such a loop after a tick or
    two, so the task's reward barely charges for it (BabyAI: 0.009 per step) while the greedy policy
    fails the episode. A revisit is judged on the frame the step leads to, which for a step that
    ends the episode is its final observation.
    """

    def __init__(self, first_obs: np.ndarray):
        self.seen = [{frame_key(image)} for image in first_obs]
        self.counts = np.zeros(len(first_obs), dtype=np.int64)

    def step(self, obs: np.ndarray, done: np.ndarray, final_obs) -> np.ndarray:
        """``bool [N]``: which envs' step led to a frame their episode has shown before."""
        revisited = np.zeros(len(obs), dtype=bool)
        for i, seen in enumerate(self.seen):
            key = frame_key(final_obs[i] if done[i] else obs[i])
            revisited[i] = key in seen
            seen.add(key)
        self.counts += revisited
        return revisited

    def end_episode(self, i: int, first_obs: np.ndarray) -> int:
        """Env ``i``'s revisits in the episode that ended; its next episode starts at ``first_obs``."""
        count, self.counts[i] = int(self.counts[i]), 0
        self.seen[i] = {frame_key(first_obs)}
        return count


class ForwardCache:
    """``forward(images) -> (logits, values)`` on CPU tensors, computed once per distinct frame.

    Valid while the weights stay fixed: one rollout. A batch's new frames are encoded together
    (each once); frames seen before in the rollout are looked up by :func:`~training.buffers.frame_key`.
    """

    def __init__(self, forward, device: torch.device):
        self.forward = forward
        self.device = device
        self.rows: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}

    def __call__(self, images: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        keys = [frame_key(image) for image in images]
        new = {key: i for i, key in enumerate(keys) if key not in self.rows}
        if new:
            logits, values = self.forward(torch.from_numpy(images[list(new.values())]).to(self.device))
            for key, row_logits, row_values in zip(new, logits.float().cpu(), values.float().cpu()):
                self.rows[key] = (row_logits, row_values)
        return (torch.stack([self.rows[key][0] for key in keys]), torch.stack([self.rows[key][1] for key in keys]))


class RolloutRunner:
    """Keeps the vector env's current observations between iterations and fills the buffers.

    ``seed`` seeds the decision sampling, and the envs' reset too unless ``env_seed`` is given.
    """

    def __init__(self, vec: gym.vector.VectorEnv, spec: TreeSpec, seed: int, gamma: float,
                 normalize_rewards: bool = False, env_seed: int | None = None, revisit_penalty: float = 0.0):
        self.vec = vec
        self.spec = spec
        self.num_envs = vec.num_envs
        local = _local_env(vec)
        self.max_steps = local.unwrapped.max_steps
        self.driver = TreeDriver(spec, local, self.num_envs)
        self.gamma = gamma
        self.generator = torch.Generator().manual_seed(seed)
        self.obs, _ = vec.reset(seed=seed if env_seed is None else env_seed)
        self._returns = np.zeros(self.num_envs)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)
        self.revisit_penalty = revisit_penalty
        self.revisits = RevisitTracker(self.obs)
        # gymnasium's NormalizeReward, applied here so that the episode statistics stay in raw reward
        self.reward_rms = RunningMeanStd(shape=()) if normalize_rewards else None
        self._discounted = np.zeros(self.num_envs)
        self.timer = PhaseTimer()  # time/rollout_{model,tree,env}_s, taken by the training loop

    def _sample(self, logits: torch.Tensor) -> tuple[np.ndarray, torch.Tensor]:
        # sampled on the host with the host generator: the same draws on every device
        log_p = torch.log_softmax(logits.float().cpu(), dim=-1)
        decisions = torch.bernoulli(log_p[..., 1].exp(), generator=self.generator).bool()
        node_log_p = log_p.gather(-1, decisions.long().unsqueeze(-1)).squeeze(-1)
        return decisions.numpy(), node_log_p

    def _step_envs(self, actions: np.ndarray, stats: EpisodeStats):
        with self.timer.phase("time/rollout_env_s"):
            obs, rewards, terminated, truncated, info = self.vec.step(actions)
        done = terminated | truncated
        revisited = self.revisits.step(obs, done, info.get("final_obs"))
        self._returns += rewards
        self._lengths += 1
        # Only the step limit is a time limit. EZPoints' other truncation (GymCards' formula length
        # limit) ends the game in a dead end: bootstrapping it would give a failure the value of play.
        time_limited = truncated & ~terminated & (self._lengths >= self.max_steps)
        for i in np.flatnonzero(done):
            stats.returns.append(float(self._returns[i]))
            stats.lengths.append(int(self._lengths[i]))
            stats.successes.append(bool(info["final_info"]["success"][i]))
            stats.revisits.append(self.revisits.end_episode(i, obs[i]))
            self._returns[i], self._lengths[i] = 0.0, 0
        final_obs = np.stack([info["final_obs"][i] for i in np.flatnonzero(time_limited)]) if time_limited.any() else None
        self.obs = obs
        if self.revisit_penalty:
            rewards = rewards - self.revisit_penalty * revisited
        return self._scaled(rewards, terminated, done).astype(np.float32), done, time_limited, final_obs

    def state(self) -> dict:
        """What --resume needs besides the model: the reward scale's running moments."""
        rms = self.reward_rms
        return {} if rms is None else {"reward_rms": [float(rms.mean), float(rms.var), float(rms.count)]}

    def load_state(self, state: dict) -> None:
        if self.reward_rms is not None:
            rms = self.reward_rms
            rms.mean, rms.var, rms.count = (np.float64(v) for v in state["reward_rms"])

    def _scaled(self, rewards: np.ndarray, terminated: np.ndarray, done: np.ndarray) -> np.ndarray:
        """Rewards divided by the running std of the discounted return when normalizing, exactly as
        ``gymnasium.wrappers.vector.NormalizeReward`` does with SAME_STEP autoreset."""
        if self.reward_rms is None:
            return rewards
        self._discounted = self._discounted * self.gamma * (1 - terminated) + rewards
        self.reward_rms.update(self._discounted)
        self._discounted[done] = 0.0
        return rewards / np.sqrt(self.reward_rms.var + 1e-8)

    @torch.inference_mode()
    @inference_threads()
    def collect_factorized(self, model: ConditionClassifier, steps: int, lam: float):
        """RL_f: ``steps`` vector steps -> (FactorizedBatch, EpisodeStats)."""
        buf = FactorizedBuffer(steps, self.num_envs, self.obs.shape[1:], len(self.spec.vocabulary))
        stats = EpisodeStats()
        timer = self.timer
        forward = ForwardCache(model.logits_and_value, device_of(model))  # decisions and values come back to the CPU
        for t in range(steps):
            with timer.phase("time/rollout_model_s"):
                logits, values = forward(self.obs)
                decisions, node_log_p = self._sample(logits)
            with timer.phase("time/rollout_tree_s"):
                actions, visited, _ = self.driver.tick_all(decisions)
            buf.images[t], buf.decisions[t], buf.visited[t] = self.obs, decisions, visited
            buf.log_probs[t] = (node_log_p * torch.from_numpy(visited)).sum(-1).numpy()
            buf.values[t] = values.numpy()
            rewards, done, time_limited, final_obs = self._step_envs(actions, stats)
            if final_obs is not None:  # bootstrap time limits: the state after them still has value
                with timer.phase("time/rollout_model_s"):
                    _, final_values = forward(final_obs)
                rewards[time_limited] += self.gamma * final_values.numpy()
            buf.rewards[t], buf.dones[t] = rewards, done
        with timer.phase("time/rollout_model_s"):
            _, last_values = forward(self.obs)
        return buf.finish(last_values.numpy(), self.gamma, lam), stats

    @torch.inference_mode()
    @inference_threads()
    def collect_expanded(self, model: ConditionClassifier, steps: int, lam: float):
        """RL_b: ``steps`` vector steps expanded into one transition per decision."""
        buf = DecisionBuffer(self.num_envs)
        stats = EpisodeStats()
        forward = ForwardCache(model.logits_and_query_values, device_of(model))
        q_first = self.driver.first_query
        timer = self.timer
        for _ in range(steps):
            with timer.phase("time/rollout_model_s"):
                logits, values = forward(self.obs)
                decisions, node_log_p = self._sample(logits)
            values = values.numpy()
            with timer.phase("time/rollout_tree_s"):
                actions, _, results = self.driver.tick_all(decisions)
            for i, result in enumerate(results):
                for v in result.visits:
                    buf.add(i, self.obs[i], v.query_id, v.decision, float(node_log_p[i, v.query_id]), float(values[i, v.query_id]))
            rewards, done, time_limited, final_obs = self._step_envs(actions, stats)
            if final_obs is not None:
                _, final_values = forward(final_obs)
                rewards[time_limited] += self.gamma * final_values[:, q_first].numpy()
            for i in range(self.num_envs):
                if buf.rows[i]:  # a tick that visits no condition has no decision to credit
                    buf.end_step(i, float(rewards[i]), bool(done[i]))
        _, last_values = forward(self.obs)
        return buf.finish(last_values[:, q_first].numpy(), self.gamma, lam), stats
