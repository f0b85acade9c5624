"""torch eager on the same checkpoint as an exported model: ``cerl-bench --checkpoint``'s baseline.

It lives here, not in ``cerl_deploy``, because the runtime package never imports torch.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from cerl_deploy.benchmark import Variant
from cerl_deploy.errors import CerlError
from cerl_deploy.executor import Executor
from cerl_deploy.runtime import Runtime
from training.checkpoint import Checkpoint


def torch_variants(runtime: Runtime, checkpoint: str, threads: int, obs: np.ndarray) -> tuple[list[Variant], dict]:
    """torch eager on the same checkpoint with the same thread count: a bare call and a full tick."""
    ckpt = Checkpoint.load(checkpoint)
    model = ckpt.model.eval()
    torch.set_num_threads(max(1, threads or os.cpu_count() or 1))
    index = {q: i for i, q in enumerate(ckpt.vocabulary)}
    missing = [q for q in runtime.tree.vocabulary if q not in index]
    if missing:
        raise CerlError(f"{checkpoint}: the checkpoint's vocabulary lacks {missing}")
    cols = np.array([index[q] for q in runtime.tree.vocabulary])
    thresholds = runtime.thresholds
    executor = Executor(runtime.tree)
    tensors = [torch.from_numpy(np.ascontiguousarray(o[None])) for o in obs]

    def bare(i: int) -> None:
        with torch.inference_mode():
            model.probs(tensors[i])

    def tick(i: int) -> str:
        with torch.inference_mode():
            p = model.probs(tensors[i])[0].numpy()
        return executor.tick_probs(p[cols], thresholds).action

    with torch.inference_mode():
        ref = model.probs(tensors[0])[0].numpy()[cols]
    parity = float(np.abs(ref - runtime.probs(obs[0])[0]).max())
    info = {"torch_version": torch.__version__, "torch_threads": torch.get_num_threads(),
            "max_abs_prob_diff_vs_onnx": parity}
    return [Variant("torch eager: bare model call", bare), Variant("torch eager: tick", tick)], info
