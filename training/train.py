"""One training run, top to bottom: labels -> imitation -> PPO over the tree -> report.

Run folder (``--out``)::

    config.json          every resolved setting
    labels.sqlite        the label store (D_sup); every label bought, committed before use
    metrics.jsonl        one JSON object per line; names below
    metrics.csv          the same rows as CSV, a header of every metric name
    tensorboard/         TensorBoard event files, one run per phase, the same names as scalars
                         (global_step: env steps; epochs for BC; see training.metric_views)
    init.pt              the model after the imitation phase (BC / DAgger), when there is one
    dsup.npz             the expert pairs kept by that phase (D_sup for ER), plain numpy arrays
    loop_pairs.npz       with ``--loop-labels``: the pairs the loop rounds labelled (ER's besides
                         D_sup), with the iteration of each (training.loop_labels)
    state.pt             the latest RL state (model + optimizer + iteration) for --resume
    model.pt             the final checkpoint (training.checkpoint format)
    report.json          the final metrics (``success_ci95``: the success rate's 95% Wilson interval;
                         ``parameter_count`` counts the critic, which only training uses;
                         ``deployed_parameter_count`` what the exported model computes; RL runs:
                         ``stopped_early``, and when true ``stop_reason``, ``stop_iteration``,
                         ``stop_env_steps``, ``stop_best_iteration``);
                         learning_curve.png the evaluation curve
    expert_usage.json    with ``--expert vlm``: requests, tokens and cost, summed over resumed runs
                         (saved before each request is sent and at every answer, before its label
                         is committed: a request in flight when the run dies is counted)

Metric names (fixed), by ``phase``:

- every row: ``phase`` (``bc``, ``dagger``, ``rl``, ``final``, ``expert_failure``), ``wall_time_s``;
- ``bc``: the collection row ``labels_spent``, ``collect_episodes``, ``collect_successful_episodes``,
  ``pairs_kept``, ``stopped_idle``; per supervised epoch ``epoch``, ``sup/val_loss``,
  ``sup/val_accuracy``; the fit's row ``bc_best_epoch``, ``bc_epochs_run``, ``bc_val_accuracy``,
  ``bc_test_accuracy``, ``bc_split`` (train/val/test sizes);
- ``dagger``, per iteration: ``iteration``, ``beta``, ``labels_spent``, ``pairs`` (aggregate size),
  ``val_accuracy`` (of that iteration's refit);
- ``rl``, per iteration: ``iteration``, ``env_steps``, ``sps`` (env steps per second of the
  iteration), ``lr``, ``labels_spent``, ``loss/policy``, ``loss/value``, ``loss/entropy``,
  ``loss/er``, ``ppo/approx_kl``, ``ppo/clipfrac``, ``ppo/gradient_steps`` (optimizer steps of the
  iteration), ``ppo/early_stop`` (1 when ``--target-kl`` cut the iteration's updates short),
  ``rollout/episodes``, ``rollout/return``, ``rollout/length``, ``rollout/success_rate``,
  ``rollout/revisits`` (steps onto a frame already seen in the episode, per episode), the
  iteration's wall seconds per phase (``training.timing``): ``time/rollout_s`` (with its parts
  ``time/rollout_model_s``, ``time/rollout_tree_s``, ``time/rollout_env_s``), ``time/update_s``
  (with ``time/er_s``), ``time/eval_s`` (evaluation iterations), ``time/loop_labels_s`` (loop
  rounds), ``time/iteration_s``; with ``--loop-labels``, the rows of a loop round also
  ``loop/episodes``, ``loop/looping_episodes`` (those whose image repeated), ``loop/labels_bought``,
  ``loop/new_pairs`` and ``loop/pairs`` (all the rounds' so far); the
  evaluation iterations (and the iteration-0 row of an initialized run) also
  ``eval/success_rate``, ``eval/decision_accuracy``, ``eval/distinct_decision_accuracy`` (over
  distinct image-query pairs), ``eval/mean_return``, ``eval/mean_length``,
  ``eval/inference_s_per_episode``, ``eval/episodes``; the evaluation at which ``--stop-at-success``
  or ``--stop-patience`` ended PPO early also ``stop/reason`` (``success_threshold`` or
  ``no_improvement``), ``stop/early`` (1) and ``stop/best_iteration``;
- ``final``: ``labels_spent`` and the ``eval/`` names.

With ``--expert vlm`` the ``final`` row (and the ``expert_failure`` row, with ``error``, when the
VLM stops answering) also has ``expert/answers``, ``expert/failures``, ``expert/http_requests``,
``expert/http_retries``, ``expert/reasks``, ``expert/prompt_tokens``, ``expert/completion_tokens``,
``expert/cost_usd`` (this run folder's totals, over resumes).

Expert failures: when the VLM expert cannot answer (server down after its retries, a refused
request, answers that stay unreadable), :class:`~cerl_deploy.errors.ExpertUnavailable` ends the
run with one line (``cerl-train`` exits 2); every label bought before it is in the store, and
``--resume`` continues from there without paying for them again.

Resume: a finished imitation phase is loaded from ``init.pt`` and ``dsup.npz``; an unfinished one
is replayed with the same seeds, finding its labels in the store, so nothing is bought twice (a
DAgger phase refits the learner on the labels in the store and continues from them). The RL
phase restarts from ``state.pt``, and the metric rows a resumed phase writes again are removed
first (``training.run_files``); the loop rounds' pairs up to that iteration come from
``loop_pairs.npz``, and a round after it is played again, finding its labels in the store.
Each PPO iteration draws its randomness from (seed, iteration), so a resumed run samples like an
uninterrupted one, except that the envs are reset at the resume point.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cerl_deploy.jsonio import write_json
from cerl_deploy.tasks import get_task, vlm_template
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE
from cerl_deploy.tasks.env_spec import env_config
from cerl_deploy.errors import CerlError, ExpertUnavailable
from cerl_deploy.tree import TreeSpec
from training.checkpoint import Checkpoint
from training.config import TrainArgs, task_mirror_queries
from training.device import resolve_device
from training.early_stopping import EvaluationStopping
from training.evaluate import EvalResult, evaluate
from cerl_deploy import experts
from cerl_deploy.experts import Expert
from training.experts import LabelingSession
from training.imitation import collect_expert_episodes, run_dagger
from training.label_store import LabelStore
from training.loop_labels import LoopLabels
from training.metric_views import tensorboard_available
from training.model import ClassifierConfig, ConditionClassifier, deployed_parameter_count, parameter_count
from training.ppo import update_expanded, update_factorized
from training.precision import prepare_model, resolve_precision
from training.rollout import RolloutRunner, make_vector_env
from training.run_files import MetricsLog, read_json, read_metrics
from training.supervised import MIRROR_AUGMENTS, LabeledPairs, SharedPairs, fit_supervised

def default_tree(task: str) -> Path:
    """The paper's tree for a task: package data of its task folder (works from any install)."""
    return get_task(task).tree_file


# Settings a resumed run may change: where things are and how hard to push the server, not what
# is labelled or trained. Of the VLM settings, only the model and the prompt must stay the same.
_RESUMABLE = ("out", "threads", "vlm", "tensorboard", "device", "vector_env", "env_workers")
_VLM_FIXED = ("model", "prompt_file")


def changed_settings(before: dict, now: dict) -> list[str]:
    """Settings of ``config.json`` that ``now`` (a run's config dict) changes, ignoring :data:`_RESUMABLE`
    and the imitation settings of an RL run that has no imitation phase (it never reads them)."""
    now = json.loads(json.dumps(now))
    imitation = now["method"] in ("bc", "dagger") or now["init"] != "none"
    ignored = _RESUMABLE if imitation else (*_RESUMABLE, "supervised", "dagger")
    changed = sorted(k for k in now if k not in ignored and _differs(before, now, k))
    vlm_before, vlm_now = before.get("vlm") or {}, now.get("vlm") or {}
    return changed + [f"vlm.{k}" for k in _VLM_FIXED if vlm_before.get(k) != vlm_now.get(k)]


# Settings added after run folders were first written, with the behaviour of the versions before.
_BEFORE_ADDED = {"normalize_rewards": False, "value_loss": "mse", "stop_evals": 1, "device": "auto",
                 "vector_env": "sync", "bc_labels": "visited", "bc_explore": 0.0, "bc_unvisited": 0.0, "class_weight": "none",
                 "augment": "none", "critic_warmup": 0, "revisit_penalty": 0.0, "patience_from": "start", "repeats": "keep",
                 "image_encoder": "table3", "loop_labels": 0, "loop_episodes": 50,
                 "loop_share": 0.5}


def _differs(before: dict, now: dict, key: str) -> bool:
    # a key that a folder written by an older version lacks is unchanged when it has the value
    # that reproduces the older behaviour (empty or None when not listed); nested dicts likewise
    if key not in before:
        return now[key] not in ([], None) and now[key] != _BEFORE_ADDED.get(key)
    if isinstance(now[key], dict) and isinstance(before[key], dict):
        return any(_differs(before[key], now[key], k) for k in now[key])
    return before[key] != now[key]


def run_config(cfg: TrainArgs, tree: TreeSpec) -> dict:
    """What ``config.json`` holds: every resolved setting and the tree's hash."""
    return {**cfg.to_dict(), "tree_sha256": tree.sha256, **env_config(cfg.task)}


def _write_config(cfg: TrainArgs, tree: TreeSpec, out: Path, resume: bool) -> None:
    config = run_config(cfg, tree)
    path = out / "config.json"
    if resume and path.exists():
        changed = changed_settings(read_json(path), config)
        if changed:
            raise CerlError(f"{path}: --resume with different settings ({', '.join(changed)}); use a new --out")
    elif not resume and (out / "metrics.jsonl").exists():
        raise CerlError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    write_json(path, config)


def with_query_mirror(cfg: TrainArgs, spec: TreeSpec) -> TrainArgs:
    """For the mirror augmentations: the task's mirror query table as query ids of the tree."""
    if cfg.supervised.augment not in MIRROR_AUGMENTS:
        return cfg
    mirror = task_mirror_queries(cfg.task, cfg.supervised.augment)
    ids = {query: i for i, query in enumerate(spec.vocabulary)}
    for query in spec.vocabulary:
        if mirror.get(query) not in ids:
            raise CerlError(f"--sup-augment {cfg.supervised.augment}: the tree's query {query!r} has no mirror "
                            f"query among the tree's ({cfg.task} declares how the mirror maps its own)")
    query_mirror = tuple(ids[mirror[query]] for query in spec.vocabulary)
    return replace(cfg, supervised=replace(cfg.supervised, query_mirror=query_mirror))


def train(args: TrainArgs, tree_path: str | Path | None = None, progress: bool = True) -> dict:
    cfg = args.resolved()
    device = resolve_device(cfg.device)  # before anything is written: a missing GPU is a one-line error
    out = Path(cfg.out)
    spec = TreeSpec.load(tree_path or default_tree(cfg.task))
    cfg = with_query_mirror(cfg, spec)
    expert = run_expert(cfg, spec)  # checks the noise queries and the prompt before anything is written
    with contextlib.ExitStack() as resources:  # closed in reverse order, whatever fails
        client = getattr(expert, "client", None)
        if client is not None:
            resources.callback(client.close)
        out.mkdir(parents=True, exist_ok=True)
        _write_config(cfg, spec, out, args.resume)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        precision = resolve_precision(cfg.precision, device)
        model = prepare_model(ConditionClassifier(ClassifierConfig(
            vocab_size=len(spec.vocabulary), image_size=cfg.image_size, image_encoder=cfg.image_encoder,
            critic="image_query" if cfg.method == "rl_b" else "image")), device)
        tensorboard = cfg.tensorboard and tensorboard_available()
        if cfg.tensorboard and not tensorboard and progress:
            print("note: the tensorboard package is not installed, so no event files are written "
                  "(pip install 'cerl-deploy[tensorboard]'); metrics.jsonl and metrics.csv are written as usual",
                  file=sys.stderr)  # notes on stderr: stdout may carry --json
        log = MetricsLog(out / "metrics.jsonl", time.time(), tensorboard=tensorboard)
        resources.callback(log.close)
        if args.resume:
            _check_labels_kept(out, cfg)
        store = LabelStore.open(out / "labels.sqlite")
        resources.callback(store.close)
        usage = _ExpertUsage(expert, out / "expert_usage.json", args.resume)
        resources.callback(usage.save)
        session = LabelingSession(expert, store, cfg.budget)
        # --loop-labels: the imitation phase buys the budget less the labels the RL phase keeps for loops
        imitation = LabelingSession(expert, store, cfg.budget - cfg.loop_labels) if cfg.loop_labels else session
        try:
            expert_pairs = (_imitation_phase(cfg, spec, model, imitation, log, out, precision, progress)
                            if cfg.needs_labels else None)
        except ExpertUnavailable as exc:
            usage.save()
            log.write(phase="expert_failure", labels_spent=session.spent, error=str(exc), **usage.metrics())
            raise ExpertUnavailable(f"{exc}. The {session.spent} labels bought so far are kept in "
                                    f"{store.path}; rerun with --resume to continue without paying for them again") from None
        stop = {}
        if cfg.uses_rl:
            stop = _rl_phase(cfg, spec, model, expert_pairs, session, log, out, precision, progress, args.resume)
        result = evaluate(model, spec, cfg.task, cfg.image_size, cfg.eval_episodes, pool=1)
        report = {**_final_report(cfg, model, result, session), **stop}
        report.update(usage.report())
        log.write(phase="final", labels_spent=session.spent, **result.metrics(), **usage.metrics())
    Checkpoint(model, spec.vocabulary, spec, cfg.task, cfg.requested_method, report).save(out / "model.pt")
    write_json(out / "report.json", report)
    from training.plots import plot_learning_curve  # matplotlib only when a run finishes
    plot_learning_curve(out / "metrics.jsonl", out / "learning_curve.png", f"{cfg.requested_method} on {cfg.task}",
                        seed=cfg.seed)
    return report


def _check_labels_kept(out: Path, cfg: TrainArgs) -> None:
    """On --resume: refuse a run folder whose labels were bought but whose label store is gone or
    emptied (resuming would silently buy every label again)."""
    if not cfg.needs_labels:
        return
    path = out / "labels.sqlite"
    stored = 0
    if path.exists():
        with LabelStore.open(path) as store:
            stored = store.count()
    if stored:
        return
    bought = max([0, *(r["labels_spent"] for r in _metric_rows(out) if type(r.get("labels_spent")) is int)])
    usage = read_json(out / "expert_usage.json") if (out / "expert_usage.json").exists() else {}
    answers = usage.get("answers", 0) if isinstance(usage, dict) else 0
    bought = max(bought, answers if isinstance(answers, int) else 0)
    if bought or (out / "dsup.npz").exists():
        what = "missing" if not path.exists() else "empty"
        raise CerlError(f"{path}: {what}, but this run bought {bought or 'some'} labels ({out}/metrics.jsonl); "
                        f"--resume would buy them all again. Restore the file, or start over on purpose with "
                        f"another --out (or delete {out})")


def _metric_rows(out: Path) -> list[dict]:
    path = out / "metrics.jsonl"
    if not path.exists():
        return []
    return [r for r in read_metrics(path) if isinstance(r, dict)]


def rl_env_seed(seed: int, iteration: int, num_envs: int) -> int:
    """The seed the RL vector env is reset with (env k gets it + k) when run ``seed`` starts or
    resumes at ``iteration``: ``seed * 1_000_003 + iteration``, which keeps runs apart, except
    that a range reaching into the evaluation seeds ``[EVAL_SEED_BASE, EVAL_SEED_BASE + 10**6)``
    (seed 1 lands there) moves 10**9 up, so no training episode replays an evaluation episode."""
    base = seed * 1_000_003 + iteration
    if base < EVAL_SEED_BASE + 10**6 and base + num_envs > EVAL_SEED_BASE:
        base += 10**9
    return base


def run_expert(cfg: TrainArgs, spec: TreeSpec) -> Expert:
    """The run's expert: the (optionally noisy) oracle, or the VLM behind ``cfg.vlm``."""
    template = vlm_template(cfg.task, cfg.vlm) if cfg.expert == "vlm" else None
    if cfg.expert == "oracle":
        cfg.label_noise.check_queries(spec.vocabulary, spec.source)
    return experts.make_expert(cfg.expert, noise=cfg.label_noise, seed=cfg.seed, vlm=cfg.vlm, template=template)


class _ExpertUsage:
    """A VLM expert's usage for the run folder: this process's, plus what earlier runs recorded."""

    def __init__(self, expert: Expert, path: Path, resume: bool):
        self.expert, self.path = expert, path
        self.client = getattr(expert, "client", None)
        self.before = read_json(path) if resume and self.client is not None and path.exists() else {}
        if self.client is not None:
            try:
                self.client.usage.merged(self.before)
            except CerlError as exc:
                raise CerlError(f"{path}: {exc}; fix or delete the file (the labels bought are in labels.sqlite, "
                                "only the spending record would restart)") from None
        self._lock = threading.Lock()  # concurrent requests save in turn: the file never goes back
        if self.client is not None and hasattr(expert, "on_answer"):
            expert.on_answer = self.save  # on disk before the label is: a killed run's spending is kept
        if self.client is not None and hasattr(self.client, "on_request"):
            self.client.on_request = self.save  # on disk before the request is sent: in-flight ones count

    def total(self):
        return self.client.usage.merged(self.before)

    def save(self) -> None:
        if self.client is not None:
            with self._lock:
                write_json(self.path, self.total().to_dict())

    def metrics(self) -> dict:
        return {} if self.client is None else {f"expert/{k}": v for k, v in self.total().to_dict().items()}

    def report(self) -> dict:
        if self.client is None:
            return {}
        cfg = self.client.config
        return {"expert": self.expert.name, "expert_usage": self.total().to_dict(),
                "expert_prices_per_1m_tokens": {"input": cfg.price_input, "output": cfg.price_output}}


def _final_report(cfg: TrainArgs, model, result: EvalResult, session: LabelingSession) -> dict:
    return {"task": cfg.task, "method": cfg.requested_method, "init": cfg.init, "er_coef": cfg.er_coef,
            "seed": cfg.seed, "profile": cfg.profile, "success_rate": result.success_rate,
            "success_ci95": list(result.success_interval),
            "decision_accuracy": result.decision_accuracy,
            "distinct_decision_accuracy": result.distinct_decision_accuracy,
            "inference_s_per_episode": result.inference_s_per_episode,
            "mean_return": result.mean_return, "mean_length": result.mean_length,
            "parameter_count": parameter_count(model), "deployed_parameter_count": deployed_parameter_count(model),
            "labels_spent": session.spent, "eval_episodes": result.episodes}


# --- imitation: buy labels, BC or DAgger --------------------------------------------------------
def _imitation_phase(cfg: TrainArgs, spec, model, session, log: MetricsLog, out: Path, precision: str,
                     progress: bool) -> LabeledPairs | None:
    """Buy the labels; BC or DAgger trains ``model`` on them. Returns D_sup (for ER)."""
    init_path, dsup_path = out / "init.pt", out / "dsup.npz"
    dagger = cfg.method == "dagger" or cfg.init == "dagger"
    fit = cfg.method == "bc" or cfg.init == "bc"
    if dsup_path.exists():  # a resumed run whose imitation phase had finished
        if init_path.exists():
            model.load_state_dict(Checkpoint.load(init_path).model.state_dict())
        return _load_pairs(dsup_path, len(spec.vocabulary))
    if not dagger:  # BC is replayed from its start (DAgger continues, so its rows stay)
        log.drop(lambda row: row.get("phase") == "bc")
    if dagger:
        bar = tqdm(total=session.budget, initial=session.spent, desc="dagger labels", disable=None if progress else True,
                   unit="label")

        def on_iteration(rec: dict) -> None:
            bar.update(rec["labels_spent"] - bar.n)
            log.write(phase="dagger", **rec)

        # DAgger keeps every label it bought, so a resumed run starts from the whole store.
        pairs, _ = run_dagger(model, cfg.task, spec, session, cfg.dagger, cfg.supervised, cfg.image_size, cfg.seed,
                              precision, on_iteration=on_iteration, initial=_store_pairs(session, spec))
        bar.close()
    else:
        # a VLM answers up to its concurrency at once: that many expert episodes run in lockstep
        parallel = cfg.vlm.concurrency if cfg.vlm is not None else 1
        # disable=None: no bar (and no carriage returns) when stderr is a log file, not a terminal
        bar = tqdm(total=session.budget, initial=session.spent, desc="expert labels", unit="label",
                   disable=None if progress else True, leave=False)
        session.on_bought = lambda spent: bar.update(spent - bar.n)
        try:
            pairs, stats = collect_expert_episodes(cfg.task, spec, session, cfg.image_size, cfg.seed, parallel=parallel,
                                                   label_all=cfg.bc_labels == "all", explore=cfg.bc_explore,
                                                   unvisited=cfg.bc_unvisited)
        finally:
            session.on_bought = None
            bar.close()
        log.write(phase="bc", labels_spent=session.spent, collect_episodes=stats.episodes,
                  collect_successful_episodes=stats.successful_episodes, pairs_kept=stats.pairs_kept,
                  stopped_idle=stats.stopped_idle)
        if progress:
            print(f"expert labels: {session.spent} bought, {stats.pairs_kept} kept from "
                  f"{stats.successful_episodes}/{stats.episodes} successful episodes"
                  + (" (the task has no more distinct pairs)" if stats.stopped_idle else ""), file=sys.stderr)
        if fit and pairs is not None:
            _fit_bc(cfg, model, pairs, log, precision, progress)
    if dagger or fit:
        Checkpoint(model, spec.vocabulary, spec, cfg.task, f"init_{'dagger' if dagger else 'bc'}").save(init_path)
    if pairs is not None:
        _save_pairs(dsup_path, pairs)  # written last: its presence marks the phase as done
    return pairs


def _save_pairs(path: Path, pairs: LabeledPairs) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, images=pairs.images, query_ids=pairs.query_ids, labels=pairs.labels)
    tmp.replace(path)


def _load_pairs(path: Path, vocab_size: int | None = None) -> LabeledPairs:
    """D_sup saved by a finished imitation phase; a file that is not one is a one-line error."""
    redo = f"delete it to redo the imitation phase from the labels in {path.parent / 'labels.sqlite'} (no label is bought twice)"
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in ("images", "query_ids", "labels") if name not in data.files]
            if missing:
                raise CerlError(f"{path}: not a D_sup file (no array {missing[0]!r}); {redo}")
            images, query_ids, labels = data["images"], data["query_ids"], data["labels"]
    except CerlError:
        raise
    except Exception as exc:  # zip, zlib, pickle refusal, EOF, bad headers: any damage is one line
        reason = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
        raise CerlError(f"{path}: not a readable D_sup file ({reason}); {redo}") from None
    n = len(labels) if labels.ndim == 1 else -1
    problem = None
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        problem = f"images are {images.dtype}{list(images.shape)}, expected uint8[N, H, W, 3]"
    elif n < 0 or images.shape[0] != n or query_ids.shape != (n,):
        problem = f"{images.shape[0]} images, {query_ids.shape} query ids and {labels.shape} labels do not match"
    elif not np.issubdtype(query_ids.dtype, np.integer) or labels.dtype not in (np.bool_, np.uint8, np.int64):
        problem = f"query ids are {query_ids.dtype} and labels {labels.dtype}, expected integers and booleans"
    elif n and vocab_size is not None and not (0 <= query_ids.min() and query_ids.max() < vocab_size):
        problem = f"query ids outside the tree's {vocab_size} queries"
    if problem:
        raise CerlError(f"{path}: not a usable D_sup file ({problem}); {redo}")
    return LabeledPairs(images, query_ids.astype(np.int64), labels.astype(bool))


def _fit_bc(cfg: TrainArgs, model, pairs: LabeledPairs, log: MetricsLog, precision: str, progress: bool) -> None:
    bar = tqdm(total=cfg.supervised.epochs, desc="bc epochs", disable=None if progress else True)

    def on_epoch(row: dict) -> None:
        bar.update(1)
        bar.set_postfix(val_loss=f"{row['val_loss']:.4f}", val_acc=f"{row['val_accuracy']:.3f}")
        log.write(phase="bc", epoch=row["epoch"], **{"sup/val_loss": row["val_loss"], "sup/val_accuracy": row["val_accuracy"]})

    result = fit_supervised(model, pairs, cfg.supervised, np.random.default_rng([cfg.seed, 0xB0]), precision, on_epoch)
    bar.close()
    log.write(phase="bc", bc_best_epoch=result.best_epoch, bc_epochs_run=result.epochs_run,
              bc_val_accuracy=result.val_accuracy, bc_test_accuracy=result.test_accuracy, bc_split=list(result.sizes))


def _store_pairs(session: LabelingSession, spec: TreeSpec) -> LabeledPairs | None:
    images, queries, labels = session.store.dataset(session.expert.name)
    if len(labels) == 0:
        return None
    return LabeledPairs(images, np.array([spec.query_id(q) for q in queries], dtype=np.int64), labels.astype(bool))


# --- RL: PPO over the factorized policy (rl_f) or the expanded baseline (rl_b) ----------------------
def _rl_phase(cfg: TrainArgs, spec, model, expert_pairs, session, log: MetricsLog, out: Path, precision: str,
              progress: bool, resume: bool) -> dict:
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, eps=1e-5)
    start, env_steps = 0, 0
    state_path = out / "state.pt"
    if resume and state_path.exists():
        state = Checkpoint.load(state_path)
        try:
            model.load_state_dict(state.model.state_dict())
            optimizer.load_state_dict(state.extra["optimizer"])
            start, env_steps = int(state.extra["iteration"]), int(state.extra["env_steps"])
            if not 0 <= start <= cfg.iterations or env_steps < 0:
                raise ValueError(f"iteration {start} of {cfg.iterations}")
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            reason = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
            raise CerlError(f"{state_path}: not a resumable RL state ({type(exc).__name__}: {reason}); delete it "
                            "to restart the RL phase (the labels are kept)") from None
    # rows after the checkpoint (or all, from the start) are about to be written again
    log.drop(lambda row: row.get("phase") == "rl" and (start == 0 or row["iteration"] > start))
    steps_per_env = max(1, cfg.rollout_steps // cfg.num_envs)
    vec = make_vector_env(cfg.task, cfg.num_envs, cfg.image_size, cfg.vector_env, cfg.env_workers)
    runner = RolloutRunner(vec, spec, seed=cfg.seed * 1_000_003 + start, gamma=cfg.gamma,
                           normalize_rewards=cfg.normalize_rewards, revisit_penalty=cfg.revisit_penalty,
                           env_seed=rl_env_seed(cfg.seed, start, cfg.num_envs))
    if start:
        try:
            runner.load_state(state.extra)
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
            reason = (str(exc).splitlines() or [type(exc).__name__])[0][:200]
            raise CerlError(f"{state_path}: not a resumable RL state ({type(exc).__name__}: {reason}); delete it "
                            "to restart the RL phase (the labels are kept)") from None
    collect = runner.collect_expanded if cfg.method == "rl_b" else runner.collect_factorized
    update = update_expanded if cfg.method == "rl_b" else update_factorized
    er_pairs = expert_pairs if cfg.er_coef > 0 else None
    if cfg.er_coef > 0 and er_pairs is None:
        raise CerlError("expert regularization needs expert labels, but none were kept (budget 0?)")
    loops = None
    if cfg.loop_labels:
        loops = LoopLabels(out / "loop_pairs.npz", cfg.budget, cfg.loop_labels, cfg.iterations, cfg.eval_interval,
                           cfg.loop_episodes, cfg.seed, start, vocab_size=len(spec.vocabulary))
        er_pairs = _with_loop_pairs(expert_pairs, loops, cfg.loop_share)
    bar = tqdm(total=cfg.iterations, initial=start, desc=f"{cfg.method} iterations",
               disable=None if progress else True)
    if start == 0 and cfg.init != "none":  # the starting point of the curve: the imitation policy
        log.write(phase="rl", iteration=0, env_steps=0, labels_spent=session.spent,
                  **evaluate(model, spec, cfg.task, cfg.image_size, cfg.eval_episodes).metrics())
    stopping = _stopping(cfg).replay(state.extra.get("evaluations", []) if start else [])
    try:
        for iteration in range(start, cfg.iterations):
            if stopping.reason is not None:  # a resumed run that had already stopped
                break
            lr = cfg.lr * (1 - iteration / cfg.iterations) if cfg.anneal_lr else cfg.lr
            for group in optimizer.param_groups:
                group["lr"] = lr
            runner.generator.manual_seed(cfg.seed * 1_000_003 + iteration)
            timer = runner.timer
            t0 = time.perf_counter()
            with timer.phase("time/rollout_s"):
                batch, episodes = collect(model, steps_per_env, cfg.gae_lambda)
            env_steps += steps_per_env * cfg.num_envs
            sps = steps_per_env * cfg.num_envs / (time.perf_counter() - t0)
            with timer.phase("time/update_s"):
                losses = update(model, optimizer, batch, cfg.ppo, np.random.default_rng([cfg.seed, iteration]), precision,
                                er_pairs, timer=timer, critic_only=iteration < cfg.critic_warmup)
            row = {"phase": "rl", "iteration": iteration + 1, "env_steps": env_steps, "sps": round(sps, 1), "lr": lr,
                   "labels_spent": session.spent, **losses, **episodes.summary()}
            if (iteration + 1) % cfg.eval_interval == 0 or iteration + 1 == cfg.iterations:
                with timer.phase("time/eval_s"):
                    row.update(evaluate(model, spec, cfg.task, cfg.image_size, cfg.eval_episodes).metrics())
                bar.set_postfix(sps=f"{sps:.0f}", success=f"{row['eval/success_rate']:.2f}",
                                acc=f"{row['eval/decision_accuracy']:.3f}")
                reason = stopping.update(iteration + 1, row["eval/success_rate"], row["eval/decision_accuracy"])
                if reason is not None and iteration + 1 < cfg.iterations:
                    row.update({"stop/reason": reason, "stop/early": 1, "stop/best_iteration": stopping.best_iteration})
                elif loops is not None and loops.due(iteration + 1):
                    with timer.phase("time/loop_labels_s"):
                        row.update(loops.run(model, cfg.task, spec, session, cfg.image_size, iteration + 1).metrics())
                    er_pairs = _with_loop_pairs(expert_pairs, loops, cfg.loop_share)
                    row.update({"labels_spent": session.spent, "loop/pairs": len(loops)})
                Checkpoint(model, spec.vocabulary, spec, cfg.task, cfg.requested_method,
                           extra={"optimizer": optimizer.state_dict(), "iteration": iteration + 1,
                                  "env_steps": env_steps, "evaluations": [list(e) for e in stopping.evaluations],
                                  **runner.state()}).save(state_path)
            row.update(timer.take(), **{"time/iteration_s": round(time.perf_counter() - t0, 4)})
            log.write(**row)
            bar.update(1)
    finally:
        bar.close()
        vec.close()
    return _stop_report(cfg, stopping, env_steps)


def _with_loop_pairs(expert_pairs: LabeledPairs, loops: LoopLabels, share: float) -> LabeledPairs | SharedPairs:
    """ER's pairs: D_sup and, for ``share`` of every batch, the pairs the loop rounds kept so far."""
    extra = loops.pairs()
    return expert_pairs if extra is None else SharedPairs(expert_pairs, extra, share)


def _stopping(cfg: TrainArgs) -> EvaluationStopping:
    threshold = None if cfg.stop_at_success is None else cfg.stop_at_success / 100
    return EvaluationStopping(threshold, cfg.stop_evals, cfg.stop_patience)


def _stop_report(cfg: TrainArgs, stopping: EvaluationStopping, env_steps: int) -> dict:
    """``report.json``'s stopping keys: whether a rule ended PPO before ``cfg.iterations``, which, and when.

    The model kept is the last one, the model of the evaluation that stopped the run, not the best
    evaluated one: the evaluation episodes are the ones the report scores, so picking the best of
    them would select on the test set and overstate the final success rate.
    """
    early = stopping.stopped_at is not None and stopping.stopped_at < cfg.iterations
    if not early:
        return {"stopped_early": False}
    return {"stopped_early": True, "stop_reason": stopping.reason, "stop_iteration": stopping.stopped_at,
            "stop_env_steps": env_steps, "stop_best_iteration": stopping.best_iteration}
