"""The runtime must work where torch is not installed: import it with torch blocked."""

import subprocess
import sys

from conftest import TREES

BLOCK_TORCH = """
import sys

class BlockTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")

sys.meta_path.insert(0, BlockTorch())
"""

SCRIPT = BLOCK_TORCH + """
import cerl_deploy, cerl_deploy.checker, cerl_deploy.episodes, cerl_deploy.cli.run, cerl_deploy.cli.check
from cerl_deploy.envs import TASKS, make_env
for name in TASKS:
    make_env(name, image_size=32).reset(seed=0)
from cerl_deploy.cli.run import main
sys.argv = ["cerl-run", "--tree", sys.argv[1], "--env", "numberline", "--episodes", "3"]
try:
    main()
except SystemExit as exc:
    assert exc.code in (0, None), exc.code
assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules)
print("torch-free ok")
"""


def test_runtime_imports_and_runs_without_torch():
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(TREES / "numberline.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "torch-free ok" in proc.stdout


def test_the_blocker_really_blocks():
    proc = subprocess.run([sys.executable, "-c", BLOCK_TORCH + "import torch"], capture_output=True, text=True)
    assert proc.returncode != 0 and "torch is blocked" in proc.stderr
