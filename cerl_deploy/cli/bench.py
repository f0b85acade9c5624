"""``cerl-bench``: latency of a deployed model and tree, variants measured side by side in one run.

Prints, from one interleaved run on the same observations: fused vs lazy ticks and a bare
``session.run``; the configured thread count vs all cores; batch 1 vs 8 vs 64 per image; an int8
model vs fp32 (``--int8``); the runtime vs torch eager on the same checkpoint (``--checkpoint``,
needs torch); the tree overhead per tick; cold start and resident memory (fresh interpreter).
"""

from __future__ import annotations

import importlib

from pathlib import Path

import click
import numpy as np

from cerl_deploy.cli import (Command, check_output_path, emit_json, json_option, json_to_stdout, load_bundle,
                             probe_option, progress_bar, quiet_option, reports_errors, text_echo, version_option)
from cerl_deploy.cpu import cpu_info, describe_cpu
from cerl_deploy.tasks.env_spec import env_options
from cerl_deploy.errors import CerlError


def _batch_sizes(ctx, param, value: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in value.split(",") if x.strip())
    except ValueError:
        raise click.BadParameter("a comma-separated list of positive integers, e.g. 1,8,64") from None
    if not sizes or min(sizes) < 1:
        raise click.BadParameter("a comma-separated list of positive integers, e.g. 1,8,64")
    return sizes


OPTION_GROUPS = [
    ("Tree and model", ("bundle_path", "tree_path", "model_path", "probe_policy")),
    ("Compared with", ("int8_path", "checkpoint", "all_threads")),
    ("Observations", ("obs_path", "env_name", "env_kwargs", "obs_key", "image_from", "action_map", "success_key",
                      "oracle", "max_steps", "frames", "save_obs")),
    ("Runtime", ("threads", "provider")),
    ("Measurement", ("batch_sizes", "rounds", "round_time", "cold_start")),
]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]}, option_groups=OPTION_GROUPS)
@version_option("cerl-bench")
@click.option("--bundle", "bundle_path", type=click.Path(dir_okay=False), help="A .cerl bundle (tree + model).")
@click.option("--tree", "tree_path", type=click.Path(dir_okay=False), help="Behavior tree JSON (with --model).")
@click.option("--model", "model_path", type=click.Path(dir_okay=False), help="Exported ONNX model (with --tree).")
@click.option("--int8", "int8_path", type=click.Path(dir_okay=False), help="An int8 export of the same model, to compare.")
@click.option("--checkpoint", type=click.Path(dir_okay=False),
              help="The model.pt the ONNX was exported from: adds torch eager (needs torch).")
@click.option("--observations", "obs_path", type=click.Path(dir_okay=False),
              help="Recorded observations: .npy uint8 [N,H,W,3] or .npz with 'images'.")
@click.option("--env", "env_name",
              help="Generate observations from this env: a built-in task, a gymnasium id or module:Class with the "
                   "own-env options (default: the model's cerl.task, with a bundle's recorded env options).")
@env_options
@click.option("--frames", type=click.IntRange(min=1), default=256, show_default=True,
              help="How many observations to generate.")
@click.option("--save-observations", "save_obs", type=click.Path(dir_okay=False),
              help="Save the observations used (.npy), to replay them later.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="onnxruntime intra-op threads of the runtime under test.")
@click.option("--provider", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
              help="onnxruntime execution provider; cuda needs the onnxruntime-gpu wheel instead of onnxruntime.")
@click.option("--all-threads", type=click.IntRange(min=0), default=0, show_default=True,
              help="The thread count compared against (0 = onnxruntime's default, all physical cores).")
@click.option("--batch-sizes", callback=_batch_sizes, default="1,8,64", show_default=True)
@click.option("--rounds", type=click.IntRange(min=1), default=5, show_default=True)
@click.option("--round-time", type=click.FloatRange(min=0.0), default=0.2, show_default=True,
              help="Seconds per variant per round.")
@click.option("--cold-start/--no-cold-start", default=True, show_default=True,
              help="Measure Runtime.load -> first action and memory in a fresh interpreter.")
@json_option("the figures")
@probe_option
@quiet_option
@reports_errors
def main(bundle_path, tree_path, model_path, int8_path, checkpoint, obs_path, env_name, frames, save_obs,
         threads, provider, all_threads, batch_sizes, rounds, round_time, cold_start, json_path, probe_policy, quiet,
         **env_values) -> None:
    """Benchmark a model and tree on recorded or generated observations.

    \b
    Examples:
      cerl-bench --bundle numberline.cerl
      cerl-bench --tree examples/trees/numberline.json --model model.onnx --int8 model.int8.onnx
      cerl-bench --bundle numberline.cerl --rounds 3 --no-cold-start --json bench.json
    """
    from cerl_deploy.benchmark import (format_benchmark, load_observations, measure_cold_start, random_observations,
                                       run_benchmark)
    from cerl_deploy.condition_model import ConditionModel, SessionSettings
    from cerl_deploy.tasks.env_spec import pop_options, recorded_spec, resolve_env
    from cerl_deploy.runtime import Runtime

    check_output_path(None if json_to_stdout(json_path) else json_path, "--json")  # before any work: not after the benchmark ran
    check_output_path(save_obs, "--save-observations")
    if bundle_path is None and (tree_path is None or model_path is None):
        raise CerlError("give --bundle, or --tree and --model")
    if bundle_path is not None and (tree_path or model_path):
        raise CerlError("--bundle holds the tree and the model: drop --tree/--model")
    settings = SessionSettings(threads=threads, provider=provider)
    if bundle_path is not None:
        runtime = load_bundle(bundle_path, probe_policy, settings=settings)
        load_args = {"bundle": str(bundle_path), "provider": provider}

        def open_model(s):
            return Runtime.load(bundle_path, settings=s, probe="off").model
    else:
        runtime = Runtime.from_files(tree=tree_path, model=model_path, settings=settings)
        load_args = {"tree": str(tree_path), "model": str(model_path), "provider": provider}

        def open_model(s):
            return ConditionModel.load(model_path, settings=s)
    int8 = None
    if int8_path:
        int8 = ConditionModel.load(int8_path, settings=settings)
        if int8.vocabulary != runtime.model.vocabulary or int8.image_size != runtime.model.image_size:
            raise CerlError(f"{int8_path}: not the same model as {runtime.model.source} (vocabulary or image size differ)")
    extra_variants = _torch_eager(checkpoint) if checkpoint else None

    if obs_path:
        obs, what = load_observations(obs_path, runtime.model), f"{obs_path}"
        obs_desc = f"{obs.shape[0]} recorded observations from {what}"
    else:
        task = env_name or runtime.model.metadata.task
        generated = None
        if task:
            from cerl_deploy.tasks.episodes import oracle_observations

            recorded = recorded_spec(runtime.env_record, f"{bundle_path}: env.json", explicit=env_name) \
                if bundle_path else None
            generated = oracle_observations(runtime.tree, resolve_env(task, pop_options(env_values), recorded), frames,
                                            runtime.model.frame_side())
        obs, obs_desc = generated or random_observations(runtime, frames)
    if save_obs:
        Path(save_obs).parent.mkdir(parents=True, exist_ok=True)
        np.save(save_obs, obs)

    say = text_echo(json_path)  # stdout: the JSON alone
    meta = runtime.model.metadata
    say(f"cerl-bench | tree {runtime.tree.source} ({len(runtime.tree.vocabulary)} queries) | model "
               f"{runtime.model.source} ({meta.precision}, {meta.image_size}x{meta.image_size}"
               + (f", {meta.parameter_count:,} parameters" if meta.parameter_count else "") + ")")
    say(f"observations: {obs_desc} | session: threads={threads}, spinning off, optimization all, "
        f"provider {provider}")
    say(f"cpu: {describe_cpu()}")
    cold = measure_cold_start(load_args, threads) if cold_start else None
    bar = progress_bar(rounds, "bench rounds", quiet, unit="round")
    try:
        result = run_benchmark(runtime, obs, int8=int8, extra_variants=extra_variants, batch_sizes=batch_sizes,
                               rounds=rounds, round_time=round_time, cold_start=cold, all_threads=all_threads,
                               open_model=open_model, on_round=bar.update)
    finally:
        bar.close()
    result["observations_source"] = obs_desc
    result["cpu"] = cpu_info()
    if runtime.probe_report is not None:
        result["probe"] = runtime.probe_report.to_dict()
    say(format_benchmark(result))
    emit_json(json_path, result, say)


def _torch_eager(checkpoint: str):
    """The torch-eager variants of ``checkpoint``: a plug-in from the exporters (the [train] extra),
    looked up by name so that the runtime package never imports torch or exporters."""
    from cerl_deploy.extras import require

    require("train", "cerl-bench --checkpoint (torch eager)")
    torch_variants = getattr(importlib.import_module("exporters.torch_eager"), "torch_variants")
    return lambda runtime, threads, obs: torch_variants(runtime, checkpoint, threads, obs)


if __name__ == "__main__":
    main()
