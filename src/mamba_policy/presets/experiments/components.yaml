# Paper Table IV (docs/reference.md §9.4): which parts of the XMamba block matter, on Adroit Door; SR_5, SR_3, SR_1 (%),
# mean ± population std over seeds 0, 1, 2. "full" is the paper's block with attention executed (preset mamba_policy);
# the released code never ran attention, so the paper's "full" row was computed as mamba_mlp (docs/reference.md §9.4 note;
# add preset mamba_policy_released as a method to reproduce that row as run). Full budget: train preset `paper`
# (3000 epochs), 3 seeds, 100 final episodes per seed. Needs Adroit (the `adroit` extra).
name: components
description: "Component ablation on Adroit Door: FiLM only; Mamba+MLP; attention+MLP; Mamba+attention; full"
paper: "docs/reference.md §9.4 (paper Table IV), SR_5 / SR_3 / SR_1"
metric: SR_5
tasks: [adroit/door]
methods:
  - {name: film_only, preset: mamba_policy_film_only, label: "FiLM only (baseline)"}
  - {name: mamba_mlp, preset: mamba_policy_mamba_mlp, label: "Mamba + MLP"}
  - {name: attn_mlp, preset: mamba_policy_attn_mlp, label: "Attention + MLP"}
  - {name: mamba_attn, preset: mamba_policy_mamba_attn, label: "Mamba + attention"}
  - {name: full, preset: mamba_policy, label: "Mamba + attention + MLP (full)"}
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
