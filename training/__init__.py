"""CERL training (torch): the shared condition classifier, experts and the label store, BC,
DAgger, PPO over the factorized policy (RL_f) and the expanded baseline (RL_b), expert
regularization, evaluation and ``cerl-train``. Installed with the ``[train]`` extra."""

import os

# torch's OpenMP threads spin on their core while they wait for work (libgomp's default). On a
# machine whose cores are shared (other runs, other users), the spinning thread takes the time
# slice the working one needs: a PPO gradient step at batch 256 took 11.5 s on 2 threads against
# 4.7 s with a passive wait (2-core AMD EPYC, load about 20; docs/results.md). libgomp reads this
# once, when torch is first imported; setdefault keeps a user's own choice.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
