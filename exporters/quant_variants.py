"""Compare int8 quantization variants against fp32 on one checkpoint (a benchmark, not a test).

::

    python -m exporters.quant_variants runs/x/model.pt --samples 512 --repeats 1000 --json variants.json

Exports fp32 once, quantizes it several ways (per-channel or per-tensor weights, reduce_range,
which node types), and reports for each: decision agreement with fp32 and accuracy against the
oracle labels on held-out rollouts, and single-image latency with 1 thread. All models are
timed in one interleaved loop (fp32, v1, v2, ..., fp32, v1, ...), so machine load hits every
variant alike. The header names this CPU: 8-bit weights saturate on x86 without VNNI.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import click

from cerl_deploy.cli import reports_errors
from cerl_deploy.cpu import cpu_info, describe_cpu
from cerl_deploy.jsonio import write_json

VARIANTS = {
    "conv+gemm, 7-bit (default)": dict(),
    "conv+gemm, 8-bit weights": dict(reduce_range=False),
    "conv+gemm per-tensor": dict(per_channel=False),
    "conv+gemm+head matmuls": dict(op_types=("Conv", "Relu", "Gemm", "MatMul")),
    "all ops (incl. softmax)": dict(op_types=None),
    "conv only": dict(op_types=("Conv", "Relu")),
}
"""Every variant but the 8-bit one keeps the default 7-bit weights (``reduce_range``)."""


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("checkpoint", type=click.Path(dir_okay=False))
@click.option("--env", "env_name", help="Task for the rollouts [default: the checkpoint's].")
@click.option("--samples", type=click.IntRange(min=1), default=512, show_default=True)
@click.option("--calibration-samples", type=click.IntRange(min=1), default=256, show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=1000, show_default=True)
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--json", "json_path", type=click.Path(dir_okay=False))
@reports_errors
def main(checkpoint: str, env_name: str | None, samples: int, calibration_samples: int, repeats: int,
         threads: int, json_path: str | None) -> None:
    from exporters.observations import gather_observations
    from exporters.onnx_export import export_onnx
    from exporters.parity import accuracy, agreement, check_parity, onnx_probs, session, single_image_latency
    from exporters.quantize import QuantConfig, quantize_int8
    from training.checkpoint import Checkpoint

    ck = Checkpoint.load(checkpoint)
    size = ck.model.config.image_size
    evaluation, calibration, notes = gather_observations(
        checkpoint, task=env_name or ck.task, image_size=size, vocabulary=ck.vocabulary, tree=ck.tree,
        parity_count=samples, calibration_count=calibration_samples, use_store=False)
    click.echo(f"{checkpoint}: {size}x{size}, {len(ck.vocabulary)} queries; {len(evaluation)} held-out "
               f"observations, {len(calibration)} for calibration; {threads} thread(s), {repeats} calls each; "
               f"CPU {describe_cpu()}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = Path(tmp) / "fp32.onnx"
        export_onnx(ck, fp32)
        parity = check_parity(ck.model, fp32, evaluation.images)
        click.echo(parity.line())
        p32 = onnx_probs(session(fp32), evaluation.images)
        acc32, n = accuracy(p32, evaluation.labels, evaluation.mask)
        paths = [fp32]
        for i, (name, kwargs) in enumerate(VARIANTS.items()):
            config = QuantConfig(**kwargs)
            out = Path(tmp) / f"v{i}.onnx"
            quantize_int8(fp32, out, calibration.images, config=config)
            p8 = onnx_probs(session(out), evaluation.images)
            frac, agreeing, pairs = agreement(p32, p8)
            acc8, _ = accuracy(p8, evaluation.labels, evaluation.mask)
            reference = onnx_probs(session(out, optimize=False), evaluation.images)
            rows.append({"variant": name, "config": config.describe(), "agreement_vs_fp32": frac,
                         "kernel_agreement": agreement(reference, p8)[0],
                         "accuracy_int8": acc8, "max_abs_diff": float(abs(p8 - p32).max()),
                         "bytes": out.stat().st_size})
            paths.append(out)
        times = single_image_latency(paths, evaluation.images, threads=threads, repeats=repeats)
        fp32_size = fp32.stat().st_size
    click.echo(f"{'variant':28s} {'ms':>7s} {'speedup':>8s} {'agree':>8s} {'kernels':>8s} {'acc':>7s} {'max|dp|':>8s} "
               f"{'MiB':>6s}")
    click.echo(f"{'fp32':28s} {times[0]:7.3f} {1:8.2f} {100:7.2f}% {'':>8s} {100 * (acc32 or 0):6.2f}% {0:8.4f} "
               f"{fp32_size / 2**20:6.1f}")
    for row, ms in zip(rows, times[1:]):
        row.update(ms=ms, speedup=times[0] / ms)
        click.echo(f"{row['variant']:28s} {ms:7.3f} {row['speedup']:8.2f} {100 * row['agreement_vs_fp32']:7.2f}% "
                   f"{100 * row['kernel_agreement']:7.2f}% {100 * (row['accuracy_int8'] or 0):6.2f}% "
                   f"{row['max_abs_diff']:8.4f} {row['bytes'] / 2**20:6.1f}")
    click.echo("agree: int8 decisions vs fp32; kernels: int8 decisions vs the model's own QDQ reference "
               "(below 100%: this CPU's integer kernels deviate, e.g. saturate)")
    if json_path:
        write_json(json_path, {"checkpoint": checkpoint, "cpu": cpu_info(), "image_size": size, "threads": threads,
                               "repeats": repeats,
                               "samples": len(evaluation), "labels": n, "fp32_ms": times[0],
                               "fp32_accuracy": acc32, "parity": parity.to_dict(), "variants": rows, "notes": notes})
        click.echo(f"wrote {json_path}")


if __name__ == "__main__":  # pragma: no cover
    main()
