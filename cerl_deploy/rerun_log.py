"""Rerun logging of deployed ticks (rerun-sdk 0.41): what the tree saw, decided and how long it took.

Entities (timelines ``tick`` = global tick, ``step`` = step in the episode, ``episode``):

| entity | what |
|---|---|
| ``camera`` | the image of the tick (``rr.Image``) |
| ``trace`` | ``rr.AnyValues``: ``node_ids``, ``query_ids``, ``decisions``, ``p_true`` of the visited conditions in order, ``action``, ``action_node`` (and ``oracle`` when checked) |
| ``path`` | the traversal as one text line (``rr.TextLog``) |
| ``action`` | the action label (``rr.TextLog``) |
| ``conditions/<id>_<name>/p_true``, ``.../decision`` | scalars of every visited condition |
| ``latency/{total,model,tree,rest,env_step}_ms`` | the latency split |
| ``reward`` | the env's reward |
| ``tree`` | static ``rr.GraphNodes`` + ``rr.GraphEdges`` laid out as a tree; per tick the node colours: the visited path highlighted (true conditions green, false red, the action blue) |

:func:`default_blueprint` lays these out: image and actions | tree graph and traversal |
p(true) and latency plots. Use :class:`RerunLogger` as a ``run_episodes`` hook, or call
:meth:`RerunLogger.log_decision` from your own loop.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cerl_deploy.decision import Decision
from cerl_deploy.errors import CerlError
from cerl_deploy.tree import Node, TreeSpec

GRAY = (150, 150, 150)
PATH = (120, 170, 235)
TRUE = (40, 180, 70)
FALSE = (220, 60, 50)
ACTION = (30, 90, 220)
_X_STEP, _Y_STEP = 140.0, 90.0


def _rr():
    os.environ.setdefault("RERUN_ANALYTICS", "false")  # never phone home from a deployment
    from cerl_deploy.extras import require

    require("rerun", "rerun logging")
    import rerun as rr

    return rr


def default_blueprint():
    """Image + actions | tree graph + traversal | p(true) + latency time series."""
    import rerun.blueprint as rrb
    from rerun.blueprint import archetypes as bpa

    graph = rrb.GraphView(
        origin="tree", name="behavior tree",
        # The nodes carry tree-layout positions; switch the force simulation off so they stay put.
        force_link=bpa.ForceLink(enabled=False), force_many_body=bpa.ForceManyBody(enabled=False),
        force_center=bpa.ForceCenter(enabled=False), force_position=bpa.ForcePosition(enabled=False),
        force_collision_radius=bpa.ForceCollisionRadius(enabled=False))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="camera", name="image"),
                         rrb.TextLogView(origin="action", name="actions"), row_shares=[3, 1]),
            rrb.Vertical(graph, rrb.TextLogView(origin="path", name="traversal"), row_shares=[3, 1]),
            rrb.Vertical(rrb.TimeSeriesView(origin="conditions", name="p(true) and decisions"),
                         rrb.TimeSeriesView(origin="latency", name="latency (ms)")),
            column_shares=[1, 1.3, 1],
        ),
        collapse_panels=True,
    )


def tree_layout(spec: TreeSpec) -> dict[int, tuple[float, float]]:
    """Node id -> (x, y): leaves side by side in preorder, parents centred over their children."""
    pos: dict[int, tuple[float, float]] = {}
    next_x = [0.0]

    def place(node: Node, depth: int) -> float:
        if not node.children:
            x = next_x[0]
            next_x[0] += _X_STEP
        else:
            xs = [place(c, depth + 1) for c in node.children]
            x = (xs[0] + xs[-1]) / 2
        pos[node.id] = (x, depth * _Y_STEP)
        return x

    place(spec.root, 0)
    return pos


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")[:40] or "node"


class RerunLogger:
    """Logs ticks to an ``.rrd`` file (``save=``) and/or a live viewer (``spawn=True``).

    It uses its own :class:`rerun.RecordingStream`, so it leaves rerun's global recording alone.
    Call :meth:`close` (or use it as a context manager) to flush the file.
    """

    def __init__(self, spec: TreeSpec, *, save: str | Path | None = None, spawn: bool = False,
                 application_id: str = "cerl-run", recording: Any = None, blueprint: Any = None):
        rr = _rr()
        self.rr = rr
        self.spec = spec
        self._closed = False
        if save is None and not spawn and recording is None:
            raise CerlError("RerunLogger needs save=PATH, spawn=True or a recording")
        self.rec = recording if recording is not None else rr.RecordingStream(application_id)
        blueprint = default_blueprint() if blueprint is None else blueprint
        if save is not None:
            path = Path(save)
            if path.parent and not path.parent.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self.rec.save(str(path), default_blueprint=blueprint)
            except Exception as exc:
                raise CerlError(f"{save}: cannot write the rerun recording ({exc})") from None
        if spawn:
            try:
                self.rec.spawn(default_blueprint=blueprint)
            except Exception as exc:
                raise CerlError(f"cannot spawn the rerun viewer ({str(exc).splitlines()[0] if str(exc) else exc})") from None
        self._prepare(spec)
        self._log_tree()

    # --- static parts --------------------------------------------------------------------------
    def _prepare(self, spec: TreeSpec) -> None:
        nodes = spec.nodes
        self._node_ids = [str(n.id) for n in nodes]
        parent: dict[int, int] = {}
        for n in nodes:
            for c in n.children:
                parent[c.id] = n.id
        self._parent = parent
        self._entity = {n.id: f"conditions/{n.id:02d}_{_slug(n.name)}" for n in spec.conditions}
        self._base_colors = np.array([GRAY] * len(nodes), dtype=np.uint8)
        self._radii_base = np.full(len(nodes), 8.0, dtype=np.float32)
        self._names = [n.name for n in nodes]

    def _log_tree(self) -> None:
        rr, spec = self.rr, self.spec
        pos = tree_layout(spec)
        labels = [f"{n.name}" if n.type not in ("condition", "action") else
                  (f"? {n.name}" if n.type == "condition" else f"! {n.function}") for n in spec.nodes]
        edges = [(str(n.id), str(c.id)) for n in spec.nodes for c in n.children]
        self.rec.log("tree", rr.GraphNodes(self._node_ids, labels=labels,
                                           positions=[pos[n.id] for n in spec.nodes],
                                           colors=self._base_colors, show_labels=True),
                     rr.GraphEdges(edges, graph_type="directed"), static=True)
        self.rec.log("tree/nodes", rr.TextDocument("\n".join(
            f"{n.id:>3} {n.type:<10} {n.name}" + (f"  [{n.function}]" if n.function else "") for n in spec.nodes)),
            static=True)

    # --- per tick ------------------------------------------------------------------------------
    def log_decision(self, image: np.ndarray | None, decision: Decision, *, tick: int, step: int | None = None,
                     episode: int | None = None, oracle: Sequence[bool] | None = None,
                     env_time: float | None = None, reward: float | None = None) -> None:
        """Log one tick: image, visited conditions, path, action, latency, tree highlight."""
        rr, rec = self.rr, self.rec
        rec.set_time("tick", sequence=tick)
        if step is not None:
            rec.set_time("step", sequence=step)
        if episode is not None:
            rec.set_time("episode", sequence=episode)
        if image is not None:
            rec.log("camera", rr.Image(image))
        visits = decision.trace.visits
        node_ids = [v.node_id for v in visits]
        decisions = [bool(v.decision) for v in visits]
        p_true = decision.visited_probs()
        values: dict[str, Any] = dict(node_ids=node_ids, query_ids=[v.query_id for v in visits],
                                      decisions=decisions, p_true=p_true, action=decision.action,
                                      action_node=decision.trace.action_node)
        if oracle is not None:
            values["oracle"] = [bool(x) for x in oracle]
        rec.log("trace", rr.AnyValues(**values))
        names = self._names
        path = " > ".join(f"{names[v.node_id]}={'T' if v.decision else 'F'}({p:.2f})"
                          for v, p in zip(visits, p_true))
        rec.log("path", rr.TextLog(f"{path} -> {decision.action}" if path else f"-> {decision.action}"))
        rec.log("action", rr.TextLog(decision.action))
        for v, p in zip(visits, p_true):
            base = self._entity[v.node_id]
            rec.log(f"{base}/p_true", rr.Scalars(p))
            rec.log(f"{base}/decision", rr.Scalars(1.0 if v.decision else 0.0))
        lat = decision.latency
        rec.log("latency/total_ms", rr.Scalars(lat.total * 1e3))
        rec.log("latency/model_ms", rr.Scalars(lat.model * 1e3))
        rec.log("latency/tree_ms", rr.Scalars(lat.tree * 1e3))
        rec.log("latency/rest_ms", rr.Scalars(lat.rest * 1e3))
        if env_time is not None:
            rec.log("latency/env_step_ms", rr.Scalars(env_time * 1e3))
        if reward is not None:
            rec.log("reward", rr.Scalars(reward))
        colors = self._base_colors.copy()
        radii = self._radii_base.copy()
        parent = self._parent
        for leaf in node_ids + [decision.trace.action_node]:
            n = parent.get(leaf)
            while n is not None:
                colors[n] = PATH
                radii[n] = 11.0
                n = parent.get(n)
        for v in visits:
            colors[v.node_id] = TRUE if v.decision else FALSE
            radii[v.node_id] = 12.0
        colors[decision.trace.action_node] = ACTION
        radii[decision.trace.action_node] = 14.0
        rec.log("tree", rr.GraphNodes(self._node_ids, colors=colors, radii=radii))

    def __call__(self, record: Any) -> None:
        """A ``run_episodes`` hook."""
        self.log_decision(record.obs, record.decision, tick=record.tick, step=record.step, episode=record.episode,
                          oracle=record.oracle, env_time=record.env_time, reward=record.reward)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.rec.flush()
            self.rec.disconnect()

    def __enter__(self) -> "RerunLogger":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


_SCALAR_KEYS = ("action", "action_node")


def read_trace(path: str | Path) -> list[dict[str, Any]]:
    """The ``trace`` rows of an ``.rrd`` file, in tick order (for tests and offline analysis)."""
    from rerun.chunk import RrdReader

    rows: dict[int, dict[str, Any]] = {}
    for chunk in RrdReader(str(path)).store().stream().filter(content="/trace/**").to_chunks():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        ticks = batch.column("tick").to_pylist()
        columns = {n: batch.column(n).to_pylist() for n in names
                   if n not in ("tick", "log_time", "step", "episode") and not n.startswith("rerun.")}
        for i, t in enumerate(ticks):
            row = rows.setdefault(t, {"tick": t})
            for n, col in columns.items():
                value = col[i]
                if n in _SCALAR_KEYS and isinstance(value, list) and len(value) == 1:
                    value = value[0]
                if value is not None:
                    row[n] = value
    for row in rows.values():
        for key in ("node_ids", "query_ids", "decisions", "p_true"):
            row.setdefault(key, [])  # rerun drops empty, untyped lists (a tick with no condition)
    return [rows[t] for t in sorted(rows)]
