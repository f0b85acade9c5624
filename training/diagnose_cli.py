"""``cerl-diagnose``: per-query accuracy, confusion, labels bought and repetition of a run folder."""

from __future__ import annotations

import click

from cerl_deploy.extras import exit_unless_installed

exit_unless_installed("train", "cerl-diagnose")  # one line, even for --help, before torch is imported below

from cerl_deploy.cli import (Command, check_output_path, emit_json, json_option, json_to_stdout,  # noqa: E402
                             quiet_option, reports_errors, text_echo, version_option)
from cerl_deploy.tasks.env_spec import env_options, pop_options, resolve_env  # noqa: E402

OPTION_GROUPS = [
    ("Env (for a --frames run)", ("env_name", "env_kwargs", "obs_key", "image_from", "action_map", "success_key", "oracle",
                                  "max_steps")),
    ("Evaluation", ("episodes",)),
]


@click.command(cls=Command, context_settings={"help_option_names": ["-h", "--help"]}, option_groups=OPTION_GROUPS)
@version_option("cerl-diagnose")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--env", "env_name", default=None,
              help="The env to play a --frames run's model in (a run on an env plays its own).")
@env_options
@click.option("--episodes", type=click.IntRange(min=1), default=None,
              help="Evaluation episodes to play per driver (default: the run's --eval-episodes).")
@json_option("the figures")
@quiet_option
@reports_errors
def main(run_dir: str, env_name: str | None, episodes: int | None, json_path: str | None, quiet: bool,
         **env_settings) -> None:
    """Diagnose RUN_DIR (a finished cerl-train run folder) on its fixed evaluation episodes.

    Plays them driven by the expert and by the learner, grades every query on every state
    against the oracle, and writes RUN_DIR/diagnosis.md and RUN_DIR/diagnosis.png: accuracy with
    95% Wilson intervals and confusion per query, split by expert- and learner-visited states;
    the labels of each answer the budget bought; how many wrong decisions repeat one the agent
    already made on the same image (loops) against first-visit errors.

    \b
    Examples:
      cerl-diagnose runs/pickup-bc
      cerl-diagnose runs/pickup-bc --episodes 20 --json runs/pickup-bc/diagnosis.json
      cerl-diagnose runs/pickup-bc --json | jq '.repetition'
      cerl-diagnose runs/frames-bc --env frozenlake-4x4
    """
    check_output_path(None if json_to_stdout(json_path) else json_path, "--json")
    task = resolve_env(env_name, pop_options(env_settings))
    from training.diagnose import diagnose  # torch loads here, after the arguments are checked
    from training.diagnosis_report import write_report

    diagnosis = diagnose(run_dir, episodes, task=task)
    md, png = write_report(diagnosis, run_dir)
    say = text_echo(json_path)  # stdout: the JSON alone
    emit_json(json_path, diagnosis.to_dict(), say)
    if not quiet:
        rep = diagnosis.repetition
        say(f"{diagnosis.method} on {diagnosis.task}: decision accuracy "
                   f"{_pct(diagnosis.decision_accuracy('learner'))} learner-driven, "
                   f"{_pct(diagnosis.decision_accuracy('expert'))} on the expert's states; "
                   f"{rep.wrong_repeats} of {rep.wrong} wrong decisions are repeats")
        worst = sorted(range(len(diagnosis.names)),
                       key=lambda i: diagnosis.visited["learner"][i].accuracy if diagnosis.visited["learner"][i].n else 2)
        for i in worst[:3]:
            c = diagnosis.visited["learner"][i]
            if c.n:
                say(f"  {diagnosis.names[i]}: {_pct(c.accuracy)} of {c.n} learner decisions "
                           f"(FP {c.fp}, FN {c.fn})")
    say(f"wrote {md}, {png}")


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}%"


if __name__ == "__main__":
    main()
