"""Chrome trace events of deployed ticks (``cerl-run --trace FILE``): open the file in Perfetto
(https://ui.perfetto.dev) or ``chrome://tracing``.

One track (pid 1, tid 1) holds nested complete events (``"ph": "X"``, microseconds)::

    episode 3                                          (args: seed, return, length)
      tick                                             (args: episode, step, action, conditions)
        model                                          (fused: the one session.run)
        tree                                           (the py_trees traversal)
          <condition name>                             (args: query, decision, p_true)
      env_step

In fused mode the tick's input checks and thresholding (``rest``) sit between ``model`` and
``tree``; in lazy and expert mode the model calls (or oracle answers) are the condition events
themselves. Condition events need node timings (``Runtime(profile_nodes=True)``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cerl_deploy.jsonio import write_json
from cerl_deploy.tree import TreeSpec

PID, TID = 1, 1


class ChromeTrace:
    """Collects events from ``run_episodes`` hooks (or :meth:`add_tick`) and writes one JSON file."""

    def __init__(self, spec: TreeSpec, mode: str = "fused", process_name: str = "cerl-run"):
        self.spec = spec
        self.mode = mode
        self.events: list[dict[str, Any]] = [
            {"name": "process_name", "ph": "M", "pid": PID, "tid": TID, "args": {"name": process_name}},
            {"name": "thread_name", "ph": "M", "pid": PID, "tid": TID, "args": {"name": f"ticks ({mode})"}},
        ]
        self._origin: float | None = None
        self._episode: int | None = None
        self._episode_start = 0.0
        self._episode_end = 0.0
        self._episode_steps = 0
        self._episode_return = 0.0

    def _us(self, t: float) -> float:
        if self._origin is None:
            self._origin = t
        return round((t - self._origin) * 1e6, 3)

    def _x(self, name: str, start: float, dur: float, cat: str, args: dict[str, Any] | None = None) -> None:
        event = {"name": name, "cat": cat, "ph": "X", "ts": self._us(start), "dur": round(dur * 1e6, 3),
                 "pid": PID, "tid": TID}
        if args:
            event["args"] = args
        self.events.append(event)

    def add_tick(self, decision: Any, *, episode: int = 0, step: int = 0, env_start: float | None = None,
                 env_time: float | None = None, reward: float = 0.0) -> None:
        """Record one tick (and its env step, when timed)."""
        lat = decision.latency
        if self._episode != episode:
            self._close_episode()
            self._episode, self._episode_start = episode, lat.start
            self._episode_steps, self._episode_return = 0, 0.0
        nodes = self.spec.nodes
        visits = decision.trace.visits
        self._x("tick", lat.start, lat.total, "tick",
                {"episode": episode, "step": step, "action": decision.action, "conditions": len(visits),
                 "model_ms": lat.model * 1e3, "tree_ms": lat.tree * 1e3, "rest_ms": lat.rest * 1e3})
        if self.mode == "fused":
            self._x("model", lat.start, lat.model, "model", {"batch": lat.batch})
        tree_start = lat.start + lat.total - (lat.tree + (lat.model if self.mode != "fused" else 0.0))
        self._x("tree", tree_start, lat.start + lat.total - tree_start, "tree")
        times = decision.node_times
        if times is not None:
            probs = decision.probs
            for k, v in enumerate(visits):
                node = nodes[v.node_id]
                self._x(node.name, times[2 * k], times[2 * k + 1] - times[2 * k],
                        "model" if self.mode != "fused" else "condition",
                        {"node_id": v.node_id, "query": node.function, "decision": v.decision,
                         "p_true": float(probs[v.query_id])})
        end = lat.start + lat.total
        if env_start is not None and env_time is not None:
            self._x("env_step", env_start, env_time, "env", {"reward": reward})
            end = env_start + env_time
        self._episode_end = end
        self._episode_steps += 1
        self._episode_return += reward

    def __call__(self, record: Any) -> None:
        """A ``run_episodes`` hook."""
        self.add_tick(record.decision, episode=record.episode, step=record.step, env_start=record.env_start,
                      env_time=record.env_time, reward=record.reward)

    def _close_episode(self) -> None:
        if self._episode is None:
            return
        self._x(f"episode {self._episode}", self._episode_start, self._episode_end - self._episode_start, "episode",
                {"length": self._episode_steps, "return": self._episode_return})
        self._episode = None

    def to_dict(self) -> dict[str, Any]:
        self._close_episode()
        events = sorted(self.events, key=lambda e: (e.get("ts", -1.0), -e.get("dur", 0.0)))
        return {"traceEvents": events, "displayTimeUnit": "ms",
                "otherData": {"tree": self.spec.source, "mode": self.mode}}

    def write(self, path: str | Path) -> None:
        """Write atomically."""
        write_json(path, self.to_dict())
