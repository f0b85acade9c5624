"""Table 3's convolutions on each distinct 9x9 window once (``training.receptive_fields``) give the
plain encoder's features and gradients, find every window exactly, and step aside where they do
not pay or a hash collides."""

import numpy as np
import pytest
import torch

from training import receptive_fields
from training.model import ClassifierConfig, ConditionClassifier
from training.precision import prepare_model
from training.rollout import make_vector_env

ENCODE_TABLE3 = receptive_fields.encode_table3


def lake_frames(size: int, steps: int = 12, seed: int = 0) -> torch.Tensor:
    """Distinct FrozenLake 4x4 frames of random walks (random maps), uint8 [n, size, size, 3]."""
    env = make_vector_env("frozenlake-4x4", 8, size)
    obs, _ = env.reset(seed=seed)
    frames, rng = [obs], np.random.default_rng(seed)
    for _ in range(steps):
        obs, *_ = env.step(rng.integers(0, 4, size=8))
        frames.append(obs)
    env.close()
    flat = np.concatenate(frames)
    return torch.from_numpy(np.unique(flat.reshape(len(flat), -1), axis=0).reshape(-1, size, size, 3))


def mosaic(n: int, cells: int, cell: int, palette: int, seed: int) -> torch.Tensor:
    """Images tiled from ``palette`` random ``cell`` x ``cell`` tiles; side ``cells * cell`` (uneven
    against the first convolution's stride 3 where ``cell`` is not a multiple of it)."""
    rng = np.random.default_rng(seed)
    tiles = rng.integers(0, 256, size=(palette, cell, cell, 3), dtype=np.uint8)
    layout = rng.integers(0, palette, size=(n, cells, cells))
    images = tiles[layout].transpose(0, 1, 3, 2, 4, 5).reshape(n, cells * cell, cells * cell, 3)
    return torch.from_numpy(np.ascontiguousarray(images))


def all_windows(images: torch.Tensor) -> torch.Tensor:
    return images.permute(0, 3, 1, 2).unfold(2, 9, 3).unfold(3, 9, 3).permute(0, 2, 3, 1, 4, 5).reshape(-1, 3, 9, 9)


@pytest.mark.parametrize("images", [lake_frames(64), lake_frames(28), mosaic(40, 5, 7, 3, 1), mosaic(60, 2, 6, 2, 2),
                                    mosaic(5, 1, 9, 1, 3)], ids=["lake64", "lake28", "mosaic35", "mosaic12", "one-window"])
def test_the_distinct_windows_rebuild_every_window_exactly(images):
    windows, ids = receptive_fields.distinct_windows(images)
    side = (images.shape[1] - 3) // 3 - 1
    assert ids.shape == (images.shape[0], side, side)
    assert torch.equal(windows[ids.reshape(-1)], all_windows(images))
    assert len(torch.unique(windows.reshape(len(windows), -1), dim=0)) == len(windows)  # each once
    assert len(windows) < ids.numel()


def plain_and_windowed(config: ClassifierConfig) -> tuple[ConditionClassifier, ConditionClassifier]:
    torch.manual_seed(0)
    plain = ConditionClassifier(config)
    windowed = prepare_model(ConditionClassifier(config))
    windowed.load_state_dict(plain.state_dict())
    return plain, windowed


def loss_and_grads(model: ConditionClassifier, images: torch.Tensor):
    model.zero_grad()
    logits, values = model.logits_and_value(images)
    loss = logits.log_softmax(-1)[..., 1].sum() + values.square().sum()
    loss.backward()
    return logits.detach(), {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("images", [lake_frames(64), mosaic(40, 5, 7, 3, 1)], ids=["lake64", "mosaic35"])
def test_the_windowed_encoder_gives_the_plain_logits_and_gradients(images, monkeypatch):
    plain, windowed = plain_and_windowed(ClassifierConfig(vocab_size=5, image_size=images.shape[1]))
    calls = []

    def counted(*args):
        calls.append(1)
        return ENCODE_TABLE3(*args)

    monkeypatch.setattr(receptive_fields, "encode_table3", counted)
    logits, grads = loss_and_grads(windowed, images)
    assert calls and not plain.distinct_windows
    expected, expected_grads = loss_and_grads(plain, images)
    torch.testing.assert_close(logits, expected, rtol=1e-5, atol=1e-6)
    assert grads.keys() == expected_grads.keys()
    for name, grad in grads.items():
        scale = expected_grads[name].abs().max().item()
        torch.testing.assert_close(grad, expected_grads[name], rtol=1e-4, atol=1e-5 * max(scale, 1e-3), msg=name)


def test_windows_that_do_not_repeat_enough_fall_back_to_the_plain_encoder():
    noise = torch.from_numpy(np.random.default_rng(0).integers(0, 256, size=(6, 32, 32, 3), dtype=np.uint8))
    plain, windowed = plain_and_windowed(ClassifierConfig(vocab_size=3, image_size=32))
    assert receptive_fields.encode_table3(windowed.image_encoder, noise) is None
    torch.testing.assert_close(windowed(noise), plain(noise), rtol=0, atol=0)


def test_a_cell_hash_collision_is_caught_and_falls_back(monkeypatch):
    images = mosaic(10, 4, 6, 3, 4)
    monkeypatch.setattr(receptive_fields, "_CELL_HASH", torch.zeros(4, dtype=torch.int64))  # every cell collides
    assert receptive_fields.distinct_windows(images) is None
    plain, windowed = plain_and_windowed(ClassifierConfig(vocab_size=3, image_size=24))
    torch.testing.assert_close(windowed(images), plain(images), rtol=0, atol=0)


def test_only_trained_table3_models_on_uint8_images_take_the_windows(monkeypatch):
    calls = []
    monkeypatch.setattr(receptive_fields, "encode_table3", lambda *a: calls.append(1))
    images = mosaic(4, 4, 6, 2, 5)
    assert not ConditionClassifier(ClassifierConfig(vocab_size=2, image_size=24)).distinct_windows  # loaded, exported
    pooled = prepare_model(ConditionClassifier(ClassifierConfig(vocab_size=2, image_size=24, image_encoder="pooled")))
    pooled(images)
    table3 = prepare_model(ConditionClassifier(ClassifierConfig(vocab_size=2, image_size=24)))
    table3.encode_images(images.float())  # float input: the plain encoder
    assert calls == []
    table3(images)
    assert calls == [1]
    monkeypatch.setenv("CERL_DISTINCT_WINDOWS", "0")  # whole images, for reproducing older runs' digits
    prepare_model(table3)(images)
    assert calls == [1] and not table3.distinct_windows


@pytest.mark.filterwarnings("ignore:`torch.jit.trace")
def test_a_traced_graph_keeps_the_plain_encoder():
    images = mosaic(4, 4, 6, 2, 6)
    _, windowed = plain_and_windowed(ClassifierConfig(vocab_size=2, image_size=24))
    traced = torch.jit.trace(windowed, images)
    assert "unique" not in str(traced.inlined_graph)
    torch.testing.assert_close(traced(mosaic(3, 4, 6, 5, 7)), windowed(mosaic(3, 4, 6, 5, 7)), rtol=1e-5, atol=1e-6)


def test_the_windowed_gradients_are_the_same_on_every_run():
    images = lake_frames(64, steps=30)
    _, windowed = plain_and_windowed(ClassifierConfig(vocab_size=4, image_size=64))
    _, first = loss_and_grads(windowed, images)
    for _ in range(3):
        _, again = loss_and_grads(windowed, images)
        assert all(torch.equal(first[name], again[name]) for name in first)


def test_the_benchmark_script_runs_both_variants_to_the_same_weights():
    import importlib.util
    import re
    from pathlib import Path

    from click.testing import CliRunner

    path = Path(__file__).resolve().parents[2] / "examples" / "bench_distinct_windows.py"
    spec = importlib.util.spec_from_file_location("bench_distinct_windows", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    result = CliRunner().invoke(bench.main, ["--batch", "24", "--image-size", "32", "--rounds", "1", "--steps", "1"])
    assert result.exit_code == 0, result.output
    assert re.search(r"round 1: whole images [\d.]+ s, windows [\d.]+ s per step, ratio [\d.]+x", result.output)
    assert "24 frames of frozenlake-4x4 at 32x32: distinct windows" in result.output
    assert float(re.search(r"largest weight difference after the same 2 steps: (\S+)", result.output)[1]) < 1e-5


def test_the_windows_run_under_bf16_autocast_as_training_does_on_bf16_cpus():
    images = lake_frames(64)
    plain, windowed = plain_and_windowed(ClassifierConfig(vocab_size=4, image_size=64))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        expected, _ = plain.logits_and_value(images)
        logits, values = windowed.logits_and_value(images)
        (logits.float().sum() + values.float().sum()).backward()
    assert logits.dtype == torch.bfloat16
    torch.testing.assert_close(logits.float(), expected.float(), rtol=2e-2, atol=2e-3)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in windowed.image_encoder.parameters())
