# Paper Table I (docs/reference.md §9.1): SR_5 (%), mean ± population std over seeds 0, 1, 2, DP3 against Mamba Policy.
# Full budget (the top level): train preset `paper` — 3000 epochs of batch 128, AdamW 1e-4, cosine with 500 warm-up
# steps, EMA, 20 evaluation episodes every 200 epochs (15 evaluations feed SR_K) — 3 seeds, and a final evaluation of
# the last EMA checkpoint over 100 fresh episodes per seed. Adroit needs gymnasium-robotics (the `adroit` extra);
# without it select the MetaWorld half with `--tasks metaworld`. DexArt is not available.
name: main_table
description: "Main table: DP3 vs Mamba Policy on Adroit hammer/door/pen and MetaWorld assembly/disassemble/stick-push"
paper: "docs/reference.md §9.1 (paper Table I), SR_5"
metric: SR_5
tasks: [adroit/hammer, adroit/door, adroit/pen, metaworld/assembly, metaworld/disassemble, metaworld/stick-push]
methods:
  - {name: dp3, label: "DP3"}
  - {name: mamba_policy, label: "Mamba Policy"}
seeds: [0, 1, 2]
train_preset: paper
final_eval_episodes: 100
final_eval_envs: 4
budgets:
  cpu:
    description: "2-core CPU (14–46 min a cell there, two cells at a time under load): both UNets at down_dims [64,128,256] (= mamba_policy_small / dp3_small), train preset cpu (batch 64, lr 1e-3) cut to 400 optimizer steps, 10 evaluation episodes every 9 epochs, 100 final episodes"
    train_preset: cpu
    overrides: ["policy.down_dims=[64,128,256]", "train.max_steps=400", "train.eval_every=9", "train.eval_episodes=10"]
    final_eval_episodes: 100
    final_eval_envs: 8
  smoke:
    description: "plumbing check: one seed, tiny nets, 2 epochs with a 2-episode evaluation after each, 4 final episodes"
    train_preset: cpu
    seeds: [0]
    overrides: ["policy.down_dims=[32,64,128]", "train.epochs=2", "train.eval_every=1", "train.eval_episodes=2", "train.checkpoint_every=1"]
    final_eval_episodes: 4
    final_eval_envs: 2
