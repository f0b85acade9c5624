"""The deployment runtime: a behavior tree whose conditions one ONNX classifier answers, no torch.

::

    from cerl_deploy import Runtime

    rt = Runtime.load("pickup.cerl")                       # a bundle written by cerl-export
    rt.probe_report                                        # its probe set, checked on this CPU
    rt = Runtime.from_files(tree="pickup.json", model="m.onnx")
    action = rt.act(image)                                 # uint8 [H, W, 3] -> action label
    decision = rt.step(image)                              # action, trace, latency
    actions = rt.act_batch(images)                         # uint8 [N, H, W, 3], one model call

Loading matches every condition query of the tree to the model's vocabulary *by text* (never by
position): a query the model does not know is an error that lists all of them. Decisions are
greedy: a condition is true when p(true) >= its threshold (0.5 unless configured per query).

A bundle with a probe set (``probe.npz``, written by ``cerl-export``) is checked where it is
loaded: the bundled model runs once on the probe images and its decisions must agree with the
fp32 model's recorded ones (``info.probe.min_agreement``, 99% by default). An int8 model that
is faithful on the exporting CPU but not on this one is refused (``probe="refuse"``, default),
loaded with a :class:`~cerl_deploy.probe.ProbeWarning` (``probe="warn"``), or loaded unchecked
(``probe="off"``); see :mod:`cerl_deploy.probe`.

Two modes give identical decisions:

- ``fused`` (default): one ``session.run`` per tick computes every query's probability, then the
  tree is ticked against the thresholded row (Eq. 4 of the paper: decisions are independent given
  the image, so reading only the visited ones is the same as asking lazily);
- ``lazy``: one ``session.run`` per visited condition (the naive deployment, for comparison).

Traversal cache (fused mode): a tick of these trees is a pure function of the condition answers
(reactive composites, leaves that never return RUNNING, no blackboard), so the runtime keeps the
:class:`TickResult` py_trees produced for each distinct row of answers and reuses it when the same
row comes again; py_trees runs once per distinct row. This takes the traversal from tens of
microseconds to about one. ``cache=False`` runs py_trees on every tick; profiling nodes
(``profile_nodes=True``) does too, since it times each condition py_trees asks for.

NaN probabilities (a broken or overflowing model): ``p >= threshold`` is False for NaN, so a NaN
would silently read as "no". ``nan_policy`` decides instead, for the conditions a tick *visits*:

- ``"raise"`` (default): :class:`NaNProbability`, one line naming the queries; nothing is acted on;
- ``"false"`` / ``"true"``: the condition reads as that answer, and :attr:`Runtime.nan_ticks`
  counts the ticks where it happened (so a report can say how often).

A NaN in a query the tick does not visit changes no decision and is ignored in every mode (lazy
mode does not even compute it), so fused and lazy decide, and raise, alike.

Threads: a :class:`Runtime` may be shared by any number of threads, in every mode. The py_trees
executor keeps per-tick scratch, so each thread ticks an executor of its own (built on its first
tick, about a millisecond); the onnxruntime session (whose ``run`` is thread-safe) and the
traversal cache (whose entries never change once written) are shared. :meth:`Runtime.fork` still
gives an independent runtime on the same session, e.g. in another mode.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path
from time import perf_counter
from typing import Any, Mapping, Sequence, TypeAlias, Union

import numpy as np
from numpy.typing import NDArray

from cerl_deploy.condition_model import ConditionModel, ImageError, ModelError, SessionSettings
from cerl_deploy.cpu import describe_cpu
from cerl_deploy.decision import Decision, TickLatency
from cerl_deploy.errors import CerlError, UnknownQueryError
from cerl_deploy.executor import DEFAULT_THRESHOLD, Executor, TickResult, greedy
from cerl_deploy.frames import check_resize
from cerl_deploy.probe import ProbeReport, ProbeSet, check_policy, check_probe, enforce, min_agreement_of
from cerl_deploy.tree import TreeSpec

Image: TypeAlias = NDArray[np.uint8]
"""One RGB image, uint8 ``[H, W, 3]`` (another size is resized when the bundle allows it)."""
ImageBatch: TypeAlias = Union[NDArray[np.uint8], Sequence[NDArray[np.uint8]]]
"""A batch: uint8 ``[N, H, W, 3]``, or a list of N images of one shape (stacked once); one image
``[H, W, 3]`` is a batch of one."""

MODES = ("fused", "lazy")
NAN_POLICIES = ("raise", "false", "true")
CACHE_LIMIT = 1 << 16
"""At most this many distinct rows of answers are remembered (then new rows run py_trees uncached)."""


class NaNProbability(CerlError):
    """The model gave NaN for a condition a tick visited, and the runtime's ``nan_policy`` is ``"raise"``."""


class Runtime:
    """A tree and a condition model, matched by query text; ``step`` / ``act`` / ``act_batch``."""

    def __init__(self, tree: TreeSpec, model: ConditionModel, *, mode: str = "fused",
                 threshold: float = DEFAULT_THRESHOLD, thresholds: Mapping[str, float] | None = None,
                 profile_nodes: bool = False, cache: bool = True, nan_policy: str = "raise",
                 resize: str | None = None):
        if mode not in MODES:
            raise CerlError(f"unknown runtime mode {mode!r}; expected one of {', '.join(MODES)}")
        if nan_policy not in NAN_POLICIES:
            raise CerlError(f"unknown nan_policy {nan_policy!r}; expected one of {', '.join(NAN_POLICIES)}")
        self.nan_policy = nan_policy
        self._nan_answer = nan_policy == "true"  # how greedy() reads a NaN (see _check_nan for "raise")
        self.nan_ticks = 0
        """Ticks in which a visited condition's p(true) was NaN (read per ``nan_policy``)."""
        self.tree = tree
        self.model = model
        self.mode = mode
        self.profile_nodes = bool(profile_nodes)
        self.columns = match_vocabulary(tree, model)
        self.thresholds = _thresholds(tree, threshold, thresholds)
        self._threshold_arg = (threshold, dict(thresholds or {}))
        self._local = threading.local()  # this thread's executor (py_trees keeps per-tick scratch)
        self._local.executor = Executor(tree)
        self._nan_lock = threading.Lock()
        self.cache = bool(cache)
        self._cache: dict[tuple[bool, ...], TickResult] = {}
        self._identity = self.columns.tolist() == list(range(len(model.vocabulary)))
        self._columns_list = self.columns.tolist()
        self._thresholds_list = self.thresholds.tolist()
        self._run = model.run
        if resize is not None:  # frames of another size: "area" resizes them as training did
            model.resize = check_resize(resize)
        self._check = model.check_images
        self._nan_row = np.full(len(tree.vocabulary), np.nan, dtype=np.float32)
        self.probe_report: ProbeReport | None = None
        """The probe-set check made by :meth:`load` (``None``: no probe set, or ``probe="off"``)."""
        self.env_record: dict[str, Any] | None = None
        """A bundle's ``env.json`` (an own env's recorded options), as data: the runtime never acts on it."""

    # --- construction --------------------------------------------------------------------------
    @classmethod
    def load(cls, bundle: str | Path, *, settings: SessionSettings | None = None, probe: str = "refuse",
             probe_min_agreement: float | None = None, provider: str | None = None, **kwargs: Any) -> "Runtime":
        """Open a ``.cerl`` bundle (tree + vocabulary + ONNX, hash-checked by :mod:`cerl_deploy.bundle`)
        and check its probe set on this machine (``probe``: ``"refuse"``, ``"warn"`` or ``"off"``;
        ``probe_min_agreement`` overrides the bundle's threshold). ``provider`` (``"cpu"`` or
        ``"cuda"``) picks the onnxruntime execution provider (see :class:`SessionSettings`)."""
        from cerl_deploy.bundle import read_bundle  # zipfile and hashing only when a bundle is used

        check_policy(probe)
        settings = _with_provider(settings, provider)
        b = read_bundle(bundle)
        tree = TreeSpec.from_json(b.tree_json, source=f"{b.source}:tree")
        model = ConditionModel.load(b.model_onnx, settings=settings, source=f"{b.source}:model.onnx")
        source = b.source
        if tuple(b.vocabulary) != model.vocabulary:
            raise ModelError(f"{source}: the bundle's vocabulary differs from its model's cerl.vocabulary")
        recorded = b.info.get("resize", "none")  # what cerl-export recorded; a dict: the graph resizes itself
        kwargs.setdefault("resize", recorded if isinstance(recorded, str) else "none")
        runtime = cls(tree, model, **kwargs)
        runtime.env_record = b.env
        if b.probe_npz is not None and probe != "off":
            runtime.probe_report = _check_bundle_probe(b, model, probe, probe_min_agreement)
        return runtime

    @classmethod
    def from_files(cls, *, tree: str | Path | TreeSpec, model: str | Path | bytes | ConditionModel,
                   settings: SessionSettings | None = None, provider: str | None = None, **kwargs: Any) -> "Runtime":
        """A tree (JSON path or :class:`TreeSpec`) and a model (ONNX path, bytes or :class:`ConditionModel`);
        ``provider`` as in :meth:`load`."""
        settings = _with_provider(settings, provider)
        spec = tree if isinstance(tree, TreeSpec) else TreeSpec.load(tree)
        cm = model if isinstance(model, ConditionModel) else ConditionModel.load(model, settings=settings)
        return cls(spec, cm, **kwargs)

    def fork(self, **changes: Any) -> "Runtime":
        """Another runtime on the same session (for another thread, or another mode)."""
        threshold, thresholds = self._threshold_arg
        kwargs = dict(mode=self.mode, threshold=threshold, thresholds=thresholds, profile_nodes=self.profile_nodes,
                      cache=self.cache, nan_policy=self.nan_policy, resize=self.model.resize)
        kwargs.update(changes)
        runtime = Runtime(self.tree, self.model, **kwargs)
        runtime.probe_report = self.probe_report
        return runtime

    @property
    def _executor(self) -> Executor:
        """The calling thread's executor (see the module docstring, "Threads")."""
        executor = getattr(self._local, "executor", None)
        if executor is None:
            executor = self._local.executor = Executor(self.tree)
        return executor

    # --- properties ----------------------------------------------------------------------------
    @property
    def vocabulary(self) -> tuple[str, ...]:
        """The tree's queries; ``Decision.probs`` and query ids follow this order."""
        return self.tree.vocabulary

    @property
    def actions(self) -> tuple[str, ...]:
        return self.tree.actions

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return self.model.image_shape

    @property
    def tree_matches_model(self) -> bool:
        """Whether the tree is the one the model was exported with (``cerl.tree_sha256``)."""
        return self.model.metadata.tree_sha256 == self.tree.sha256

    # --- inference -----------------------------------------------------------------------------
    def probs(self, images: ImageBatch) -> NDArray[np.float32]:
        """p(true) ``[B, len(vocabulary)]`` in the tree's query order (one model call)."""
        p = self._run(self._check(images))
        return p if self._identity else p[:, self.columns]

    def act(self, image: Image) -> str:
        """The action label for one uint8 image ``[H, W, 3]``."""
        return self.step(image).action

    def step(self, image: Image) -> Decision:
        """One greedy tick: the action, the visited conditions and the latency split."""
        if self.mode == "lazy":
            return self._step_lazy(image)
        return self._step_fused(image, single=True)[0]

    def step_batch(self, images: ImageBatch) -> list[Decision]:
        """One decision per image of a batch ``[N, H, W, 3]`` (fused: one model call for all N).

        Every decision of the batch carries the batch's :class:`TickLatency` (``batch=N``).
        """
        if self.mode == "lazy":
            return [self._step_lazy(image) for image in self._check(images)]
        return self._step_fused(images, single=False)

    def act_batch(self, images: ImageBatch) -> list[str]:
        """Action labels for a batch of images ``[N, H, W, 3]`` (many agents, a vector env)."""
        if self.mode == "lazy":
            return [self._step_lazy(image).action for image in self._check(images)]
        return [r.action for r in self._tick_fused(images, single=False)[1]]

    # --- the two ways of ticking: fused (one model call, then the tree) and lazy ----------------
    def _step_fused(self, images: Any, single: bool) -> list[Decision]:
        """:meth:`_tick_fused`'s ticks as decisions."""
        probs, results, node_times, latency = self._tick_fused(images, single)
        return [Decision(r.action, r, latency, probs[i], node_times and node_times[i]) for i, r in enumerate(results)]

    def _tick_fused(self, images: Any, single: bool):
        """One model call for the batch, then one tick per image on its thresholded row
        (remembered traversals when caching; per-node times when profiling). ``single``: one
        image, handled as one row ``[V]`` (the per-tick path, kept free of per-batch work).
        Returns the rows of p(true), the tick results, the node times (or None) and the latency."""
        t0 = perf_counter()
        batch = self._check(images)
        if single and batch.shape[0] != 1:
            raise _one_image_error(batch)
        t1 = perf_counter()
        p = self._run(batch)
        t2 = perf_counter()
        if single:
            p = p[0]
        if not self._identity:
            p = p[..., self.columns]
        answers = greedy(p, self.thresholds, nan_answer=self._nan_answer)
        rows = [answers] if single else answers
        t3 = perf_counter()
        if self.profile_nodes:
            timed = [self._tick_timed(row.__getitem__) for row in rows]
            results, node_times = [r for r, _ in timed], [tuple(times) for _, times in timed]
        else:
            tick = self._tick_row
            results, node_times = [tick(answers)] if single else [tick(row) for row in rows], None
        t4 = perf_counter()
        probs = [p] if single else p
        if np.isnan(p).any():
            for row_probs, result in zip(probs, results):
                self._check_nan(row_probs, result)
        latency = TickLatency(t0, t4 - t0, t2 - t1, t4 - t3, (t1 - t0) + (t3 - t2), 1, len(results))
        return probs, results, node_times, latency

    def _step_lazy(self, image: np.ndarray) -> Decision:
        """One model call per visited condition; its time counts as ``model``, not ``tree``."""
        t0 = perf_counter()
        batch = self._check(image)
        if batch.shape[0] != 1:
            raise _one_image_error(batch)
        probs = self._nan_row.copy()
        run, columns, thresholds = self._run, self._columns_list, self._thresholds_list
        model_time = 0.0
        calls = 0
        nan_answer = self._nan_answer

        def answer(query_id: int) -> bool:
            nonlocal model_time, calls
            s = perf_counter()
            p = float(run(batch)[0, columns[query_id]])
            model_time += perf_counter() - s
            calls += 1
            probs[query_id] = p
            # greedy()'s rule for one query; "raise" raises after the tick, not inside py_trees
            return nan_answer if p != p else p >= thresholds[query_id]

        t1 = perf_counter()
        result, times = self._tick_timed(answer) if self.profile_nodes else (self._executor.tick(answer), None)
        t2 = perf_counter()
        self._check_nan(probs, result)
        latency = TickLatency(t0, t2 - t0, model_time, (t2 - t1) - model_time, t1 - t0, calls, 1)
        return Decision(result.action, result, latency, probs, tuple(times) if times is not None else None)

    def _tick_row(self, row: list[bool]) -> TickResult:
        """Tick on a row of answers, reusing the traversal remembered for that row (see "Traversal
        cache" in the module docstring)."""
        if not self.cache:
            return self._executor.tick_row(row)
        key = tuple(row)
        result = self._cache.get(key)
        if result is None:
            result = self._executor.tick_row(row)
            if len(self._cache) < CACHE_LIMIT:
                self._cache[key] = result
        return result

    def _tick_timed(self, answer) -> tuple[TickResult, list[float]]:
        """Tick with ``answer(query_id)``, recording the (start, end) of each answer (never cached:
        the times are what is measured)."""
        times: list[float] = []
        add = times.append

        def decide(query_id: int) -> bool:
            add(perf_counter())
            decision = answer(query_id)
            add(perf_counter())
            return decision

        return self._executor.tick(decide), times

    def _check_nan(self, p: np.ndarray, result: TickResult) -> None:
        """Apply ``nan_policy`` to the conditions ``result`` visited (``p``: the tick's row)."""
        if not np.isnan(p).any():  # the common case: one vectorised test
            return
        bad = [v.query_id for v in result.visits if math.isnan(p[v.query_id])]
        if not bad:
            return
        if self.nan_policy == "raise":
            queries = ", ".join(repr(self.tree.vocabulary[q]) for q in dict.fromkeys(bad))
            raise NaNProbability(f"{self.model.source}: the model gave p(true) = NaN for {queries}; no action "
                                 "is taken on it (Runtime(nan_policy='false' or 'true') reads NaN as that answer)")
        with self._nan_lock:
            self.nan_ticks += 1

    def clear_cache(self) -> None:
        """Forget the remembered traversals (the next ticks run py_trees again)."""
        self._cache.clear()

    def __repr__(self) -> str:
        return (f"Runtime({self.tree.source!r}, {self.model.source!r}, mode={self.mode!r}, "
                f"{len(self.tree.vocabulary)} queries)")


def match_vocabulary(tree: TreeSpec, model: ConditionModel) -> np.ndarray:
    """For each tree query, its column in the model's ``probs``; every missing query is an error."""
    index = {q: i for i, q in enumerate(model.vocabulary)}
    missing = [q for q in tree.vocabulary if q not in index]
    if missing:
        listed = "; ".join(repr(q) for q in missing)
        raise UnknownQueryError(f"{model.source}: the model's vocabulary lacks {len(missing)} of the "
                                f"{len(tree.vocabulary)} queries of {tree.source}: {listed}")
    return np.array([index[q] for q in tree.vocabulary], dtype=np.intp)


def _check_bundle_probe(b: Any, model: ConditionModel, policy: str, min_agreement: float | None) -> ProbeReport:
    """Run the bundle's probe set through its model here; refuse or warn per ``policy``."""
    from cerl_deploy.bundle import PROBE

    where = f"{b.source}: {PROBE}"
    probe = ProbeSet.from_bytes(b.probe_npz, where, image_size=model.image_shape[:2], vocab_size=len(model.vocabulary))
    threshold = min_agreement_of(b.info, b.source) if min_agreement is None else float(min_agreement)
    report = check_probe(model, probe, min_agreement=threshold)
    quantization = b.info.get("quantization")
    checked_on = quantization.get("checked_on") if isinstance(quantization, dict) else None
    enforce(report, policy, b.source, describe_cpu(checked_on) if isinstance(checked_on, dict) else None)
    return report


def _thresholds(tree: TreeSpec, default: float, per_query: Mapping[str, float] | None) -> np.ndarray:
    values = np.full(len(tree.vocabulary), _check_threshold(default, "threshold"), dtype=np.float32)
    for query, value in (per_query or {}).items():
        if query not in tree.vocabulary:
            raise UnknownQueryError(f"threshold given for {query!r}, which is not a query of {tree.source}")
        values[tree.vocabulary.index(query)] = _check_threshold(value, f"threshold of {query!r}")
    return values


def _check_threshold(value: float, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise CerlError(f"{what} must be a number in [0, 1], got {value!r}") from None
    if math.isnan(v) or not 0.0 <= v <= 1.0:
        raise CerlError(f"{what} must be in [0, 1], got {value!r}")
    return v


def _one_image_error(batch: np.ndarray) -> CerlError:
    return ImageError(f"step() takes one image [H, W, 3], got a batch of {batch.shape[0]}; use step_batch/act_batch")


def _with_provider(settings: SessionSettings | None, provider: str | None) -> SessionSettings | None:
    if provider is None:
        return settings
    return (settings or SessionSettings()).with_(provider=provider, providers=None)


def load(path: str | Path, **kwargs: Any) -> Runtime:
    """Shorthand for :meth:`Runtime.load`."""
    return Runtime.load(path, **kwargs)


__all__ = ["Decision", "MODES", "NAN_POLICIES", "NaNProbability", "Runtime", "SessionSettings", "TickLatency", "match_vocabulary"]
