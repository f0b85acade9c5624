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

from dataclasses import asdict, dataclass, fields, replace

from gymnasium.envs.registration import load_env_creator

from cerl_deploy.experts import EXPERTS
from cerl_deploy.experts.noise import LabelNoise
from cerl_deploy.tasks import get_task, is_builtin
from cerl_deploy.tasks.registry import task_values
from cerl_deploy.experts.vlm.config import VLMConfig
from training.imitation import DAGGER_REPEATS, DaggerConfig
from training.model import IMAGE_ENCODERS
from training.ppo import PPOConfig
from training.supervised import (AUGMENTS, CLASS_WEIGHTS, MIRROR_AUGMENTS, MIRROR_QUERY_TABLES, PATIENCE_FROM,
                                 ROTATION_INVARIANT_TASKS, SupervisedConfig)

METHODS = ("bc", "dagger", "rl_f", "rl_b", "cerl")
RL_METHODS = ("rl_f", "rl_b")
"""The resolved methods with an RL phase (``cerl`` resolves to ``rl_f``)."""
BC_LABELS = ("visited", "all")
INITS = ("none", "bc", "dagger")


@dataclass(frozen=True)
class TrainArgs:
    """Every setting of one training run (``cerl-train``), declared once.

    A user's instance leaves ``None`` where the profile decides; a profile (:data:`PROFILES`) is a
    partial instance of the same class; :meth:`resolved` applies the user's settings over the
    profile with :func:`dataclasses.replace`, then the task's per-profile values (``task.json``)
    and the method's implications, and gives the full instance that ``config.json`` records.
    """

    task: str = ""
    """Built-in task name, e.g. ``frozenlake-4x4`` (or an own env's id)."""
    method: str = "cerl"
    """``bc``, ``dagger``, ``rl_f``, ``rl_b`` or ``cerl`` (= ``rl_f`` + ``--init bc`` + ``--er-coef 0.1``);
    resolved: the algorithm that runs (``cerl`` resolves to ``rl_f``)."""
    requested_method: str | None = None
    """Set by :meth:`resolved`: the method as asked for (``cerl`` stays ``cerl``)."""
    init: str | None = None
    """Initialisation before RL: ``none``, ``bc`` or ``dagger`` (RL methods only)."""
    er_coef: float | None = None
    """lambda_ER, the weight of the expert cross-entropy in every PPO update (RL methods only)."""
    budget: int | None = None
    """Expert labels to buy (exactly; fewer only if the task has fewer distinct pairs). Default: the task's
    value for the profile."""
    seed: int = 0
    """Seeds torch, numpy and the training episodes (never the evaluation episodes)."""
    out: str = "runs/run"
    """Run folder: labels, metrics, checkpoints, plot, report."""
    profile: str = "cpu"
    """``cpu`` or ``paper`` (Table 5): the :data:`PROFILES` entry that fills the unset settings."""
    iterations: int | None = None
    """PPO iterations. Default: the task's value for the profile."""
    rollout_steps: int | None = None
    """Env steps per PPO iteration (T), across all envs."""
    num_envs: int | None = None
    """Vectorized envs (one batched forward per vector step)."""
    image_size: int | None = None
    """Side of the square observation in pixels."""
    image_encoder: str | None = None
    """The classifier's image encoder (:data:`~training.model.IMAGE_ENCODERS`): ``table3``, the paper's (None
    resolves to it), or ``pooled``, translation-invariant (:mod:`training.model`)."""
    eval_interval: int | None = None
    """PPO iterations between greedy evaluations."""
    eval_episodes: int | None = None
    """Fixed evaluation episodes per evaluation (seeds ``EVAL_SEED_BASE + i``)."""
    lr: float | None = None
    """PPO learning rate (Adam), annealed linearly to 0 when ``anneal_lr``."""
    anneal_lr: bool | None = None
    """Anneal the PPO learning rate linearly to 0 over the iterations (set by the profile)."""
    gamma: float | None = None
    """Discount factor (set by the profile)."""
    gae_lambda: float | None = None
    """GAE's lambda (set by the profile)."""
    normalize_rewards: bool | None = None
    """Divide PPO rewards by the running std of the discounted return (gymnasium's NormalizeReward)."""
    ppo: PPOConfig | None = None
    """PPO's epochs, minibatches, clipping and loss weights (the profile's, with the options below applied)."""
    supervised: SupervisedConfig | None = None
    """BC's (and DAgger's) supervised fitting: batch size, epochs, patience, learning rate (the profile's)."""
    dagger: DaggerConfig | None = None
    """DAgger's label quota per iteration (the task's value for the profile) and its mixture schedule."""
    dagger_beta0: float | None = None
    """DAgger's beta_0, the expert's share of the first iteration's ticks (None: the paper's 1.0): sets
    ``dagger.beta0``."""
    dagger_alpha: float | None = None
    """DAgger's decay, beta_i = min(1, beta_0 * alpha**i) (None: the paper's 0.95): sets ``dagger.alpha``."""
    dagger_quota: int | None = None
    """DAgger's labels per iteration (None: the task's value for the profile): sets ``dagger.quota``."""
    dagger_repeats: str | None = None
    """``keep`` or ``once`` (:attr:`~training.imitation.DaggerConfig.repeats`; None: ``keep``, Algorithm 2's):
    sets ``dagger.repeats``."""
    sup_class_weight: str = "none"
    """``none`` or ``balanced`` (:attr:`~training.supervised.SupervisedConfig.class_weight`): sets ``supervised.class_weight``."""
    sup_augment: str = "none"
    """One of :data:`~training.supervised.AUGMENTS` (:attr:`~training.supervised.SupervisedConfig.augment`): sets
    ``supervised.augment``."""
    sup_patience_from: str = "start"
    """``start`` or ``above-base-rate`` (:attr:`~training.supervised.SupervisedConfig.patience_from`): sets
    ``supervised.patience_from``."""
    bc_labels: str = "visited"
    """What BC's expert episodes label: ``visited`` (the queries the expert's traversal visits, the
    paper's D_sup) or ``all`` (every query of the tree on each of those states; each is a label)."""
    bc_explore: float = 0.0
    """Probability that a step of BC's expert episodes takes a random action of the tree's instead of
    the expert's (the labels stay the expert's answers on the states reached; every episode is then
    kept). 0 is the paper's BC. Also the BC initialisation of CERL."""
    bc_unvisited: float = 0.0
    """Probability that a query the expert's traversal does not visit on a state of BC's episodes is
    labelled too (each such answer a label of the budget): the answers its own path never needs
    ("the step ahead is blocked" on a path that is always clear) at a share of the budget. 0 is the
    paper's BC; 1 is ``bc_labels="all"``."""
    loop_labels: int = 0
    """Labels of the budget kept from the imitation phase for the RL phase's loop rounds
    (:mod:`training.loop_labels`): after each evaluation but the last, the greedy policy plays
    ``loop_episodes`` training episodes and the expert labels the states of the cycles it repeats;
    the pairs join ER's. 0: none, as in the paper (RL methods with ER only)."""
    loop_episodes: int = 50
    """Greedy training episodes per loop round (``loop_labels`` above 0)."""
    loop_share: float = 0.5
    """Share of every ER batch drawn from the loop rounds' pairs once there are any
    (:class:`~training.supervised.SharedPairs`); the rest comes from D_sup."""
    precision: str = "auto"
    """``auto`` (bf16 where the CPU runs it natively), ``bf16`` or ``fp32``."""
    threads: int | None = None
    """torch intra-op threads (default: torch's choice)."""
    vector_env: str = "sync"
    """How the training envs run: ``sync`` in this process, ``async`` in worker processes
    (``env_workers``); the same seed gives the same results either way."""
    env_workers: int | None = None
    """``async`` only: how many worker processes step the envs, each a contiguous group of them
    (:class:`~training.env_workers.WorkerVectorEnv`). Default: one per env (gymnasium's
    AsyncVectorEnv). Giving it implies ``vector_env="async"``."""
    expert: str = "oracle"
    """Who labels: ``oracle`` (the env's ground truth) or ``vlm`` (an OpenAI-compatible server, ``vlm``)."""
    expert_noise: float = 0.0
    """Probability that the oracle's answer is flipped (emulates an imperfect VLM)."""
    expert_noise_query: tuple[tuple[str, float], ...] = ()
    """Per-query flip probabilities of the oracle, overriding ``expert_noise`` for those queries."""
    vlm: VLMConfig | None = None
    """The VLM expert's server and settings (``expert == "vlm"``); holds no API key."""
    tensorboard: bool = True
    """Also write TensorBoard event files (``out/tensorboard``) when the tensorboard package is installed."""
    minibatch_size: int | None = None
    """PPO transitions per gradient step (RL_f: env steps; RL_b: decisions): sets ``ppo.minibatch_size``."""
    num_minibatches: int | None = None
    """Split each rollout into this many minibatches instead of using ``minibatch_size``: sets ``ppo``'s."""
    value_loss: str | None = None
    """``mse`` or ``huber`` (:class:`~training.ppo.PPOConfig`): sets ``ppo.value_loss``."""
    target_kl: float | None = None
    """Stop an iteration's PPO minibatches past 1.5x this approx-KL: sets ``ppo.target_kl``."""
    entropy_coef: float | None = None
    """Weight of the node-level entropy bonus (None: the profile's, Table 5's 0.05): sets ``ppo.entropy_coef``."""
    sup_epochs: int | None = None
    """Maximum supervised epochs (BC, DAgger updates): sets ``supervised.epochs``."""
    resume: bool = False
    """Continue the run in ``out`` from its last checkpoint (labels already bought are reused)."""
    stop_at_success: float | None = None
    """Stop PPO once this evaluation success rate (percent) is reached ``stop_evals`` times in a row
    (RL methods; None: never, as in both profiles)."""
    stop_evals: int | None = None
    """Consecutive evaluations at or above ``stop_at_success`` needed to stop (resolved: 1 when unset)."""
    stop_patience: int | None = None
    """Stop PPO after this many evaluations without a new best model (RL methods; None: never)."""
    device: str = "auto"
    """torch device: ``auto`` (CUDA when available, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``."""
    critic_warmup: int = 0
    """PPO iterations at the start of RL that fit the critic alone (RL methods): the image encoder
    and the classifier keep the imitation phase's weights, so the first policy updates have a
    fitted value baseline and the new critic's errors do not reach the shared encoder. 0: none, as
    in the paper."""
    revisit_penalty: float = 0.0
    """Reward taken off a PPO step that leads to a frame already seen in its episode (RL methods;
    :class:`~training.rollout.RevisitTracker`): the greedy policy loops forever where the sampled one
    revisits a frame, so this charges the sampled policy for its greedy loops. In the task's reward
    units; the reported returns stay the task's. 0: none, as in the paper."""

    def resolved(self) -> "TrainArgs":
        """The full settings: this instance's over its profile's, then the task's and the method's."""
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {tuple(PROFILES)}, got {self.profile!r}")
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
        given = {f.name: getattr(self, f.name) for f in fields(self) if getattr(self, f.name) is not None}
        merged = replace(PROFILES[self.profile], **given)
        if self.requested_method is None:  # the user's settings (a resolved instance was checked already)
            _check_stopping(method, merged)
            _check_critic_warmup(method, merged)
            _check_revisit_penalty(method, merged)
        _check_bc_options(self)
        if self.image_encoder not in (None, *IMAGE_ENCODERS):
            raise ValueError(f"image_encoder must be one of {IMAGE_ENCODERS}, got {self.image_encoder!r}")
        if self.env_workers is not None and not 1 <= self.env_workers <= merged.num_envs:
            raise ValueError(f"--env-workers is from 1 to the number of envs ({merged.num_envs}), got {self.env_workers}")
        values = task_values(self.task, self.profile)
        ppo = replace(merged.ppo, er_coef=er, **_given(minibatch_size=self.minibatch_size,
                                                       num_minibatches=self.num_minibatches,
                                                       target_kl=self.target_kl, value_loss=self.value_loss,
                                                       entropy_coef=self.entropy_coef))
        supervised = replace(merged.supervised, class_weight=self.sup_class_weight, augment=self.sup_augment,
                             patience_from=self.sup_patience_from, **_given(epochs=self.sup_epochs))
        dagger = replace(_pick(self.dagger, DaggerConfig(quota=values.dagger_quota)),
                         **_given(beta0=self.dagger_beta0, alpha=self.dagger_alpha, quota=self.dagger_quota,
                                  repeats=self.dagger_repeats))
        _check_dagger_options(method, init, dagger, self)
        _check_loop_labels(method, er, _pick(self.budget, values.budget), _pick(self.iterations, values.rl_iterations),
                           merged, self)
        return replace(
            merged, method=method, requested_method=self.requested_method or self.method, init=init, er_coef=er,
            budget=_pick(self.budget, values.budget), iterations=_pick(self.iterations, values.rl_iterations),
            image_encoder=self.image_encoder or "table3",
            dagger=dagger, ppo=ppo, supervised=supervised, dagger_beta0=dagger.beta0, dagger_alpha=dagger.alpha,
            dagger_quota=dagger.quota, dagger_repeats=dagger.repeats,
            expert_noise_query=tuple((str(q), float(r)) for q, r in self.expert_noise_query),
            minibatch_size=ppo.minibatch_size, num_minibatches=ppo.num_minibatches, value_loss=ppo.value_loss,
            target_kl=ppo.target_kl, entropy_coef=ppo.entropy_coef, sup_epochs=supervised.epochs,
            stop_evals=_pick(merged.stop_evals, 1),
            vector_env="async" if self.env_workers is not None else merged.vector_env)

    @property
    def label_noise(self) -> LabelNoise:
        return LabelNoise(self.expert_noise, dict(self.expert_noise_query))

    @property
    def uses_rl(self) -> bool:
        return self.method in RL_METHODS

    @property
    def needs_labels(self) -> bool:
        return not self.uses_rl or self.init != "none" or self.er_coef > 0

    def to_dict(self) -> dict:
        """What ``config.json`` records: every setting, the CLI's shorthands for nested ones
        (:data:`NESTED_SHORTHANDS`, recorded inside ``ppo`` and ``supervised``) left out."""
        return {k: v for k, v in asdict(self).items() if k not in NESTED_SHORTHANDS}


NESTED_SHORTHANDS = ("minibatch_size", "num_minibatches", "value_loss", "target_kl", "entropy_coef", "sup_epochs",
                     "sup_class_weight", "sup_augment", "sup_patience_from", "dagger_beta0", "dagger_alpha", "dagger_quota",
                     "dagger_repeats", "resume")
"""Fields that set a nested setting (or how to run, ``resume``): not keys of ``config.json``."""
NOT_OPTIONS = ("requested_method", "anneal_lr", "gamma", "gae_lambda", "ppo", "supervised", "dagger", "vlm")
"""Fields no ``cerl-train`` option sets: the profile's or the resolution's (``vlm``: built from
the ``--vlm-*`` options, which :class:`~cerl_deploy.experts.vlm.config.VLMConfig` declares)."""


def _check_stopping(method: str, merged: TrainArgs) -> None:
    """The stopping rules (:class:`~training.early_stopping.EvaluationStopping`) are for RL runs."""
    if method in ("bc", "dagger") and (merged.stop_at_success is not None or merged.stop_patience is not None):
        raise ValueError(f"--stop-at-success and --stop-patience apply to RL methods, not {method}")
    if merged.stop_evals is not None and merged.stop_at_success is None:
        raise ValueError("--stop-evals needs --stop-at-success")
    if merged.stop_at_success is not None and not 0 <= merged.stop_at_success <= 100:
        raise ValueError(f"--stop-at-success is a percentage from 0 to 100, got {merged.stop_at_success}")


def _check_critic_warmup(method: str, merged: TrainArgs) -> None:
    """The critic's warm-up is a schedule of the RL phase."""
    if merged.critic_warmup < 0:
        raise ValueError(f"--critic-warmup is a number of PPO iterations, 0 or more, got {merged.critic_warmup}")
    if method in ("bc", "dagger") and merged.critic_warmup:
        raise ValueError(f"--critic-warmup applies to RL methods, not {method}")


def _check_revisit_penalty(method: str, merged: TrainArgs) -> None:
    """The penalty shapes the RL phase's reward."""
    if not 0.0 <= merged.revisit_penalty < float("inf"):
        raise ValueError(f"--revisit-penalty is a reward, 0 or more, got {merged.revisit_penalty}")
    if method in ("bc", "dagger") and merged.revisit_penalty:
        raise ValueError(f"--revisit-penalty applies to RL methods, not {method}")


def _check_dagger_options(method: str, init: str, dagger: DaggerConfig, args: TrainArgs) -> None:
    """The mixture schedule is DAgger's: an option for it on a run without DAgger is a mistake."""
    if not 0.0 <= dagger.beta0 <= 1.0:
        raise ValueError(f"--dagger-beta0 is a probability from 0 to 1, got {dagger.beta0}")
    if not 0.0 < dagger.alpha <= 1.0:
        raise ValueError(f"--dagger-alpha is a decay above 0 and at most 1, got {dagger.alpha}")
    if dagger.quota < 1:
        raise ValueError(f"--dagger-quota is a number of labels, 1 or more, got {dagger.quota}")
    if dagger.repeats not in DAGGER_REPEATS:
        raise ValueError(f"--dagger-repeats is one of {', '.join(DAGGER_REPEATS)}, got {dagger.repeats!r}")
    given = any(v is not None for v in (args.dagger_beta0, args.dagger_alpha, args.dagger_quota, args.dagger_repeats))
    if given and args.requested_method is None and "dagger" not in (method, init):
        raise ValueError("--dagger-beta0, --dagger-alpha, --dagger-quota and --dagger-repeats apply to --method "
                         "dagger or --init dagger")


def _check_loop_labels(method: str, er_coef: float, budget: int, iterations: int, merged: TrainArgs,
                       args: TrainArgs) -> None:
    """The loop rounds spend part of the budget during RL and reach the classifier through ER."""
    if args.loop_labels < 0:
        raise ValueError(f"--loop-labels is a number of labels, 0 or more, got {args.loop_labels}")
    if args.loop_episodes < 1:
        raise ValueError(f"--loop-episodes is a number of episodes, 1 or more, got {args.loop_episodes}")
    if not 0.0 < args.loop_share < 1.0:
        raise ValueError(f"--loop-share is a share of the ER batch, above 0 and below 1, got {args.loop_share}")
    if not args.loop_labels or args.requested_method is not None:
        return
    if method not in RL_METHODS or er_coef <= 0:
        raise ValueError("--loop-labels needs an RL method with expert regularization (--er-coef above 0; "
                         "--method cerl has 0.1): the loop rounds' labels reach the classifier through ER")
    if args.loop_labels >= budget:
        raise ValueError(f"--loop-labels {args.loop_labels} leaves no labels of the budget ({budget}) for the "
                         "imitation phase")
    if merged.eval_interval >= iterations:
        raise ValueError(f"--loop-labels needs an evaluation before the last PPO iteration (--eval-interval "
                         f"{merged.eval_interval}, --iterations {iterations}): the rounds follow them")


def task_mirror_queries(task: str, augment: str) -> dict[str, str] | None:
    """For a mirror augmentation, a built-in task's query table (each query -> its mirror query;
    ``MIRROR_QUERY_TABLES`` names the env class attribute); None for a task whose env declares
    none, and for own tasks."""
    if not is_builtin(task):
        return None
    return getattr(load_env_creator(get_task(task).entry_point), MIRROR_QUERY_TABLES[augment], None)


def _check_bc_options(args: TrainArgs) -> None:
    """BC's label and fit options (issue 21's measured options; the paper's settings by default)."""
    if args.bc_labels not in BC_LABELS:
        raise ValueError(f"bc_labels must be one of {BC_LABELS}, got {args.bc_labels!r}")
    if not 0.0 <= args.bc_explore < 1.0:
        raise ValueError(f"--bc-explore is a probability from 0 to below 1, got {args.bc_explore}")
    if not 0.0 <= args.bc_unvisited <= 1.0:
        raise ValueError(f"--bc-unvisited is a probability from 0 to 1, got {args.bc_unvisited}")
    if args.bc_unvisited and args.bc_labels == "all":
        raise ValueError("--bc-unvisited samples the queries --bc-labels all labels on every state: give one of them")
    if args.sup_class_weight not in CLASS_WEIGHTS:
        raise ValueError(f"sup_class_weight must be one of {CLASS_WEIGHTS}, got {args.sup_class_weight!r}")
    if args.sup_patience_from not in PATIENCE_FROM:
        raise ValueError(f"sup_patience_from must be one of {PATIENCE_FROM}, got {args.sup_patience_from!r}")
    if args.sup_augment not in AUGMENTS:
        raise ValueError(f"sup_augment must be one of {AUGMENTS}, got {args.sup_augment!r}")
    if args.sup_augment in MIRROR_AUGMENTS and task_mirror_queries(args.task, args.sup_augment) is None:
        axis = "main-diagonal" if args.sup_augment == "transpose" else "left-right"
        raise ValueError(f"--sup-augment {args.sup_augment} needs the task's mirror queries (which query a {axis} "
                         f"mirror turns into which); {args.task} declares none")
    if args.sup_augment == "rot90" and is_builtin(args.task) and args.task not in ROTATION_INVARIANT_TASKS:
        raise ValueError(f"--sup-augment rot90 changes the answers of {args.task}'s queries; it applies to "
                         f"{', '.join(ROTATION_INVARIANT_TASKS)} and own tasks")


def _pick(mine, default):
    return default if mine is None else mine


def _given(**settings) -> dict:
    return {k: v for k, v in settings.items() if v is not None}


PROFILES = {
    "paper": TrainArgs(
        profile="paper", image_size=128, rollout_steps=2000, num_envs=8, lr=5e-5, anneal_lr=True,
        eval_interval=10, eval_episodes=100, gamma=0.99, gae_lambda=0.95, normalize_rewards=False,
        ppo=PPOConfig(epochs=4, minibatch_size=256, clip=0.2, value_coef=0.5, entropy_coef=0.05),
        supervised=SupervisedConfig(batch_size=64, epochs=100, patience=30, lr=1e-4),
    ),
    # The cpu profile's values were chosen by measurement: see docs/results.md.
    "cpu": TrainArgs(
        profile="cpu", image_size=64, rollout_steps=1024, num_envs=16, lr=2.5e-4, anneal_lr=True,
        eval_interval=5, eval_episodes=100, gamma=0.99, gae_lambda=0.95, normalize_rewards=False,
        ppo=PPOConfig(epochs=4, minibatch_size=256, clip=0.2, value_coef=0.5, entropy_coef=0.05, value_loss="huber"),
        supervised=SupervisedConfig(batch_size=64, epochs=100, patience=30, lr=1e-3),
    ),
}
"""The profiles, partial :class:`TrainArgs` (the per-task values are data in each ``task.json``
under the profile's name). ``paper`` is Table 5; ``cpu`` trains each task in minutes on a 2-core
CPU. Why each value is what it is: docs/results.md."""
