"""Side-by-side latency benchmarks of a deployed tree (what ``cerl-bench`` prints).

Every variant is one callable doing one unit of work (a tick, a batch, a bare model call) on the
next observation of a fixed list. Variants run round-robin: each round times every variant for
about ``round_time`` seconds, so slow drifts of the machine (frequency, other load) hit all of
them alike; a variant's figure is the median over its calls, and ratios are taken between
medians of the same run.

Other variants come in as a plug-in (``extra_variants``): ``cerl-bench --checkpoint`` passes the
torch-eager one of :mod:`exporters.torch_eager`, so this module never imports torch or exporters.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cerl_deploy.condition_model import ConditionModel, SessionSettings
from cerl_deploy.errors import CerlError
from cerl_deploy.executor import Executor, decisions, greedy
from cerl_deploy.runtime import Runtime

TARGETS = {
    "fused_over_bare": 1.2,   # a fused tick costs at most 1.2x a bare session.run
    "tree_overhead_us": 100.0,  # traversal + bookkeeping per tick
    "torch_over_runtime": 1.3,  # the runtime at least 1.3x faster than torch eager
    "cold_start_s": 1.0,        # Runtime.load -> first action
}
COLD_START_TIMEOUT_S = 120
"""The cold-start interpreter is given up on after this long (the target is 1 s)."""


@dataclass
class Variant:
    """One timed unit of work."""

    name: str
    fn: Callable[[int], Any]  # fn(i): one unit of work on observation i
    per: int = 1  # images per call (batch size), for per-image figures
    samples: list[float] = field(default_factory=list)

    def stats(self) -> dict[str, float]:
        x = np.asarray(self.samples) * 1e6
        return {"median_us": float(np.median(x)), "p90_us": float(np.percentile(x, 90)),
                "mean_us": float(x.mean()), "min_us": float(x.min()), "calls": int(x.size),
                "per_image_us": float(np.median(x)) / self.per, "batch": self.per}


ExtraVariants = Callable[["Runtime", int, np.ndarray], "tuple[list[Variant], dict[str, Any]]"]
"""A plug-in adding variants: ``(runtime, threads, observations) -> (variants, facts)``."""


def time_variants(variants: list[Variant], n_obs: int, rounds: int = 5, round_time: float = 0.2,
                  warmup: int = 3, on_round: Callable[[], None] | None = None) -> None:
    """Round-robin timing; fills ``variant.samples`` with seconds per call (``on_round()`` after
    each round: a progress bar)."""
    pc = time.perf_counter
    for v in variants:
        for i in range(warmup):
            v.fn(i % n_obs)
    i = 0
    for _ in range(rounds):
        for v in variants:
            add = v.samples.append
            fn = v.fn
            start = pc()
            calls = 0
            while calls < 3 or pc() - start < round_time:
                s = pc()
                fn(i % n_obs)
                add(pc() - s)
                i += 1
                calls += 1
        if on_round is not None:
            on_round()


def load_observations(path: str | Path, model: ConditionModel) -> np.ndarray:
    """Recorded observations: ``.npy`` uint8 [N, H, W, 3], or ``.npz`` with ``images`` (or one array)."""
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise CerlError(f"{path}: no such file") from None
    except (OSError, ValueError) as exc:
        raise CerlError(f"{path}: not a .npy/.npz array file ({str(exc).splitlines()[0]})") from None
    if isinstance(data, np.lib.npyio.NpzFile):
        with data:
            keys = list(data.keys())
            if "images" in keys:
                data = data["images"]
            elif len(keys) == 1:
                data = data[keys[0]]
            else:
                raise CerlError(f"{path}: an .npz with several arrays needs one named 'images' (has {keys})")
    from cerl_deploy.condition_model import ImageError

    try:
        batch = model.check_images(data)
    except ImageError as exc:
        raise ImageError(f"{path}: {exc}") from None
    return batch


def random_observations(runtime: Runtime, count: int, seed: int = 0) -> tuple[np.ndarray, str]:
    """Seeded random images of the model's size (when no env gives real ones)."""
    rng = np.random.default_rng(seed)
    h, w, _ = runtime.model.image_shape  # the graph's input (camera frames when it resizes itself)
    return rng.integers(0, 256, (count, h, w, 3), dtype=np.uint8), f"{count} random images"


def measure_cold_start(load_args: dict[str, Any], threads: int) -> dict[str, float]:
    """In a fresh interpreter: import time, Runtime.load -> first action, and resident memory."""
    script = r"""
import json, sys, time
def rss_mb():
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t0 = time.perf_counter()
import numpy as np
from cerl_deploy.runtime import Runtime
from cerl_deploy.condition_model import SessionSettings
t1 = time.perf_counter()
rss0 = rss_mb()
args = json.loads(sys.argv[1])
settings = SessionSettings(threads=args.pop("threads"), provider=args.pop("provider", "cpu"))
t2 = time.perf_counter()
rt = Runtime.load(args["bundle"], settings=settings) if "bundle" in args else Runtime.from_files(tree=args["tree"], model=args["model"], settings=settings)
image = np.zeros(rt.image_shape, np.uint8)
rt.act(image)
t3 = time.perf_counter()
rss1 = rss_mb()
print(json.dumps({"import_s": t1 - t0, "cold_start_s": t3 - t2, "rss_before_load_mb": rss0, "rss_loaded_mb": rss1,
                  "rss_model_mb": rss1 - rss0}))
"""
    args = dict(load_args, threads=threads)
    env = dict(os.environ)
    try:
        proc = subprocess.run([sys.executable, "-c", script, json.dumps(args)], capture_output=True, text=True,
                              timeout=COLD_START_TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"no first action within {COLD_START_TIMEOUT_S} s"}
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["failed"])[-1]}
    # The figures are the child's last stdout line; anything else (nothing at all, or a stray
    # print from a library) is a failed measurement, reported like the others.
    lines = proc.stdout.strip().splitlines()
    try:
        figures = json.loads(lines[-1]) if lines else None
    except json.JSONDecodeError:
        figures = None
    if not isinstance(figures, dict):
        return {"error": f"the measuring interpreter printed no figures (last line: {lines[-1][:200]!r})"
                if lines else "the measuring interpreter printed no figures"}
    return figures


def run_benchmark(runtime: Runtime, obs: np.ndarray, *, int8: ConditionModel | None = None,
                  extra_variants: ExtraVariants | None = None, batch_sizes: tuple[int, ...] = (1, 8, 64),
                  rounds: int = 5, round_time: float = 0.2, cold_start: dict[str, Any] | None = None,
                  all_threads: int = 0,
                  open_model: Callable[[SessionSettings], ConditionModel] | None = None,
                  on_round: Callable[[], None] | None = None) -> dict[str, Any]:
    """Time the variants side by side and return figures and ratios (a JSON-able dict).

    ``open_model(settings)`` opens the same model again with other session settings (for the
    thread comparison); without it that comparison is skipped. ``extra_variants(runtime, threads,
    observations)`` returns more variants and a dict of facts about them (e.g. torch eager).
    """
    model = runtime.model
    threads = model.settings.threads
    batch_obs = model.check_images(obs)
    n = batch_obs.shape[0]
    frames = [np.ascontiguousarray(o) for o in batch_obs]
    singles = [f[None] for f in frames]
    run = model.session.run
    name = model.input_name
    lazy = runtime.fork(mode="lazy", profile_nodes=False)
    fused = runtime.fork(mode="fused", profile_nodes=False, cache=True)
    uncached = runtime.fork(mode="fused", profile_nodes=False, cache=False)

    # decisions identical in both modes, on every observation
    identical = all(fused.step(f).trace == lazy.step(f).trace for f in frames)
    # the executor alone, on the decisions the model makes for these observations
    rows = greedy(fused.probs(batch_obs), fused.thresholds)
    executor = Executor(runtime.tree)

    variants = [
        Variant("bare session.run (batch 1)", lambda i: run(None, {name: singles[i]})),
        Variant("fused tick", lambda i: fused.step(frames[i])),
        Variant("fused tick, no traversal cache", lambda i: uncached.step(frames[i])),
        Variant("lazy tick", lambda i: lazy.step(frames[i])),
        Variant("executor alone (precomputed decisions)", lambda i: executor.tick_row(rows[i])),
    ]
    all_model = None
    if all_threads != threads and open_model is not None:
        all_model = open_model(model.settings.with_(threads=all_threads))
        all_rt = Runtime(runtime.tree, all_model)
        variants.append(Variant(f"fused tick, threads={_threads_label(all_threads)}", lambda i: all_rt.step(frames[i])))
    int8_rt = None
    int8_agreement = None
    if int8 is not None:
        int8_rt = Runtime(runtime.tree, int8)
        run8, name8 = int8.session.run, int8.input_name
        variants.append(Variant(f"bare session.run, {int8.metadata.precision} model",
                                lambda i: run8(None, {name8: singles[i]})))
        variants.append(Variant(f"fused tick, {int8.metadata.precision} model", lambda i: int8_rt.step(frames[i])))
        p32, p8 = model.run(batch_obs), int8.run(batch_obs)
        int8_agreement = float((decisions(p32) == decisions(p8)).mean())
    for b in batch_sizes:
        batches = [np.ascontiguousarray(batch_obs[np.arange(i, i + b) % n]) for i in range(0, n, max(1, n // 16))]
        nb = len(batches)
        variants.append(Variant(f"act_batch (batch {b})", lambda i, bs=batches, nb=nb: fused.act_batch(bs[i % nb]), per=b))
    torch_info: dict[str, Any] = {}
    if extra_variants is not None:
        tv, torch_info = extra_variants(runtime, threads, batch_obs)
        variants += tv

    time_variants(variants, n, rounds=rounds, round_time=round_time, on_round=on_round)
    stats = {v.name: v.stats() for v in variants}
    med = {k: s["median_us"] for k, s in stats.items()}

    # the runtime's own overhead per tick, from the latency split of real fused ticks
    def overhead_us(rt: Runtime) -> tuple[float, float]:
        lat = [rt.step(frames[i % n]).latency for i in range(max(200, n))]
        return (float(np.median([(x.tree + x.rest) * 1e6 for x in lat])),
                float(np.median([x.tree * 1e6 for x in lat])))

    cached_us, cached_tree_us = overhead_us(fused)
    uncached_us, uncached_tree_us = overhead_us(uncached)
    ratios: dict[str, float] = {
        "fused_over_bare": med["fused tick"] / med["bare session.run (batch 1)"],
        "fused_uncached_over_bare": med["fused tick, no traversal cache"] / med["bare session.run (batch 1)"],
        "lazy_over_fused": med["lazy tick"] / med["fused tick"],
        "tree_overhead_us": cached_us,
        "tree_traversal_us": cached_tree_us,
        "tree_overhead_uncached_us": uncached_us,
        "tree_traversal_uncached_us": uncached_tree_us,
        "fused_minus_bare_us": med["fused tick"] - med["bare session.run (batch 1)"],
    }
    if all_model is not None:
        ratios["all_threads_over_configured"] = med[f"fused tick, threads={_threads_label(all_threads)}"] / med["fused tick"]
    if int8_rt is not None:
        ratios["int8_over_fp32"] = med[f"fused tick, {int8.metadata.precision} model"] / med["fused tick"]
        ratios["fp32_bare_over_int8_bare"] = (med["bare session.run (batch 1)"]
                                              / med[f"bare session.run, {int8.metadata.precision} model"])
    base = stats[f"act_batch (batch {batch_sizes[0]})"]["per_image_us"] if batch_sizes else None
    for b in batch_sizes:
        ratios[f"per_image_batch{b}_over_batch{batch_sizes[0]}"] = stats[f"act_batch (batch {b})"]["per_image_us"] / base
    if "torch eager: tick" in med:
        ratios["torch_over_runtime"] = med["torch eager: tick"] / med["fused tick"]
        ratios["torch_bare_over_bare"] = med["torch eager: bare model call"] / med["bare session.run (batch 1)"]
    out = {
        "tree": runtime.tree.source, "model": model.source, "precision": model.metadata.precision,
        "queries": len(runtime.tree.vocabulary), "image_size": model.image_size,
        "observations": n, "session": model.settings.describe(), "cpu_count": os.cpu_count(),
        "decisions_identical_fused_lazy": identical, "compared_threads": _threads_label(all_threads),
        "variants": stats, "ratios": ratios, "targets": TARGETS,
        "visited_conditions_per_tick": float(np.mean([len(fused.step(f).visits) for f in frames[:200]])),
    }
    if int8_agreement is not None:
        out["int8_decision_agreement"] = int8_agreement
    if torch_info:
        out["torch"] = torch_info
    if cold_start is not None:
        out["cold_start"] = cold_start
    return out


def _threads_label(threads: int) -> str:
    return f"{threads}" if threads else f"0 (all {os.cpu_count()} cores)"


def format_benchmark(result: dict[str, Any]) -> str:
    """The figures as a table, then the ratios against the targets."""
    lines = [f"{'variant':<48} {'median us':>10} {'p90 us':>10} {'per image':>10} {'calls':>7}"]
    for name, s in result["variants"].items():
        lines.append(f"{name:<48} {s['median_us']:>10.1f} {s['p90_us']:>10.1f} {s['per_image_us']:>10.1f} {s['calls']:>7}")
    r = result["ratios"]
    lines += ["", "ratios (same run, medians)"]
    lines.append(f"  fused tick / bare session.run     {r['fused_over_bare']:6.3f}x   (target <= {TARGETS['fused_over_bare']}x;"
                 f" +{r['fused_minus_bare_us']:.1f} us)")
    lines.append(f"  lazy tick / fused tick            {r['lazy_over_fused']:6.3f}x   "
                 f"({result['visited_conditions_per_tick']:.2f} conditions visited per tick; decisions identical: "
                 f"{'yes' if result['decisions_identical_fused_lazy'] else 'NO'})")
    lines.append(f"  fused tick, no traversal cache    {r['fused_uncached_over_bare']:6.3f}x bare session.run")
    lines.append(f"  tree traversal + bookkeeping      {r['tree_overhead_us']:6.1f} us (target <= {TARGETS['tree_overhead_us']:.0f} us; "
                 f"traversal {r['tree_traversal_us']:.1f} us, traversal cache on)")
    lines.append(f"  ... with py_trees every tick      {r['tree_overhead_uncached_us']:6.1f} us "
                 f"(traversal {r['tree_traversal_uncached_us']:.1f} us, no cache)")
    if "all_threads_over_configured" in r:
        label = f"threads={result['compared_threads']} / threads={result['session'].get('threads', '?')}"
        lines.append(f"  {label:<34}{r['all_threads_over_configured']:6.3f}x   (fused ticks)")
    if "int8_over_fp32" in r:
        lines.append(f"  int8 tick / fp32 tick             {r['int8_over_fp32']:6.3f}x")
        lines.append(f"  int8 speed-up, one image a call   {r['fp32_bare_over_int8_bare']:6.3f}x   (bare session.run; "
                     f"int8 decisions agree with fp32 on {100 * result['int8_decision_agreement']:.2f}% of "
                     f"{result['observations']} observations x {result['queries']} queries)")
    for k, v in r.items():
        if k.startswith("per_image_batch"):
            b = k[len("per_image_batch"):].split("_")[0]
            lines.append(f"  per image, batch {b:<3} / batch 1     {v:6.3f}x")
    if "torch_over_runtime" in r:
        t = result.get("torch", {})
        lines.append(f"  torch eager tick / runtime tick   {r['torch_over_runtime']:6.3f}x   (target >= {TARGETS['torch_over_runtime']}x;"
                     f" {t.get('torch_threads')} torch thread(s); bare calls {r['torch_bare_over_bare']:.3f}x;"
                     f" max |p_torch - p_onnx| {t.get('max_abs_prob_diff_vs_onnx', float('nan')):.2e})")
    if "probe" in result:
        p = result["probe"]
        lines.append(f"  probe set at load: {p['precision']} agrees with fp32 on {100 * p['agreement']:.2f}% "
                     f"({p['agreeing']}/{p['pairs']}) in {p['milliseconds']:.1f} ms: "
                     f"{'ok' if p['passed'] else 'BELOW ' + format(100 * p['min_agreement'], '.2f') + '%'}")
    cs = result.get("cold_start")
    if cs:
        if "error" in cs:
            lines.append(f"  cold start: failed ({cs['error']})")
        else:
            lines.append(f"  cold start (Runtime.load -> first action) {cs['cold_start_s'] * 1e3:.1f} ms "
                         f"(target < {TARGETS['cold_start_s']:.0f} s; import {cs['import_s'] * 1e3:.0f} ms)")
            lines.append(f"  resident memory: {cs['rss_loaded_mb']:.1f} MB with the model loaded "
                         f"({cs['rss_before_load_mb']:.1f} MB after imports, +{cs['rss_model_mb']:.1f} MB for the model)")
    return "\n".join(lines)
