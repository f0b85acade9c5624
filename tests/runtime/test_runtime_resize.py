"""Frames of another size at deployment: Runtime(resize="area") applies the training-side resize."""

import numpy as np
import pytest

from cerl_deploy.condition_model import ImageError
from cerl_deploy.frames import resize_batch
from cerl_deploy.runtime import Runtime
from cerl_deploy.tree import TreeSpec
from tests.helpers.trees import TREES
from tests.helpers.toy_onnx import write_toy_model


def test_runtime_resizes_frames_of_any_size_as_training_does(tmp_path):
    spec = TreeSpec.load(TREES / "frozenlake.json")
    path = write_toy_model(tmp_path / "m.onnx", list(spec.vocabulary), 16, seed=1)
    camera = np.random.default_rng(1).integers(0, 256, (3, 48, 64, 3), dtype=np.uint8)
    strict = Runtime.from_files(tree=spec, model=path)
    with pytest.raises(ImageError, match="shape \\(48, 64, 3\\)"):
        strict.step(camera[0])
    rt = Runtime.from_files(tree=spec, model=path, resize="area")
    trained = resize_batch(camera, 16)  # what training fed the model (custom envs, recorded frames)
    np.testing.assert_array_equal(rt.probs(camera), strict.probs(trained))
    assert rt.step(camera[0]).trace == strict.step(trained[0]).trace
    assert rt.act_batch(camera) == strict.act_batch(trained)
    assert rt.fork(mode="lazy").act(camera[1]) == strict.act(trained[1])
    with pytest.raises(ImageError, match="dtype float32"):
        rt.step(camera[0].astype(np.float32))
