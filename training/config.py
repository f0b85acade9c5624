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

from cerl_deploy.experts import EXPERTS
from cerl_deploy.experts.noise import LabelNoise
from cerl_deploy.tasks import is_builtin
from cerl_deploy.tasks.registry import task_values
from cerl_deploy.experts.vlm.config import VLMConfig
from training.imitation import DaggerConfig
from training.ppo import PPOConfig
from training.supervised import AUGMENTS, CLASS_WEIGHTS, ROTATION_INVARIANT_TASKS, SupervisedConfig

METHODS = ("bc", "dagger", "rl_f", "rl_b", "cerl")
BC_LABELS = ("visited", "all")
INITS = ("none", "bc", "dagger")


@dataclass(frozen=True)
class Profile:
    """Everything a profile fixes. The per-task values (label budget, DAgger quota, PPO iterations)
    are data in each task's ``task.json`` under the profile's name: :meth:`budget`, :meth:`dagger`
    and :meth:`rl_iterations` read them. Why each value is what it is: docs/results.md."""

    name: str
    """``paper`` or ``cpu``: also the key of the per-task values in each ``task.json``."""
    image_size: int
    """Side of the square observation."""
    rollout_steps: int
    """Env steps per PPO iteration (T), across all envs."""
    num_envs: int
    """Envs stepped together (one batched forward per vector step)."""
    lr: float
    """PPO learning rate (Adam), linearly annealed to 0 when ``anneal_lr``."""
    anneal_lr: bool
    """Anneal the PPO learning rate linearly to 0 over the iterations."""
    eval_interval: int
    """Greedy evaluation every this many PPO iterations."""
    eval_episodes: int
    """Fixed evaluation episodes per evaluation (seeds ``EVAL_SEED_BASE + i``)."""
    ppo: PPOConfig
    """PPO's epochs, minibatches, clipping and loss weights."""
    supervised: SupervisedConfig
    """BC's (and DAgger's) supervised fitting: batch size, epochs, patience, learning rate."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE's lambda."""
    normalize_rewards: bool = False
    """Divide PPO rewards by the running std of the discounted return (gymnasium's NormalizeReward)."""

    def budget(self, task: str) -> int:
        return task_values(task, self.name).budget

    def dagger(self, task: str) -> DaggerConfig:
        return DaggerConfig(quota=task_values(task, self.name).dagger_quota)

    def rl_iterations(self, task: str) -> int:
        return task_values(task, self.name).rl_iterations


PROFILES = {
    "paper": Profile(
        name="paper", image_size=128, rollout_steps=2000,
        num_envs=8, lr=5e-5, anneal_lr=True, eval_interval=10, eval_episodes=100,
        ppo=PPOConfig(epochs=4, minibatch_size=256, clip=0.2, value_coef=0.5, entropy_coef=0.05),
        supervised=SupervisedConfig(batch_size=64, epochs=100, patience=30, lr=1e-4),
    ),
    # The cpu profile's values were chosen by measurement: see docs/results.md.
    "cpu": Profile(
        name="cpu", image_size=64, rollout_steps=1024,
        num_envs=16, lr=2.5e-4, anneal_lr=True, eval_interval=5, eval_episodes=100,
        ppo=PPOConfig(epochs=4, minibatch_size=256, clip=0.2, value_coef=0.5, entropy_coef=0.05, value_loss="huber"),
        supervised=SupervisedConfig(batch_size=64, epochs=100, patience=30, lr=1e-3),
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
    """Vectorized envs (one batched forward per vector step)."""
    image_size: int | None = None
    """Side of the square observation in pixels."""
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
    """PPO iterations between greedy evaluations."""
    eval_episodes: int | None = None
    """Fixed evaluation episodes per evaluation."""
    sup_epochs: int | None = None
    """Maximum supervised epochs (BC, DAgger updates)."""
    sup_class_weight: str = "none"
    """``none`` or ``balanced`` (:attr:`~training.supervised.SupervisedConfig.class_weight`)."""
    sup_augment: str = "none"
    """``none`` or ``rot90`` (:attr:`~training.supervised.SupervisedConfig.augment`; BabyAI and own tasks)."""
    bc_labels: str = "visited"
    """What BC's expert episodes label: ``visited`` (the queries the expert's traversal visits, the
    paper's D_sup) or ``all`` (every query of the tree on each of those states; each is a label)."""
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
        if self.bc_labels not in BC_LABELS:
            raise ValueError(f"bc_labels must be one of {BC_LABELS}, got {self.bc_labels!r}")
        if self.sup_class_weight not in CLASS_WEIGHTS:
            raise ValueError(f"sup_class_weight must be one of {CLASS_WEIGHTS}, got {self.sup_class_weight!r}")
        if self.sup_augment not in AUGMENTS:
            raise ValueError(f"sup_augment must be one of {AUGMENTS}, got {self.sup_augment!r}")
        if self.sup_augment == "rot90" and is_builtin(self.task) and self.task not in ROTATION_INVARIANT_TASKS:
            raise ValueError(f"--sup-augment rot90 changes the answers of {self.task}'s queries; it applies to "
                             f"{', '.join(ROTATION_INVARIANT_TASKS)} and own tasks")
        sup = replace(profile.supervised, epochs=pick(self.sup_epochs, profile.supervised.epochs),
                      class_weight=self.sup_class_weight, augment=self.sup_augment)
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
            tensorboard=self.tensorboard, bc_labels=self.bc_labels,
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
    bc_labels: str = "visited"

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
