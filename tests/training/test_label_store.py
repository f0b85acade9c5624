"""The label store: round trips, deduplication, clear errors, and a writer killed mid-loop."""

import select
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from cerl_deploy.tasks import make_env
from cerl_deploy.errors import CerlError
from cerl_deploy.experts.base import ExpertAnswer, LabelRequest
from training.label_store import LabelStore, LabelStoreError

QUERIES = ("Is current position less than target?", "Is current position greater than target?")


def image(value, size=8):
    return np.full((size, size, 3), value, np.uint8)


def request(img, query="q", **kwargs):
    return LabelRequest(img, query, **kwargs)


@pytest.fixture
def store(tmp_path):
    with LabelStore.open(tmp_path / "labels.db") as s:
        yield s


def numberline_requests(steps=6, seed=3):
    """Requests for every tree query over a few NumberLine states (real 32x32 observations)."""
    env = make_env("numberline", image_size=32)
    obs, _ = env.reset(seed=seed)
    out = []
    for t in range(steps):
        out += [LabelRequest.from_env(env, obs, q, episode=0, step=t) for q in QUERIES]
        obs, _, terminated, truncated, _ = env.step(t % 2)
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + t + 1)
    return out


def test_dataset_round_trips_real_observations(store):
    requests = numberline_requests()
    answers = [ExpertAnswer(r.oracle(), raw=f"raw {i}") for i, r in enumerate(requests)]
    store.add_many(requests, answers, "oracle")
    images, queries, labels = store.dataset()
    distinct = {(store.image_key(r.image), r.query) for r in requests}
    assert images.dtype == np.uint8 and images.shape == (len(distinct), 32, 32, 3)
    assert labels.dtype == np.bool_
    expected = {(store.image_key(r.image), r.query): a.label for r, a in zip(requests, answers)}
    for img, query, label in zip(images, queries, labels):
        assert expected[(store.image_key(img), query)] == label
    first = next(store.iter_rows())
    assert np.array_equal(first.image, requests[0].image)
    assert (first.query, first.source, first.raw) == (requests[0].query, "oracle", "raw 0")
    assert (first.episode, first.step) == (0, 0) and first.context.startswith("Number line from 0 to 5.")
    assert all(row.image_key == store.image_key(row.image) for row in store.iter_rows())


def test_same_image_and_query_is_stored_once_and_first_label_wins(store):
    img = image(7)
    assert store.add(request(img), ExpertAnswer(True), "oracle") is True
    assert store.add(request(img.copy()), ExpertAnswer(False), "oracle") is True
    assert store.count() == 1 and store.lookup(img, "q", "oracle") is True
    store.add(request(img), ExpertAnswer(False), "vlm")  # another source is another label
    store.add(request(img, "other"), ExpertAnswer(False), "oracle")
    assert store.count() == 3 and store.count("oracle") == 2
    assert store.lookup(img, "q", "vlm") is False and store.lookup(image(8), "q", "oracle") is None


def test_a_frame_is_stored_once_for_all_its_queries(store):
    img = image(1)
    store.add_many([request(img, "a"), request(img, "b")], [ExpertAnswer(True)] * 2, "oracle")
    with sqlite3.connect(store.path) as db:
        assert db.execute("SELECT COUNT(*) FROM images").fetchone()[0] == 1
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # a file property


def test_image_key_depends_on_shape_and_bytes():
    flat = np.arange(48, dtype=np.uint8)
    assert LabelStore.image_key(flat.reshape(4, 4, 3)) != LabelStore.image_key(flat.reshape(2, 8, 3))
    assert LabelStore.image_key(image(1)) == LabelStore.image_key(image(1).copy())
    assert LabelStore.image_key(image(1)) != LabelStore.image_key(image(2))
    with pytest.raises(CerlError, match="uint8 HxWx3"):
        LabelStore.image_key(np.zeros((4, 4, 3), np.float32))


def test_dataset_needs_one_image_shape(store):
    assert store.dataset()[0].shape == (0, 0, 0, 3)
    store.add(request(image(0, 8)), ExpertAnswer(True), "a")
    store.add(request(image(0, 16)), ExpertAnswer(True), "b")
    assert store.dataset("a")[0].shape == (1, 8, 8, 3)
    with pytest.raises(LabelStoreError, match="one label store per image size"):
        store.dataset()


def test_not_a_label_store_is_one_clear_line(tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(LabelStoreError, match="not a label store") as err:
        LabelStore.open(junk)
    assert str(junk) in str(err.value) and "\n" not in str(err.value)

    other = tmp_path / "other.db"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE users (name TEXT)")
    with pytest.raises(LabelStoreError, match="another schema"):
        LabelStore.open(other)

    with pytest.raises(LabelStoreError, match="cannot open"):
        LabelStore.open(tmp_path)  # a directory

    newer = tmp_path / "newer.db"
    LabelStore.open(newer).close()
    with sqlite3.connect(newer) as db:
        db.execute("UPDATE meta SET value = '99' WHERE key = 'format_version'")
    with pytest.raises(LabelStoreError, match="version 99"):
        LabelStore.open(newer)


WRITER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from cerl_deploy.experts.base import ExpertAnswer, LabelRequest
    from training.label_store import LabelStore

    store = LabelStore.open(sys.argv[1])
    img = np.zeros((16, 16, 3), np.uint8)
    i = 0
    while True:
        img.flat[:8] = np.frombuffer(i.to_bytes(8, "little"), np.uint8)
        store.add(LabelRequest(img, f"query {i % 5}"), ExpertAnswer(i % 3 == 0, raw=str(i)), "oracle")
        i += 1
        print(i, flush=True)  # only after add() returned, i.e. after COMMIT
    """
)


def read_count(stream, deadline):
    """The last committed count the writer reported before ``deadline`` (blocking at most until then)."""
    ready, _, _ = select.select([stream], [], [], max(0.0, deadline - time.monotonic()))
    if not ready:
        raise AssertionError("the writer reported nothing in time")
    line = stream.readline()
    if not line:
        raise AssertionError("the writer exited early")
    return int(line)


def test_labels_survive_a_killed_writer_and_readers_see_commits(tmp_path):
    path = tmp_path / "labels.db"
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    reported, deadline = 0, time.monotonic() + 20
    try:
        reported = read_count(writer.stdout, deadline)  # the store exists once the first label is in
        with LabelStore.open(path) as reader:  # concurrent reader while the writer commits (WAL)
            while reported < 150:
                reported = read_count(writer.stdout, deadline)
                if reported % 50 == 0:
                    assert reader.count() >= reported
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait(5)
    # Lines already printed but unread also count as committed.
    reported = max([reported] + [int(line) for line in writer.stdout.read().split()])
    writer.stdout.close()
    assert writer.returncode == -signal.SIGKILL
    with LabelStore.open(path) as store:
        assert store.integrity_check() == "ok"
        assert store.count() >= reported
        rows = {row.raw: row for row in store.iter_rows()}
        for i in range(reported):
            assert rows[str(i)].label == (i % 3 == 0) and rows[str(i)].query == f"query {i % 5}"
