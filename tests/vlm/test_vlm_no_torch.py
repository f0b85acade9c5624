"""The VLM client, prompts, the local server and ``cerl-run --expert vlm`` work without torch."""

import subprocess
import sys
from pathlib import Path

TREE = Path(__file__).resolve().parents[2] / "examples" / "trees" / "numberline.json"

SCRIPT = """
import sys

class BlockTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")

sys.meta_path.insert(0, BlockTorch())
import cerl_deploy.experts, cerl_deploy.experts.answerer, cerl_deploy.experts.vlm.expert, cerl_deploy.experts.vlm.options
from tests.helpers.fake_vlm_server import FakeVLMServer
from cerl_deploy.cli.run import main

with FakeVLMServer() as server:
    sys.argv = ["cerl-run", "--tree", sys.argv[1], "--env", "numberline", "--episodes", "2", "--image-size", "32",
                "--expert", "vlm", "--vlm-base-url", server.url, "--vlm-model", "oracle-echo"]
    try:
        main()
    except SystemExit as exc:
        assert exc.code in (0, None), exc.code
    assert server.answered and all(e.prompt.startswith("Game: NumberLine-v0") for e in server.exchanges)
assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules)
print("vlm torch-free ok")
"""


def test_cerl_run_vlm_is_torch_free():
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(TREE)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert "vlm torch-free ok" in proc.stdout and "success rate        100.00 %" in proc.stdout
