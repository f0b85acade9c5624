"""Training arguments, the methods of the paper's Table 1, and the two profiles.

Methods (``--method``), each row of Table 1 being one command:

| Table 1 row | command |
|---|---|
| BC | ``--method bc`` |
| DAgger | ``--method dagger`` |
| RL_b | ``--method rl_b`` |
| RL_f | ``--method rl_f`` |
| init_BC + RL_f + ER 1.0 | ``--method rl_f --init bc --er-coef 1.0`` |
| init_BC + RL_f + ER 0.1 (CERL) | ``--method cerl`` (= ``rl_f --init bc --er-coef 0.1``) |
| RL_f + ER 0.1 (no init) | ``--method rl_f --er-coef 0.1`` |
| init_BC + RL_f (no ER) | ``--method rl_f --init bc`` |
| init_DA + RL_f + ER 0.1 | ``--method rl_f --init dagger --er-coef 0.1`` |

Profiles: ``paper`` is Table 5 exactly; ``cpu`` is what trains each task in minutes on a 2-core
CPU (smaller images, shorter rollouts, a larger learning rate, fewer iterations).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from cerl_deploy.noise import LabelNoise
from cerl_deploy.vlm.client import VLMConfig
from training.imitation import DaggerConfig
from training.ppo import PPOConfig
from training.supervised import SupervisedConfig

METHODS = ("bc", "dagger", "rl_f", "rl_b", "cerl")
EXPERTS = ("oracle", "vlm")
INITS = ("none", "bc", "dagger")
SMALL_TASKS = ("numberline", "frozenlake-4x4")  # Table 5: budget 1,000 and DAgger quota 100
SHORT_TASKS = ("numberline", "blackjack")  # Table 5: 200 PPO iterations instead of 500


@dataclass(frozen=True)
class Profile:
    """Everything a profile fixes; :meth:`budget`, :meth:`dagger` and :meth:`rl_iterations` give per-task values."""

    name: str
    image_size: int
    """Side of the square observation."""
    rl_iterations_short: int
    """PPO iterations for NumberLine and BlackJack."""
    rl_iterations_long: int
    """PPO iterations for the other tasks."""
    rollout_steps: int
    """Env steps per PPO iteration (T), across all envs."""
    num_envs: int
    """Envs stepped together (one batched forward per vector step)."""
    lr: float
    """PPO learning rate (Adam), linearly annealed to 0 when ``anneal_lr``."""
    anneal_lr: bool
    eval_interval: int
    """Greedy evaluation every this many PPO iterations."""
    eval_episodes: int
    ppo: PPOConfig
    supervised: SupervisedConfig
    budget_small: int
    """Expert label budget for NumberLine and FrozenLake 4x4."""
    budget_large: int
    dagger_quota_small: int
    dagger_quota_large: int
    rl_iterations_per_task: tuple[tuple[str, int], ...] = ()
    """(task, PPO iterations) pairs that override ``rl_iterations_short`` / ``_long``."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    normalize_rewards: bool = False
    """Divide PPO rewards by the running std of the discounted return (gymnasium's NormalizeReward)."""

    def budget(self, task: str) -> int:
        return self.budget_small if task in SMALL_TASKS else self.budget_large

    def dagger(self, task: str) -> DaggerConfig:
        return DaggerConfig(quota=self.dagger_quota_small if task in SMALL_TASKS else self.dagger_quota_large)

    def rl_iterations(self, task: str) -> int:
        override = dict(self.rl_iterations_per_task).get(task)
        if override is not None:
            return override
        return self.rl_iterations_short if task in SHORT_TASKS else self.rl_iterations_long


PROFILES = {
    "paper": Profile(
        name="paper", image_size=128, rl_iterations_short=200, rl_iterations_long=500, rollout_steps=2000,
        num_envs=8, lr=5e-5, anneal_lr=True, eval_interval=10, eval_episodes=100,
        ppo=PPOConfig(epochs=4, minibatch_size=256, clip=0.2, value_coef=0.5, entropy_coef=0.05),
        supervised=SupervisedConfig(batch_size=64, epochs=100, patience=30, lr=1e-4),
        budget_small=1000, budget_large=10000, dagger_quota_small=100, dagger_quota_large=1000,
    ),
    # Measured on FrozenLake 4x4 (seed 0): 512-step rollouts plateaued at 90-94% success over 150
    # iterations; 1,024-step rollouts reached 95-96% by iteration 60. 96x96 images did no better
    # than 64x64 at twice the cost. NumberLine's RL_f from scratch was at 89% after 30 iterations.
    "cpu": Profile(
        name="cpu", image_size=64, rl_iterations_short=60, rl_iterations_long=80, rollout_steps=1024,
        num_envs=16, lr=2.5e-4, anneal_lr=True, eval_interval=5, eval_episodes=100,
        # Huber value loss: EZPoints' +10 rewards gave value errors near 10, whose MSE gradient through
        # the shared image encoder wrecked a perfect BC policy on seed 1 (100% -> 0% success; 100% with
        # Huber). Below an error of 1 it is the MSE, so tasks with rewards in [0, 1] see nearly the
        # same loss (FrozenLake 4x4's CERL from the same BC policy: 98% success, 97% with the MSE).
        ppo=PPOConfig(epochs=4, minibatch_size=256, clip=0.2, value_coef=0.5, entropy_coef=0.05, value_loss="huber"),
        # Table 5's 100 epochs and patience 30: FrozenLake 8x8's BC sat on the per-query base rates
        # (82.2% validation accuracy) for 25 epochs before it learned the images; patience 15 had
        # stopped it there (BC success 0% -> 21%, the best epoch picked by validation accuracy).
        supervised=SupervisedConfig(batch_size=64, epochs=100, patience=30, lr=1e-3),
        # 3,000 labels instead of the paper's 10,000 on the larger tasks: BC on EZPoints' 10,000
        # (16,923 kept rows with repeats) ran 100 epochs in 15 min here, longer than the RL phase.
        budget_small=1000, budget_large=3000, dagger_quota_small=100, dagger_quota_large=300,
        # FrozenLake 4x4's CERL: 80 iterations ended seed 0 (2 threads) and seed 2 (1 thread) at 94%,
        # still rising; 160 (10 min idle, 2 threads) end seeds 0, 1, 2 at 98, 100, 98% success and
        # 96.5-98.5% decision accuracy.
        rl_iterations_per_task=(("frozenlake-4x4", 160),),
    ),
}


@dataclass
class TrainArgs:
    """One training run (``cerl-train``); ``None`` fields take the profile's per-task value."""

    task: str
    """Built-in task name, e.g. ``frozenlake-4x4``."""
    method: str = "cerl"
    """``bc``, ``dagger``, ``rl_f``, ``rl_b`` or ``cerl`` (= ``rl_f`` + ``--init bc`` + ``--er-coef 0.1``)."""
    init: str | None = None
    """Initialisation before RL: ``none``, ``bc`` or ``dagger`` (RL methods only)."""
    er_coef: float | None = None
    """lambda_ER, the weight of the expert cross-entropy in every PPO update (RL methods only)."""
    budget: int | None = None
    """Expert labels to buy (exactly; fewer only if the task has fewer distinct pairs)."""
    seed: int = 0
    """Seeds torch, numpy and the training episodes (never the evaluation episodes)."""
    out: str = "runs/run"
    """Run folder: labels, metrics, checkpoints, plot, report."""
    profile: str = "cpu"
    """``cpu`` or ``paper`` (Table 5)."""
    iterations: int | None = None
    """PPO iterations."""
    rollout_steps: int | None = None
    """Env steps per PPO iteration."""
    num_envs: int | None = None
    image_size: int | None = None
    lr: float | None = None
    """PPO learning rate (annealed linearly to 0 when the profile anneals)."""
    minibatch_size: int | None = None
    """PPO transitions per gradient step (RL_f: env steps; RL_b: decisions)."""
    num_minibatches: int | None = None
    """Split each rollout into this many minibatches instead of using ``minibatch_size``."""
    normalize_rewards: bool | None = None
    """Scale PPO rewards by the running std of the discounted return (see :class:`Profile`)."""
    value_loss: str | None = None
    """``mse`` or ``huber`` (:class:`~training.ppo.PPOConfig`)."""
    target_kl: float | None = None
    """Stop an iteration's PPO minibatches past 1.5x this approx-KL (:class:`~training.ppo.PPOConfig`)."""
    eval_interval: int | None = None
    eval_episodes: int | None = None
    sup_epochs: int | None = None
    """Maximum supervised epochs (BC, DAgger updates)."""
    precision: str = "auto"
    """``auto`` (bf16 where the CPU runs it natively), ``bf16`` or ``fp32``."""
    threads: int | None = None
    """torch intra-op threads (default: torch's choice)."""
    expert: str = "oracle"
    """Who labels: ``oracle`` (the env's ground truth) or ``vlm`` (an OpenAI-compatible server, ``vlm``)."""
    expert_noise: float = 0.0
    """Probability that the oracle's answer is flipped (emulates an imperfect VLM)."""
    expert_noise_query: tuple[tuple[str, float], ...] = ()
    """Per-query flip probabilities of the oracle, overriding ``expert_noise`` for those queries."""
    vlm: VLMConfig | None = None
    """The VLM expert's server and settings (``expert == "vlm"``); holds no API key."""
    resume: bool = False
    """Continue the run in ``out`` from its last checkpoint (labels already bought are reused)."""
    tensorboard: bool = True
    """Also write TensorBoard event files (``out/tensorboard``) when the tensorboard package is installed."""

    def resolved(self) -> "ResolvedArgs":
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        profile = PROFILES[self.profile]
        method, init, er = self.method, self.init, self.er_coef
        if method == "cerl":
            method, init, er = "rl_f", init or "bc", 0.1 if er is None else er
        if method in ("bc", "dagger"):
            if init not in (None, "none") or er not in (None, 0.0):
                raise ValueError(f"--init and --er-coef apply to RL methods, not {method}")
            init, er = "none", 0.0
        init, er = init or "none", 0.0 if er is None else er
        if init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {init!r}")
        if self.expert not in EXPERTS:
            raise ValueError(f"expert must be one of {EXPERTS}, got {self.expert!r}")
        if self.expert == "vlm" and self.vlm is None:
            raise ValueError("--expert vlm needs --vlm-base-url and --vlm-model")
        if self.expert != "vlm" and self.vlm is not None:
            raise ValueError("VLM settings need --expert vlm")
        if self.expert != "oracle" and (self.expert_noise or self.expert_noise_query):
            raise ValueError("--expert-noise and --expert-noise-query apply to --expert oracle")
        if self.minibatch_size is not None and self.num_minibatches is not None:
            raise ValueError("give --minibatch-size or --minibatches, not both")
        pick = lambda mine, default: default if mine is None else mine  # noqa: E731
        sup = replace(profile.supervised, epochs=pick(self.sup_epochs, profile.supervised.epochs))
        return ResolvedArgs(
            task=self.task, method=method, requested_method=self.method, init=init, er_coef=er,
            budget=pick(self.budget, profile.budget(self.task)), seed=self.seed, out=self.out, profile=profile.name,
            iterations=pick(self.iterations, profile.rl_iterations(self.task)),
            rollout_steps=pick(self.rollout_steps, profile.rollout_steps), num_envs=pick(self.num_envs, profile.num_envs),
            image_size=pick(self.image_size, profile.image_size),
            eval_interval=pick(self.eval_interval, profile.eval_interval),
            eval_episodes=pick(self.eval_episodes, profile.eval_episodes), lr=pick(self.lr, profile.lr), anneal_lr=profile.anneal_lr,
            gamma=profile.gamma, gae_lambda=profile.gae_lambda,
            normalize_rewards=pick(self.normalize_rewards, profile.normalize_rewards),
            ppo=replace(profile.ppo, er_coef=er, minibatch_size=pick(self.minibatch_size, profile.ppo.minibatch_size),
                        num_minibatches=pick(self.num_minibatches, profile.ppo.num_minibatches),
                        target_kl=pick(self.target_kl, profile.ppo.target_kl),
                        value_loss=pick(self.value_loss, profile.ppo.value_loss)),
            supervised=sup, dagger=profile.dagger(self.task), precision=self.precision, threads=self.threads,
            expert=self.expert, expert_noise=self.expert_noise,
            expert_noise_query=tuple((str(q), float(r)) for q, r in self.expert_noise_query), vlm=self.vlm,
            tensorboard=self.tensorboard,
        )


@dataclass(frozen=True)
class ResolvedArgs:
    """Every setting of a run, with the profile applied; written to ``config.json``."""

    task: str
    method: str
    requested_method: str
    init: str
    er_coef: float
    budget: int
    seed: int
    out: str
    profile: str
    iterations: int
    rollout_steps: int
    num_envs: int
    image_size: int
    eval_interval: int
    eval_episodes: int
    lr: float
    anneal_lr: bool
    gamma: float
    gae_lambda: float
    normalize_rewards: bool
    ppo: PPOConfig
    supervised: SupervisedConfig
    dagger: DaggerConfig
    precision: str
    threads: int | None
    expert: str
    expert_noise: float
    expert_noise_query: tuple[tuple[str, float], ...] = ()
    vlm: VLMConfig | None = None
    tensorboard: bool = True

    @property
    def label_noise(self) -> LabelNoise:
        return LabelNoise(self.expert_noise, dict(self.expert_noise_query))

    @property
    def uses_rl(self) -> bool:
        return self.method in ("rl_f", "rl_b")

    @property
    def needs_labels(self) -> bool:
        return not self.uses_rl or self.init != "none" or self.er_coef > 0

    def to_dict(self) -> dict:
        return asdict(self)
