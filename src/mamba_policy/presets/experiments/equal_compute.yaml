# Paper-size policies at equal compute, as step counts (docs/results.md, "Paper sizes at equal compute"). The paper
# (Table I, docs/reference.md §9.1) trains every method for the same 3000 epochs and reports the 47.9 M Mamba Policy
# ahead of the 255 M DP3; a user with one machine gives each the same time instead. A time budget is not portable
# (the steps a CPU-minute buys differ by a factor of 2 or more between the Xeons these ran on), so each method here
# trains for the optimizer steps it reached in 15 minutes of one core in `equal_compute_minutes` (one torch thread,
# CPU clock, the first machine), rounded to a multiple of 5: DP3 280 (it reached 282 and 294), Mamba Policy 1010
# (1012), as released 1285 (1287). Every cell is then the same on every machine and resumes anywhere.
# The training preset is `paper` otherwise (AdamW 1e-4, batch 128, EMA, cosine) with a 2.5 % warm-up (the share the
# paper's 500 steps are of its schedule), 10 scripted-expert demos, 512 points, horizon 4 / To 2 / Ta 3, the paper's
# widths. An evaluation of 10 episodes after the epochs that cross each fifth of the steps (5 per cell, for SR_5), then
# the last EMA checkpoint on 100 fresh episodes. `mamba_policy_released` is the network the authors trained (its
# attention never runs). The `*_280steps` methods are the equal-steps view: the Mamba Policies for DP3's 280 steps.
# Labels count denoiser parameters, as the paper does (`mamba-policy info`; the point encoder adds 0.06 M to each).
name: equal_compute
description: "Paper-size DP3, Mamba Policy and Mamba Policy as released, each for the steps 15 minutes of one core bought it"
paper: "docs/reference.md §9.1 (paper Table I), at equal training time instead of equal epochs"
metric: SR_5
tasks: [metaworld/assembly, metaworld/stick-push]
methods:
  - {name: dp3, label: "DP3 (255 M)",
     overrides: ["train.max_steps=280", "train.warmup_steps=7", "train.eval_every_steps=56"]}
  - {name: mamba_policy, label: "Mamba Policy (47.9 M)",
     overrides: ["train.max_steps=1010", "train.warmup_steps=25", "train.eval_every_steps=202"]}
  - {name: mamba_policy_released, label: "Mamba Policy as released (31.3 M)",
     overrides: ["train.max_steps=1285", "train.warmup_steps=32", "train.eval_every_steps=257"]}
  - {name: mamba_policy_280steps, preset: mamba_policy, label: "Mamba Policy (47.9 M), 280 steps",
     overrides: ["train.max_steps=280", "train.warmup_steps=7", "train.eval_every_steps=56"]}
  - {name: mamba_policy_released_280steps, preset: mamba_policy_released,
     label: "Mamba Policy as released (31.3 M), 280 steps",
     overrides: ["train.max_steps=280", "train.warmup_steps=7", "train.eval_every_steps=56"]}
views:
  - title: "Equal compute: the steps 15 CPU-minutes bought each method"
    note: "DP3 280 steps, Mamba Policy 1010, as released 1285: what one core's 15 minutes of training bought each on the machine that fixed them."
    methods: [dp3, mamba_policy, mamba_policy_released]
  - title: "Equal steps: DP3's 280"
    note: "The same 280 optimizer steps, warm-up and evaluations for all three; DP3's rows are its cells of the equal-compute view."
    methods: [dp3, mamba_policy_280steps, mamba_policy_released_280steps]
seeds: [0, 1, 2]
train_preset: paper
overrides: ["train.threads=1", "train.eval_every=0", "train.eval_episodes=10", "train.eval_envs=5",
            "train.checkpoint_every=10"]
final_eval_episodes: 100
final_eval_envs: 10
budgets:
  smoke:
    description: "plumbing check: one seed, tiny nets, 6 steps with an evaluation after every 2, 4 final episodes"
    seeds: [0]
    overrides: ["policy.down_dims=[32,64,128]", "train.eval_episodes=2", "train.eval_envs=1",
                "train.checkpoint_every=1", "train.batch_size=16"]
    method_overrides: ["train.max_steps=6", "train.eval_every_steps=2", "train.warmup_steps=1"]  # after the methods' own
    final_eval_episodes: 4
    final_eval_envs: 2
