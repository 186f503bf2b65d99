# Paper's efficiency table (docs/reference.md §9.2): the success columns, SR_1 (%) on three hard MetaWorld tasks.
# The other columns (parameters, FLOPs, memory) are measurements of the networks, not of training runs: they are not
# part of this sweep. Full budget: train preset `paper` (3000 epochs), seeds 0, 1, 2, 100 final episodes per seed.
name: efficiency
description: "Efficiency table's tasks: DP3 vs Mamba Policy on MetaWorld stick-pull, disassemble, pick-out-of-hole"
paper: "docs/reference.md §9.2 (paper's efficiency table), SR_1"
metric: SR_1
tasks: [metaworld/stick-pull, metaworld/disassemble, metaworld/pick-out-of-hole]
methods:
  - {name: dp3, label: "DP3"}
  - {name: mamba_policy, label: "Mamba Policy"}
seeds: [0, 1, 2]
train_preset: paper
final_eval_episodes: 100
final_eval_envs: 4
budgets:
  cpu:
    description: "2-core CPU: both UNets at down_dims [64,128,256], train preset cpu (300 epochs of batch 64), 100 final episodes"
    train_preset: cpu
    overrides: ["policy.down_dims=[64,128,256]"]
    final_eval_episodes: 100
    final_eval_envs: 2
  smoke:
    description: "plumbing check: one seed, tiny nets, 2 epochs with a 2-episode evaluation after each, 4 final episodes"
    train_preset: cpu
    seeds: [0]
    overrides: ["policy.down_dims=[32,64,128]", "train.epochs=2", "train.eval_every=1", "train.eval_episodes=2", "train.checkpoint_every=1"]
    final_eval_episodes: 4
    final_eval_envs: 2
