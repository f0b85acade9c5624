"""onnxruntime execution providers: SessionSettings(provider=...), Runtime.load(provider=...), --provider."""

import numpy as np
import onnxruntime as ort
import pytest
from click.testing import CliRunner

from cerl_deploy.cli.bench import main as bench_main
from cerl_deploy.cli.run import main as run_main
from cerl_deploy.condition_model import PROVIDERS, ConditionModel, ProviderError, SessionSettings
from cerl_deploy.errors import CerlError
from cerl_deploy.runtime import Runtime
from cerl_deploy.tree import TreeSpec
from tests.helpers.toy_onnx import toy_probs, toy_weights, write_toy_model
from tests.helpers.trees import TREES

SIDE = 16
HAS_CUDA_EP = "CUDAExecutionProvider" in ort.get_available_providers()
needs_cuda_ep = pytest.mark.skipif(not HAS_CUDA_EP, reason="needs onnxruntime-gpu and a CUDA GPU")
without_cuda_ep = pytest.mark.skipif(HAS_CUDA_EP, reason="checks the error of an onnxruntime without CUDA")


@pytest.fixture
def files(tmp_path):
    spec = TreeSpec.load(TREES / "frozenlake.json")
    return TREES / "frozenlake.json", write_toy_model(tmp_path / "m.onnx", spec.vocabulary, SIDE, task="frozenlake-4x4"), spec


def test_the_cpu_provider_is_the_default_and_computes_the_model(files):
    _, model_path, spec = files
    model = ConditionModel.load(model_path, settings=SessionSettings(provider="cpu"))
    assert model.session.get_providers() == ["CPUExecutionProvider"]
    assert ConditionModel.load(model_path).settings.execution_providers == PROVIDERS["cpu"]
    images = np.random.default_rng(0).integers(0, 256, (4, SIDE, SIDE, 3), dtype=np.uint8)
    w, b = toy_weights(len(spec.vocabulary))
    np.testing.assert_allclose(model.probs(images), toy_probs(images, w, b), atol=1e-6)


def test_explicit_providers_override_the_provider_and_unknown_names_are_refused():
    assert SessionSettings(provider="cuda", providers=("CPUExecutionProvider",)).execution_providers == ("CPUExecutionProvider",)
    assert SessionSettings(provider="cuda").describe()["providers"] == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(CerlError, match="unknown execution provider 'gpu'"):
        SessionSettings(provider="gpu")


@without_cuda_ep
def test_cuda_without_the_gpu_wheel_is_a_one_line_error_naming_the_wheel_and_the_available_providers(files):
    tree, model_path, _ = files
    for load in (lambda: ConditionModel.load(model_path, settings=SessionSettings(provider="cuda")),
                 lambda: Runtime.from_files(tree=tree, model=model_path, provider="cuda")):
        with pytest.raises(ProviderError) as info:
            load()
        message = str(info.value)
        assert "\n" not in message and "CUDAExecutionProvider is not available" in message
        assert "onnxruntime-gpu" in message and ", ".join(ort.get_available_providers()) in message


@without_cuda_ep
@pytest.mark.parametrize("cli, extra", [(run_main, ["--episodes", "1"]), (bench_main, ["--rounds", "1", "--frames", "4"])])
def test_provider_cuda_without_cuda_exits_2_with_one_line(files, cli, extra):
    tree, model_path, _ = files
    result = CliRunner().invoke(cli, ["--tree", str(tree), "--model", str(model_path), "--provider", "cuda", *extra])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "onnxruntime-gpu" in lines[0] and "available: " in lines[0], result.output


def test_provider_cpu_in_the_clis_runs(files):
    tree, model_path, _ = files
    result = CliRunner().invoke(run_main, ["--tree", str(tree), "--model", str(model_path), "--provider", "cpu",
                                           "--episodes", "2"])
    assert result.exit_code == 0, result.output


@needs_cuda_ep
def test_cuda_computes_what_the_cpu_computes(files):
    tree, model_path, _ = files
    images = np.random.default_rng(1).integers(0, 256, (8, SIDE, SIDE, 3), dtype=np.uint8)
    cuda = Runtime.from_files(tree=tree, model=model_path, provider="cuda")
    assert cuda.model.session.get_providers()[0] == "CUDAExecutionProvider"
    cpu = Runtime.from_files(tree=tree, model=model_path, provider="cpu")
    np.testing.assert_allclose(cuda.model.probs(images), cpu.model.probs(images), atol=1e-5)
