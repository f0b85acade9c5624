"""Command-line entry points. Shared here: how errors reach the user, and how outputs are written.

Every error is one line ``Error: ...`` with exit code 2 (or the error's own code): the project's
errors through :func:`reports_errors`, click's usage errors (a bad option value, a folder where a
file is expected) through :class:`Command`, which drops click's usage block and hint. Output
paths are checked with :func:`check_output_path` before any work, and files are written
atomically with the mode the umask gives a new file (:func:`new_file_mode`, 0644 typically; a
temporary file from ``mkstemp`` would otherwise stay 0600).
"""

from __future__ import annotations

import contextlib
import fnmatch
import functools
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence, TypeVar

import click

from cerl_deploy.errors import CerlError
from cerl_deploy.jsonio import new_file_mode, write_json, write_text  # noqa: F401  (the CLIs' writers)

F = TypeVar("F", bound=Callable[..., Any])


class UserError(click.ClickException):
    """Shown as one line ``Error: ...`` with exit code 2, never a traceback."""

    exit_code = 2


def _one_line(text: str) -> str:
    return " ".join(text.split())


OptionGroups = Sequence[tuple[str, Sequence[str]]]
"""``[(heading, [patterns]), ...]``: an option belongs to the first heading with a pattern (fnmatch)
matching its parameter name (``vlm_*``) or one of its flags (``--vlm-*``)."""

GENERAL = ("General", ("--help", "--version", "quiet", "json_path"))
"""Appended to every command's groups: the options every tool has."""

OTHER = "Other options"
"""The heading of options no group claims: they still show, and ``tests/test_cli_conventions.py``
lists them so that a new option gets its heading."""


class Command(click.Command):
    """A click command with the project's conventions. Use as ``@click.command(cls=Command, ...)``.

    - Usage errors are one line ``Error: ...``, exit code 2 (click's own print the usage and a
      "Try --help" hint around it).
    - ``option_groups=[("VLM", ["vlm_*"]), ...]``: ``--help`` lists the options under these headings
      (in this order), matched by parameter name or flag; an option no group claims is listed under
      "Other options". A table beside the decorators, so that adding an option never needs a
      different decorator: a new ``--vlm-x`` joins "VLM" by its name alone.
    - ``renamed={"--task": "--env"}``: an old spelling still works for one release; using it
      prints one line ``deprecated: --task is now --env`` on stderr.
    """

    def __init__(self, *args: Any, option_groups: OptionGroups = (), renamed: Mapping[str, str] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.option_groups: list[tuple[str, tuple[str, ...]]] = [(t, tuple(p)) for t, p in option_groups]
        self.renamed: dict[str, str] = dict(renamed or {})

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except click.UsageError as exc:
            raise UserError(_one_line(exc.format_message())) from None

    def parse_args(self, ctx, args):
        for old, new in self.renamed.items():
            # both spellings of a single-valued option: click would keep the last one silently
            head = args[:args.index("--")] if "--" in args else args
            flags = [a.partition("=")[0] for a in head]
            option = next((p for p in self.params if new in getattr(p, "opts", ())), None)
            if old in flags and flags.count(old) + flags.count(new) > 1 and not getattr(option, "multiple", False):
                raise UserError(f"{old} is the old name of {new}: give {new} once")
        return super().parse_args(ctx, rename_flags(args, self.renamed))

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except click.UsageError as exc:
            raise UserError(_one_line(exc.format_message())) from None

    def group_of(self, param: click.Parameter) -> str:
        """The heading ``param`` is listed under in ``--help``."""
        names = [param.name or "", *getattr(param, "opts", ()), *getattr(param, "secondary_opts", ())]
        for title, patterns in [*self.option_groups, GENERAL]:
            if any(fnmatch.fnmatchcase(name, pattern) for pattern in patterns for name in names):
                return title
        return OTHER

    def format_options(self, ctx, formatter):
        sections: dict[str, list[tuple[str, str]]] = {title: [] for title, _ in self.option_groups}
        sections[OTHER], sections[GENERAL[0]] = [], []
        for param in self.get_params(ctx):
            if not isinstance(param, click.Option):
                continue  # arguments are in the usage line and the docstring
            record = param.get_help_record(ctx)
            if record is not None:
                sections[self.group_of(param)].append(record)
        for title, records in sections.items():
            if records:
                with formatter.section(title):
                    formatter.write_dl(records)


class Group(click.Group):
    """A click group whose subcommands are :class:`Command` and whose own options (``--version``,
    ``--help``) are listed under "General", as every command's are."""

    command_class = Command
    group_of = Command.group_of
    option_groups: list[tuple[str, tuple[str, ...]]] = []

    def format_options(self, ctx, formatter):
        Command.format_options(self, ctx, formatter)  # type: ignore[arg-type]
        self.format_commands(ctx, formatter)


def rename_flags(args: Sequence[str], renamed: Mapping[str, str]) -> list[str]:
    """``args`` with each old spelling in ``renamed`` (also as ``--old=value``) replaced by the new
    one, and one deprecation line on stderr per old spelling used; nothing after ``--`` changes."""
    out, warned = [], set()
    for i, arg in enumerate(args):
        if arg == "--":
            return out + list(args[i:])
        flag, eq, value = arg.partition("=")
        if flag in renamed:
            if flag not in warned:
                click.echo(f"deprecated: {flag} is now {renamed[flag]} ({flag} goes in the next release)", err=True)
                warned.add(flag)
            arg = renamed[flag] + eq + value
        out.append(arg)
    return out


def ungrouped_options(command: click.Command, ctx: click.Context | None = None) -> list[str]:
    """The flags of ``command``'s options that no heading claims (listed under "Other options")."""
    if not isinstance(command, (Command, Group)):
        return [p.opts[0] for p in command.params if isinstance(p, click.Option)]
    ctx = ctx or click.Context(command)
    return [p.opts[0] for p in command.get_params(ctx) if isinstance(p, click.Option) and not p.hidden
            and command.group_of(p) == OTHER]


def quiet_option(fn: F) -> F:
    """``-q/--quiet``: no progress bars and no notes on stderr (the report itself is still printed)."""
    return click.option("-q", "--quiet", is_flag=True, help="No progress bars or notes on stderr.")(fn)


def json_option(what: str = "the report") -> Callable[[F], F]:
    """``--json [PATH]``: ``what`` as JSON on stdout (the text report then goes to stderr), or into
    the file PATH. Take the value with :func:`json_to_stdout`."""
    return click.option("--json", "json_path", is_flag=False, flag_value="-", default=None, metavar="[PATH]",
                        type=click.Path(dir_okay=False, allow_dash=True),
                        help=f"Print {what} as JSON on stdout (the text goes to stderr), or write it to PATH.")


def json_to_stdout(json_path: str | None) -> bool:
    """Whether ``--json`` asked for JSON on stdout (no PATH given)."""
    return json_path == "-"


def text_echo(json_path: str | None) -> Callable[..., None]:
    """Where the text report goes: stdout, or stderr when ``--json`` prints the JSON on stdout (so
    that ``tool --json | jq`` reads one document)."""
    return functools.partial(click.echo, err=True) if json_to_stdout(json_path) else click.echo


def emit_json(json_path: str | None, data: Any, echo: Callable[[str], None] = click.echo) -> None:
    """Write ``data`` where ``--json`` said: stdout (one JSON document) or the file PATH (then
    ``echo`` says so)."""
    import json

    if json_path is None:
        return
    if json_to_stdout(json_path):
        click.echo(json.dumps(data, indent=2, ensure_ascii=False, default=str))
    else:
        write_json(json_path, data)
        echo(f"wrote {json_path}")


class _NoBar:
    """What :func:`progress_bar` gives without tqdm: the same calls, nothing drawn."""

    n = 0

    def update(self, k: int = 1) -> None:
        self.n += k

    def close(self) -> None:
        pass


def progress_bar(total: int | None, desc: str, quiet: bool = False, unit: str = "it", initial: int = 0):
    """A tqdm bar on stderr, off when stderr is not a terminal (``disable=None``: a log file gets no
    carriage returns) or with ``--quiet``; without tqdm (a base install), no bar."""
    try:
        from tqdm import tqdm
    except ImportError:
        bar = _NoBar()
        bar.n = initial
        return bar
    return tqdm(total=total, desc=desc, unit=unit, initial=initial, disable=True if quiet else None, leave=False,
                file=sys.stderr)


class Interrupted(CerlError):
    """SIGINT or SIGTERM stopped a command (exit code 130, as a shell reports Ctrl-C)."""

    exit_code = 130


@contextlib.contextmanager
def interrupt_on_sigterm() -> Iterator[None]:
    """Within the block, SIGTERM (what batch schedulers and Ray send first) raises
    ``KeyboardInterrupt`` in the main thread, as SIGINT does, so one ``except`` handles both and
    every ``finally`` on the way out runs. Outside the main thread this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def signal_name(exc: KeyboardInterrupt) -> str:
    """``SIGTERM`` for an interrupt raised by :func:`interrupt_on_sigterm`, else ``SIGINT``."""
    return exc.args[0] if exc.args and exc.args[0] == "SIGTERM" else "SIGINT"


def check_output_path(path: str | Path | None, option: str) -> None:
    """Fail now, in one line, when ``path`` (given with ``option``) cannot be written as a file
    later: it is a folder, or its nearest existing ancestor is a file or not writable. A missing
    parent folder is fine (writers create it)."""
    if path is None:
        return
    target = Path(path)
    if target.is_dir():
        raise CerlError(f"{option} {path}: is a folder, expected a file path")
    _check_parent(target, option, path)


def check_output_folder(path: str | Path | None, option: str) -> None:
    """:func:`check_output_path` for an output folder: ``path`` is a folder or can be made one."""
    if path is None:
        return
    target = Path(path)
    if target.exists() and not target.is_dir():
        raise CerlError(f"{option} {path}: is a file, expected a folder")
    if not target.exists():
        _check_parent(target, option, path)
    elif not os.access(target, os.W_OK | os.X_OK):
        raise CerlError(f"{option} {path}: cannot write in this folder")


def _check_parent(target: Path, option: str, shown) -> None:
    ancestor = target.absolute().parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise CerlError(f"{option} {shown}: {ancestor} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise CerlError(f"{option} {shown}: cannot write in {ancestor}")




def reports_errors(fn: F) -> F:
    """Turn the project's errors (and unreadable files) into a one-line message with exit code 2
    (or the error's own ``exit_code``)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except CerlError as exc:
            error = UserError(str(exc))
            error.exit_code = getattr(exc, "exit_code", UserError.exit_code)
            raise error from None
        except OSError as exc:
            raise UserError(f"{exc.filename or ''}: {exc.strerror or exc}".lstrip(": ")) from None

    return wrapper  # type: ignore[return-value]


def version_option(prog_name: str) -> Callable[[F], F]:
    """``--version``: the package's version, the same for every tool."""
    from cerl_deploy import __version__

    return click.version_option(__version__, "--version", prog_name=prog_name, message="%(prog)s %(version)s")


PROBE_POLICIES = ("refuse", "warn", "off")  # cerl_deploy.probe.POLICIES, without importing onnxruntime here


def probe_option(fn: F) -> F:
    """``--probe refuse|warn|off``: what a bundle whose probe set fails on this CPU does."""
    return click.option("--probe", "probe_policy", type=click.Choice(PROBE_POLICIES), default="refuse",
                        show_default=True,
                        help="A bundle's model whose decisions on its bundled probe set fall short of the fp32 ones "
                             "on this CPU: refuse it, warn and go on, or skip the check.")(fn)


def load_bundle(path: str | Path, probe_policy: str = "refuse", **kwargs: Any):
    """``Runtime.load`` for a CLI: the probe check's verdict as one line (a warning too)."""
    import warnings

    from cerl_deploy.probe import ProbeWarning
    from cerl_deploy.runtime import Runtime

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ProbeWarning)
        runtime = Runtime.load(path, probe=probe_policy, **kwargs)
    for w in caught:
        click.echo(f"warning: {w.message}", err=True)
    if runtime.probe_report is not None:
        click.echo(runtime.probe_report.line(), err=True)
    return runtime
