"""Record frames from expert episodes of an env, as a camera log for ``cerl-label`` would be.

Plays the tree with the env's oracle answering (the expert's episodes), and writes under ``--out``
one PNG per step (the env's own frame size for an own env, ``--image-size`` for a built-in one),
``frames.jsonl`` (file, text: the env's ``info["text"]``, a VLM's context) and, with ``--labels
all``, ``labels.csv`` (frame, query, answer for every query: what human annotators would hand in).

    python examples/record_frames.py --env frozenlake-4x4 --tree examples/trees/frozenlake.json \\
        --episodes 40 --out frames/frozenlake
    cd examples/custom_task && python ../record_frames.py --env courier:CourierEnv --obs-key camera \\
        --action-map action_map.json --oracle courier:truth --tree tree.json --episodes 30 --labels all --out frames

Episode ``i`` is reset with seed ``--seed-base + i`` (default 0: never an evaluation episode), or
with ``--bc-seed S`` on the seed of the ``i``-th expert episode that ``cerl-train --seed S --method
bc`` plays. ``--successful-only`` drops the episodes the expert failed, as BC in the env does, and
``--episodes`` then counts the episodes kept. With both, the frames are those of the episodes BC
in the env keeps with the oracle as its expert (one episode at a time), for a paired comparison
(``examples/frames_vs_env.py``).
"""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

import click
from PIL import Image

from cerl_deploy.cli import reports_errors
from cerl_deploy.errors import CerlError
from cerl_deploy.tasks.env_spec import env_options, pop_options, resolve_env
from cerl_deploy.tasks import make_env
from cerl_deploy.tasks.episodes import training_episode_seeds
from cerl_deploy.executor import Executor
from cerl_deploy.tree import TreeSpec


@click.command()
@click.option("--env", "env_name", required=True)
@env_options
@click.option("--tree", "tree_path", required=True, type=click.Path(dir_okay=False))
@click.option("--episodes", type=click.IntRange(min=1), default=20, show_default=True)
@click.option("--seed-base", type=int, default=None, help="Episode i is reset with seed SEED_BASE + i (default 0).")
@click.option("--bc-seed", type=int, default=None,
              help="Record the expert episodes of cerl-train --seed S's BC phase instead of --seed-base + i.")
@click.option("--successful-only", is_flag=True,
              help="Drop the episodes the expert failed (as BC in the env does); --episodes counts the ones kept.")
@click.option("--image-size", type=click.IntRange(min=8), default=128, show_default=True,
              help="Frame size of a built-in env (an own env's frames keep their size).")
@click.option("--labels", type=click.Choice(["none", "all"]), default="none", show_default=True)
@click.option("--out", required=True, type=click.Path(file_okay=False))
@reports_errors
def main(env_name, tree_path, episodes, seed_base, bc_seed, successful_only, image_size, labels, out, **options) -> None:
    if bc_seed is not None and seed_base is not None:
        raise click.UsageError("give --seed-base or --bc-seed, not both")
    name = resolve_env(env_name, pop_options(options))
    spec = TreeSpec.load(tree_path)
    env = make_env(name, image_size=image_size)
    executor = Executor(spec)
    action_index = {label: env.action_index(label) for label in spec.actions}
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = training_episode_seeds(bc_seed) if bc_seed is not None else itertools.count(seed_base or 0)
    contexts, rows, n, played, kept = [], [], 0, 0, 0
    while kept < episodes:
        if played >= 10 * episodes + 100:
            raise CerlError(f"{name}: the expert succeeded in {kept} of {played} episodes; {episodes} wanted")
        obs, info = env.reset(seed=next(seeds))
        played += 1
        frames, episode_rows, done, success = [], [], False, False
        while not done:
            file = f"{kept:04d}_{n + len(frames):06d}.png"
            frames.append((file, getattr(env, "camera_frame", obs), info.get("text", "")))
            if labels == "all":
                episode_rows += [(file, q, env.answer(q)) for q in spec.vocabulary]
            action = executor.tick(lambda qid: env.answer(spec.vocabulary[qid])).action
            obs, _, terminated, truncated, info = env.step(action_index[action])
            done, success = terminated or truncated, bool(info.get("success", False))
        if successful_only and not success:
            continue
        for file, frame, text in frames:
            Image.fromarray(frame).save(out_dir / file)
            contexts.append({"file": file, "text": text})
        rows += episode_rows
        n += len(frames)
        kept += 1
    env.close()
    (out_dir / "frames.jsonl").write_text("".join(json.dumps(c) + "\n" for c in contexts), encoding="utf-8")
    if labels == "all":
        with (out_dir / "labels.csv").open("w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(["frame", "query", "answer"])
            writer.writerows((f, q, "true" if a else "false") for f, q, a in rows)
    click.echo(f"wrote {n} frames from {kept} episodes to {out_dir}"
               + (f" ({played - kept} failed episodes dropped)" if played > kept else "")
               + (f" ({len(rows)} labels in labels.csv)" if rows else ""))


if __name__ == "__main__":
    main()
