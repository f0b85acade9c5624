"""cerl-sweep: a small NumberLine sweep through local Ray, its resume after an interrupted trial, the tables."""

import json
import sqlite3
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from cerl_deploy.stats import wilson_interval
from training.sweep import NOT_REPRODUCED, Trial, markdown, plan, resolve_rows, summarize
from training.table import slug

ROOT = Path(__file__).resolve().parents[2]
CERL = "init_BC + RL_f + ER 0.1 (CERL)"
# seconds per trial: 20 labels, one supervised epoch, one PPO iteration of 16 steps, 4 evaluation episodes
TINY = dict(image_size=16, num_envs=2, rollout_steps=16, eval_episodes=4, eval_interval=1, iterations=1,
            sup_epochs=1, precision="fp32")
BUDGETS = [20]  # the CLI's --budget 20: the runs live in <row>/budget20/seed<k>


@pytest.fixture(scope="module")
def local_ray():
    """One small local Ray for the module (its start-up costs seconds on a shared 2-core machine)."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.tune")
    from training.sweep import start_local_ray

    start_local_ray(2, verbose=0)  # as cerl-sweep does: the trials at this process's priority, not 15 below
    yield ray
    ray.shutdown()


def label_rows(folder: Path) -> int:
    with sqlite3.connect(folder / "labels.sqlite") as db:
        return db.execute("SELECT COUNT(*) FROM labels").fetchone()[0]


@pytest.fixture(scope="module")
def first_sweep(local_ray, tmp_path_factory):
    from training.sweep import sweep

    out = tmp_path_factory.mktemp("sweep")
    summary, failures = sweep(out, ["numberline"], ["BC", CERL], [0, 1], budgets=BUDGETS, verbose=0, **TINY)
    return out, summary, failures


def test_small_sweep_runs_every_trial_and_tabulates(first_sweep):
    out, summary, failures = first_sweep
    assert failures == []
    trials = plan(out, ["numberline"], ["BC", CERL], [0, 1], BUDGETS)
    assert all(t.finished for t in trials) and len(summary["runs"]) == 4
    for t in trials:
        report = json.loads((t.folder / "report.json").read_text())
        assert report["seed"] == t.seed and report["eval_episodes"] == 4
        assert label_rows(t.folder) == report["labels_spent"] == 20
        run = next(r for r in summary["runs"] if (r["row"], r["seed"]) == (t.row, t.seed))
        assert run["success_ci95"] == list(wilson_interval(round(4 * report["success_rate"]), 4))
    assert [len(g["seeds"]) for g in summary["rows"]] == [2, 2]
    table = (out / "sweep.md").read_text()
    assert table.count("| numberline | BC | ") == 3 and table.count(f"| numberline | {CERL} | ") == 3
    assert (out / "sweep.png").stat().st_size > 0
    assert json.loads((out / "sweep.json").read_text())["rows"][0]["paper"] == 1.0
    assert len(list((out / "tune").glob("*/numberline-*-seed*"))) == 4  # Tune's own trial folders


def test_resumed_sweep_reruns_only_the_interrupted_trial_and_buys_no_label_twice(first_sweep):
    from training.sweep import sweep

    out, _, _ = first_sweep
    trials = plan(out, ["numberline"], ["BC", CERL], [0, 1], BUDGETS)
    before = {t: ((t.folder / "report.json").stat().st_mtime_ns, label_rows(t.folder)) for t in trials}
    # a sweep killed while this trial's imitation phase ran: its labels are in the store, nothing after them
    killed = trials[3]
    for name in ("report.json", "model.pt", "state.pt", "dsup.npz", "init.pt"):
        (killed.folder / name).unlink()
    summary, failures = sweep(out, ["numberline"], ["BC", CERL], [0, 1], budgets=BUDGETS, verbose=0, **TINY)
    assert failures == [] and len(summary["runs"]) == 4
    for t in trials:
        mtime, labels = before[t]
        assert label_rows(t.folder) == labels == 20  # no label bought twice
        if t != killed:
            assert (t.folder / "report.json").stat().st_mtime_ns == mtime  # finished trials are not rerun
    assert killed.finished and (killed.folder / "model.pt").exists()
    report = json.loads((killed.folder / "report.json").read_text())
    assert report["labels_spent"] == 20 and report["resumed"] is True
    assert not json.loads((trials[0].folder / "report.json").read_text())["resumed"]
    assert "(resumed)" in (out / "sweep.md").read_text()
    latest = max((out / "tune").iterdir(), key=lambda p: p.name)
    assert [p.name for p in latest.glob("numberline-*")] == [f"numberline-{slug(CERL)}-budget20-seed1"]
    # and a sweep with nothing left to run submits no trial (no new Tune experiment)
    tune_runs = sorted((out / "tune").iterdir())
    assert sweep(out, ["numberline"], ["BC"], [0], budgets=BUDGETS, verbose=0, **TINY)[1] == []
    assert sorted((out / "tune").iterdir()) == tune_runs


def test_a_finished_run_with_other_settings_stops_the_sweep(first_sweep):
    from cerl_deploy.errors import CerlError
    from training.sweep import sweep

    out, _, _ = first_sweep
    with pytest.raises(CerlError, match="other settings"):
        sweep(out, ["numberline"], ["BC"], [0], budgets=BUDGETS, verbose=0, **{**TINY, "sup_epochs": 2})


def test_without_ray_cerl_sweep_says_so_in_one_line(monkeypatch):
    from training.sweep_cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    monkeypatch.setitem(sys.modules, "ray.tune", None)
    result = CliRunner().invoke(main, ["--env", "numberline"])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == ["Error: cerl-sweep needs Ray Tune, which is not installed: "
                                                  "pip install 'cerl-deploy[sweep]'"]


def test_rows_by_name_folder_alias_or_all():
    assert resolve_rows(("all",)) == resolve_rows(()) and len(resolve_rows(())) == 9
    assert resolve_rows(("CERL", "init_bc___rl_f___er_0_1__cerl", "RL_b")) == [CERL, "RL_b"]
    from cerl_deploy.errors import CerlError

    with pytest.raises(CerlError, match="--row 'PPO'"):
        resolve_rows(("PPO",))


def fake_run(folder: Path, rate: float, episodes: int = 100, seed: int = 0) -> None:
    folder.mkdir(parents=True)
    folder.joinpath("report.json").write_text(json.dumps(
        {"success_rate": rate, "eval_episodes": episodes, "decision_accuracy": 0.9, "labels_spent": 1000,
         "wall_time_s": 10.0, "seed": seed}))


def test_table_puts_the_paper_beside_ours_and_marks_separated_intervals(tmp_path):
    rates = {("frozenlake-4x4", "RL_f"): (0.97, 0.99), ("frozenlake-4x4", "BC"): (0.98, 0.96),
             ("blackjack", "RL_b"): (0.45, 0.44)}
    trials = []
    for (task, row), seed_rates in rates.items():
        for seed, rate in enumerate(seed_rates):
            t = Trial(task, row, seed, tmp_path / task / row / f"seed{seed}")
            fake_run(t.folder, rate, seed=seed)
            trials.append(t)
    summary = summarize(trials)
    groups = {(g["task"], g["row"]): g for g in summary["rows"]}
    rl_f = groups["frozenlake-4x4", "RL_f"]
    # paper 97.75% of 400 episodes = 391: Wilson [95.8, 98.8]; ours overlaps it
    assert rl_f["paper_ci95"] == pytest.approx(list(wilson_interval(391, 400)))
    assert rl_f["std"] == pytest.approx(0.014142, abs=1e-6) and not rl_f["separated"]
    bc = groups["frozenlake-4x4", "BC"]  # paper 65.5%: far below our 96-98%
    assert bc["separated"] and bc["reproduced"]
    rl_b = groups["blackjack", "RL_b"]  # paper 28.0% against our 44.5%: separated, and marked not reproduced
    assert rl_b["separated"] and not rl_b["reproduced"]
    table = markdown(summary)
    assert "| frozenlake-4x4 | BC | 2 | 97.0 ± 1.4 | [84.3, 100.0] | [93.6, 98.6] | 65.50 [60.7, 70.0] | differs |" in table
    assert "| 28.00 [23.8, 32.6] † | differs, not reproduced † |" in table
    assert NOT_REPRODUCED["RL_b"] in table


def test_cli_passes_the_training_options_and_prints_the_table(first_sweep):
    from training.sweep_cli import main

    out, _, _ = first_sweep
    tiny = ["--image-size", 16, "--num-envs", 2, "--rollout-steps", 16, "--eval-episodes", 4, "--eval-interval", 1,
            "--iterations", 1, "--budget", 20, "--sup-epochs", 1, "--precision", "fp32"]
    args = ["--env", "numberline", "--row", "BC", "--row", "CERL", "--seed", 0, "--seed", 1, "--out", out, "--quiet"]
    result = CliRunner().invoke(main, [str(a) for a in args + tiny])  # every run is finished: nothing to submit
    assert result.exit_code == 0, result.output
    assert "### Over seeds, beside the paper's Table 1" in result.output and f"| numberline | {CERL} | 2 |" in result.output
    at = tiny.index("--sup-epochs") + 1
    other = tiny[:at] + [2] + tiny[at + 1:]  # other settings than the finished runs'
    result = CliRunner().invoke(main, [str(a) for a in args + other])
    assert result.exit_code == 2 and "a finished run with other settings" in result.output
    # the supervised options reach the trials' settings: a finished run without them does not match
    result = CliRunner().invoke(main, [str(a) for a in args + tiny + ["--sup-class-weight", "balanced"]])
    assert result.exit_code == 2 and "a finished run with other settings (supervised)" in result.output


def test_an_augmentation_the_task_cannot_take_is_refused_before_ray_starts(tmp_path):
    from training.sweep_cli import main

    result = CliRunner().invoke(main, ["--env", "babyai-goto", "--env", "numberline", "--row", "BC",
                                       "--sup-augment", "mirror", "--out", str(tmp_path / "sweep")])
    assert result.exit_code == 2 and "--sup-augment mirror needs the task's mirror queries" in result.output
    assert not (tmp_path / "sweep").exists()


def test_the_plots_blackjack_references_are_the_exact_rates():
    import importlib.util

    from training.sweep import BLACKJACK_EXACT

    spec = importlib.util.spec_from_file_location("blackjack_win_rate", ROOT / "examples" / "blackjack_win_rate.py")
    bj = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bj)
    assert BLACKJACK_EXACT["oracle tree"] == pytest.approx(float(bj.win_rate(bj.tree_policy()).win), abs=5e-6)
    assert BLACKJACK_EXACT["best policy"] == pytest.approx(float(bj.best_outcome(lambda o: o.win).win), abs=5e-6)


def test_a_failed_trial_is_reported_by_its_message():
    from training.sweep import _last_line

    wrapped = RuntimeError("Traceback (most recent call last):\n  File ...\n"
                           "cerl_deploy.errors.CerlError: expert regularization needs expert labels (budget 0?)\n")
    assert _last_line(wrapped) == "expert regularization needs expert labels (budget 0?)"
    assert _last_line(RuntimeError("")) == "RuntimeError"


def test_a_sweep_over_budgets_tabulates_and_plots_against_the_budget(tmp_path):
    from training.sweep import budget_figure

    accuracies = {(1000, 0): 0.80, (1000, 1): 0.84, (3000, 0): 0.90, (3000, 1): 0.92}
    trials = []
    for (budget, seed), accuracy in accuracies.items():
        t = Trial("babyai-goto", CERL, seed, tmp_path / "babyai-goto" / slug(CERL) / f"budget{budget}" / f"seed{seed}",
                  budget)
        fake_run(t.folder, 0.5 + budget / 10_000, seed=seed)
        report = json.loads((t.folder / "report.json").read_text())
        t.folder.joinpath("report.json").write_text(json.dumps({**report, "decision_accuracy": accuracy}))
        trials.append(t)
    summary = summarize(trials[::-1])  # the curve is in budget order whatever the trials' order
    (curve,) = summary["budget_curves"]
    assert [g["budget"] for g in curve["points"]] == [1000, 3000]
    # mean 0.82, std 0.02828, t(0.975, 1) = 12.706: 0.82 -+ 0.25412, clipped to [0, 1]
    assert curve["points"][0]["decision_accuracy_t_ci95"] == pytest.approx([0.82 - 0.25412, 1.0], abs=1e-4)
    assert curve["points"][1]["mean"] == pytest.approx(0.8)
    table = markdown(summary)
    assert "| task | Table 1 row | budget | seed |" in table and f"| babyai-goto | {CERL} | 3000 | 2 | 80.0 " in table
    assert "### Against the label budget" in table and "| 82.00 [56.6, 100.0] |" in table
    fig = budget_figure(summary)
    assert [ax.get_xscale() for ax in fig.axes] == ["log", "log"]
    assert [len(ax.lines) for ax in fig.axes] == [1, 1]
    assert fig.axes[0].get_legend().get_texts()[0].get_text() == f"{CERL} (2 seeds)"


def test_tasks_with_their_own_default_budgets_share_one_line_per_row_in_the_plot(tmp_path):
    from training.sweep import sweep_figure

    trials = []
    for task, budget in (("frozenlake-4x4", 1000), ("babyai-goto", 3000)):  # each its profile's budget
        for seed in (0, 1):
            t = Trial(task, CERL, seed, tmp_path / task / slug(CERL) / f"seed{seed}")
            fake_run(t.folder, 0.9, seed=seed)
            t.folder.joinpath("config.json").write_text(json.dumps({"budget": budget}))
            trials.append(t)
    fig = sweep_figure(summarize(trials))
    assert [tick.get_text() for tick in fig.axes[0].get_yticklabels()] == [CERL]
    assert [len(ax.collections) for ax in fig.axes] == [3, 3]  # seeds, mean, paper: on the one line


def test_budgets_are_a_grid_axis_with_one_folder_each(first_sweep):
    from training.sweep import sweep

    out, _, _ = first_sweep
    summary, failures = sweep(out, ["numberline"], ["BC"], [0], budgets=[10, 20], verbose=0, **TINY)
    assert failures == []
    low, high = plan(out, ["numberline"], ["BC"], [0], [10, 20])
    assert low.folder == out / "numberline" / "bc" / "budget10" / "seed0" and low.finished
    assert json.loads((low.folder / "report.json").read_text())["labels_spent"] == label_rows(low.folder) <= 10
    assert [p["budget"] for p in summary["budget_curves"][0]["points"]] == [10, 20]
    assert (out / "budgets.png").stat().st_size > 0 and "### Against the label budget" in (out / "sweep.md").read_text()


class FakeRay:
    """What the checks before a sweep ask of Ray: its nodes, and init (which must not be reached)."""

    def __init__(self, *resources: dict):
        self.resources = resources

    def nodes(self):
        return [{"Alive": True, "Resources": r} for r in self.resources] + [{"Alive": False, "Resources": {"CPU": 64}}]

    def init(self, **kwargs):
        raise AssertionError(f"ray.init reached with {kwargs}")


def test_a_trial_no_node_can_hold_fails_locally_and_warns_on_a_cluster(capsys):
    from cerl_deploy.errors import CerlError
    from training.sweep import _check_resources

    ray = FakeRay({"CPU": 2.0}, {"CPU": 1.0, "GPU": 1.0})
    _check_resources(ray, 2, 1, cluster=False)  # each fits on some node
    with pytest.raises(CerlError, match=r"^--cpus-per-trial 4: no Ray node has 4 CPUs \(the largest has 2\)$"):
        _check_resources(ray, 4, 0, cluster=False)  # the dead node's 64 CPUs do not count
    with pytest.raises(CerlError, match=r"^--gpus-per-trial 2: no Ray node has 2 GPUs \(the largest has 1\)$"):
        _check_resources(ray, 1, 2, cluster=False)
    _check_resources(ray, 4, 0, cluster=True)  # an autoscaler may add the node: a warning only
    assert "warning: --cpus-per-trial 4: no Ray node has 4 CPUs" in capsys.readouterr().err


def test_an_address_where_no_cluster_listens_fails_in_one_line_without_calling_ray():
    import socket

    from cerl_deploy.errors import CerlError
    from training.sweep import _join_cluster

    with socket.socket() as probe:  # a port that was free a moment ago: nothing listens there now
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(CerlError, match=rf"^--address 127\.0\.0\.1:{port}: no Ray cluster answers there"):
        _join_cluster(FakeRay(), f"127.0.0.1:{port}", verbose=0)
    with pytest.raises(CerlError, match="expected HOST:PORT"):
        _join_cluster(FakeRay(), "head-node", verbose=0)


def test_a_local_sweeps_trials_run_at_the_sweeps_priority():
    import os
    import subprocess

    pytest.importorskip("ray")
    script = ("import os, ray\n"
              "from training.sweep import start_local_ray\n"
              "start_local_ray(1, verbose=0)\n"
              "print(ray.get(ray.remote(lambda: os.getpriority(os.PRIO_PROCESS, 0)).remote()))\n"
              "ray.shutdown()\n")
    env = {k: v for k, v in os.environ.items() if k != "RAY_worker_niceness"}  # Ray's own default: 15
    result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env={**env, "PYTHONPATH": str(ROOT)},
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-2000:]
    assert int(result.stdout.split()[-1]) == os.getpriority(os.PRIO_PROCESS, 0)


@pytest.mark.slow
@pytest.mark.parametrize("signal_name", ["SIGKILL", "SIGTERM"])
def test_a_sweep_killed_mid_trial_finishes_when_rerun(tmp_path, signal_name):
    """The real thing: cerl-sweep killed while a trial trains (SIGKILL: the sweep and everything it
    started, at once; SIGTERM: the sweep alone, which stops as Ctrl-C does, exit 130); the same
    command then keeps the finished run, resumes the killed one from its folder and buys no label twice."""
    import contextlib
    import os
    import signal
    import subprocess
    import time

    pytest.importorskip("ray.tune")
    out = tmp_path / "sweep"
    tiny = ["--image-size", "16", "--num-envs", "2", "--rollout-steps", "16", "--eval-episodes", "4",
            "--eval-interval", "50", "--iterations", "150", "--budget", "20", "--sup-epochs", "1", "--precision", "fp32"]
    command = [sys.executable, "-m", "training.sweep_cli", "--env", "numberline", "--row", "BC", "--row", "CERL",
               "--seed", "0", "--num-cpus", "1", "--quiet", "--out", str(out), *tiny]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cerl = plan(out.resolve(), ["numberline"], ["BC", CERL], [0], [20])
    first = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, text=True, start_new_session=True,
                             stderr=subprocess.PIPE if signal_name == "SIGTERM" else subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while time.time() < deadline:  # BC finished and CERL is past its imitation phase, into PPO
            metrics = cerl[1].folder / "metrics.jsonl"
            if cerl[0].finished and metrics.exists() and '"phase": "rl"' in metrics.read_text():
                break
            time.sleep(1)
        else:
            pytest.fail("the CERL trial never reached its RL phase")
        if signal_name == "SIGTERM":
            first.send_signal(signal.SIGTERM)
            stderr = first.communicate(timeout=120)[1]
            assert first.returncode == 130, stderr[-2000:]
            assert stderr.strip().splitlines()[-1] == ("Error: stopped before 1 of the sweep's trials finished; "
                                                       "run the same command again to continue them (finished runs are kept)")
            assert json.loads((out / "sweep.json").read_text())["unfinished"] == [cerl[1].name]
    finally:
        with contextlib.suppress(ProcessLookupError):  # the sweep and everything it started (after SIGTERM: what is left)
            os.killpg(first.pid, signal.SIGKILL)
        first.wait()
    assert cerl[0].finished and not cerl[1].finished
    bc_report = (cerl[0].folder / "report.json").stat().st_mtime_ns
    second = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert second.returncode == 0, second.stderr[-2000:]
    assert cerl[1].finished and (cerl[0].folder / "report.json").stat().st_mtime_ns == bc_report
    assert label_rows(cerl[1].folder) == json.loads((cerl[1].folder / "report.json").read_text())["labels_spent"] == 20


def test_a_sweep_stopped_before_its_trials_finished_says_so_and_exits_130(tmp_path, monkeypatch):
    import training.sweep as sweep_module
    from training.sweep_cli import main

    # Tune returns from fit() when Ctrl-C stops it; here nothing runs at all, with no trial failed
    monkeypatch.setattr(sweep_module, "_run_on_ray", lambda *args, **kwargs: [])
    out = tmp_path / "sweep"
    result = CliRunner().invoke(main, ["--env", "numberline", "--row", "BC", "--seed", "0", "--seed", "1",
                                       "--out", str(out), "--quiet"])
    assert result.exit_code == 130, result.output
    assert result.output.strip().splitlines()[-1] == (
        "Error: stopped before 2 of the sweep's trials finished; run the same command again to continue them "
        "(finished runs are kept)")
    summary = json.loads((out / "sweep.json").read_text())
    assert summary["unfinished"] == ["numberline / BC / seed 0", "numberline / BC / seed 1"]
    assert (out / "sweep.md").read_text().startswith("**Unfinished: 2 trials** (the sweep was stopped")
