"""The training options shared by ``cerl-train``, ``training.table`` and ``training.compare``.

Each decorator adds one option named after its ``TrainArgs`` field, so a command can hand what it
receives to ``TrainArgs`` (or to ``cerl-train``) unchanged. ``None`` means "the profile's value".
"""

from __future__ import annotations

import click

from training.config import BC_LABELS, PROFILES
from training.imitation import DAGGER_REPEATS
from training.model import IMAGE_ENCODERS, MAX_IMAGE_SIZE, MIN_IMAGE_SIZE
from training.supervised import AUGMENTS, CLASS_WEIGHTS, PATIENCE_FROM

profile = click.option("--profile", type=click.Choice(list(PROFILES)), default="cpu", show_default=True,
                       help="paper = Table 5; cpu = minutes on a 2-core CPU.")
threads = click.option("--threads", type=click.IntRange(min=1), default=None,
                       help="torch intra-op threads (per run).")
iterations = click.option("--iterations", type=click.IntRange(min=1), default=None,
                          help="PPO iterations (default: the profile's).")
image_size = click.option("--image-size", type=click.IntRange(min=MIN_IMAGE_SIZE, max=MAX_IMAGE_SIZE), default=None,
                          help="Image side in pixels (default: the profile's).")
image_encoder = click.option(
    "--image-encoder", type=click.Choice(IMAGE_ENCODERS), default=None,
    help="The classifier's image encoder: table3 (the paper's, the default) or pooled (translation-invariant: "
         "convolutions, then their maximum and mean over the image, so what is learned at one place holds at all).")
num_envs = click.option("--num-envs", type=click.IntRange(min=1), default=None,
                        help="Vectorized envs (default: the profile's).")
minibatch_size = click.option(
    "--minibatch-size", type=click.IntRange(min=1), default=None,
    help="PPO transitions per gradient step (RL_f: env steps; RL_b: decisions; default: the profile's).")
minibatches = click.option(
    "--minibatches", "num_minibatches", type=click.IntRange(min=1), default=None,
    help="Split each rollout into this many minibatches instead (the same optimizer steps for RL_f and RL_b).")
eval_interval = click.option("--eval-interval", type=click.IntRange(min=1), default=None,
                             help="PPO iterations between evaluations (default: the profile's).")
value_loss = click.option(
    "--value-loss", type=click.Choice(["mse", "huber"]), default=None,
    help="Critic loss: mse, or huber (the MSE below an error of 1, linear beyond; default: the profile's).")
normalize_rewards = click.option(
    "--normalize-rewards/--raw-rewards", default=None,
    help="Scale PPO rewards by the running std of the discounted return (default: the profile's).")
critic_warmup = click.option(
    "--critic-warmup", type=click.IntRange(min=0), default=None, metavar="N",
    help="Fit the critic alone for the first N PPO iterations, the classifier kept as imitation left it (default 0).")
revisit_penalty = click.option(
    "--revisit-penalty", type=click.FloatRange(min=0), default=None, metavar="R",
    help="Take R off the reward of a PPO step onto a frame already seen in its episode: the greedy policy "
         "would loop there until the step limit (default 0).")
sup_class_weight = click.option(
    "--sup-class-weight", type=click.Choice(CLASS_WEIGHTS), default="none", show_default=True,
    help="balanced: weigh both answers of every query alike in the BC / DAgger loss.")
sup_augment = click.option(
    "--sup-augment", type=click.Choice(AUGMENTS), default="none", show_default=True,
    help="rot90: turn BC / DAgger training images by random multiples of 90 degrees (BabyAI, own tasks); "
         "mirror: mirror one in two left to right, swapping left and right queries; dihedral: both (BabyAI); "
         "transpose: mirror one in two over the main diagonal, swapping right for down and left for up (FrozenLake).")
sup_patience_from = click.option(
    "--sup-patience-from", type=click.Choice(PATIENCE_FROM), default="start", show_default=True,
    help="When BC / DAgger's early-stopping patience starts: at the first epoch (Table 5), or at the first "
         "whose validation accuracy beats the per-query base rates (a fit stuck on them goes on).")
bc_labels = click.option(
    "--bc-labels", type=click.Choice(BC_LABELS), default="visited", show_default=True,
    help="What BC's expert episodes label: the visited queries, or all queries of each state (each a label).")
bc_explore = click.option(
    "--bc-explore", type=click.FloatRange(0, 1, max_open=True), default=0.0, show_default=True, metavar="P",
    help="BC's expert episodes take a random action of the tree's with probability P at each step "
         "(labels stay the expert's; every episode is kept).")
bc_unvisited = click.option(
    "--bc-unvisited", type=click.FloatRange(0, 1), default=0.0, show_default=True, metavar="P",
    help="BC's expert episodes also label each query their traversal does not visit on a state with "
         "probability P (each a label; 1 is --bc-labels all).")
dagger_beta0 = click.option(
    "--dagger-beta0", type=click.FloatRange(0, 1), default=None, metavar="B",
    help="DAgger: probability that the expert, not the learner, acts at a tick in the first iteration "
         "(default 1.0, the paper's; lower puts more of the budget on the learner's own states).")
dagger_alpha = click.option(
    "--dagger-alpha", type=click.FloatRange(0, 1, min_open=True), default=None, metavar="A",
    help="DAgger: the expert's share decays as B * A**iteration (default 0.95, the paper's).")
dagger_quota = click.option(
    "--dagger-quota", type=click.IntRange(1), default=None, metavar="N",
    help="DAgger: labels bought per iteration, the last one getting what remains (default: the task's, "
         "a tenth of the profile's budget). With --dagger-alpha near 0, the budget less N goes to the "
         "states of the learner fitted on the first N.")
dagger_repeats = click.option(
    "--dagger-repeats", type=click.Choice(DAGGER_REPEATS), default=None,
    help="DAgger: keep every labelled visit in the aggregate (keep, Algorithm 2's; the default) or each "
         "(image, query) pair once per episode (once: a learner stuck on one state adds it once, not once "
         "per step until the step limit).")
loop_labels = click.option(
    "--loop-labels", type=click.IntRange(0), default=0, show_default=True, metavar="N",
    help="RL with ER: keep N labels of the budget for the states the greedy policy loops on. After each "
         "evaluation but the last, it plays --loop-episodes training episodes; where an image repeats, the expert "
         "labels the queries of the states of that cycle, and ER fits them.")
loop_episodes = click.option(
    "--loop-episodes", type=click.IntRange(1), default=50, show_default=True, metavar="E",
    help="Greedy training episodes per loop round (--loop-labels).")
loop_share = click.option(
    "--loop-share", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=0.5, show_default=True,
    metavar="F", help="Share of every ER batch drawn from the loop rounds' pairs once there are any (--loop-labels).")
tensorboard = click.option(
    "--tensorboard/--no-tensorboard", default=True, show_default=True,
    help="Also write TensorBoard event files to OUT/tensorboard (needs the tensorboard package: "
         "pip install 'cerl-deploy[tensorboard]'; metrics.jsonl and metrics.csv are always written).")


def rl_settings(fn):
    """The RL settings a multi-run driver (training.compare, cerl-sweep) passes to every run."""
    for option in reversed((iterations, image_size, image_encoder, num_envs, minibatch_size, minibatches, eval_interval,
                            value_loss, normalize_rewards, critic_warmup, revisit_penalty)):
        fn = option(fn)
    return fn


def supervised_settings(fn):
    """How the expert's labels are bought and learned (cerl-train, cerl-sweep): what to label, weights, augmentation."""
    for option in reversed((sup_class_weight, sup_augment, sup_patience_from, bc_labels, bc_explore, bc_unvisited,
                            dagger_beta0, dagger_alpha, dagger_quota, dagger_repeats, loop_labels, loop_episodes,
                            loop_share)):
        fn = option(fn)
    return fn
