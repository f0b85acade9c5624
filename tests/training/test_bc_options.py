"""BC's options against issue 21: --bc-labels all, --bc-explore, --sup-class-weight balanced, --sup-augment
rot90 / mirror / dihedral."""

import numpy as np
import pytest
import torch

from cerl_deploy.tasks import make_env
from cerl_deploy.tree import TreeSpec
from training.config import TrainArgs
from training.experts import LabelingSession
from training.imitation import collect_expert_episodes
from training.label_store import LabelStore
from training.model import ClassifierConfig, ConditionClassifier
from training.supervised import (LabeledPairs, SupervisedConfig, balanced_weights, evaluate_pairs, fit_supervised,
                                 base_rate_accuracy, mirrored, pair_cross_entropy, rotated, transposed,
                                 PATIENCE_FROM)
from cerl_deploy.tasks.babyai.env import TARGET_LEFT, TARGET_RIGHT
from training.train import default_tree, with_query_mirror
from cerl_deploy import experts


def _session(tmp_path, budget):
    store = LabelStore.open(tmp_path / "labels.sqlite")
    return LabelingSession(experts.make_expert("oracle"), store, budget), store


@pytest.mark.parametrize("label_all", [False, True])
def test_bc_labels_all_answers_every_query_of_each_state(tmp_path, label_all):
    spec = TreeSpec.load(default_tree("frozenlake-4x4"))
    session, store = _session(tmp_path, 60)
    pairs, stats = collect_expert_episodes("frozenlake-4x4", spec, session, 16, seed=0, label_all=label_all)
    assert session.spent == 60 and stats.pairs_kept == len(pairs)
    keys = [LabelStore.image_key(img) for img in pairs.images]
    per_state = {}
    for key, q in zip(keys, pairs.query_ids):
        per_state.setdefault(key, set()).add(int(q))
    full = sum(len(qs) == len(spec.vocabulary) for qs in per_state.values())
    if label_all:
        assert full == len(per_state)  # every kept state carries every query
    else:
        assert full < len(per_state)  # the traversal rarely asks all four on one state
    store.close()


def test_bc_explore_leaves_the_experts_path_keeps_every_episode_and_replays_exactly(tmp_path):
    spec = TreeSpec.load(default_tree("frozenlake-4x4"))
    runs = {}
    for explore in (0.0, 0.3):
        session, store = _session(tmp_path / str(explore), 300)
        pairs, stats = collect_expert_episodes("frozenlake-4x4", spec, session, 16, seed=0, explore=explore)
        runs[explore] = pairs
        if explore:  # random steps walk into holes: failed episodes, whose labels are kept
            assert stats.successful_episodes < stats.episodes - 1 and stats.pairs_kept == len(pairs)
            again, _ = collect_expert_episodes("frozenlake-4x4", spec, session, 16, seed=0, explore=explore)
            assert session.spent == 300  # the replay drew the same steps and found every label in the store
            assert np.array_equal(again.images, pairs.images) and np.array_equal(again.labels, pairs.labels)
        else:  # the oracle-driven tree never falls in: all succeed but the one the budget cut
            assert stats.successful_episodes == stats.episodes - 1
        store.close()
    keys = {explore: {LabelStore.image_key(img) for img in pairs.images} for explore, pairs in runs.items()}
    assert keys[0.3] - keys[0.0]  # states the expert's own path does not reach


def _queries_per_state(pairs):
    per_state = {}
    for image, q in zip(pairs.images, pairs.query_ids):
        per_state.setdefault(LabelStore.image_key(image), set()).add(int(q))
    return per_state


def test_bc_unvisited_labels_a_share_of_the_unvisited_queries_besides_the_visited_and_replays_exactly(tmp_path):
    spec = TreeSpec.load(default_tree("frozenlake-4x4"))
    session, store = _session(tmp_path / "visited", 400)
    visited = _queries_per_state(collect_expert_episodes("frozenlake-4x4", spec, session, 16, seed=0)[0])
    store.close()
    session, store = _session(tmp_path / "half", 400)
    pairs, stats = collect_expert_episodes("frozenlake-4x4", spec, session, 16, seed=0, unvisited=0.5)
    assert session.spent == 400 and stats.pairs_kept == len(pairs)
    sampled = _queries_per_state(pairs)
    common = visited.keys() & sampled.keys()  # the first episodes: the same expert path, the same states
    assert len(common) > 30 and len(sampled) < len(visited)  # the extra labels cost states
    extra = unvisited = 0
    for key in common:
        assert visited[key] <= sampled[key]  # every visited query keeps its label
        extra += len(sampled[key] - visited[key])
        unvisited += len(spec.vocabulary) - len(visited[key])
    assert 0.35 < extra / unvisited < 0.65  # each unvisited query with probability 0.5
    again, _ = collect_expert_episodes("frozenlake-4x4", spec, session, 16, seed=0, unvisited=0.5)
    assert session.spent == 400  # the replay drew the same queries and found every label in the store
    assert np.array_equal(again.images, pairs.images) and np.array_equal(again.query_ids, pairs.query_ids)
    store.close()


def test_balanced_weights_make_both_answers_of_a_query_weigh_alike():
    pairs = LabeledPairs(np.zeros((6, 8, 8, 3), np.uint8), np.array([0, 0, 0, 0, 1, 1]),
                         np.array([True, True, True, False, True, True]))
    w = balanced_weights(pairs, 3)
    assert w[0, 1] * 3 == pytest.approx(w[0, 0] * 1) == pytest.approx(2.0)  # 3 True and 1 False weigh 2 each
    assert w[1].tolist() == [0.0, 1.0]  # a query with one answer keeps weight 1
    assert w[2].tolist() == [0.0, 0.0]


def test_weighted_cross_entropy_with_unit_weights_is_the_plain_one():
    torch.manual_seed(0)
    model = ConditionClassifier(ClassifierConfig(vocab_size=2, image_size=12))
    rng = np.random.default_rng(0)
    pairs = LabeledPairs(rng.integers(0, 255, (5, 12, 12, 3), dtype=np.uint8), np.array([0, 1, 0, 1, 0]),
                         np.array([True, False, False, True, True]))
    plain = pair_cross_entropy(model, pairs)
    assert pair_cross_entropy(model, pairs, np.ones((2, 2))).item() == pytest.approx(plain.item(), rel=1e-6)


def test_rotated_turns_images_by_quarter_turns_and_keeps_labels():
    rng = np.random.default_rng(1)
    pairs = LabeledPairs(rng.integers(0, 255, (16, 8, 8, 3), dtype=np.uint8), np.arange(16) % 3, np.arange(16) % 2 == 0)
    out = rotated(pairs, np.random.default_rng(2))
    assert np.array_equal(out.labels, pairs.labels) and np.array_equal(out.query_ids, pairs.query_ids)
    for a, b in zip(pairs.images, out.images):
        assert any(np.array_equal(np.rot90(a, k, axes=(0, 1)), b) for k in range(4))
    assert not np.array_equal(out.images, pairs.images)


@pytest.mark.parametrize("task", ["babyai-goto", "babyai-pickup"])
def test_a_quarter_turn_of_the_babyai_room_keeps_every_answer(task):
    """What makes rot90 answer-preserving: turning the room (agent, heading and object) by 90
    degrees leaves every oracle answer as it was."""
    env = make_env(task, image_size=64)
    level = env.unwrapped.level
    vocabulary = list(env.unwrapped.ORACLE)
    for seed in range(20):
        env.reset(seed=seed)
        before = [env.answer(q) for q in vocabulary]
        (tx, ty), (ax, ay) = level.target.cur_pos, level.agent_pos
        turn = lambda x, y: (7 - y, x)  # noqa: E731  (clockwise on the 8x8 grid, y pointing down)
        level.grid.set(tx, ty, None)
        level.grid.set(*turn(tx, ty), level.target)
        level.target.cur_pos = turn(tx, ty)
        level.agent_pos, level.agent_dir = turn(ax, ay), (level.agent_dir + 1) % 4
        env.unwrapped._plans = (None, {})
        assert [env.answer(q) for q in vocabulary] == before, seed


@pytest.mark.parametrize("task", ["babyai-goto", "babyai-pickup"])
def test_a_mirrored_babyai_room_answers_each_query_as_its_mirror_query(task):
    """What makes mirror answer-preserving: the room mirrored left to right (agent, heading and
    object) answers each query as the original answers its MIRROR_QUERIES partner."""
    env = make_env(task, image_size=64)
    level, mirror = env.unwrapped.level, env.unwrapped.MIRROR_QUERIES
    vocabulary = list(env.unwrapped.ORACLE)
    assert sorted(mirror) == sorted(vocabulary) and all(mirror[mirror[q]] == q for q in vocabulary)
    swapped = 0
    for seed in range(30):
        env.reset(seed=seed)
        before = {q: env.answer(q) for q in vocabulary}
        (tx, ty), (ax, ay) = level.target.cur_pos, level.agent_pos
        flip = lambda x, y: (7 - x, y)  # noqa: E731  (left to right on the 8x8 grid)
        level.grid.set(tx, ty, None)
        level.grid.set(*flip(tx, ty), level.target)
        level.target.cur_pos = flip(tx, ty)
        level.agent_pos, level.agent_dir = flip(ax, ay), (2, 1, 0, 3)[level.agent_dir]  # east <-> west
        env.unwrapped._plans = (None, {})
        assert {q: env.answer(mirror[q]) for q in vocabulary} == before, seed
        swapped += before[TARGET_LEFT] != before[TARGET_RIGHT]
    assert swapped > 5  # the swap was exercised, not only queries that keep their answer


def test_the_tree_gets_the_tasks_mirror_as_query_ids():
    from cerl_deploy.errors import CerlError

    spec = TreeSpec.load(default_tree("babyai-goto"))
    mirror = with_query_mirror(TrainArgs(task="babyai-goto", sup_augment="dihedral").resolved(), spec).supervised.query_mirror
    left, right = spec.vocabulary.index(TARGET_LEFT), spec.vocabulary.index(TARGET_RIGHT)
    assert (mirror[left], mirror[right]) == (right, left) and all(mirror[mirror[i]] == i for i in range(len(mirror)))
    assert with_query_mirror(TrainArgs(task="babyai-goto").resolved(), spec).supervised.query_mirror is None
    lopsided = TreeSpec.from_dict({"type": "sequence", "name": "Root", "children": [
        {"type": "condition", "name": "Left", "function": TARGET_LEFT},
        {"type": "action", "name": "Turn", "function": "turn left"}]})
    with pytest.raises(CerlError, match="the tree's query .*left side.* has no mirror query among the tree's"):
        with_query_mirror(TrainArgs(task="babyai-goto", sup_augment="mirror").resolved(), lopsided)


@pytest.mark.parametrize("augment, mirror_image", [
    (mirrored, lambda images: images[:, :, ::-1]),  # left to right
    (transposed, lambda images: np.swapaxes(images, 1, 2)),  # over the main diagonal
])
def test_the_mirrors_flip_half_the_images_and_swap_their_queries(augment, mirror_image):
    rng = np.random.default_rng(1)
    pairs = LabeledPairs(rng.integers(0, 255, (200, 8, 8, 3), dtype=np.uint8), np.arange(200) % 3,
                         np.arange(200) % 2 == 0)
    out = augment(pairs, np.random.default_rng(2), query_mirror=(1, 0, 2))
    flipped = np.array([not np.array_equal(a, b) for a, b in zip(pairs.images, out.images)])
    assert 70 < flipped.sum() < 130 and np.array_equal(out.labels, pairs.labels)
    assert np.array_equal(out.images[flipped], mirror_image(pairs.images[flipped]))
    assert np.array_equal(out.query_ids[flipped], np.array([1, 0, 2])[pairs.query_ids[flipped]])
    assert np.array_equal(out.query_ids[~flipped], pairs.query_ids[~flipped])


def test_base_rate_accuracy_answers_each_query_with_its_training_majority():
    train = LabeledPairs(np.zeros((7, 2, 2, 3), np.uint8), np.array([0, 0, 0, 1, 1, 2, 2]),
                         np.array([True, True, False, False, False, True, False]))
    # majority: 0 True, 1 False, 2 a tie (False), 3 absent (False)
    val = LabeledPairs(np.zeros((5, 2, 2, 3), np.uint8), np.array([0, 0, 1, 2, 3]),
                       np.array([True, False, False, True, False]))
    assert base_rate_accuracy(train, val) == 3 / 5


def test_patience_from_the_base_rates_lets_a_slow_fit_leave_the_plateau():
    """A query whose answer only a small patch of the image gives: with lr 1e-4 the fit sits on
    the base rates longer than a patience of 3 epochs; counted from the first epoch above them it
    learns the patch."""
    rng = np.random.default_rng(0)
    n = 400
    on = rng.random(n) < 0.25
    images = rng.integers(0, 60, (n, 12, 12, 3)).astype(np.uint8)
    images[on, 5:7, 5:7] = 200
    pairs = LabeledPairs(images, np.zeros(n, np.int64), on)
    accuracy = {}
    for start in PATIENCE_FROM:
        torch.manual_seed(0)
        model = ConditionClassifier(ClassifierConfig(vocab_size=1, image_size=12))
        cfg = SupervisedConfig(epochs=60, patience=3, patience_from=start)
        accuracy[start] = fit_supervised(model, pairs, cfg, np.random.default_rng(0), "fp32")
    assert accuracy["start"].val_accuracy <= 0.8 and accuracy["start"].epochs_run < 10
    assert accuracy["above-base-rate"].val_accuracy >= 0.95


def test_frozenlakes_tree_gets_the_transpose_as_query_ids():
    spec = TreeSpec.load(default_tree("frozenlake-8x8"))
    table = with_query_mirror(TrainArgs(task="frozenlake-8x8", sup_augment="transpose").resolved(),
                              spec).supervised.query_mirror
    right = spec.vocabulary.index("Does moving RIGHT lead to a non-hole tile?")
    down = spec.vocabulary.index("Does moving DOWN lead to a non-hole tile?")
    assert (table[right], table[down]) == (down, right) and sorted(table) == list(range(len(spec.vocabulary)))
    with pytest.raises(ValueError, match="--sup-augment transpose needs the task's mirror queries .*main-diagonal"):
        TrainArgs(task="babyai-goto", sup_augment="transpose").resolved()


def block_pairs(n: int, query: int, rng) -> LabeledPairs:
    """A bright block in the left or right half of a dark image; query 0 asks "left?", 1 "right?"."""
    left = rng.random(n) < 0.5
    images = np.full((n, 12, 12, 3), 20, np.uint8)
    for i, row in enumerate(rng.integers(0, 9, n)):
        column = rng.integers(0, 3) if left[i] else rng.integers(7, 10)  # the mirror images of the left ones
        images[i, row:row + 3, column:column + 3] = 220
    return LabeledPairs(images, np.full(n, query), left if query == 0 else ~left)


@pytest.mark.parametrize("augment, accuracy", [("mirror", (0.95, 1.0)), ("none", (0.0, 0.6))])
def test_mirror_teaches_the_right_query_from_left_labels_alone(augment, accuracy):
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    model = ConditionClassifier(ClassifierConfig(vocab_size=2, image_size=12))
    cfg = SupervisedConfig(epochs=20, patience=20, lr=1e-3, augment=augment,
                           query_mirror=(1, 0) if augment == "mirror" else None)
    fit_supervised(model, block_pairs(240, query=0, rng=rng), cfg, np.random.default_rng(0), "fp32")
    _, right = evaluate_pairs(model, block_pairs(200, query=1, rng=rng), "fp32")  # never labelled
    assert accuracy[0] <= right <= accuracy[1]


def test_fit_with_the_options_learns_a_separable_query():
    # the label is whether the image is bright: all options still fit it
    rng = np.random.default_rng(0)
    bright = rng.random(120) < 0.2  # a rare answer
    images = np.where(bright[:, None, None, None], 200, 20).astype(np.uint8) * np.ones((120, 12, 12, 3), np.uint8)
    pairs = LabeledPairs(images, np.zeros(120, np.int64), bright)
    torch.manual_seed(0)
    model = ConditionClassifier(ClassifierConfig(vocab_size=1, image_size=12))
    cfg = SupervisedConfig(epochs=15, patience=15, lr=1e-3, class_weight="balanced", augment="rot90")
    result = fit_supervised(model, pairs, cfg, np.random.default_rng(0), "fp32")
    assert result.val_accuracy == 1.0


def test_the_options_are_validated_and_resolved():
    cfg = TrainArgs(task="babyai-pickup", method="bc", bc_labels="all", sup_class_weight="balanced",
                    sup_augment="rot90").resolved()
    assert (cfg.bc_labels, cfg.supervised.class_weight, cfg.supervised.augment) == ("all", "balanced", "rot90")
    default = TrainArgs(task="babyai-pickup").resolved()
    assert (default.bc_labels, default.supervised.class_weight, default.supervised.augment) == ("visited", "none", "none")
    with pytest.raises(ValueError, match="changes the answers of frozenlake-4x4"):
        TrainArgs(task="frozenlake-4x4", sup_augment="rot90").resolved()
    with pytest.raises(ValueError, match="--sup-augment mirror needs the task's mirror queries"):
        TrainArgs(task="frozenlake-4x4", sup_augment="mirror").resolved()
    with pytest.raises(ValueError, match="bc_labels"):
        TrainArgs(task="numberline", bc_labels="some").resolved()
    with pytest.raises(ValueError, match="sup_patience_from must be one of"):
        TrainArgs(task="numberline", sup_patience_from="never").resolved()
    assert TrainArgs(task="numberline", sup_patience_from="above-base-rate").resolved().supervised.patience_from == \
        "above-base-rate"
    with pytest.raises(ValueError, match="--bc-explore is a probability from 0 to below 1, got 1.0"):
        TrainArgs(task="numberline", bc_explore=1.0).resolved()
    with pytest.raises(ValueError, match="--bc-unvisited is a probability from 0 to 1, got 1.5"):
        TrainArgs(task="numberline", bc_unvisited=1.5).resolved()
    with pytest.raises(ValueError, match="give one of them"):
        TrainArgs(task="numberline", bc_unvisited=0.2, bc_labels="all").resolved()


def test_cerl_train_with_the_dihedral_augmentation_records_the_mirror(tmp_path):
    import json

    from click.testing import CliRunner

    from training.cli import main

    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["--env", "babyai-goto", "--method", "bc", "--budget", "40", "--image-size", "16",
                                       "--sup-epochs", "2", "--eval-episodes", "2", "--sup-augment", "dihedral",
                                       "--bc-explore", "0.2", "--bc-unvisited", "0.1", "--precision", "fp32", "--quiet", "--no-tensorboard",
                                       "--out", str(out)])
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    spec = TreeSpec.load(default_tree("babyai-goto"))
    assert config["supervised"]["augment"] == "dihedral" and config["bc_explore"] == 0.2
    assert config["bc_unvisited"] == 0.1
    assert config["supervised"]["query_mirror"][spec.vocabulary.index(TARGET_LEFT)] == spec.vocabulary.index(TARGET_RIGHT)
