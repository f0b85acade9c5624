"""Who answers a tree's conditions when no model does, behind one torch-free interface.

:class:`~cerl_deploy.experts.base.Expert` (label requests in, answers out, batched) is what
training buys labels from and what ``cerl-run`` asks tick by tick (through
:class:`~cerl_deploy.experts.answerer.ExpertAnswerer`). The experts, each written once: the
ground-truth oracle with optional label noise (:mod:`~cerl_deploy.experts.oracle`,
:mod:`~cerl_deploy.experts.noise`) and a real VLM (:mod:`~cerl_deploy.experts.vlm`, whose HTTP
client needs the ``[vlm]`` extra). :func:`make_expert` is the one place that chooses among them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from cerl_deploy.errors import CerlError
from cerl_deploy.experts.base import Expert, ExpertAnswer, LabelRequest, StreamingExpert
from cerl_deploy.experts.noise import LabelNoise

if TYPE_CHECKING:
    from cerl_deploy.experts.vlm.config import VLMConfig

EXPERTS = ("oracle", "vlm")
"""The expert kinds of ``--expert``."""


def make_expert(kind: str, *, noise: LabelNoise | None = None, seed: int | None = 0,
                vlm: "VLMConfig | None" = None, template: str | None = None) -> Expert:
    """The expert of ``--expert KIND``: the oracle (flipped by ``noise``, drawn from ``seed``) or
    the VLM behind ``vlm`` prompted with ``template`` (the task's prompt, or ``vlm.prompt_file``)."""
    if kind == "oracle":
        from cerl_deploy.experts.oracle import OracleExpert

        return OracleExpert(noise or LabelNoise(), seed=seed)
    if kind == "vlm":
        if vlm is None:
            raise CerlError("--expert vlm needs --vlm-base-url and --vlm-model")
        from cerl_deploy.experts.vlm.client import VLMClient
        from cerl_deploy.experts.vlm.expert import VLMExpert

        client = VLMClient(vlm, seed=seed)
        try:
            return VLMExpert(client, template)
        except BaseException:
            client.close()  # nothing else holds it yet
            raise
    raise CerlError(f"unknown expert {kind!r}; experts are {', '.join(EXPERTS)}")


__all__ = ["EXPERTS", "Expert", "ExpertAnswer", "LabelRequest", "StreamingExpert", "make_expert"]
