"""Embedding the runtime in your own agent loop (no gymnasium env, no torch).

Your program owns the loop: it reads an image from wherever images come from (a camera driver, a
simulator, a video, a robot's message bus), asks the runtime for an action and carries it out::

    rt = Runtime.load("pickup.cerl")           # or Runtime.from_files(tree=..., model=...)
    while running:
        image = camera.read()                  # uint8 [H, W, 3], the model's image size
        action = rt.act(image)                 # the label of one of the tree's action nodes
        robot.do(action)

``rt.step(image)`` gives the same action with the trace (visited conditions, their decisions and
p(true)) and the latency split; ``rt.act_batch(images)`` serves many agents with one model call.

Run it::

    python examples/embed_agent_loop.py --bundle pickup.cerl --steps 50
    python examples/embed_agent_loop.py --tree examples/trees/numberline.json --model m.onnx \\
        --frames recorded/ --agents 4 --rerun loop.rrd

``--frames DIR`` replays images from a folder (``.png``/``.jpg``/``.npy``, resized to the
model's size); without it a synthetic camera makes frames (enough to see the plumbing work).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from cerl_deploy import CerlError, Runtime, SessionSettings
from cerl_deploy.profiling import format_latency_table, LatencyLog


class SyntheticCamera:
    """Stands in for a camera driver: a drifting colour field with a moving square."""

    def __init__(self, size: int, seed: int = 0):
        self.size = size
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self.base = self.rng.integers(0, 256, 3)

    def read(self) -> np.ndarray:
        s, t = self.size, self.t
        self.t += 1
        frame = np.empty((s, s, 3), np.uint8)
        frame[:] = (self.base + 9 * t * np.array([1, 2, 3])) % 256
        x = (3 * t) % max(1, s - s // 4)
        frame[s // 3: s // 3 + s // 4, x: x + s // 4] = 255 - frame[0, 0]
        return frame


class FolderCamera:
    """Replays recorded images from a folder, in name order, resized to the model's size."""

    SUFFIXES = (".png", ".jpg", ".jpeg", ".npy")

    def __init__(self, folder: Path, size: int):
        from PIL import Image

        self.files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in self.SUFFIXES)
        if not self.files:
            raise CerlError(f"{folder}: no .png/.jpg/.npy images")
        self.size, self.i, self.Image = size, 0, Image

    def read(self) -> np.ndarray:
        path = self.files[self.i % len(self.files)]
        self.i += 1
        if path.suffix.lower() == ".npy":
            image = self.Image.fromarray(np.load(path).astype(np.uint8))
        else:
            image = self.Image.open(path).convert("RGB")
        if image.size != (self.size, self.size):
            image = image.resize((self.size, self.size), self.Image.Resampling.BOX)
        return np.asarray(image, dtype=np.uint8)


class Robot:
    """Stands in for an actuator: it only counts what it was told to do."""

    def __init__(self, name: str):
        self.name = name
        self.done: Counter[str] = Counter()

    def do(self, action: str) -> None:
        self.done[action] += 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", help="a .cerl bundle")
    parser.add_argument("--tree", help="behavior tree JSON (with --model)")
    parser.add_argument("--model", help="exported ONNX model (with --tree)")
    parser.add_argument("--frames", type=Path, help="a folder of recorded images to replay")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--agents", type=int, default=1, help="> 1: one act_batch call serves all agents")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (0 = all cores)")
    parser.add_argument("--rerun", help="also log every tick of agent 0 to this .rrd file")
    args = parser.parse_args(argv)

    try:
        settings = SessionSettings(threads=args.threads)
        if args.bundle:
            rt = Runtime.load(args.bundle, settings=settings)
        elif args.tree and args.model:
            rt = Runtime.from_files(tree=args.tree, model=args.model, settings=settings)
        else:
            parser.error("give --bundle, or --tree and --model")
        side = rt.image_shape[0]
        cameras = [FolderCamera(args.frames, side) if args.frames else SyntheticCamera(side, seed=k)
                   for k in range(args.agents)]
        robots = [Robot(f"robot-{k}") for k in range(args.agents)]
        logger = None
        if args.rerun:
            from cerl_deploy.rerun_log import RerunLogger

            logger = RerunLogger(rt.tree, save=args.rerun, application_id="embed-agent-loop")

        latency = LatencyLog()
        for t in range(args.steps):
            if args.agents == 1:
                image = cameras[0].read()
                decision = rt.step(image)                      # action + trace + latency
                robots[0].do(decision.action)
                latency.add(**decision.latency.as_dict())
                if logger is not None:
                    logger.log_decision(image, decision, tick=t)
                if t < 3:
                    seen = ", ".join(f"{rt.tree.nodes[v.node_id].name}={v.decision} (p={p:.2f})"
                                     for v, p in zip(decision.visits, decision.visited_probs()))
                    print(f"tick {t}: {seen} -> {decision.action}")
            else:
                images = np.stack([cam.read() for cam in cameras])  # [agents, H, W, 3]
                decisions = rt.step_batch(images)              # one model call for every agent
                for robot, decision in zip(robots, decisions):
                    robot.do(decision.action)
                latency.add(**decisions[0].latency.as_dict())
                if logger is not None:
                    logger.log_decision(images[0], decisions[0], tick=t)
                if t < 3:
                    print(f"tick {t}: " + ", ".join(f"{r.name} -> {d.action}" for r, d in zip(robots, decisions)))
        if logger is not None:
            logger.close()
    except CerlError as exc:
        print(f"Error: {exc}", file=sys.stderr)
        return 2
    for robot in robots:
        print(f"{robot.name}: " + ", ".join(f"{a} x{n}" for a, n in robot.done.most_common()))
    title = "latency per tick (ms)" + (f" [batch of {args.agents}]" if args.agents > 1 else "")
    print(format_latency_table(latency.summary(), title))
    return 0


if __name__ == "__main__":
    sys.exit(main())
