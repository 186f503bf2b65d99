# Paper-size policies at equal training time, as a true time budget on the machine that runs it (docs/results.md,
# "Paper sizes at equal compute"). The paper (Table I, docs/reference.md §9.1) trains every method for the same 3000
# epochs and reports the 47.9 M Mamba Policy ahead of the 255 M DP3; a user with one machine gives each the same time
# instead. Here each cell trains for 15 minutes of its process's CPU time on one torch thread (train.budget_clock=cpu:
# other work on the machine does not eat into it), with the schedule of the train preset `paper` (AdamW 1e-4, batch
# 128, EMA, cosine with warm-up) fitted to those minutes (train/budget.py). 10 scripted-expert demos, 512 points,
# horizon 4 / To 2 / Ta 3, the paper's widths. Evaluations of 10 episodes after every 3 minutes of training (5 per
# cell, for SR_5), then the last EMA checkpoint on 100 fresh episodes. `mamba_policy_released` is the network the
# authors trained (its attention never runs).
# The steps a CPU-minute buys differ from machine to machine (one Xeon ran the same cells 2.6-2.9x slower per
# CPU-second than another), so this answers "which is better in 15 minutes of *my* CPU"; `equal_compute` runs the
# same study as fixed step counts, taken from this preset's first cells, and gives the same numbers on every machine.
name: equal_compute_minutes
description: "Paper-size DP3, Mamba Policy and Mamba Policy as released, each given 15 CPU-minutes of training on one thread"
paper: "docs/reference.md §9.1 (paper Table I), at equal training time instead of equal epochs"
metric: SR_5
tasks: [metaworld/assembly, metaworld/stick-push]
methods:
  - {name: dp3, label: "DP3 (255 M)"}
  - {name: mamba_policy, label: "Mamba Policy (47.9 M)"}
  - {name: mamba_policy_released, label: "Mamba Policy as released (31.3 M)"}
seeds: [0, 1, 2]
train_preset: paper
overrides: ["train.max_minutes=15", "train.budget_clock=cpu", "train.threads=1", "train.eval_every=0",
            "train.eval_every_minutes=3", "train.eval_episodes=10", "train.eval_envs=5", "train.checkpoint_every=10"]
final_eval_episodes: 100
final_eval_envs: 10
budgets:
  smoke:
    description: "plumbing check: one seed, tiny nets, 5 CPU-seconds of training with a timed evaluation after 2 s, 4 final episodes"
    seeds: [0]
    overrides: ["policy.down_dims=[32,64,128]", "train.max_minutes=0.0834", "train.eval_every_minutes=0.0334",
                "train.eval_episodes=2", "train.eval_envs=1", "train.checkpoint_every=1", "train.batch_size=16"]
    final_eval_episodes: 4
    final_eval_envs: 2
