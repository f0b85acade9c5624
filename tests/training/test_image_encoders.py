"""The classifier's two image encoders: Table 3's (the default) and the translation-invariant one."""

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from training.checkpoint import Checkpoint
from training.cli import main
from training.config import TrainArgs
from training.model import (IMAGE_ENCODERS, MIN_IMAGE_SIZE, ClassifierConfig, ConditionClassifier,
                            deployed_parameter_count)


HEADS = 8 * 32 + 32 * 32 + 32 + 96 * 64 + 64 + 64 * 2 + 2
"""The query embedding and projection and the actor, for a vocabulary of 8: the same for both encoders."""


def _model(encoder: str, image_size: int = 64, seed: int = 0) -> ConditionClassifier:
    torch.manual_seed(seed)
    return ConditionClassifier(ClassifierConfig(vocab_size=8, image_size=image_size, image_encoder=encoder)).eval()


def _blob_at(row: int, col: int, size: int = 64) -> torch.Tensor:
    """A black image with one 8x8 patterned square at (row, col): an agent on an empty lake."""
    image = np.zeros((1, size, size, 3), dtype=np.uint8)
    rng = np.random.default_rng(7)
    image[0, row:row + 8, col:col + 8] = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    return torch.from_numpy(image)


def test_the_default_is_table_3_and_its_weights_are_the_papers():
    default = TrainArgs(task="numberline").resolved().image_encoder
    assert ClassifierConfig(vocab_size=8).image_encoder == "table3" == default
    # Conv(3,64,k3,s3) + Conv(64,64,k3) + Linear(64*19*19, 64) at 64x64, then the query and actor layers
    conv = (3 * 9 * 64 + 64) + (64 * 9 * 64 + 64)
    assert deployed_parameter_count(_model("table3")) == conv + 64 * 19 * 19 * 64 + 64 + HEADS == 1_525_090


@pytest.mark.parametrize("size", [MIN_IMAGE_SIZE, 16, 64, 128])
def test_pooled_weights_do_not_grow_with_the_image(size):
    pooled = _model("pooled", size)
    convs = (3 * 9 * 32 + 32) + (32 * 9 * 64 + 64) + 2 * (64 * 9 * 64 + 64)
    assert deployed_parameter_count(pooled) == convs + 128 * 64 + 64 + HEADS == 109_154
    images = torch.randint(0, 256, (3, size, size, 3), dtype=torch.uint8)
    assert pooled(images).shape == (3, 8, 2)


def test_pooled_features_do_not_depend_on_where_a_thing_stands():
    # Shifts by a multiple of the encoder's total stride (3 * 2) inside the image: the same
    # feature map, moved, so the same maximum and mean; Table 3's flattened features move with it.
    places = [(12, 12), (12 + 12, 12 + 6), (12 + 24, 12 + 30)]
    for encoder, same in (("pooled", True), ("table3", False)):
        model = _model(encoder)
        with torch.no_grad():
            features = [model.encode_images(_blob_at(r, c)) for r, c in places]
            empty = model.encode_images(torch.zeros_like(_blob_at(0, 0)))
        assert float((features[0] - empty).abs().max()) > 1e-3  # the blob is seen at all
        diffs = [float((f - features[0]).abs().max()) for f in features[1:]]
        assert all(d < 1e-5 for d in diffs) if same else all(d > 1e-3 for d in diffs), (encoder, diffs)


def test_the_encoder_is_checked_and_kept_in_the_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="image_encoder must be one of"):
        ClassifierConfig(vocab_size=8, image_encoder="resnet")
    with pytest.raises(ValueError, match="image_encoder must be one of"):
        TrainArgs(task="numberline", image_encoder="resnet").resolved()
    with pytest.raises(ValueError, match="image_size must be an integer from 9"):
        ClassifierConfig(vocab_size=8, image_size=MIN_IMAGE_SIZE - 1)  # Table 3's encoder needs 9
    assert set(IMAGE_ENCODERS) == {"table3", "pooled"}


def test_a_pooled_run_trains_resumes_and_loads_with_its_encoder(tmp_path):
    from tests.training.test_train_cli import TINY

    args = ["--out", str(tmp_path / "run"), *TINY, "--env", "frozenlake-4x4", "--method", "cerl", "--budget", "30",
            "--iterations", "1", "--image-encoder", "pooled"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "run" / "config.json").read_text())["image_encoder"] == "pooled"
    ckpt = Checkpoint.load(tmp_path / "run" / "model.pt")
    assert ckpt.model.config.image_encoder == "pooled" and ckpt.model.config.image_size == 16
    other = CliRunner().invoke(main, [*args[:-1], "table3", "--resume"])
    assert other.exit_code == 2 and "different settings (image_encoder)" in other.output


def test_a_folder_written_before_the_option_resumes_as_table_3():
    from training.train import changed_settings

    table3 = json.loads(json.dumps(TrainArgs(task="frozenlake-4x4").resolved().to_dict()))
    pooled = TrainArgs(task="frozenlake-4x4", image_encoder="pooled").resolved().to_dict()
    older = {k: v for k, v in table3.items() if k != "image_encoder"}
    assert changed_settings(older, table3) == [] and changed_settings(older, pooled) == ["image_encoder"]


@pytest.mark.parametrize("size", [MIN_IMAGE_SIZE, 10, 11, 64, 127])
def test_the_pool_covers_the_whole_feature_map(size):
    # its windows are sized from image_size: the maximum and the mean of every position, none left out
    encoder = _model("pooled", size).image_encoder
    x = torch.rand(2, 3, size, size)
    with torch.no_grad():
        fmap = encoder[:8](x)
        pooled = encoder[8](fmap)
    assert torch.allclose(pooled, torch.cat([fmap.amax(dim=(2, 3)), fmap.mean(dim=(2, 3))], dim=1), atol=1e-6)
