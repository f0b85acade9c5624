"""Table 1 rows x tasks x seeds as Ray Tune trials, tabulated with intervals beside the paper's numbers.

    cerl-sweep --env numberline --row all --seed 0 --seed 1 --seed 2 --seed 3 --out runs/sweep
    cerl-sweep --env all --row CERL --seed 0 --seed 1 --cpus-per-trial 2 --out runs/sweep-cerl

Each trial is one ``training.table`` row, i.e. a ``cerl-train`` run, in its own run folder
``OUT/<task>/<row>/seed<k>`` (the layout of ``training.compare``). Rows are named as in
``training.table.ROWS`` (or by their folder name, e.g. ``init_bc_rl_f_er_0_1_cerl``; ``CERL`` is
short for that row; ``all`` is every row); the training options are those of ``training.table`` and
``training.compare``, plus ``--rollout-steps``, ``--eval-episodes`` and ``--sup-epochs``. ``--budget``
(repeatable) adds the label budget as a grid axis, each run in ``OUT/<task>/<row>/budget<B>/seed<k>``,
and the tables and ``budgets.png`` then show success and decision accuracy against the budget.

Resume: the run folders are the sweep's state. A run whose ``report.json`` exists is finished and
is not submitted again (its settings are checked against the sweep's); every other run is a trial,
and a run folder that a killed sweep left half-done continues with ``cerl-train --resume``
semantics: the labels in its ``labels.sqlite`` are reused, never bought again. So rerunning the
same command after a kill (or a failed trial) finishes the sweep. Ray Tune's own files for each
invocation go to ``OUT/tune/<UTC time>/`` (trial logs, ``result.json``).

Outputs, in ``OUT``: ``sweep.md`` (one line per run, success with its 95% Wilson interval over the
evaluation episodes; then per task and row the mean, std and 95% Student-t interval over seeds, the
pooled Wilson interval and the paper's Table 1 value, marked where the intervals separate),
``sweep.json`` (the same numbers, and under ``unfinished`` the trials a Ctrl-C or SIGTERM stopped),
``sweep.png`` (per-seed success, our intervals, the paper's value).

Where it runs:

- Local (default): Ray starts inside ``cerl-sweep`` on this machine (``--num-cpus`` cores, default
  all) and stops with it; nothing to set up. Each trial reserves ``--cpus-per-trial`` cores (its
  torch threads) and ``--gpus-per-trial`` GPUs, so ``num-cpus / cpus-per-trial`` trials run at once.
- ``--address HOST:6379`` joins a running Ray cluster. Every node needs the same Python environment
  (``pip install 'cerl-deploy[train,sweep]'``, the same version of this package) and ``OUT`` must be a
  folder every node sees at the same path (a shared file system such as NFS), because trials write
  their run folders there. To start a cluster::

      # on the head node
      ray start --head --port=6379 --num-cpus=16      # prints the address to give the workers
      # on every worker node
      ray start --address=HEAD_IP:6379
      # anywhere that reaches the head, with OUT on the shared file system
      cerl-sweep --address HEAD_IP:6379 --env all --row all --seed 0 --seed 1 --seed 2 --seed 3 \\
          --cpus-per-trial 4 --out /shared/runs/table1
      # when done, on every node
      ray stop

  ``--address auto`` joins the cluster that ``ray start`` started on this machine.

Comparing with the paper: Table 1 gives one number per cell, the mean of four seeds on 100
evaluation episodes each, with no spread. Its interval here is the Wilson interval of those 400
episodes (evaluation noise only, so narrower than the truth). Ours is the wider of the Student-t
interval over seeds and the Wilson interval of all our seeds' episodes pooled (the t-interval alone
is [x, x] when every seed scores the same). Cells whose intervals do not overlap are marked
``differs``. The paper's RL_b results are marked as not reproduced: a faithful RL_b learns faster
per env step than RL_f here (see "RL_f against RL_b" in docs/results.md).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import math
import os
import re
import signal
import socket
import textwrap
import threading
from dataclasses import dataclass
from pathlib import Path

from cerl_deploy.jsonio import write_json, write_text
from cerl_deploy.errors import CerlError
from cerl_deploy.stats import (
    format_percent_interval,
    overlap,
    pooled_wilson,
    seed_summary,
    successes_of,
    wilson_interval,
)
from training.table import ROWS, slug

CLUSTER_CONNECT_TIMEOUT_S = 10
RAY_MISSING = "cerl-sweep needs Ray Tune, which is not installed: pip install 'cerl-deploy[sweep]'"

# The paper's Table 1, success rate (%), mean of four seeds on 100 evaluation episodes each.
PAPER_EPISODES = 400
_PAPER_TASKS = ("numberline", "blackjack", "ezpoints", "frozenlake-4x4", "frozenlake-8x8", "babyai-goto", "babyai-pickup")
PAPER_TABLE1 = {row: dict(zip(_PAPER_TASKS, values)) for row, values in {
    "BC": (100.00, 40.25, 84.50, 65.50, 13.75, 78.75, 35.50),
    "DAgger": (100.00, 36.25, 44.50, 69.75, 19.75, 66.25, 15.75),
    "RL_b": (100.00, 28.00, 0.00, 0.00, 0.00, 5.25, 0.75),
    "RL_f": (100.00, 44.00, 0.00, 97.75, 0.00, 86.75, 2.50),
    "init_BC + RL_f + ER 1.0": (100.00, 42.50, 89.00, 95.50, 58.50, 95.25, 65.00),
    "init_BC + RL_f + ER 0.1 (CERL)": (100.00, 44.25, 85.00, 97.25, 66.50, 95.50, 70.75),
    "RL_f + ER 0.1 (no init)": (100.00, 40.25, 0.00, 99.00, 21.75, 98.75, 9.50),
    "init_BC + RL_f (no ER)": (100.00, 41.75, 78.00, 95.00, 59.25, 95.50, 71.00),
    "init_DA + RL_f + ER 0.1": (100.00, 45.25, 79.00, 96.50, 69.25, 93.00, 35.25),
}.items()}
NOT_REPRODUCED = {"RL_b": "the paper's RL_b is not reproduced: a faithful RL_b learns faster per env step than RL_f "
                          "(docs/results.md, RL_f against RL_b)"}
ROW_ALIASES = {"CERL": "init_BC + RL_f + ER 0.1 (CERL)"}
# BlackJack's exact win rates under the env's rules (examples/blackjack_win_rate.py): the oracle-driven
# tree, and the policy that maximizes the win rate. The plot draws them as references.
BLACKJACK_EXACT = {"oracle tree": 0.38948, "best policy": 0.43163}


def resolve_rows(names: tuple[str, ...]) -> list[str]:
    """Row names as given (a Table 1 name, its folder name, an alias, or ``all``) -> Table 1 names."""
    if not names or "all" in names:
        return list(ROWS)
    by_slug = {slug(row): row for row in ROWS}
    rows = []
    for name in names:
        row = name if name in ROWS else ROW_ALIASES.get(name) or by_slug.get(name)
        if row is None:
            raise CerlError(f"--row {name!r}: not a Table 1 row; one of {', '.join(map(repr, ROWS))} "
                            f"(or its folder name, CERL, all)")
        if row not in rows:
            rows.append(row)
    return rows


@dataclass(frozen=True)
class Trial:
    """One (task, row, budget, seed) run and where it lives."""

    task: str
    row: str
    seed: int
    folder: Path
    budget: int | None = None
    """Expert labels; None: the profile's (or the sweep's ``budget`` setting)."""

    @property
    def finished(self) -> bool:
        return (self.folder / "report.json").exists()

    @property
    def name(self) -> str:
        budget = "" if self.budget is None else f" / {self.budget} labels"
        return f"{self.task} / {self.row}{budget} / seed {self.seed}"


def plan(out: Path, tasks, rows, seeds, budgets=(None,)) -> list[Trial]:
    """The trials in submission order; a run given a budget lives in ``<row>/budget<B>/seed<k>``."""
    return [Trial(task, row, seed, trial_folder(out, task, row, seed, budget), budget)
            for task in tasks for row in rows for budget in budgets for seed in seeds]


def trial_folder(out: Path, task: str, row: str, seed: int, budget: int | None = None) -> Path:
    row_folder = out / task / slug(row)
    return (row_folder if budget is None else row_folder / f"budget{budget}") / f"seed{seed}"


def run_trial(config: dict) -> None:
    """The Ray Tune trainable: one ``training.table`` row (a ``cerl-train`` run, resumed if started)."""
    from ray import tune

    from training.table import run_row

    report = run_row(config["task"], config["row"], Path(config["folder"]), config["seed"], config["profile"],
                     config["threads"], progress=False, **_with_budget(config["overrides"], config.get("budget")))
    tune.report({k: report[k] for k in ("success_rate", "decision_accuracy", "labels_spent")})


def sweep(out: str | Path, tasks, rows, seeds, profile: str = "cpu", *, budgets=(None,), cpus_per_trial: float = 1,
          gpus_per_trial: float = 0, address: str | None = None, num_cpus: int | None = None,
          verbose: int = 1, **overrides) -> tuple[dict, list[str]]:
    """Run every unfinished trial on Ray Tune, then tabulate every finished one.

    ``budgets``: one grid axis of expert-label budgets (``None``: the profile's, or ``budget`` among
    the overrides, in the folder layout without a budget level). Returns the summary (what
    ``sweep.json`` holds) and one line per trial that failed. Uses the Ray that is already
    initialised in this process, else starts one (``address``: joins a cluster).
    """
    out = Path(out).resolve()  # Tune runs each trial in its own working directory
    trials = plan(out, tasks, rows, seeds, budgets)
    threads = max(1, int(cpus_per_trial))
    for t in trials:  # a finished run with other settings stops the sweep before anything runs
        if t.finished:
            _check_finished(t, profile, threads, overrides)
    todo = [t for t in trials if not t.finished]
    failures = _run_on_ray(out, todo, profile, threads, cpus_per_trial, gpus_per_trial, address, num_cpus,
                           verbose, overrides) if todo else []
    summary = summarize(trials)
    # a trial neither finished nor failed did not run to its end: Tune was stopped (Ctrl-C, SIGTERM)
    summary["unfinished"] = [t.name for t in trials
                             if not t.finished and not any(line.startswith(f"{t.name}: ") for line in failures)]
    write_json(out / "sweep.json", summary)
    write_text(out / "sweep.md", markdown(summary) + "\n")
    if summary["runs"]:
        plot(summary, out / "sweep.png")
    if summary["budget_curves"]:
        plot_budgets(summary, out / "budgets.png")
    return summary, failures


def _with_budget(overrides: dict, budget: int | None) -> dict:
    return overrides if budget is None else {**overrides, "budget": budget}


def _check_finished(trial: Trial, profile: str, threads: int, overrides: dict) -> None:
    from training.table import run_row

    run_row(trial.task, trial.row, trial.folder, trial.seed, profile, threads, progress=False,
            **_with_budget(overrides, trial.budget))


def _run_on_ray(out: Path, todo: list[Trial], profile, threads, cpus_per_trial, gpus_per_trial, address, num_cpus,
                verbose, overrides) -> list[str]:
    import ray
    from ray import tune

    started = not ray.is_initialized()
    if started:
        if address:
            _join_cluster(ray, address, verbose)
        else:
            start_local_ray(num_cpus, verbose)
    if gpus_per_trial and "device" in _train_fields():  # cerl-train's --device, where this version has it
        overrides = {**overrides, "device": "cuda"}
    try:
        _check_resources(ray, cpus_per_trial, gpus_per_trial, cluster=bool(address))
        # one grid axis over the trials themselves (not a product of tasks x rows x seeds): only the unfinished ones
        space = {"trial": tune.grid_search([{"task": t.task, "row": t.row, "seed": t.seed, "budget": t.budget,
                                             "folder": str(t.folder)} for t in todo])}
        trainable = tune.with_resources(
            tune.with_parameters(cerl_trial, profile=profile, threads=threads, overrides=overrides),
            {"cpu": cpus_per_trial, "gpu": gpus_per_trial})
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        tuner = tune.Tuner(
            trainable,
            param_space=space,
            # reused actors keep torch imported between trials (seconds each on a small machine)
            tune_config=tune.TuneConfig(trial_name_creator=_trial_name, trial_dirname_creator=_trial_name,
                                        reuse_actors=True),
            run_config=tune.RunConfig(name=stamp, storage_path=str(out / "tune"), verbose=verbose,
                                      failure_config=tune.FailureConfig(max_failures=0, fail_fast=False)),
        )
        with _sigterm_as_ctrl_c():
            results = tuner.fit()
        failures = []
        for result in results:
            if result.error is not None:
                t = result.config["trial"]
                name = Trial(t["task"], t["row"], t["seed"], Path(t["folder"]), t.get("budget")).name
                failures.append(f"{name}: {_last_line(result.error)}")
        return failures
    finally:
        if started:
            ray.shutdown()


@contextlib.contextmanager
def _sigterm_as_ctrl_c():
    """SIGTERM (``kill``, a batch scheduler's first signal) stops the sweep as Ctrl-C does: Tune
    stops its trials, saves its state and returns, so the sweep tabulates what finished and exits
    130. Without this, Ray's own handler ends the process at once, with no word of what ran. (Not
    ``cerl_deploy.cli.interrupt_on_sigterm``, which raises KeyboardInterrupt: Tune listens for SIGINT.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: os.kill(os.getpid(), signal.SIGINT))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def start_local_ray(num_cpus: int | None, verbose: int) -> None:
    """Ray on this machine, for this sweep. Its workers import this very checkout, whatever their
    working directory. They run at the sweep's own priority: Ray starts workers at niceness 15
    unless told otherwise, and then any other process on the machine, another training run
    included, takes the cores from the trials (a trial took 20x longer beside three nice-0 runs)."""
    import ray

    # an increment over the raylet's niceness (the sweep's), read by the raylet that init starts; the user's value wins
    os.environ.setdefault("RAY_worker_niceness", "0")
    root = str(Path(__file__).resolve().parents[1])
    path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
    ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=verbose > 0,
             runtime_env={"env_vars": {"PYTHONPATH": path}})


def _join_cluster(ray, address: str, verbose: int) -> None:
    """``ray.init(address=...)``, failing in one line where Ray itself would retry for ever: a
    HOST:PORT where nothing listens, or ``auto`` with no cluster started on this machine."""
    if address != "auto":
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise CerlError(f"--address {address!r}: expected HOST:PORT (the head node's GCS port, 6379 by default) "
                            "or auto")
        try:
            socket.create_connection((host, int(port)), timeout=CLUSTER_CONNECT_TIMEOUT_S).close()
        except OSError as exc:
            raise CerlError(f"--address {address}: no Ray cluster answers there ({exc.strerror or exc}); "
                            "start one with `ray start --head --port=6379` (docs/usage.md, cerl-sweep)") from None
    try:
        ray.init(address=address, log_to_driver=verbose > 0)
    except ConnectionError as exc:
        raise CerlError(f"--address {address}: {_last_line(exc)}") from None


def _check_resources(ray, cpus_per_trial: float, gpus_per_trial: float, cluster: bool) -> None:
    """Ray Tune waits for ever for a trial no node can hold; say so instead (a cluster with an
    autoscaler may still add such a node: there it is a warning)."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    for what, need in (("CPU", cpus_per_trial), ("GPU", gpus_per_trial)):
        most = max((n.get(what, 0.0) for n in nodes), default=0.0)
        if need > most:
            option = f"--{what.lower()}s-per-trial {need:g}"
            message = f"{option}: no Ray node has {need:g} {what}{'' if need == 1 else 's'} (the largest has {most:g})"
            if not cluster:
                raise CerlError(message)
            import click

            click.echo(f"warning: {message}; the trials wait until the cluster adds such a node", err=True)


def cerl_trial(config: dict, profile: str, threads: int, overrides: dict) -> None:
    """What Tune calls: the grid gives the (task, row, seed, folder), ``with_parameters`` the settings."""
    run_trial({**config["trial"], "profile": profile, "threads": threads, "overrides": overrides})


def _trial_name(trial) -> str:
    t = trial.config["trial"]
    budget = "" if t.get("budget") is None else f"-budget{t['budget']}"
    return f"{t['task']}-{slug(t['row'])}{budget}-seed{t['seed']}"


def _train_fields() -> set[str]:
    from training.config import TrainArgs

    return set(TrainArgs.__dataclass_fields__)


def _last_line(error: BaseException) -> str:
    """The message a trial's error ends with (Ray wraps it in the remote traceback), without its class."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    if not lines:
        return type(error).__name__
    return re.sub(r"^(?:\w+\.)*\w*(?:Error|Exception|Unavailable): ", "", lines[-1])


# --- tables ----------------------------------------------------------------------------------
def summarize(trials: list[Trial]) -> dict:
    """Every finished run, and per (task, row) the across-seed statistics and the paper's value."""
    from training.run_files import read_json

    runs, groups = [], {}
    for t in trials:
        if not t.finished:
            continue
        r = read_json(t.folder / "report.json")
        episodes = int(r["eval_episodes"])
        low, high = wilson_interval(successes_of(r["success_rate"], episodes), episodes)
        run = {"task": t.task, "row": t.row, "budget": _budget_of(t), "seed": t.seed, "folder": str(t.folder),
               "success_rate": r["success_rate"], "success_ci95": [low, high], "eval_episodes": episodes,
               "decision_accuracy": r["decision_accuracy"], "labels_spent": r["labels_spent"],
               "wall_time_s": r.get("wall_time_s"), "resumed": bool(r.get("resumed"))}
        runs.append(run)
        groups.setdefault((t.task, t.row, run["budget"]), []).append(run)
    rows = [_group(task, row, budget, rs) for (task, row, budget), rs in groups.items()]
    return {"runs": runs, "rows": rows, "budget_curves": _budget_curves(rows),
            "paper_episodes": PAPER_EPISODES, "not_reproduced": NOT_REPRODUCED}


def _budget_of(trial: Trial) -> int | None:
    """The run's label budget: the sweep's, else the one its config.json resolved (the profile's)."""
    from training.run_files import read_json

    if trial.budget is not None:
        return trial.budget
    config = trial.folder / "config.json"
    return read_json(config).get("budget") if config.exists() else None


def _group(task: str, row: str, budget: int | None, runs: list[dict]) -> dict:
    rates = [r["success_rate"] for r in runs]
    s = seed_summary(rates, bounds=(0.0, 1.0))
    pooled = pooled_wilson(rates, [r["eval_episodes"] for r in runs])
    ours = pooled if math.isnan(s.low) else (min(s.low, pooled[0]), max(s.high, pooled[1]))
    accuracy = seed_summary([r["decision_accuracy"] for r in runs], bounds=(0.0, 1.0))
    group = {"task": task, "row": row, "budget": budget, "seeds": [r["seed"] for r in runs], "mean": s.mean,
             "std": None if math.isnan(s.std) else s.std, "t_ci95": None if math.isnan(s.low) else [s.low, s.high],
             "pooled_wilson_ci95": list(pooled), "ci95": list(ours),
             "decision_accuracy_mean": accuracy.mean,
             "decision_accuracy_t_ci95": None if math.isnan(accuracy.low) else [accuracy.low, accuracy.high],
             "labels_spent_mean": sum(r["labels_spent"] for r in runs) / len(runs)}
    paper = PAPER_TABLE1.get(row, {}).get(task)
    if paper is not None:
        paper_ci = wilson_interval(round(paper / 100 * PAPER_EPISODES), PAPER_EPISODES)
        group.update(paper=paper / 100, paper_ci95=list(paper_ci), separated=not overlap(ours, paper_ci),
                     reproduced=row not in NOT_REPRODUCED)
    return group


def _budget_curves(groups: list[dict]) -> list[dict]:
    """Per (task, row) swept over two or more budgets: its groups in budget order (the paper's Figure 3)."""
    by_row = {}
    for g in groups:
        by_row.setdefault((g["task"], g["row"]), []).append(g)
    return [{"task": task, "row": row, "points": sorted(gs, key=lambda g: g["budget"])}
            for (task, row), gs in by_row.items() if len(gs) > 1 and all(g["budget"] is not None for g in gs)]


def _percent(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{100 * x:.{digits}f}"


def markdown(summary: dict) -> str:
    """``sweep.md``: the runs, the rows over seeds beside the paper's Table 1, and (for a sweep over
    budgets) success and decision accuracy against the budget. A budget column appears when the
    runs have more than one budget."""
    by_budget = len({r["budget"] for r in summary["runs"]}) > 1
    head, rule = ("budget | ", "---|") if by_budget else ("", "")

    def budget_cell(item: dict) -> str:
        return f"{item['budget']} | " if by_budget else ""

    unfinished = summary.get("unfinished") or []
    lines = [f"**Unfinished: {len(unfinished)} trials** (the sweep was stopped; the same command continues it): "
             + "; ".join(unfinished), ""] if unfinished else []
    lines += ["### Runs", "",
             f"| task | Table 1 row | {head}seed | success % [95% CI, Wilson] | decision accuracy % | labels | wall time (s) |",
             f"|---|---|{rule}---|---|---|---|---|"]
    for r in summary["runs"]:
        wall = "-" if r["wall_time_s"] is None else f"{r['wall_time_s']:.0f}" + (" (resumed)" if r.get("resumed") else "")
        lines.append(f"| {r['task']} | {r['row']} | {budget_cell(r)}{r['seed']} | {_percent(r['success_rate'])} "
                     f"{format_percent_interval(*r['success_ci95'])} | {_percent(r['decision_accuracy'], 2)} | "
                     f"{r['labels_spent']} | {wall} |")
    lines += ["", "### Over seeds, beside the paper's Table 1", "",
              f"| task | Table 1 row | {head}seeds | success % mean ± std | 95% CI (t, seeds) | 95% CI (Wilson, pooled) "
              f"| paper % [95% CI, Wilson, {summary['paper_episodes']} ep.] | vs paper |",
              f"|---|---|{rule}---|---|---|---|---|---|"]
    notes = []
    for g in summary["rows"]:
        spread = "" if g["std"] is None else f" ± {100 * g['std']:.1f}"
        t_ci = "-" if g["t_ci95"] is None else format_percent_interval(*g["t_ci95"])
        if "paper" in g:
            paper = f"{100 * g['paper']:.2f} {format_percent_interval(*g['paper_ci95'])}"
            verdict = "differs" if g["separated"] else "overlaps"
            if not g["reproduced"]:
                paper, verdict = paper + " †", verdict + ", not reproduced †"
                notes.append(summary["not_reproduced"][g["row"]])
        else:
            paper, verdict = "-", "-"
        lines.append(f"| {g['task']} | {g['row']} | {budget_cell(g)}{len(g['seeds'])} | {100 * g['mean']:.1f}{spread} | "
                     f"{t_ci} | {format_percent_interval(*g['pooled_wilson_ci95'])} | {paper} | {verdict} |")
    if any(r.get("resumed") for r in summary["runs"]):
        lines += ["", "(resumed): the run was killed and resumed; its wall time is the resumed process's only."]
    lines += ["", "`differs`: the paper's interval and ours (the wider of the two CIs) do not overlap."]
    if notes:
        lines.append(f"† {notes[0]}.")
    if summary.get("budget_curves"):
        lines += ["", "### Against the label budget", "",
                  "| task | Table 1 row | budget | seeds | success % mean [95% CI] | decision accuracy % mean [95% CI, t] |",
                  "|---|---|---|---|---|---|"]
        for curve in summary["budget_curves"]:
            for g in curve["points"]:
                accuracy_ci = ("" if g["decision_accuracy_t_ci95"] is None
                               else " " + format_percent_interval(*g["decision_accuracy_t_ci95"]))
                lines.append(f"| {g['task']} | {g['row']} | {g['budget']} | {len(g['seeds'])} | "
                             f"{100 * g['mean']:.1f} {format_percent_interval(*g['ci95'])} | "
                             f"{100 * g['decision_accuracy_mean']:.2f}{accuracy_ci} |")
        lines += ["", "Success: the wider of the t interval over seeds and the pooled Wilson interval; decision "
                  "accuracy: the t interval over seeds (none for one seed)."]
    return "\n".join(lines)


def plot(summary: dict, path: Path) -> None:
    """Write :func:`sweep_figure` to ``path``."""
    fig = sweep_figure(summary)
    import matplotlib.pyplot as plt

    fig.savefig(path)
    plt.close(fig)


def sweep_figure(summary: dict):
    """Per task: each seed's success (dots), our 95% interval (bar), the paper's value (red x); on
    BlackJack also the exact win rates of the oracle tree and of the best policy (dashed lines).
    Each panel's title says how many seeds its rows have; a row of one seed is labelled so, as its
    interval is then the Wilson one over that seed's episodes, not a spread over seeds. A sweep over
    budgets has one line per row and budget."""
    from training.plots import seeds_text  # first: it selects the headless backend

    import matplotlib.pyplot as plt

    # one line per row and budget only where a task's row has several budgets (a budget curve), not
    # where the tasks' own default budgets differ (then every task's row shares one line)
    budgets_of: dict[tuple, set] = {}
    for g in summary["rows"]:
        budgets_of.setdefault((g["task"], g["row"]), set()).add(g.get("budget"))
    by_budget = any(len(b) > 1 for b in budgets_of.values())

    def key_of(item: dict) -> tuple:
        return item["row"], item.get("budget") if by_budget else None

    order = {row: i for i, row in enumerate(ROWS)}
    keys = sorted({key_of(g) for g in summary["rows"]},
                  key=lambda k: (order.get(k[0], len(order)), -1 if k[1] is None else k[1]))
    tasks = list(dict.fromkeys(g["task"] for g in summary["rows"]))
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks) + 2.5, 0.5 * len(keys) + 1.6), dpi=110,
                             sharey=True, squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for y, (row, budget) in enumerate(keys):
            g = next((g for g in summary["rows"] if g["task"] == task and key_of(g) == (row, budget)), None)
            if g is None:
                continue
            lo, hi = g["ci95"]
            ax.plot([100 * lo, 100 * hi], [y, y], color="C0", lw=4, alpha=0.4, solid_capstyle="butt")
            seeds = [100 * r["success_rate"] for r in summary["runs"] if r["task"] == task and key_of(r) == (row, budget)]
            ax.scatter(seeds, [y] * len(seeds), color="C0", s=14, zorder=3)
            ax.scatter([100 * g["mean"]], [y], color="C0", marker="|", s=200, zorder=3)
            if "paper" in g:
                ax.scatter([100 * g["paper"]], [y], color="C3", marker="x", s=50, zorder=4,
                           alpha=1.0 if g["reproduced"] else 0.4)
        if task == "blackjack":
            for (name, rate), style in zip(BLACKJACK_EXACT.items(), (":", "--")):
                ax.axvline(100 * rate, color="0.4", ls=style, lw=1, label=f"{name} (exact) {100 * rate:.1f}%")
            ax.legend(loc="lower right", fontsize=7)
        seeds = [len(g["seeds"]) for g in summary["rows"] if g["task"] == task]
        ax.set_title(f"{task}: greedy success, {seeds_text(seeds)}", fontsize=10)
        ax.set_xlim(-3, 103)
        ax.set_xlabel("evaluation success (%)")
        ax.grid(axis="x", alpha=0.3)
    labels = []
    for row, budget in keys:
        counts = {len(g["seeds"]) for g in summary["rows"] if key_of(g) == (row, budget)}
        label = f"{row} @ {budget} labels" if by_budget else row
        labels.append(f"{label} (1 seed)" if counts == {1} else label)
    axes[0][0].set_yticks(range(len(keys)), labels)
    axes[0][0].invert_yaxis()
    title = ("Table 1 rows: evaluation success (%). dots: seeds; bar: 95% CI (the wider of Student t over seeds and "
             "Wilson pooled over episodes; Wilson alone for 1 seed); x: paper (faded: not reproduced)")
    fig.suptitle("\n".join(textwrap.wrap(title, width=int(fig.get_figwidth() * 13))), fontsize=9)
    fig.tight_layout()
    return fig


def plot_budgets(summary: dict, path: Path) -> None:
    """Write :func:`budget_figure` to ``path``."""
    fig = budget_figure(summary)
    import matplotlib.pyplot as plt

    fig.savefig(path)
    plt.close(fig)


def budget_figure(summary: dict):
    """Per task (columns): success (top) and decision accuracy (bottom) against the label budget
    (log scale), one line per row, the mean over seeds with its 95% interval (the paper's Figure 3)."""
    from training.plots import seeds_text  # first: it selects the headless backend

    import matplotlib.pyplot as plt

    curves = summary["budget_curves"]
    tasks = list(dict.fromkeys(c["task"] for c in curves))
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.2 * len(tasks) + 1, 6.4), dpi=110, sharex=True,
                             squeeze=False)
    rows = list(dict.fromkeys(c["row"] for c in curves))
    for column, task in enumerate(tasks):
        top, bottom = axes[0][column], axes[1][column]
        for curve in (c for c in curves if c["task"] == task):
            color = f"C{rows.index(curve['row'])}"
            points = curve["points"]
            budgets = [g["budget"] for g in points]
            label = f"{curve['row']} ({seeds_text([len(g['seeds']) for g in points])})"
            for ax, mean_key, ci_key in ((top, "mean", "ci95"), (bottom, "decision_accuracy_mean",
                                                                   "decision_accuracy_t_ci95")):
                means = [100 * g[mean_key] for g in points]
                ax.plot(budgets, means, "o-", color=color, label=label)
                spans = [(budget, g[ci_key]) for budget, g in zip(budgets, points) if g[ci_key] is not None]
                if spans:
                    ax.fill_between([b for b, _ in spans], [100 * ci[0] for _, ci in spans],
                                    [100 * ci[1] for _, ci in spans], color=color, alpha=0.15)
        top.set_title(task, fontsize=10)
        for ax, what in ((top, "success (%)"), (bottom, "decision accuracy (%)")):
            ax.set_xscale("log")
            ax.set_ylim(-3, 103)
            ax.grid(alpha=0.3)
            if column == 0:
                ax.set_ylabel(what)
        bottom.set_xlabel("expert labels (budget)")
        top.legend(loc="lower right", fontsize=7)
    title = ("Against the label budget: mean over seeds; band: 95% CI (success: the wider of t over seeds and "
             "pooled Wilson; accuracy: t over seeds)")
    fig.suptitle("\n".join(textwrap.wrap(title, width=int(fig.get_figwidth() * 13))), fontsize=9)
    fig.tight_layout()
    return fig
