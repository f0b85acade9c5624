"""A real VLM as the expert: the paper's prompts, an OpenAI-compatible client, answer parsing.

Torch-free (``cerl-run`` and training use it). :mod:`~cerl_deploy.experts.vlm.prompts` fills the
task prompts (each task's prompt file lives in its task folder), :mod:`~cerl_deploy.experts.vlm.parse`
reads the JSON verdict, :mod:`~cerl_deploy.experts.vlm.client` talks to the server (retries,
backoff, concurrency, usage and cost), :mod:`~cerl_deploy.experts.vlm.expert` is the
:class:`~cerl_deploy.experts.base.Expert` behind it, and :mod:`~cerl_deploy.experts.vlm.config`
holds its settings (from which :mod:`~cerl_deploy.experts.vlm.options` generates the ``--vlm-*``
options).

The client needs the ``[vlm]`` extra (httpx, pillow); the settings, the prompts and the parser do
not, so importing this package never imports httpx.
"""
