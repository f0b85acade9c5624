"""The embedding API: loading, matching by query text, fused vs lazy, thresholds, batches, images."""

import numpy as np
import pytest

from cerl_deploy.condition_model import ConditionModel, ImageError, SessionSettings
from cerl_deploy.errors import CerlError, UnknownQueryError
from cerl_deploy.runtime import Runtime
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREE_FILES, TREES
from tests.helpers.toy_onnx import toy_probs, toy_weights, write_toy_model
from tests.helpers.trees import act, cond, node

SIDE = 16


def images(n, seed=0, side=SIDE):
    return np.random.default_rng(seed).integers(0, 256, (n, side, side, 3), dtype=np.uint8)


@pytest.fixture
def frozen(tmp_path):
    """The frozenlake tree and a model whose vocabulary is the tree's reversed, plus one extra query."""
    spec = TreeSpec.load(TREES / "frozenlake.json")
    vocab = list(reversed(spec.vocabulary)) + ["Is there an extra query?"]
    path = write_toy_model(tmp_path / "m.onnx", vocab, SIDE, seed=3)
    return spec, vocab, path


def test_queries_are_matched_by_text_not_position(frozen):
    spec, vocab, path = frozen
    rt = Runtime.from_files(tree=spec, model=path)
    assert rt.columns.tolist() == [vocab.index(q) for q in spec.vocabulary]
    x = images(5)
    w, b = toy_weights(len(vocab), 3)
    expected = toy_probs(x, w, b)[:, rt.columns]
    np.testing.assert_allclose(rt.probs(x), expected, atol=1e-6)
    d = rt.step(x[0])
    np.testing.assert_allclose(d.probs, expected[0], atol=1e-6)
    for v in d.visits:
        assert v.decision == (d.probs[v.query_id] >= 0.5)
    assert d.action in spec.actions


def test_missing_queries_are_all_listed(tmp_path):
    spec = TreeSpec.load(TREES / "frozenlake.json")
    path = write_toy_model(tmp_path / "m.onnx", spec.vocabulary[2:5], SIDE)
    with pytest.raises(UnknownQueryError) as err:
        Runtime.from_files(tree=spec, model=path)
    msg = str(err.value)
    assert "lacks 5 of the 8 queries" in msg and "\n" not in msg
    for q in spec.vocabulary[:2] + spec.vocabulary[5:]:
        assert repr(q) in msg
    assert repr(spec.vocabulary[3]) not in msg


@pytest.mark.parametrize("tree_file", TREE_FILES, ids=[p.stem for p in TREE_FILES])
def test_fused_and_lazy_give_identical_decisions(tree_file, tmp_path):
    spec = TreeSpec.load(tree_file)
    path = write_toy_model(tmp_path / "m.onnx", spec.vocabulary, SIDE, seed=len(spec.vocabulary))
    fused = Runtime.from_files(tree=spec, model=path)
    lazy = fused.fork(mode="lazy")
    assert lazy.model is fused.model
    actions = set()
    for x in images(60, seed=1):
        a, b = fused.step(x), lazy.step(x)
        assert a.trace == b.trace
        assert a.latency.model_calls == 1 and b.latency.model_calls == len(b.visits)
        visited = [v.query_id for v in b.visits]
        np.testing.assert_allclose(b.probs[visited], a.probs[visited], atol=1e-6)
        unvisited = sorted(set(range(len(spec.vocabulary))) - set(visited))
        assert np.isnan(b.probs[unvisited]).all()
        actions.add(a.action)
    assert actions <= set(spec.actions)


def test_thresholds_global_and_per_query(frozen):
    spec, _, path = frozen
    model = ConditionModel.load(path)
    x = images(40, seed=2)
    always = Runtime(spec, model, threshold=0.0)
    # threshold 0: every condition is true, so the first sequence always runs
    assert {always.act(i) for i in x} == {"RIGHT"}
    q0, q1 = spec.vocabulary[0], spec.vocabulary[1]
    strict = Runtime(spec, model, thresholds={q0: 1.0}, threshold=0.5)
    for i in x:
        d = strict.step(i)
        assert d.visits[0].query_id == 0 and d.visits[0].decision is False
        for v in d.visits[1:]:
            assert v.decision == (d.probs[v.query_id] >= 0.5)
    assert strict.thresholds[0] == 1.0 and strict.thresholds[1] == 0.5
    with pytest.raises(UnknownQueryError, match="not a query of"):
        Runtime(spec, model, thresholds={"Is it raining?": 0.3})
    with pytest.raises(CerlError, match=r"in \[0, 1\]"):
        Runtime(spec, model, thresholds={q1: 1.5})


def test_batches_match_single_steps(frozen):
    spec, _, path = frozen
    rt = Runtime.from_files(tree=spec, model=path)
    x = images(64, seed=4)
    singles = [rt.step(i) for i in x]
    assert rt.act_batch(x) == [d.action for d in singles]
    batch = rt.step_batch(x)
    assert [d.trace for d in batch] == [d.trace for d in singles]
    assert batch[0].latency.batch == 64 and batch[0].latency.model_calls == 1
    assert rt.act_batch(list(x[:3])) == [d.action for d in singles[:3]]
    lazy = rt.fork(mode="lazy")
    assert lazy.act_batch(x[:8]) == [d.action for d in singles[:8]]


def test_batch_methods_are_precisely_typed():
    """act_batch / step_batch / probs take a uint8 array or a list of them (as the test above
    passes), and say what they return: an IDE and mypy see it without reading the code."""
    import typing

    from numpy.typing import NDArray

    from cerl_deploy.decision import Decision

    image_batch = typing.Union[NDArray[np.uint8], typing.Sequence[NDArray[np.uint8]]]
    for method, returns in ((Runtime.act_batch, list[str]), (Runtime.step_batch, list[Decision])):
        hints = typing.get_type_hints(method)
        assert hints == {"images": image_batch, "return": returns}, method.__name__
    assert typing.get_type_hints(Runtime.act)["return"] is str


def test_latency_split_and_node_profile(frozen):
    spec, _, path = frozen
    rt = Runtime.from_files(tree=spec, model=path, profile_nodes=True)
    for mode in ("fused", "lazy"):
        r = rt.fork(mode=mode)
        d = r.step(images(1)[0])
        lat = d.latency
        assert min(lat.total, lat.model, lat.tree, lat.rest) >= 0
        assert lat.model + lat.tree + lat.rest == pytest.approx(lat.total, rel=1e-6, abs=1e-9)
        assert len(d.node_times) == 2 * len(d.visits)
        assert all(t >= 0 for t in d.node_durations())
        assert lat.start <= d.node_times[0] <= d.node_times[-1] <= lat.start + lat.total
    assert Runtime.from_files(tree=spec, model=path).step(images(1)[0]).node_times is None
    batch = rt.step_batch(images(3))  # a profiled batch times each image's visits too
    assert all(len(d.node_times) == 2 * len(d.visits) for d in batch)
    assert [d.trace for d in batch] == [rt.fork(profile_nodes=False).step(i).trace for i in images(3)]


@pytest.mark.parametrize("bad,what", [
    (np.zeros((SIDE + 1, SIDE, 3), np.uint8), "shape (17, 16, 3)"),
    (np.zeros((SIDE, SIDE, 4), np.uint8), "shape (16, 16, 4)"),
    (np.zeros((SIDE, SIDE), np.uint8), "shape (16, 16)"),
    (np.zeros((SIDE, SIDE, 3), np.float32), "dtype float32"),
    (np.zeros((0, SIDE, SIDE, 3), np.uint8), "shape (0, 16, 16, 3)"),
    ([[1, 2, 3]], "got list"),
    ("image.png", "got str"),
])
def test_bad_images_are_one_clear_error(frozen, bad, what):
    spec, _, path = frozen
    rt = Runtime.from_files(tree=spec, model=path)
    for call in (rt.step, rt.act, rt.act_batch, rt.fork(mode="lazy").step):
        with pytest.raises(ImageError) as err:
            call(bad)
        msg = str(err.value)
        assert what in msg and "\n" not in msg
        if "got" not in what:
            assert "(16, 16, 3)" in msg and "uint8" in msg


def test_step_takes_one_image_and_non_contiguous_input_is_fine(frozen):
    spec, _, path = frozen
    rt = Runtime.from_files(tree=spec, model=path)
    x = images(2)
    with pytest.raises(ImageError, match="step_batch"):
        rt.step(x)
    flipped = x[0][:, ::-1]  # a non-contiguous view
    assert rt.step(flipped).trace == rt.step(np.ascontiguousarray(flipped)).trace


def test_session_settings(tmp_path, frozen):
    spec, _, path = frozen
    so = SessionSettings().session_options()
    assert so.intra_op_num_threads == 1
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    custom = SessionSettings(threads=2, spinning=True, optimization="basic", config={"session.use_env_allocators": "0"})
    so = custom.session_options()
    assert so.intra_op_num_threads == 2 and so.get_session_config_entry("session.intra_op.allow_spinning") == "1"
    rt = Runtime.from_files(tree=spec, model=path, settings=custom)
    assert rt.model.settings is custom
    import onnxruntime as ort

    raw = ort.SessionOptions()
    assert SessionSettings(options=raw).session_options() is raw
    with pytest.raises(CerlError, match="optimization level"):
        SessionSettings(optimization="max")
    with pytest.raises(CerlError, match="mode"):
        Runtime.from_files(tree=spec, model=path, mode="eager")


def test_tree_without_conditions_and_repeated_queries(tmp_path):
    spec = TreeSpec.from_dict(node("selector", node("sequence", cond("a"), cond("b"), act("X")),
                                   node("sequence", cond("a", "again"), act("Y")), act("Z")))
    path = write_toy_model(tmp_path / "m.onnx", ["b", "a"], SIDE)
    rt = Runtime.from_files(tree=spec, model=path)
    lazy = rt.fork(mode="lazy")
    for x in images(30, seed=5):
        assert rt.step(x).trace == lazy.step(x).trace
    only = Runtime.from_files(tree=TreeSpec.from_dict(node("selector", act("X"))), model=path)
    d = only.step(images(1)[0])
    assert d.action == "X" and d.visits == () and d.visited_probs() == []


def test_top_level_exports_are_lazy():
    import cerl_deploy

    assert cerl_deploy.Runtime is Runtime
    assert cerl_deploy.SessionSettings is SessionSettings
    with pytest.raises(AttributeError):
        cerl_deploy.NoSuchThing  # noqa: B018


@pytest.mark.parametrize("tree_file", TREE_FILES, ids=[p.stem for p in TREE_FILES])
def test_traversal_cache_is_exact(tree_file, tmp_path):
    spec = TreeSpec.load(tree_file)
    path = write_toy_model(tmp_path / "m.onnx", spec.vocabulary, SIDE, seed=11)
    cached = Runtime.from_files(tree=spec, model=path)
    plain = cached.fork(cache=False)
    assert cached.cache and not plain.cache
    x = images(80, seed=9)
    x = np.concatenate([x, x[:20]])  # repeated images hit the cache
    for i in x:
        assert cached.step(i).trace == plain.step(i).trace
    assert cached.act_batch(x) == plain.act_batch(x)
    rows = {tuple((cached.probs(i)[0] >= 0.5).tolist()) for i in x}
    assert len(cached._cache) == len(rows) and plain._cache == {}
    profiled = cached.fork(profile_nodes=True)
    assert [profiled.step(i).trace for i in x[:10]] == [plain.step(i).trace for i in x[:10]]
    assert profiled._cache == {}
    cached.clear_cache()
    assert cached._cache == {}
