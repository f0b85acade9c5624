"""The area resize (training = deployment) and recorded frames on disk (cerl_deploy.frames)."""

import json

import numpy as np
import pytest
from PIL import Image

from cerl_deploy.errors import CerlError
from cerl_deploy.frames import resize_batch, resize_frames, resize_image
from cerl_deploy.tasks.recorded_frames import load_frames


def test_area_resize_known_answers():
    frame = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(4, 4, 3)
    blocks = frame.reshape(2, 2, 2, 2, 3).astype(float).mean(axis=(1, 3))
    np.testing.assert_array_equal(resize_image(frame, 2), np.floor(blocks + 0.5).astype(np.uint8))
    assert (resize_image(frame, 4) == frame).all()
    # 3 -> 2: output pixel 0 is input 0 plus half of input 1, over 1.5 pixels
    row = np.array([[[0, 0, 0], [90, 90, 90], [180, 180, 180]]], np.uint8).repeat(3, axis=0)
    assert resize_image(row, 2)[0, :, 0].tolist() == [30, 150]
    # upscaling repeats pixels; a constant frame stays constant at any size
    assert (resize_image(np.full((5, 7, 3), 77, np.uint8), 13) == 77).all()
    assert resize_image(np.zeros((1, 1, 3), np.uint8) + 9, 4).shape == (4, 4, 3)


def test_resize_is_deterministic_and_batched():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 37, 53, 3), dtype=np.uint8)
    batch = resize_batch(frames, 16)
    for frame, out in zip(frames, batch):
        np.testing.assert_array_equal(resize_image(frame, 16), out)
    np.testing.assert_array_equal(resize_frames(frames, 16), batch)
    assert resize_frames(frames, 16, "none") is frames
    with pytest.raises(CerlError, match="unknown resize policy 'bicubic'"):
        resize_frames(frames, 16, "bicubic")


# --- recorded frames --------------------------------------------------------------------------------
def write_pngs(folder, sizes):
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i, (h, w) in enumerate(sizes):
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(folder / f"f{i}.png")
    return folder


def test_folder_with_context(tmp_path):
    folder = write_pngs(tmp_path / "frames", [(20, 30), (20, 30), (10, 10)])
    (folder / "frames.jsonl").write_text(json.dumps({"file": "f1.png", "text": "door open"}) + "\n\n")
    frames = load_frames(folder, 8)
    assert frames.names == ["f0.png", "f1.png", "f2.png"] and frames.texts == ["", "door open", ""]
    assert frames.images.shape == (3, 8, 8, 3)
    original = np.asarray(Image.open(folder / "f0.png"))
    np.testing.assert_array_equal(frames.images[0], resize_image(original, 8))


def test_npz_frames(tmp_path):
    images = np.random.default_rng(0).integers(0, 256, (4, 6, 6, 3), dtype=np.uint8)
    np.savez(tmp_path / "f.npz", images=images, names=np.array(["a", "b", "c", "d"]), texts=np.array(["1", "2", "3", "4"]))
    frames = load_frames(tmp_path / "f.npz", None)
    assert frames.names == ["a", "b", "c", "d"] and frames.texts[2] == "3"
    np.testing.assert_array_equal(frames.images, images)


def test_bad_frames_are_one_line(tmp_path):
    folder = write_pngs(tmp_path / "mixed", [(20, 30), (10, 10)])
    with pytest.raises(CerlError, match="frame f1.png is 10x10, the first is 30x20; give --image-size"):
        load_frames(folder, None)
    (folder / "broken.png").write_bytes(b"not a png")
    with pytest.raises(CerlError, match="broken.png: cannot decode the image"):
        load_frames(folder, 8)
    (folder / "broken.png").unlink()
    (folder / "frames.jsonl").write_text('{"file": "nope.png", "text": ""}\n')
    with pytest.raises(CerlError, match="frames.jsonl:1: \\$.file: no frame 'nope.png'"):
        load_frames(folder, 8)
    np.savez(tmp_path / "bad.npz", images=np.zeros((2, 4, 4), np.float32))
    with pytest.raises(CerlError, match="images: expected uint8 \\[N, H, W, 3\\]"):
        load_frames(tmp_path / "bad.npz", 8)
    with pytest.raises(CerlError, match="no such folder"):
        load_frames(tmp_path / "missing", 8)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CerlError, match="no frames"):
        load_frames(tmp_path / "empty", 8)
