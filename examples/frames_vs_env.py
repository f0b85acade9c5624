"""Recorded frames against the simulator: does BC on labelled camera frames match BC in the env?

For each seed, at the same label budget:

1. ``cerl-train --env frozenlake-4x4 --method bc --budget B`` (labels bought in the env);
2. frames recorded from FrozenLake 4x4 expert episodes (``examples/record_frames.py``), labelled by
   ``cerl-label --expert vlm`` against ``examples/oracle_vlm_server.py`` (started here), and
   ``cerl-train --frames``; the model is then graded on the same fixed evaluation episodes.

``--pairing paired`` (default) records, per seed, the expert episodes the env run's BC phase kept
(``record_frames.py --bc-seed S --successful-only``): both arms then see the same states, and any
difference is the frames road's (PNG files, the VLM protocol, the frame loader). ``independent``
records one set of other episodes (seeds 0..N-1) for all seeds: the difference then also holds the
seed-to-seed spread of BC, which at this budget is larger than the road's.

    python examples/frames_vs_env.py --budget 1000 --seeds 0 1 2 --image-size 64 --sup-epochs 100 --out runs/frames_vs_env

Prints a table of decision accuracy (and success) per seed and the means; writes OUT/summary.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run(*args: str) -> None:
    subprocess.run([sys.executable, *args], check=True)


def evaluate_frames_model(model_path: Path, tree: Path, image_size: int, episodes: int) -> dict:
    from cerl_deploy.tree import TreeSpec
    from training.checkpoint import Checkpoint
    from training.evaluate import evaluate

    model = Checkpoint.load(model_path).model
    return evaluate(model, TreeSpec.load(tree), "frozenlake-4x4", image_size, episodes, pool=1).metrics("")


def label(frames: Path, tree: Path, url: str, budget: int, image_size: int, out: Path) -> None:
    run("-m", "training.label", str(frames), "--tree", str(tree), "--expert", "vlm", "--vlm-base-url", url,
        "--vlm-model", "oracle-echo", "--budget", str(budget), "--image-size", str(image_size), "--out", str(out), "--quiet")


def kept_episodes(env_run: Path) -> int:
    """The expert episodes BC in the env kept (the successful ones before the budget ran out)."""
    for line in (env_run / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if "collect_successful_episodes" in row:
            return int(row["collect_successful_episodes"])
    raise SystemExit(f"{env_run}: no collection row in metrics.jsonl")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--budget", type=int, default=300)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--image-size", type=int, default=32)
    parser.add_argument("--sup-epochs", type=int, default=30)
    parser.add_argument("--pairing", choices=["paired", "independent"], default="paired")
    parser.add_argument("--episodes", type=int, default=200, help="independent: expert episodes recorded")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("runs/frames_vs_env"))
    args = parser.parse_args()
    tree = HERE / "trees" / "frozenlake.json"
    common = ["--image-size", str(args.image_size), "--sup-epochs", str(args.sup_epochs), "--threads", str(args.threads),
              "--quiet"]
    record = [str(HERE / "record_frames.py"), "--env", "frozenlake-4x4", "--tree", str(tree),
              "--image-size", str(args.image_size)]
    # the oracle server reuses a test fixture (tests.helpers): it runs as a module of the clone's root
    server = subprocess.Popen([sys.executable, "-m", "examples.oracle_vlm_server", "--port", "0"],
                              stdout=subprocess.PIPE, text=True, cwd=HERE.parent)
    url = server.stdout.readline().split(" at ")[1].split(" ")[0]
    rows = []
    try:
        shared = args.out / "labelled"
        if args.pairing == "independent" and not (shared / "label_report.json").exists():
            run(*record, "--episodes", str(args.episodes), "--out", str(args.out / "frames"))
            label(args.out / "frames", tree, url, args.budget, args.image_size, shared)
        for seed in args.seeds:
            env_run, frames_run = args.out / f"env_bc_seed{seed}", args.out / f"frames_bc_seed{seed}"
            t0 = time.time()
            if not (env_run / "report.json").exists():
                run("-m", "training.cli", "--env", "frozenlake-4x4", "--method", "bc", "--budget", str(args.budget),
                    "--seed", str(seed), "--eval-episodes", str(args.eval_episodes), "--out", str(env_run), *common)
            env_s = time.time() - t0
            t0 = time.time()
            labelled = shared
            if args.pairing == "paired":
                frames, labelled = args.out / f"frames_seed{seed}", args.out / f"labelled_seed{seed}"
                if not (labelled / "label_report.json").exists():
                    run(*record, "--episodes", str(kept_episodes(env_run)), "--bc-seed", str(seed), "--successful-only",
                        "--out", str(frames))
                    label(frames, tree, url, args.budget, args.image_size, labelled)
            if not (frames_run / "report.json").exists():
                run("-m", "training.cli", "--frames", str(labelled), "--tree", str(tree), "--method", "bc",
                    "--seed", str(seed), "--out", str(frames_run), *common)
            graded = evaluate_frames_model(frames_run / "model.pt", tree, args.image_size, args.eval_episodes)
            frames_s = time.time() - t0
            env_report = json.loads((env_run / "report.json").read_text())
            frames_report = json.loads((frames_run / "report.json").read_text())
            labels_bought = json.loads((labelled / "label_report.json").read_text())["labels_spent"]
            rows.append({"seed": seed, "env_decision_accuracy": env_report["decision_accuracy"],
                         "env_success_rate": env_report["success_rate"], "env_labels": env_report["labels_spent"],
                         "frames_decision_accuracy": graded["decision_accuracy"], "frames_success_rate": graded["success_rate"],
                         "frames_labels": labels_bought, "frames_rows": frames_report["rows"],
                         "frames_test_accuracy": frames_report["test_accuracy"],
                         "env_wall_s": round(env_s, 1), "frames_wall_s": round(frames_s, 1)})
            print(json.dumps(rows[-1]), flush=True)
    finally:
        server.terminate()
        server.wait()
    mean = {k: sum(r[k] for r in rows) / len(rows) for k in rows[0] if k != "seed"}
    summary = {"budget": args.budget, "image_size": args.image_size, "sup_epochs": args.sup_epochs,
               "pairing": args.pairing, "rows": rows, "mean": mean,
               "gap_points": 100 * (mean["frames_decision_accuracy"] - mean["env_decision_accuracy"])}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"decision accuracy, mean of {len(rows)} seeds ({args.pairing}): env BC {100 * mean['env_decision_accuracy']:.2f} %, "
          f"frames BC {100 * mean['frames_decision_accuracy']:.2f} % (gap {summary['gap_points']:+.2f} points)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
