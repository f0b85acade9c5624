"""The runtime must work where torch is not installed: import it with torch blocked."""

import subprocess
import sys

from tests.helpers.trees import TREES

from tests.helpers.toy_onnx import write_toy_model  # noqa: E402  (onnx.helper, no torch)

BLOCK_TORCH = """
import sys

class BlockTorch:
    attempts = []  # a `try: import torch` that swallows the ImportError is still caught here

    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            import traceback
            BlockTorch.attempts.append("".join(traceback.format_stack(limit=8)))
            raise ImportError("torch is blocked in this test")

sys.meta_path.insert(0, BlockTorch())
"""

SCRIPT = BLOCK_TORCH + """
import cerl_deploy, cerl_deploy.checker, cerl_deploy.tasks.episodes, cerl_deploy.cli.run, cerl_deploy.cli.check
from cerl_deploy.tasks import TASKS, make_env
for name in TASKS:
    make_env(name, image_size=32).reset(seed=0)
from cerl_deploy.cli.run import main
sys.argv = ["cerl-run", "--tree", sys.argv[1], "--env", "numberline", "--episodes", "3"]
try:
    main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
assert not BlockTorch.attempts, BlockTorch.attempts[0]
print("torch-free ok")
"""

RUNTIME_SCRIPT = BLOCK_TORCH + """
import numpy as np
import cerl_deploy, cerl_deploy.runtime, cerl_deploy.condition_model, cerl_deploy.decision
import cerl_deploy.rerun_log, cerl_deploy.trace, cerl_deploy.benchmark, cerl_deploy.bundle, cerl_deploy.cli.bench
from cerl_deploy import Runtime
tree, model = sys.argv[1], sys.argv[2]
rt = Runtime.from_files(tree=tree, model=model)
assert rt.act(np.zeros((32, 32, 3), np.uint8)) in rt.actions
assert len(rt.act_batch(np.zeros((4, 32, 32, 3), np.uint8))) == 4
from cerl_deploy.cli.run import main
sys.argv = ["cerl-run", "--tree", tree, "--model", model, "--episodes", "2"]
try:
    main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
assert not BlockTorch.attempts, BlockTorch.attempts[0]
print("runtime torch-free ok")
"""


def test_runtime_imports_and_runs_without_torch():
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(TREES / "numberline.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "torch-free ok" in proc.stdout


def test_deployment_runtime_runs_without_torch(tmp_path):
    from cerl_deploy.tree import TreeSpec

    tree = TREES / "numberline.json"
    model = write_toy_model(tmp_path / "m.onnx", TreeSpec.load(tree).vocabulary, 32, task="numberline")
    proc = subprocess.run([sys.executable, "-c", RUNTIME_SCRIPT, str(tree), str(model)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "runtime torch-free ok" in proc.stdout


def test_the_blocker_really_blocks():
    proc = subprocess.run([sys.executable, "-c", BLOCK_TORCH + "import torch"], capture_output=True, text=True)
    assert proc.returncode != 0 and "torch is blocked" in proc.stderr
