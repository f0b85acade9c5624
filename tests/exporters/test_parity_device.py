"""The export parity check's torch reference on a device (cerl-export --device)."""

from __future__ import annotations

import pytest
import torch
from click.testing import CliRunner

from exporters.cli import main
from exporters.parity import check_parity, torch_probs
from tests.helpers.export_fixtures import checkpoint_file, real_images, shared_export  # noqa: F401 (fixture)

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return shared_export(tmp_path_factory)


def test_device_cpu_is_the_default_parity_exactly(exported):
    ck, path = exported
    images = real_images(8)
    default, cpu = check_parity(ck.model, path, images), check_parity(ck.model, path, images, device="cpu")
    assert default == cpu and default.passed and cpu.torch_device == "cpu"
    assert "(cpu)" not in cpu.line()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error without a CUDA GPU")
def test_export_device_cuda_without_cuda_is_one_line_and_writes_nothing(checkpoint_file, tmp_path):  # noqa: F811
    out = tmp_path / "m.onnx"
    result = CliRunner().invoke(main, [str(checkpoint_file), "-o", str(out), "--device", "cuda"])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "--device cuda: CUDA is not available" in lines[0], result.output
    assert not out.exists()


@needs_cuda
def test_parity_on_cuda_passes_at_the_fp32_tolerance_and_leaves_the_model_on_the_cpu(exported):
    ck, path = exported
    images = real_images(16)
    report = check_parity(ck.model, path, images, device="cuda")
    assert report.passed, report.line()
    assert report.torch_device.startswith("cuda") and "(cuda" in report.line()
    assert all(p.device.type == "cpu" for p in ck.model.parameters())
    assert abs(torch_probs(ck.model, images, device="cuda") - torch_probs(ck.model, images)).max() <= 1e-5
