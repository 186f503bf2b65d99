# Paper Table III (docs/reference.md §9.3): the XMamba UNet with each SSM mixer against DP3 on Adroit Pen;
# SR_5, SR_3 and SR_1 (%), mean ± population std over seeds 0, 1, 2. Full budget: train preset `paper`
# (3000 epochs), 3 seeds, 100 final episodes per seed. Needs Adroit (the `adroit` extra).
name: ssm_variants
description: "SSM variants on Adroit Pen: Mamba-1, Mamba-2, bidirectional Mamba, Hydra, against DP3"
paper: "docs/reference.md §9.3 (paper Table III), SR_5 / SR_3 / SR_1"
metric: SR_5
tasks: [adroit/pen]
methods:
  - {name: dp3, label: "DP3"}
  - {name: mamba_policy, label: "Mamba-V1"}
  - {name: mamba_policy_v2, label: "Mamba-V2"}
  - {name: mamba_policy_bi, label: "Bi-SSM"}
  - {name: mamba_policy_hydra, label: "Hydra"}
seeds: [0, 1, 2]
train_preset: paper
final_eval_episodes: 100
final_eval_envs: 4
budgets:
  cpu:
    description: "2-core CPU: every UNet at down_dims [64,128,256], train preset cpu (300 epochs of batch 64), 100 final episodes"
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
