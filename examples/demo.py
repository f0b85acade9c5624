"""The whole pipeline on FrozenLake 4x4, with the ground-truth oracle as the expert (no API key).

    python examples/demo.py [--out runs/demo] [--iterations N] [--full]

1. ``cerl-train``: CERL (BC init on 1,000 oracle labels, then PPO over the tree with ER 0.1),
   CPU profile, stopping once four evaluations in a row (20 iterations) reach 100% success
   (``--stop-at-success 100 --stop-evals 4``; ``--full`` runs all the profile's iterations);
2. ``cerl-export``: the checkpoint to a verified ONNX model, bundled with the tree and vocabulary;
3. ``cerl-run``: the bundle on the 100 fixed evaluation episodes, with latency profiling, a Chrome
   trace and a rerun recording of every decision;
4. a table of success, decision accuracy, latency and model size, and the paths written.

Each step is the real command-line tool, run as a user would run it; the commands are printed.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent
STOP_WHEN_DONE = ["--stop-at-success", "100", "--stop-evals", "4"]  # four evaluations in a row (20 iterations)


def run(*command: str) -> None:
    print("$ " + " ".join(shlex.quote(c) for c in command), flush=True)
    subprocess.run([str(BIN / command[0]), *command[1:]], check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/demo", help="folder for everything the demo writes")
    parser.add_argument("--iterations", type=int, default=None, help="PPO iterations (default: the CPU profile's)")
    parser.add_argument("--full", action="store_true", help="no early stop: all the profile's PPO iterations")
    args = parser.parse_args()
    out = Path(args.out)
    start = time.time()

    train = ["cerl-train", "--env", "frozenlake-4x4", "--method", "cerl", "--seed", "0", "--out", str(out / "train")]
    if args.iterations:
        train += ["--iterations", str(args.iterations)]
    if not args.full:
        train += STOP_WHEN_DONE
    if (out / "train" / "config.json").exists():
        train.append("--resume")  # a second demo run continues (or reuses) the first one's training
    if not (out / "train" / "model.pt").exists():
        run(*train)
    bundle = out / "frozenlake-4x4.cerl"
    run("cerl-export", str(out / "train" / "model.pt"), "--bundle", str(bundle), "--json", str(out / "export.json"))
    run("cerl-run", "--bundle", str(bundle), "--episodes", "100", "--json", str(out / "run.json"),
        "--trace", str(out / "trace.json"), "--rerun", str(out / "run.rrd"))
    summarize(out, time.time() - start)


def summarize(out: Path, seconds: float) -> None:
    run_report = json.loads((out / "run.json").read_text())
    train_report = json.loads((out / "train" / "report.json").read_text())
    total = run_report["latency_ms"]["total"]
    model_file = out / "train" / "model.onnx"
    rows = [
        ("success rate (100 eval episodes)", f"{100 * run_report['success_rate']:.1f} %"),
        ("decision accuracy vs the oracle", f"{100 * run_report['decision_accuracy']:.2f} %"),
        ("tick latency p50 / p99", f"{total['p50']:.3f} / {total['p99']:.3f} ms"),
        ("model call p50", f"{run_report['latency_ms']['model']['p50']:.3f} ms"),
        ("parameters", f"{train_report['parameter_count']:,}"),
        ("ONNX model size", f"{model_file.stat().st_size / 2**20:.2f} MiB" if model_file.exists() else "-"),
        ("labels bought", str(train_report["labels_spent"])),
        ("wall time", f"{seconds / 60:.1f} min"),
    ]
    width = max(len(k) for k, _ in rows)
    print("\nCERL on FrozenLake 4x4, deployed from the bundle")
    for key, value in rows:
        print(f"  {key:<{width}}  {value}")
    print("\nwritten:")
    for path in (out / "train" / "model.pt", model_file, out / "frozenlake-4x4.cerl", out / "run.json",
                 out / "trace.json", out / "run.rrd", out / "train" / "learning_curve.png", out / "train" / "metrics.jsonl"):
        print(f"  {path}")


if __name__ == "__main__":
    main()
