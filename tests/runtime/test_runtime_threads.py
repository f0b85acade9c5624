"""One Runtime shared by 8 threads, in every mode, gives the single-threaded answers: no errors, no
wrong action, no mixed-up trace (each thread ticks its own executor; the cache is shared)."""

import sys
import threading

import numpy as np
import pytest

from cerl_deploy.runtime import Runtime
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from tests.helpers.toy_onnx import toy_model

SIDE = 16
CONFIGS = [dict(mode="fused"), dict(mode="fused", cache=False), dict(mode="fused", profile_nodes=True),
           dict(mode="lazy"), dict(mode="lazy", profile_nodes=True)]


@pytest.fixture(scope="module")
def frames():
    return np.random.default_rng(7).integers(0, 256, (64, SIDE, SIDE, 3), dtype=np.uint8)


@pytest.fixture
def fast_switching():
    before = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible: races show up at once
    yield
    sys.setswitchinterval(before)


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: "-".join(f"{k}={v}" for k, v in c.items()))
def test_a_runtime_shared_by_8_threads_gives_the_single_threaded_answers(frames, fast_switching, config):
    spec = TreeSpec.load(TREES / "frozenlake.json")
    from cerl_deploy.condition_model import ConditionModel

    model = ConditionModel.load(toy_model(spec.vocabulary, SIDE, seed=3, scale=40.0).SerializeToString())
    reference = Runtime(spec, model, **config)
    expected = [reference.step(f) for f in frames]
    assert len({d.action for d in expected}) > 1  # the frames do lead to different actions
    shared = Runtime(spec, model, **config)
    errors, wrong = [], []
    start = threading.Barrier(8)

    def worker(offset: int) -> None:
        try:
            start.wait()
            for round_ in range(6):
                for i in range(len(frames)):
                    j = (i * 7 + offset + round_) % len(frames)
                    got = shared.step(frames[j])
                    if got.action != expected[j].action or got.trace.visits != expected[j].trace.visits:
                        wrong.append((j, got.action, expected[j].action))
                if shared.act_batch(frames[offset::8]) != [d.action for d in expected[offset::8]]:
                    wrong.append(("batch", offset))
        except Exception as exc:  # noqa: BLE001 - collected, then asserted empty
            errors.append(repr(exc))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors and not wrong, (errors[:3], wrong[:3])
