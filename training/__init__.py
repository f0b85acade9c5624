"""CERL training (torch): the shared condition classifier, experts and the label store, BC,
DAgger, PPO over the factorized policy (RL_f) and the expanded baseline (RL_b), expert
regularization, evaluation and ``cerl-train``. Installed with the ``[train]`` extra."""
