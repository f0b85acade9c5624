"""The area resize inside the exported graph (cerl-export --input-size): numpy resize + model == graph.

Every check compares the graph with :func:`cerl_deploy.frames.resize_batch`, the function training
and the Python runtime use, on random frames (every pixel value) and on real ones (FrozenLake
rendered at camera sizes, an own env's native frames): the resized frames must be identical
bytes, and p(true) identical (toy model) or within the export parity limit (the trained network).
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from cerl_deploy.condition_model import ConditionModel, ImageError, ModelError
from cerl_deploy.frames import GraphResize, resize_batch
from cerl_deploy.runtime import Runtime
from cerl_deploy.tree import TreeSpec
from exporters.resize_graph import RESIZED, camera_frames, embed_resize, with_resize
from tests.helpers.export_fixtures import FROZENLAKE_TREE, IMAGE_SIZE, shared_export
from tests.helpers.toy_onnx import toy_model, toy_probs, toy_weights

VOCAB = ["q0", "q1", "q2"]
SIZES = [(48, 64), (100, 100), (7, 9), (33, 16), (16, 16), (480, 640)]


def resized_by_graph(model: onnx.ModelProto, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(probs, the graph's resized frames) for ``frames``."""
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    probe.graph.output.append(helper.make_tensor_value_info(RESIZED, TensorProto.UINT8, None))
    probs, resized = ort.InferenceSession(probe.SerializeToString()).run(None, {"images": frames})
    return probs, resized


def real_camera_frames(side: int, count: int = 6) -> np.ndarray:
    """FrozenLake frames rendered at ``side`` x ``side`` (a camera of that resolution)."""
    from cerl_deploy.tasks import make_env

    env = make_env("frozenlake-4x4", image_size=side)
    frames = []
    obs, _ = env.reset(seed=3)
    for step in range(count):
        frames.append(obs)
        obs, _, done, truncated, _ = env.step(step % 4)
        if done or truncated:
            obs, _ = env.reset(seed=4 + step)
    env.close()
    return np.stack(frames)


@pytest.mark.parametrize("source", SIZES)
def test_graph_resize_is_the_numpy_resize_bit_for_bit(source):
    model = toy_model(VOCAB, 16, seed=2)
    wrapped = with_resize(model, source)
    onnx.checker.check_model(wrapped, full_check=True)
    frames = np.random.default_rng(sum(source)).integers(0, 256, (4, *source, 3), dtype=np.uint8)
    frames[0] = 255  # the extremes: no overflow past 255, no negative rounding
    frames[1] = 0
    probs, resized = resized_by_graph(wrapped, frames)
    expected = resize_batch(frames, 16)
    np.testing.assert_array_equal(resized, expected)
    plain = ort.InferenceSession(model.SerializeToString()).run(None, {"images": expected})[0]
    np.testing.assert_array_equal(probs, plain)  # the model's own nodes, on the same bytes
    np.testing.assert_allclose(probs, toy_probs(expected, *toy_weights(len(VOCAB), 2)), atol=1e-6)


@pytest.mark.parametrize("side", [100, 128, 40])
def test_graph_resize_on_real_frames(side):
    frames = real_camera_frames(side)
    wrapped = with_resize(toy_model(VOCAB, 32, seed=1), (side, side))
    _, resized = resized_by_graph(wrapped, frames)
    np.testing.assert_array_equal(resized, resize_batch(frames, 32))


def test_own_env_native_frames():
    from tests.helpers.own_envs import Corridor

    env = Corridor(length=5, side=15)
    frames = []
    env.reset(seed=0)
    for _ in range(4):
        frames.append(env.frame())
        env.step(1)
    frames = np.stack(frames)  # 15 x 30 frames, squeezed to 16 x 16
    _, resized = resized_by_graph(with_resize(toy_model(VOCAB, 16), (15, 30)), frames)
    np.testing.assert_array_equal(resized, resize_batch(frames, 16))


def test_metadata_and_runtime_feed_camera_frames_as_they_come(tmp_path):
    spec = TreeSpec.load(FROZENLAKE_TREE)
    plain = toy_model(list(spec.vocabulary), 16, seed=1)
    wrapped = with_resize(plain, (48, 64))
    meta = {p.key: p.value for p in wrapped.metadata_props}
    assert json.loads(meta["cerl.resize"]) == {"method": "area", "from": [48, 64], "to": [16, 16]}
    assert meta["cerl.image_size"] == "16" and meta["cerl.vocabulary"] == json.dumps(list(spec.vocabulary))
    path = tmp_path / "camera.onnx"
    onnx.save(wrapped, path)
    onnx.save(plain, tmp_path / "plain.onnx")
    model = ConditionModel.load(path)
    assert model.image_shape == (48, 64, 3) and model.image_size == 16
    assert model.graph_resize == GraphResize("area", (48, 64), (16, 16))
    assert model.metadata.to_dict()["resize"] == {"method": "area", "from": [48, 64], "to": [16, 16]}
    camera = np.random.default_rng(5).integers(0, 256, (5, 48, 64, 3), dtype=np.uint8)
    strict = Runtime.from_files(tree=spec, model=tmp_path / "plain.onnx")
    for resize in ("none", "area"):  # the numpy resize is skipped: the graph does it
        rt = Runtime.from_files(tree=spec, model=path, resize=resize)
        np.testing.assert_array_equal(rt.probs(camera), strict.probs(resize_batch(camera, 16)))
        assert rt.act_batch(camera) == strict.act_batch(resize_batch(camera, 16))
        with pytest.raises(ImageError, match=r"shape \(16, 16, 3\).*takes uint8 RGB images of shape \(48, 64, 3\)"):
            rt.step(camera[0, :16, :16])
    with pytest.raises(Exception, match="takes 48x64 camera frames"):
        model.frame_side()
    with pytest.raises(Exception, match="already resizes"):
        with_resize(wrapped, (48, 64))


@pytest.mark.parametrize("value, message", [
    ('{"method": "bilinear", "from": [4, 4], "to": [16, 16]}', "expected"),
    ('{"method": "area", "from": [4, 4], "to": [8, 8]}', "resizes to \\[8, 8\\], but cerl.image_size is 16"),
    ('{"method": "area", "from": [0, 4], "to": [16, 16]}', "'from' and 'to' must be"),
    ("not json", "not JSON"),
])
def test_bad_resize_metadata_is_one_line(tmp_path, value, message):
    wrapped = with_resize(toy_model(VOCAB, 16), (4, 4))
    helper.set_model_props(wrapped, {**{p.key: p.value for p in wrapped.metadata_props}, "cerl.resize": value})
    onnx.save(wrapped, tmp_path / "m.onnx")
    with pytest.raises(ModelError, match=message):
        ConditionModel.load(tmp_path / "m.onnx")


def test_trained_network_with_the_resize_matches_numpy_resize_and_torch(tmp_path_factory, tmp_path):
    from exporters.parity import check_parity

    ck, plain = shared_export(tmp_path_factory)
    frames = np.concatenate([real_camera_frames(50, 8), camera_frames(real_camera_frames(IMAGE_SIZE, 4), (50, 50),
                                                                        random=8)])
    embed_resize(plain, tmp_path / "camera.onnx", (50, 50), vocab_size=len(ck.vocabulary))
    report = check_parity(ck.model, tmp_path / "camera.onnx", frames, torch_images=resize_batch(frames, IMAGE_SIZE))
    assert report.passed and report.samples == 20, report.line()
    assert ConditionModel.load(tmp_path / "camera.onnx").image_shape == (50, 50, 3)


@pytest.mark.slow
def test_cli_input_size_fp32_int8_and_bundle(tmp_path):
    """cerl-export --input-size with --quantize int8 --bundle: both graphs resize, the bundle runs camera frames."""
    from click.testing import CliRunner

    from exporters.cli import main
    from tests.helpers.export_fixtures import make_checkpoint

    make_checkpoint().save(tmp_path / "model.pt")
    out = CliRunner().invoke(main, [str(tmp_path / "model.pt"), "--input-size", "40x56", "--quantize", "int8",
                                    "--min-agreement", "0", "--bundle", str(tmp_path / "b.cerl"), "--parity-samples",
                                    "24", "--calibration-samples", "24", "--bench-repeats", "0",
                                    "--json", str(tmp_path / "r.json")])
    assert out.exit_code == 0, out.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["resize"]["parity"]["passed"] and report["resize"]["from"] == [40, 56]
    assert "parity vs int8 model + numpy resize" in out.output and "identical 100.00%" in out.output
    for name in ("model.onnx", "model.int8.onnx"):
        assert ConditionModel.load(tmp_path / name).image_shape == (40, 56, 3)
    rt = Runtime.load(tmp_path / "b.cerl")
    assert rt.model.metadata.precision == "int8" and rt.probe_report.samples == 24
    from cerl_deploy.bundle import read_bundle

    assert read_bundle(tmp_path / "b.cerl").info["resize"] == {"method": "area", "from": [40, 56], "to": [32, 32]}
    camera = np.random.default_rng(0).integers(0, 256, (3, 40, 56, 3), dtype=np.uint8)
    plain8 = ConditionModel.load(tmp_path / "model.int8.onnx")
    assert rt.probs(camera).shape == (3, len(plain8.vocabulary))
