"""int8: static QDQ quantization of a small model keeps its decisions and its contract, on any CPU.

Figures that depend on the CPU's int8 kernels are not asserted against fp32 directly: the int8
model is compared with its own QDQ reference (every graph optimisation off, so QuantizeLinear ->
DequantizeLinear -> float Conv/Gemm, the same arithmetic everywhere), and that reference is
compared with fp32. Where a figure truly depends on the instruction set (the 16-bit saturation of
x86 kernels without VNNI), the test names the feature it needs and is skipped elsewhere.
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from tests.helpers.export_fixtures import IMAGE_SIZE, checkpoint_file, real_images, shared_export  # noqa: F401  (fixture)

from cerl_deploy.cpu import cpu_info, describe_cpu, has_int8_dot
from exporters.onnx_export import check_onnx, read_metadata
from exporters.parity import onnx_probs, session
from exporters.quantize import QuantConfig, evaluate_int8, op_histogram, quantize_int8, read_quantization

X86_WITHOUT_INT8_DOT = cpu_info()["machine"] in ("x86_64", "AMD64") and "avx2" in cpu_info()["features"] \
    and not has_int8_dot()


@pytest.fixture(scope="module")
def quantized(tmp_path_factory):
    ck, fp32 = shared_export(tmp_path_factory)
    out = tmp_path_factory.mktemp("int8") / "model.int8.onnx"
    quantize_int8(fp32, out, real_images(32, seed_base=940_000), image_size=IMAGE_SIZE,
                  vocab_size=len(ck.vocabulary))
    return ck, fp32, out


def held_out_probs(fp32, int8, count=48):
    """fp32, int8 (this CPU's kernels) and int8's QDQ reference on held-out frames."""
    held_out = real_images(count, seed_base=950_000)
    return (onnx_probs(session(fp32), held_out), onnx_probs(session(int8), held_out),
            onnx_probs(session(int8, optimize=False), held_out))


def test_int8_kernels_match_their_reference_on_this_cpu(quantized):
    # 7-bit weights (the default) cannot saturate the 16-bit sums of x86 kernels without VNNI, and
    # nothing saturates on VNNI, AMX or ARM: the integer kernels compute what the QDQ graph says.
    _, fp32, int8 = quantized
    _, p8, reference = held_out_probs(fp32, int8)
    assert ((p8 >= 0.5) == (reference >= 0.5)).mean() >= 0.99, describe_cpu()
    assert np.abs(p8 - reference).max() < 0.02, describe_cpu()


def test_int8_agrees_with_fp32(quantized):
    ck, fp32, int8 = quantized
    p32, p8, reference = held_out_probs(fp32, int8)
    assert p8.shape == p32.shape and p8.dtype == np.float32
    # the test head is deliberately steep (logit std 3): quantization itself flips a few pairs
    # (95.6% with 8-bit, 96.0% with 7-bit weights in the reference arithmetic, on 96 frames)
    assert ((reference >= 0.5) == (p32 >= 0.5)).mean() >= 0.93
    assert ((p8 >= 0.5) == (p32 >= 0.5)).mean() >= 0.93, describe_cpu()
    assert np.abs(p8 - p32).max() < 0.3


@pytest.mark.skipif(not X86_WITHOUT_INT8_DOT, reason="needs an x86 CPU with AVX2 and no VNNI/AMX (VPMADDUBSW saturation)")
def test_8bit_weights_saturate_without_vnni(quantized, tmp_path):
    # Why 7-bit weights are the default: on this CPU the u8s8 kernels saturate with 8-bit weights,
    # so the model no longer computes its own QDQ graph (measured 0.73 agreement with fp32 here).
    ck, fp32, default = quantized
    full = tmp_path / "full.onnx"
    quantize_int8(fp32, full, real_images(32, seed_base=940_000), config=QuantConfig(reduce_range=False))
    _, p8, reference = held_out_probs(fp32, full)
    assert ((p8 >= 0.5) == (reference >= 0.5)).mean() < 0.9, describe_cpu()
    _, q8, q_reference = held_out_probs(fp32, default)
    assert ((q8 >= 0.5) == (q_reference >= 0.5)).mean() >= 0.99


@pytest.mark.skipif(not has_int8_dot(), reason="needs an int8 dot product (AVX-512 VNNI, AVX-VNNI, AMX or ARM dotprod)")
def test_8bit_weights_are_exact_with_an_int8_dot_product(quantized, tmp_path):
    ck, fp32, _ = quantized
    full = tmp_path / "full.onnx"
    quantize_int8(fp32, full, real_images(32, seed_base=940_000), config=QuantConfig(reduce_range=False))
    _, p8, reference = held_out_probs(fp32, full)
    assert ((p8 >= 0.5) == (reference >= 0.5)).mean() >= 0.99, describe_cpu()


def test_int8_graph_keeps_the_contract(quantized):
    ck, fp32, int8 = quantized
    check_onnx(int8, image_size=IMAGE_SIZE, vocab_size=len(ck.vocabulary))  # full check + signature
    ops = op_histogram(int8)
    assert ops.get("QuantizeLinear", 0) >= 3 and ops.get("DequantizeLinear", 0) >= 3
    model = onnx.load(str(int8))
    producer = next(n for n in model.graph.node if "probs" in n.output)
    assert producer.op_type != "DequantizeLinear"  # the softmax output stays fp32
    assert sorted(p.name for p in int8.parent.iterdir()) == ["model.int8.onnx"]
    assert int8.stat().st_size < fp32.stat().st_size / 2


def test_int8_metadata(quantized):
    ck, fp32, int8 = quantized
    meta, meta32 = read_metadata(int8), read_metadata(fp32)
    assert meta["cerl.precision"] == "int8" and meta32["cerl.precision"] == "fp32"
    for key in ("cerl.vocabulary", "cerl.image_size", "cerl.task", "cerl.tree_sha256", "cerl.method",
                "cerl.parameter_count", "cerl.package_version", "cerl.format_version"):
        assert meta[key] == meta32[key], key
    assert json.loads(meta["cerl.vocabulary"]) == list(ck.vocabulary)
    q = read_quantization(int8)
    assert q["config"]["reduce_range"] is True and q["config"]["per_channel"] is True
    assert "7-bit (reduce_range)" in q["config"]["description"] and q["calibration_samples"] == 32
    assert {k: q["calibrated_on"][k] for k in ("model", "machine", "features")} == cpu_info()
    assert q["calibrated_on"]["onnxruntime"]
    assert "cerl.quantization" not in meta32


def test_runtime_loads_int8(quantized):
    from cerl_deploy.condition_model import ConditionModel

    _, _, int8 = quantized
    cm = ConditionModel.load(int8)
    assert cm.metadata.precision == "int8"


def test_evaluate_int8_report(quantized):
    ck, fp32, int8 = quantized
    from exporters.observations import rollout_observations

    obs = rollout_observations("frozenlake-4x4", IMAGE_SIZE, ck.vocabulary, 16, seed_base=960_000, tree=ck.tree)
    report = evaluate_int8(fp32, int8, obs.images, obs.labels, obs.mask, bench_repeats=5)
    assert report.pairs == 16 * len(ck.vocabulary) and report.labels == report.pairs
    # the figures are the models' own: recomputed here from their probabilities
    d32 = onnx_probs(session(fp32), obs.images) >= 0.5
    d8 = onnx_probs(session(int8), obs.images) >= 0.5
    assert report.agreeing == int((d8 == d32).sum()) and report.agreement_vs_fp32 == report.agreeing / report.pairs
    assert report.agreement_vs_fp32 >= 0.85  # 0.906 on these 16 frames; the steep test head flips a few
    assert report.accuracy_int8 == float((d8 == obs.labels).mean())
    assert report.accuracy_fp32 == float((d32 == obs.labels).mean())
    # every label is on a pair, so the accuracies differ by at most the pairs where int8 disagrees
    assert abs(report.accuracy_int8 - report.accuracy_fp32) <= 1 - report.agreement_vs_fp32 + 1e-9
    assert report.fp32_ms > 0 and report.int8_ms > 0 and report.speedup == report.fp32_ms / report.int8_ms
    reference = onnx_probs(session(int8, optimize=False), obs.images) >= 0.5
    assert report.kernel_agreement == float((reference == d8).mean()) >= 0.99
    assert report.lines() == [
        f"int8 vs fp32 on 16 held-out observations: decision agreement {100 * report.agreement_vs_fp32:.2f}% "
        f"({report.agreeing}/{report.pairs}), max |p_int8 - p_fp32| {report.max_abs_diff:.4f}",
        f"int8 kernels vs the QDQ reference on {describe_cpu()}: decision agreement "
        f"{100 * report.kernel_agreement:.2f}%, max |dp| {report.kernel_max_abs_diff:.4f}",
        f"accuracy vs expert labels ({report.pairs} labels): int8 {100 * report.accuracy_int8:.2f}%, "
        f"fp32 {100 * report.accuracy_fp32:.2f}%",
        f"speed, one image per call, 1 thread (median of 5, interleaved): fp32 {report.fp32_ms:.3f} ms, "
        f"int8 {report.int8_ms:.3f} ms -> {report.speedup:.2f}x",
    ]


def test_per_tensor_and_all_ops_variants_run(quantized, tmp_path):
    ck, fp32, _ = quantized
    for i, config in enumerate([QuantConfig(per_channel=False), QuantConfig(op_types=None, reduce_range=True)]):
        out = tmp_path / f"v{i}.onnx"
        quantize_int8(fp32, out, real_images(8, seed_base=970_000), config=config)
        assert read_metadata(out)["cerl.precision"] == "int8"


def test_cli_quantize_and_bundle(checkpoint_file, tmp_path):  # noqa: F811
    from cerl_deploy.bundle import read_bundle
    from exporters.cli import main

    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(checkpoint_file.read_bytes())
    result = CliRunner().invoke(main, [str(ckpt), "--quantize", "int8", "--bundle", str(tmp_path / "m.cerl"),
                                       "--parity-samples", "24", "--calibration-samples", "24",
                                       "--bench-repeats", "20", "--min-agreement", "0.9",
                                       "--json", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output
    out = result.output
    assert f"wrote {tmp_path / 'model.onnx'}" in out and f"wrote {tmp_path / 'model.int8.onnx'}" in out
    assert "onnx.checker (full check): ok" in out
    assert "parity vs torch on 24 observations" in out and "greedy decisions identical 100.00%" in out
    q = json.loads((tmp_path / "r.json").read_text())["int8"]
    assert q["agreement_vs_fp32"] >= 0.9  # the --min-agreement gate it passed
    # the printed figures are the reported ones
    assert (f"int8 vs fp32 on 24 held-out observations: decision agreement {100 * q['agreement_vs_fp32']:.2f}% "
            f"({q['agreeing']}/{q['pairs']})") in out
    assert (f"accuracy vs expert labels ({q['labels']} labels): int8 {100 * q['accuracy_int8']:.2f}%, "
            f"fp32 {100 * q['accuracy_fp32']:.2f}%\n") in out
    assert f"int8 {q['int8_ms']:.3f} ms -> {q['speedup']:.2f}x\n" in out
    b = read_bundle(tmp_path / "m.cerl")
    info = b.manifest["info"]
    assert info["precision"] == "int8"
    assert b.model_onnx == (tmp_path / "model.int8.onnx").read_bytes()
    # the CPU it was calibrated and checked on, in the model and in the bundle
    recorded = read_quantization(tmp_path / "model.int8.onnx")
    assert info["quantization"] == recorded == q["quantization"]
    assert {k: recorded["checked_on"][k] for k in ("model", "machine", "features")} == cpu_info()
    assert recorded["check"]["agreement_vs_fp32"] == q["agreement_vs_fp32"] and recorded["check"]["pairs"] == q["pairs"]
    assert f"calibrated and checked on {describe_cpu()}" in out
    # the probe set: calibration images with the fp32 model's p(true), checked again at load
    assert info["probe"] == {"samples": 24, "min_agreement": 0.9, "reference": "fp32"}
    assert b.probe_npz is not None
    probe = json.loads((tmp_path / "r.json").read_text())["bundle"]["probe"]
    assert probe["samples"] == 24 and probe["pairs"] == 24 * len(b.vocabulary) and probe["passed"]
    assert "probe set: int8 decisions agree with fp32 on" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.cerl", "model.int8.onnx", "model.onnx", "model.pt",
                                                          "r.json"]


def test_unfaithful_int8_bundle_is_refused_at_load(quantized, tmp_path):
    """A deliberately unfaithful int8 model (its Gemm weight scales negated) bundled with the fp32
    probe set: refused by Runtime.load and cerl-export --verify-bundle, loaded under probe="warn"."""
    import onnx.numpy_helper as nh

    from cerl_deploy.bundle import write_bundle
    from cerl_deploy.probe import ProbeError, ProbeSet, ProbeWarning
    from cerl_deploy.runtime import Runtime
    from exporters.cli import main

    ck, fp32, int8 = quantized
    model = onnx.load(str(int8))
    inits = {i.name: i for i in model.graph.initializer}
    gemm = next(n for n in model.graph.node if n.op_type == "Gemm")
    weight_dq = next(n for n in model.graph.node if n.op_type == "DequantizeLinear" and n.output[0] == gemm.input[1])
    scale = inits[weight_dq.input[1]]
    scale.CopyFrom(nh.from_array(-nh.to_array(scale), scale.name))
    images = real_images(32, seed_base=940_000)
    path = tmp_path / "unfaithful.cerl"
    write_bundle(path, tree_json=ck.tree.canonical_json(), vocabulary=list(ck.vocabulary),
                 model_onnx=model.SerializeToString(), info={"precision": "int8", "probe": {"min_agreement": 0.99}},
                 probe_npz=ProbeSet(images, onnx_probs(session(fp32), images)).to_bytes())
    with pytest.raises(ProbeError, match="the int8 model is not faithful on this CPU"):
        Runtime.load(path)
    with pytest.warns(ProbeWarning):
        assert Runtime.load(path, probe="warn").probe_report.agreement < 0.9
    result = CliRunner().invoke(main, ["--verify-bundle", str(path)])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and "not faithful on this CPU" in lines[0], result.output


@pytest.mark.slow
def test_cli_int8_gate(checkpoint_file, tmp_path, monkeypatch):  # noqa: F811
    import exporters.quantize as quantize
    from exporters.cli import main

    real = quantize.evaluate_int8

    def poor(*args, **kwargs):
        report = real(*args, **kwargs)
        report.agreement_vs_fp32, report.agreeing = 0.5, report.pairs // 2
        return report

    monkeypatch.setattr(quantize, "evaluate_int8", poor)
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(checkpoint_file.read_bytes())
    result = CliRunner().invoke(main, [str(ckpt), "--quantize", "int8", "--parity-samples", "8",
                                       "--calibration-samples", "8", "--bench-repeats", "0"])
    assert result.exit_code == 2
    assert "below --min-agreement 99.00%; int8 model not written" in result.output
    assert not (tmp_path / "model.int8.onnx").exists() and (tmp_path / "model.onnx").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
