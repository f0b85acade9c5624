"""How much an imperfect expert costs the oracle-driven trees: success rate at label-noise rates.

Each visited condition's oracle answer is flipped with probability p (``cerl-run --expert oracle
--expert-noise p``), on the fixed evaluation episodes (seed 1_000_000 + i), for every task, with
several noise seeds (the mean is reported; noise 0 is deterministic and run once). The paper's
GPT-4.1-mini expert row is printed underneath for comparison.

    python examples/noise_table.py                      # 100 episodes x 4 noise seeds, ~2 minutes
    python examples/noise_table.py --json runs/noise.json --markdown runs/noise.md
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from cerl_deploy.tasks import TASKS, get_task, make_env
from cerl_deploy.experts import make_expert
from cerl_deploy.experts.answerer import ExpertAnswerer
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE, run_episodes
from cerl_deploy.experts.noise import LabelNoise
from cerl_deploy.tree import TreeSpec

SHORT = {"numberline": "NL", "blackjack": "BJ", "ezpoints": "EZP", "frozenlake-4x4": "FL4x4",
         "frozenlake-8x8": "FL8x8", "babyai-goto": "GoTo", "babyai-pickup": "PickUp"}
PAPER_EXPERT = {"numberline": 100.00, "blackjack": 36.75, "ezpoints": 78.00, "frozenlake-4x4": 98.25,
                "frozenlake-8x8": 82.00, "babyai-goto": 99.75, "babyai-pickup": 99.50}


def measure(task: str, noise: float, episodes: int, seeds: int, image_size: int) -> dict:
    env = make_env(task, image_size=image_size)
    spec = TreeSpec.load(get_task(task).tree_file)
    runs = []
    for seed in range(1 if noise == 0 else seeds):
        answerer = ExpertAnswerer(make_expert("oracle", noise=LabelNoise(noise), seed=seed), env, spec)
        report = run_episodes(env, spec, answerer, episodes, EVAL_SEED_BASE, check_oracle=True)
        runs.append({"seed": seed, "success_rate": report.success_rate, "decision_accuracy": report.decision_accuracy,
                     "mean_return": report.mean_return, "mean_length": report.mean_length})
    env.close()
    return {"task": task, "noise": noise, "runs": runs,
            "success_rate": float(np.mean([r["success_rate"] for r in runs])),
            "success_rate_std": float(np.std([r["success_rate"] for r in runs])),
            "decision_accuracy": float(np.mean([r["decision_accuracy"] for r in runs]))}


def markdown(results: list[dict], tasks: list[str], noises: list[float], key: str, paper: bool) -> str:
    cell = {(r["task"], r["noise"]): 100 * r[key] for r in results}
    head = "| expert | " + " | ".join(SHORT.get(t, t) for t in tasks) + " | avg |"
    lines = [head, "|" + "---|" * (len(tasks) + 2)]
    for p in noises:
        values = [cell[t, p] for t in tasks]
        name = "oracle" if p == 0 else f"oracle, noise {p:g}"
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in values) + f" | {np.mean(values):.2f} |")
    if paper and all(t in PAPER_EXPERT for t in tasks):
        values = [PAPER_EXPERT[t] for t in tasks]
        lines.append("| paper: GPT-4.1-mini | " + " | ".join(f"{v:.2f}" for v in values) + f" | {np.mean(values):.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", dest="task", action="append", choices=list(TASKS), help="default: all seven")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.2])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seeds", type=int, default=4, help="noise seeds per rate (the mean is reported)")
    parser.add_argument("--image-size", type=int, default=32, help="the oracle ignores the pixels")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--markdown", type=Path)
    args = parser.parse_args(argv)
    tasks = args.task or list(TASKS)
    results, t0 = [], time.time()
    for task in tasks:
        for p in args.noise:
            results.append(measure(task, p, args.episodes, args.seeds, args.image_size))
            print(f"{task:15s} noise {p:<5g} success {100 * results[-1]['success_rate']:6.2f} % "
                  f"(sd {100 * results[-1]['success_rate_std']:.2f} over seeds), decision accuracy "
                  f"{100 * results[-1]['decision_accuracy']:6.2f} %  [{time.time() - t0:.0f} s]", flush=True)
    title = (f"Success rate (%) of the oracle-driven trees when each answer is flipped with probability p "
             f"({args.episodes} evaluation episodes, seeds {EVAL_SEED_BASE}+i; mean of {args.seeds} noise seeds)")
    success = markdown(results, tasks, args.noise, "success_rate", paper=True)
    accuracy = markdown(results, tasks, args.noise, "decision_accuracy", paper=False)
    text = f"{title}\n\n{success}\n\nDecision accuracy (%) against the oracle, same runs\n\n{accuracy}\n"
    print("\n" + text)
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"episodes": args.episodes, "seeds": args.seeds, "results": results}, indent=2))


if __name__ == "__main__":
    main()
