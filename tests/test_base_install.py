"""The base install (``pip install cerl-deploy``: numpy, onnxruntime, py_trees, click) runs a bundle.

Each check runs in a fresh interpreter with the optional packages blocked (torch, gymnasium,
minigrid, httpx, rerun, PIL): a bundle loads and acts, ``cerl-check`` proves a tree,
``cerl-export --verify-bundle`` reads the bundle back, and everything that needs an extra says so
in one line that names it. CI also runs this file in a venv holding the base package alone (plus
pytest and onnx, which the toy model builder needs), where those packages are really absent.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from cerl_deploy.bundle import write_bundle
from cerl_deploy.tree import TreeSpec
from tests.helpers.toy_onnx import toy_model
from tests.helpers.trees import ROOT, TREES

OPTIONAL = ("torch", "gymnasium", "minigrid", "httpx", "rerun", "PIL", "pygame", "tqdm", "matplotlib")
SIDE = 32

BLOCKER = f"""
import sys

class BlockOptional:
    '''Raise ImportError for the optional packages, as where they are not installed.'''

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {OPTIONAL!r}:
            raise ImportError(f"{{name}} is blocked in this test")

sys.meta_path.insert(0, BlockOptional())


def cli(main, *args):
    '''Run a click command; return its exit code and what it printed (stdout + stderr).'''
    import contextlib, io
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            main.main(list(args), prog_name="cmd", standalone_mode=True)
            code = 0
        except SystemExit as exc:
            code = exc.code or 0
    return code, out.getvalue()
"""


def run_blocked(script: str, *args: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-c", BLOCKER + script, *map(str, args)], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def one_line(output: str) -> str:
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1, output
    assert "Traceback" not in output
    return lines[0]


@pytest.fixture
def bundle(tmp_path):
    spec = TreeSpec.load(TREES / "numberline.json")
    path = tmp_path / "numberline.cerl"
    model = toy_model(spec.vocabulary, SIDE, task="numberline", tree_sha256=spec.sha256).SerializeToString()
    write_bundle(path, tree_json=spec.canonical_json(), vocabulary=list(spec.vocabulary), model_onnx=model,
                 info={"precision": "fp32", "task": "numberline"})
    return path


def test_the_blocker_blocks():
    proc = subprocess.run([sys.executable, "-c", BLOCKER + "import PIL"], capture_output=True, text=True)
    assert proc.returncode != 0 and "PIL is blocked" in proc.stderr


def test_a_bundle_loads_and_acts(bundle):
    proc = run_blocked("""
import numpy as np
import cerl_deploy
from cerl_deploy import Runtime
rt = Runtime.load(sys.argv[1])
frame = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
assert rt.act(frame) in rt.actions
actions = rt.act_batch(np.stack([frame] * 5))
assert len(actions) == 5 and set(actions) <= set(rt.actions)
assert rt.act(frame) == actions[0]  # the same image, the same greedy action
loaded = sorted(m for m in sys.modules if m.split(".")[0] in {optional!r})
assert not loaded, loaded
print("acted", rt.act(frame))
""".replace("{optional!r}", repr(OPTIONAL)), bundle)
    assert proc.stdout.startswith("acted ")


def test_cerl_check_and_verify_bundle(bundle):
    proc = run_blocked("""
from cerl_deploy.cli.check import main as check
from exporters.cli import main as export
code, out = cli(check, sys.argv[1])
assert code == 0 and "ok: every tick ends at exactly one action" in out, out
from cerl_deploy.tasks import TASKS  # the registry and its package data need no extra
for task in TASKS.values():
    code, out = cli(check, str(task.tree_file))
    assert code == 0 and "ok:" in out and "{condition}" in task.prompt_template(), (task.name, out)
    assert task.values("paper").budget > 0
code, out = cli(export, "--verify-bundle", sys.argv[2])
assert code == 0 and "valid cerl bundle" in out, out
print("checked")
""", TREES / "frozenlake.json", bundle)
    assert "checked" in proc.stdout


@pytest.mark.parametrize(("extra", "script"), [
    ("tasks", "from cerl_deploy.cli.check import main\nprint(cli(main, '--env', 'frozenlake-4x4', sys.argv[1]))"),
    ("tasks", "from cerl_deploy.cli.run import main\n"
              "print(cli(main, '--tree', sys.argv[1], '--env', 'frozenlake-4x4', '--episodes', '1'))"),
    ("tasks", "from cerl_deploy.cli.run import main\nprint(cli(main, '--bundle', sys.argv[2], '--episodes', '1'))"),
    ("vlm", "try:\n    import cerl_deploy.experts.vlm.client\nexcept ImportError as exc:\n    print((2, str(exc)))"),
    ("rerun", "from cerl_deploy.rerun_log import RerunLogger\nfrom cerl_deploy.tree import TreeSpec\n"
              "from cerl_deploy.errors import CerlError\ntry:\n    RerunLogger(TreeSpec.load(sys.argv[1]))\n"
              "except CerlError as exc:\n    print((2, str(exc)))"),
])
def test_a_missing_extra_is_one_line_that_names_it(extra, script, bundle):
    code, out = eval(run_blocked(script, TREES / "frozenlake.json", bundle).stdout.strip().splitlines()[-1])
    assert code == 2
    assert one_line(out).endswith(f"pip install 'cerl-deploy[{extra}]'"), out


@pytest.mark.parametrize("args", [["--help"], ["--env", "numberline", "--out", "x"]])
def test_cerl_train_without_the_train_extra_names_it(args):
    proc = subprocess.run([sys.executable, "-c", BLOCKER + "import runpy\nrunpy.run_module('training.cli', run_name='__main__')",
                           *args], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2 and proc.stdout == ""
    assert one_line(proc.stderr) == "Error: cerl-train needs the [train] extra: pip install 'cerl-deploy[train]'"
