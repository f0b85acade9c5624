"""``cerl-run``: greedy episodes of a tree on a built-in environment, with latency profiling.

Model mode: ``cerl-run --tree pickup.json --model m.onnx`` (or ``--bundle x.cerl``); the env comes
from the model's ``cerl.task`` metadata unless ``--env`` names one, and the oracle grades every
visited decision (the decision accuracy at deployment). Expert mode: ``cerl-run --tree t.json
--env numberline`` (``--expert oracle``, the default without a model); ``--expert oracle
--expert-noise P`` flips the oracle's answers (an imperfect expert), ``--expert vlm --vlm-base-url
URL --vlm-model NAME`` asks a VLM every visited condition. Both are graded against the oracle.
"""

from __future__ import annotations

from contextlib import ExitStack

import click

from cerl_deploy import MAX_IMAGE_SIZE
from cerl_deploy.checker import check_tree
from cerl_deploy.cli import (Command, Interrupted, check_output_path, emit_json, interrupt_on_sigterm, json_option,
                             json_to_stdout, load_bundle, probe_option, progress_bar, quiet_option, reports_errors,
                             signal_name, text_echo, version_option)
from cerl_deploy.tasks import TASKS, make_env, vlm_template
from cerl_deploy.tasks.env_spec import env_options, pop_options, recorded_spec, resolve_env
from cerl_deploy.tasks.episodes import EVAL_SEED_BASE, AnswererStepper, RunReport, run_episodes
from cerl_deploy.errors import CerlError, ExpertUnavailable, TreeCheckError
from cerl_deploy.profiling import PERCENTILES, format_latency_table
from cerl_deploy.stats import format_percent_interval, wilson_interval
from cerl_deploy.tree import TreeSpec
from cerl_deploy.experts import EXPERTS, make_expert
from cerl_deploy.experts.answerer import ExpertAnswerer
from cerl_deploy.experts.vlm.options import noise_from_options, noise_options, pop_vlm_config, vlm_options

DEFAULT_IMAGE_SIZE = 128

OPTION_GROUPS = [
    ("Tree and model", ("tree_path", "model_path", "bundle_path", "info", "probe_policy")),
    ("Task/env", ("env_name", "env_kwargs", "obs_key", "image_from", "action_map", "success_key", "oracle",
                  "max_steps", "image_size")),
    ("Expert", ("expert", "expert_*")),
    ("VLM", ("vlm_*",)),
    ("Evaluation", ("episodes", "seed_base", "no_check")),
    ("Runtime", ("mode", "threads", "provider", "threshold", "nan_policy", "node_profile")),
    ("Output", ("trace_path", "rerun_path", "rerun_spawn")),
]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]}, option_groups=OPTION_GROUPS)
@version_option("cerl-run")
@click.option("--tree", "tree_path", type=click.Path(dir_okay=False), help="Behavior tree JSON.")
@click.option("--model", "model_path", type=click.Path(dir_okay=False), help="Exported ONNX condition model.")
@click.option("--bundle", "bundle_path", type=click.Path(dir_okay=False), help="A .cerl bundle (tree + model).")
@click.option("--info", is_flag=True, help="With --bundle: print the bundle's model card (Markdown) and exit.")
@probe_option
@click.option("--env", "env_name", metavar="NAME",
              help=f"Environment: a built-in one ({', '.join(TASKS)}), a gymnasium id or module:Class "
                   "(default with a model: the model's cerl.task).")
@env_options
@click.option("--expert", type=click.Choice(EXPERTS), default=None,
              help="Answer the conditions with the env's ground-truth oracle (the default without "
                   "--model/--bundle) or a VLM (--vlm-base-url, --vlm-model) instead of a model.")
@noise_options
@click.option("--expert-seed", type=int, default=0, show_default=True, help="Seeds the oracle's noise.")
@vlm_options
@click.option("--episodes", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--seed-base", type=int, default=EVAL_SEED_BASE, show_default=True,
              help="Episode i is reset with seed SEED_BASE + i (the fixed evaluation episodes).")
@click.option("--image-size", type=click.IntRange(min=8, max=MAX_IMAGE_SIZE), default=None,
              help=f"Env image size (expert mode, default {DEFAULT_IMAGE_SIZE}); a model fixes its own.")
@click.option("--mode", type=click.Choice(["fused", "lazy"]), default="fused", show_default=True,
              help="fused: one model call per tick; lazy: one per visited condition.")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="onnxruntime intra-op threads (default 1).")
@click.option("--provider", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
              help="onnxruntime execution provider; cuda needs the onnxruntime-gpu wheel instead of onnxruntime.")
@click.option("--threshold", type=click.FloatRange(0.0, 1.0), default=0.5, show_default=True,
              help="A condition is true when p(true) >= THRESHOLD.")
@click.option("--nan-policy", type=click.Choice(["raise", "false", "true"]), default="raise", show_default=True,
              help="When the model gives NaN for a visited condition: stop with an error, or read it as "
                   "false / true (the ticks where that happened are counted in the report).")
@click.option("--node-profile/--no-node-profile", default=False, show_default=True,
              help="Time every condition node (py_trees then runs every tick, which adds its cost to the "
                   "latency); off, the runtime reuses remembered traversals, as an embedded runtime does.")
@json_option()
@click.option("--trace", "trace_path", type=click.Path(dir_okay=False),
              help="Write Chrome trace events (open in Perfetto; one span per condition with --node-profile).")
@click.option("--rerun", "rerun_path", type=click.Path(dir_okay=False), help="Log every tick to a rerun .rrd file.")
@click.option("--rerun-spawn", is_flag=True, help="Log every tick to a live rerun viewer.")
@click.option("--no-check", is_flag=True,
              help="Skip cerl-check's proof before the first episode (it takes the conditions as "
                   "independent; a tree whose conditions exclude each other may fail it and still run).")
@quiet_option
@reports_errors
def main(tree_path: str | None, model_path: str | None, bundle_path: str | None, info: bool, probe_policy: str,
         env_name: str | None,
         expert: str | None, expert_noise: float, expert_noise_query: tuple[str, ...], expert_seed: int,
         episodes: int, seed_base: int, image_size: int | None, mode: str,
         threads: int | None, provider: str, threshold: float, nan_policy: str, node_profile: bool, json_path: str | None,
         trace_path: str | None, rerun_path: str | None, rerun_spawn: bool, no_check: bool, quiet: bool,
         **vlm_settings) -> None:
    """Run greedy episodes and report success, decision accuracy, return, length and latency.

    Exit codes: 0 done, 1 the tree can tick into a dead end or two actions (found before the first
    episode, as cerl-check finds it), 2 bad input or an expert that could not answer.

    \b
    Examples:
      cerl-run --tree examples/trees/numberline.json --env numberline --episodes 20
      cerl-run --bundle numberline.cerl --episodes 100 --json report.json
      cerl-run --bundle numberline.cerl --node-profile          # per-node latency table
      cerl-run --bundle numberline.cerl --info                  # the model card
    """
    if info:
        _print_card(bundle_path)
        return
    for path, option in ((None if json_to_stdout(json_path) else json_path, "--json"), (trace_path, "--trace"),
                         (rerun_path, "--rerun")):
        check_output_path(path, option)  # before any episode: not after they ran
    use_model = model_path is not None or bundle_path is not None
    own_env = pop_options(vlm_settings)
    vlm_config = pop_vlm_config(expert or "", vlm_settings)
    noise = noise_from_options(expert or "oracle", expert_noise, expert_noise_query)
    if use_model and (expert is not None or not noise.is_clean):
        raise CerlError("--expert (and its noise) answers the conditions instead of a model: give --expert or "
                        "--model/--bundle, not both")
    if model_path is not None and bundle_path is not None:
        raise CerlError("--model and --bundle both give a model: choose one")
    if bundle_path is not None and tree_path is not None:
        raise CerlError("--bundle already holds its tree: drop --tree (or use --tree with --model)")
    if model_path is not None and tree_path is None:
        raise CerlError("--model needs --tree (or use --bundle, which holds both)")
    if not use_model and tree_path is None:
        raise CerlError("give --tree (with --env for the oracle, or with --model), or --bundle")

    explicit_env, recorded = env_name, None
    if use_model:
        runtime, spec, env_name, image_size = _load_model(tree_path, model_path, bundle_path, probe_policy, env_name,
                                                          image_size, mode, threads, threshold, node_profile,
                                                          nan_policy, provider)
        decider, who = runtime, f"model {bundle_path or model_path} ({mode})"
        # an own env's options recorded in the bundle (env.json); options given here override them
        recorded = recorded_spec(runtime.env_record, f"{bundle_path}: env.json", explicit=explicit_env)
    else:
        expert = expert or "oracle"
        if env_name is None:
            raise CerlError("--env is required with --expert (the oracle lives in the environment)")
        spec = TreeSpec.load(tree_path)
        image_size = image_size or DEFAULT_IMAGE_SIZE
        runtime, decider, who = None, None, f"expert {expert}"
    env_name = resolve_env(env_name, own_env, recorded)  # a built-in name, or an own env with its options

    if not no_check:
        _check_tree(spec)  # a tree that can dead-end fails here, not with a TickError mid-run

    with ExitStack() as stack:
        env = make_env(env_name, image_size=image_size)
        stack.callback(env.close)
        for label in spec.actions:
            env.action_index(label)  # fail before the first episode, naming the label
        unanswerable = [q for q in spec.vocabulary if q not in env.ORACLE]
        if unanswerable and not use_model and expert == "oracle":
            raise CerlError(f"{spec.source}: {env_name}'s oracle cannot answer {unanswerable[0]!r}")
        client = None
        if decider is None:
            if not noise.is_clean:
                noise.check_queries(spec.vocabulary, spec.source)
            template = vlm_template(env_name, vlm_config) if expert == "vlm" else None
            chosen = make_expert(expert, noise=noise, seed=expert_seed, vlm=vlm_config, template=template)
            client = getattr(chosen, "client", None)
            if client is not None:
                stack.callback(client.close)
                who = f"expert {chosen.name} at {vlm_config.base_url}"
            elif not noise.is_clean:
                who = f"expert {chosen.name} (seed {expert_seed})"
            decider = AnswererStepper(spec, ExpertAnswerer(chosen, env, spec), profile_nodes=node_profile)
        graded = use_model or expert == "vlm" or not noise.is_clean  # a decider that can disagree with the oracle

        hooks = []
        tracer = None
        if trace_path:
            from cerl_deploy.trace import ChromeTrace

            tracer = ChromeTrace(spec, mode=mode if use_model else ("vlm" if expert == "vlm" else "oracle"))
            hooks.append(tracer)
        if rerun_path or rerun_spawn:
            from cerl_deploy.rerun_log import RerunLogger

            logger = RerunLogger(spec, save=rerun_path, spawn=rerun_spawn)
            stack.callback(logger.close)
            hooks.append(logger)
        bar = progress_bar(episodes, "episodes", quiet, unit="episode")
        stack.callback(bar.close)
        hooks.append(lambda record: bar.update(record.episode - bar.n))  # the episodes finished before this tick
        report, stopped, stop_error = RunReport(spec=spec), None, ExpertUnavailable
        try:
            with interrupt_on_sigterm():
                run_episodes(env, spec, decider, episodes, seed_base, check_oracle=graded and not unanswerable,
                             hooks=hooks, into=report)
                bar.update(len(report.episodes) - bar.n)
        except ExpertUnavailable as exc:
            stopped = f"{exc} (VLM usage so far: {client.usage.summary()})" if client is not None else str(exc)
            if not report.episodes:
                raise ExpertUnavailable(stopped) from None
            # the episodes finished before the expert stopped were paid for: report them, then fail
        except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: the finished episodes are still reported
            stopped, stop_error = f"interrupted by {signal_name(exc)}", Interrupted
            if client is not None:
                stopped += f" (VLM usage so far: {client.usage.summary()})"
            if not report.episodes:
                raise Interrupted(f"{stopped} before the first episode finished") from None

    played = len(report.episodes)
    say = text_echo(json_path)  # stdout: the JSON alone
    say(f"{env_name} | tree {spec.source} | {who} | {played}{f' of {episodes}' if stopped else ''} episodes "
               f"(seeds {seed_base}..{seed_base + played - 1}) | image {image_size}x{image_size}")
    if graded and unanswerable:
        say(f"note: {env_name}'s oracle cannot answer {unanswerable[0]!r}: no decision accuracy")
    if runtime is not None and runtime.nan_ticks:
        say(f"note: in {runtime.nan_ticks} ticks the model gave NaN for a visited condition, read as "
                   f"{nan_policy} (--nan-policy)")
    if runtime is not None and not runtime.tree_matches_model:
        say("note: the tree differs from the one the model was exported with (matched by query text)")
    say(format_report(report, oracle_mode=not use_model and expert != "vlm",
                      measured=latency_mode(use_model, mode, node_profile)))
    if client is not None:
        say(f"VLM usage: {client.usage.summary()}")
    if trace_path:
        tracer.write(trace_path)
        say(f"wrote {trace_path}")
    if rerun_path:
        say(f"wrote {rerun_path}")
    if json_path:
        data = {"env": env_name, "tree": spec.source, "tree_sha256": spec.sha256, "node_profile": node_profile,
                "expert": None if use_model else decider.answerer.name, "seed_base": seed_base, "image_size": image_size}
        if not use_model and not noise.is_clean:
            data.update(expert_noise=noise.to_dict(), expert_seed=expert_seed)
        if client is not None:
            data.update(vlm={k: v for k, v in vlm_config.to_dict().items() if k != "prompt_file"},
                        expert_usage=client.usage.to_dict())
        if runtime is not None:
            data.update(model=bundle_path or model_path, mode=mode, threshold=threshold, nan_policy=nan_policy,
                        nan_ticks=runtime.nan_ticks,
                        session=runtime.model.settings.describe(), model_metadata=runtime.model.metadata.to_dict())
        data.update(report.to_dict())
        data["success_ci95"] = list(success_interval(report))
        if stopped:
            data.update(episodes_requested=episodes, stopped=stopped)
        emit_json(json_path, data, say)
    if stopped:
        raise stop_error(f"{stopped}; the report above covers the {played} "
                         f"episode{'s' * (played != 1)} finished before it")


def _print_card(bundle_path: str | None) -> None:
    """``--info``: the verified bundle's model card; nothing runs."""
    from cerl_deploy.bundle import read_bundle
    from cerl_deploy.model_card import card_text

    if bundle_path is None:
        raise CerlError("--info prints a bundle's model card: give --bundle X.cerl")
    click.echo(card_text(read_bundle(bundle_path).card))


def _check_tree(spec: TreeSpec) -> None:
    """What cerl-check proves, before any episode: every tick ends at exactly one action."""
    cx = check_tree(spec).counterexample
    if cx is not None:
        when = ", ".join(f"{spec.nodes[v.node_id].path}={v.decision}" for v in cx.traversal.visits)
        raise TreeCheckError(f"{spec.source}: {cx.reason}" + (f" (when {when})" if when else "")
                             + f"; cerl-check {spec.source} prints the counterexample, --no-check runs it anyway")


def _load_model(tree_path, model_path, bundle_path, probe_policy, env_name, image_size, mode, threads, threshold,
                node_profile, nan_policy="raise", provider="cpu"):
    from cerl_deploy.condition_model import SessionSettings
    from cerl_deploy.runtime import Runtime

    settings = SessionSettings(provider=provider) if threads is None else SessionSettings(threads=threads, provider=provider)
    kwargs = dict(settings=settings, mode=mode, threshold=threshold, profile_nodes=node_profile, nan_policy=nan_policy)
    if bundle_path is not None:
        runtime = load_bundle(bundle_path, probe_policy, **kwargs)
    else:
        runtime = Runtime.from_files(tree=tree_path, model=model_path, **kwargs)
    meta = runtime.model.metadata
    if env_name is None:
        if not meta.task:
            raise CerlError(f"{runtime.model.source}: the model's metadata names no task (cerl.task); pass --env")
        env_name = meta.task
    side = runtime.model.frame_side()  # the camera's side when the graph resizes itself (cerl.resize)
    if image_size is not None and image_size != side:
        raise CerlError(f"--image-size {image_size} does not match the model, which takes "
                        f"{side}x{side} images")
    return runtime, runtime.tree, env_name, side


def success_interval(report: RunReport) -> tuple[float, float]:
    """The 95% Wilson interval of the success rate over the report's episodes."""
    return wilson_interval(sum(e.success for e in report.episodes), len(report.episodes))


def latency_mode(use_model: bool, mode: str, node_profile: bool) -> str:
    """How the latency was measured, for its heading: with per-node profiling (py_trees runs every
    tick, its cost included) or as an embedded runtime runs (the traversal cache on)."""
    if node_profile:
        return "with node profiling (--node-profile): py_trees runs every tick, each condition timed"
    if use_model and mode == "fused":
        return "as embedded: traversal cache on, no node profiling"
    return "without node profiling"


def format_report(report: RunReport, oracle_mode: bool = True, measured: str = "without node profiling") -> str:
    low, high = success_interval(report)
    lines = [
        f"success rate       {100 * report.success_rate:7.2f} %   95% CI {format_percent_interval(low, high)} "
        f"(Wilson, {len(report.episodes)} episodes)",
    ]
    accuracy = report.decision_accuracy
    if accuracy is not None:
        lines.append(f"decision accuracy  {100 * accuracy:7.2f} %   (visited conditions vs the oracle)")
        lines.append(f"  distinct pairs   {100 * report.distinct_decision_accuracy:7.2f} %   "
                     "(each image-query pair counted once)")
    lines += [
        f"mean return        {report.mean_return:7.3f}",
        f"mean length        {report.mean_length:7.2f}",
        f"conditions / tick  {report.conditions_per_tick:7.2f}",
        "",
        f"latency measured {measured}",
        format_latency_table(report.latency.summary(),
                             "latency per tick (ms)" + (" [model = oracle]" if oracle_mode else "")),
        "",
        format_latency_table(report.episode_latency_summary(), "mean tick per episode (ms)"),
        "",
        format_node_table(report),
    ]
    return "\n".join(lines)


def format_node_table(report: RunReport) -> str:
    """Per condition node: calls, latency percentiles (us) and accuracy against the oracle."""
    cols = [f"p{p}" for p in PERCENTILES] + ["max", "mean"]
    rows = report.node_table()
    width = max([len(f"{r['node_id']:>3} {r['name']}") for r in rows] + [24])
    width = min(width, 48)
    head = f"{'condition node (us)':<{width}}  {'calls':>7}  " + "  ".join(f"{c:>8}" for c in cols) + "  accuracy"
    lines = [head]
    for r in rows:
        label = f"{r['node_id']:>3} {r['name']}"[:width]
        stats = r["latency_ms"]
        if stats.get("n"):
            cells = "  ".join(f"{stats[c] * 1e3:>8.2f}" for c in cols)
        else:  # not profiled (without --node-profile)
            cells = "  ".join(f"{'-':>8}" for _ in cols)
        acc = r["decision_accuracy"]
        lines.append(f"{label:<{width}}  {r['calls']:>7}  {cells}  " + (f"{100 * acc:7.2f}%" if acc is not None else "       -"))
    return "\n".join(lines)


if __name__ == "__main__":
    main()
