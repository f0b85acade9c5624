"""Rerun logging: the .rrd read back (rerun-sdk 0.41 RrdReader) holds exactly the run's trace."""

import json
import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

os.environ["RERUN_ANALYTICS"] = "false"

from cerl_deploy.cli.run import main  # noqa: E402
from cerl_deploy.tasks import make_env  # noqa: E402
from cerl_deploy.tasks.episodes import run_episodes  # noqa: E402
from cerl_deploy.rerun_log import RerunLogger, read_trace, tree_layout  # noqa: E402
from cerl_deploy.runtime import Runtime  # noqa: E402
from cerl_deploy.tree import TreeSpec  # noqa: E402
from tests.helpers.trees import TREES  # noqa: E402
from tests.helpers.toy_onnx import write_toy_model  # noqa: E402

SIDE = 32


@pytest.fixture
def frozen(tmp_path):
    spec = TreeSpec.load(TREES / "frozenlake.json")
    path = write_toy_model(tmp_path / "m.onnx", spec.vocabulary, SIDE, task="frozenlake-4x4", seed=7)
    return spec, path


def test_logged_decisions_equal_the_run_trace(frozen, tmp_path):
    spec, path = frozen
    rt = Runtime.from_files(tree=spec, model=path, profile_nodes=True)
    env = make_env("frozenlake-4x4", image_size=SIDE)
    rrd = tmp_path / "run.rrd"
    records = []
    with RerunLogger(spec, save=rrd) as logger:
        run_episodes(env, spec, rt, 3, check_oracle=True, hooks=[records.append, logger])
    rows = read_trace(rrd)
    assert len(rows) == len(records) > 0
    for row, rec in zip(rows, records):
        d = rec.decision
        assert row["tick"] == rec.tick
        assert row["node_ids"] == [v.node_id for v in d.visits]
        assert row["query_ids"] == [v.query_id for v in d.visits]
        assert row["decisions"] == [v.decision for v in d.visits]
        assert row["p_true"] == pytest.approx(d.visited_probs(), abs=1e-6)
        assert row["action"] == d.action and row["action_node"] == d.action_node
        assert row["oracle"] == rec.oracle
    proc = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "RERUN_ANALYTICS": "false"})
    assert proc.returncode == 0, proc.stderr


def test_recording_has_images_tree_latency_and_blueprint(frozen, tmp_path):
    from rerun.chunk import RrdReader

    spec, path = frozen
    rt = Runtime.from_files(tree=spec, model=path)
    env = make_env("frozenlake-4x4", image_size=SIDE)
    rrd = tmp_path / "run.rrd"
    with RerunLogger(spec, save=rrd) as logger:
        run_episodes(env, spec, rt, 1, hooks=[logger])
    store = RrdReader(str(rrd)).store()

    def columns(content):
        names = set()
        for chunk in store.stream().filter(content=content).to_chunks():
            names |= set(chunk.to_record_batch().schema.names)
        return names

    assert "Image:buffer" in columns("/camera/**")
    tree_cols = columns("/tree")
    assert {"GraphNodes:node_ids", "GraphNodes:positions", "GraphNodes:labels", "GraphEdges:edges",
            "GraphNodes:colors"} <= tree_cols
    assert "Scalars:scalars" in columns("/latency/**")
    assert "Scalars:scalars" in columns("/conditions/**")
    assert "TextLog:text" in columns("/action/**") and "TextLog:text" in columns("/path/**")
    edges = []
    for chunk in store.stream().filter(content="/tree").to_chunks():
        batch = chunk.to_record_batch()
        if "GraphEdges:edges" in batch.schema.names:
            edges = batch.column("GraphEdges:edges").to_pylist()[0]
    assert len(edges) == len(spec.nodes) - 1
    # the default blueprint travels with the file: six views (image, actions, graph, traversal, two plots)
    reader = RrdReader(str(rrd))
    (blueprint,) = reader.blueprints()
    entities = {str(c.entity_path) for c in reader.store(store=blueprint).stream().to_chunks()}
    views = {e for e in entities if e.startswith("/view/") and e.count("/") == 2}
    assert len(views) == 6
    assert any(e.endswith("/ForceManyBody") for e in entities)  # the graph view pins the tree layout


def test_tree_layout_is_a_tree():
    spec = TreeSpec.load(TREES / "ezpoints.json")
    pos = tree_layout(spec)
    assert len(pos) == len(spec.nodes)
    for n in spec.nodes:
        for c in n.children:
            assert pos[c.id][1] > pos[n.id][1]
    leaves = [pos[n.id][0] for n in spec.nodes if not n.children]
    assert leaves == sorted(leaves) and len(set(leaves)) == len(leaves)


def test_cli_rerun_file_matches_the_json_report(frozen, tmp_path):
    spec, path = frozen
    rrd, out = tmp_path / "cli.rrd", tmp_path / "r.json"
    result = CliRunner().invoke(main, ["--tree", str(TREES / "frozenlake.json"), "--model", str(path),
                                       "--episodes", "2", "--rerun", str(rrd), "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert f"wrote {rrd}" in result.output
    rows = read_trace(rrd)
    report = json.loads(out.read_text())
    assert len(rows) == sum(e["length"] for e in report["per_episode"])
    calls = {n["node_id"]: n["calls"] for n in report["nodes"]}
    logged = {}
    for row in rows:
        for node_id in row["node_ids"]:
            logged[node_id] = logged.get(node_id, 0) + 1
    assert logged == calls
    assert all("oracle" in row for row in rows)


def test_logger_needs_a_sink(frozen):
    from cerl_deploy.errors import CerlError

    with pytest.raises(CerlError, match="needs save=PATH"):
        RerunLogger(frozen[0])
