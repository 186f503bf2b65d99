# Paper's horizon ablation (docs/reference.md §9.5, a figure): prediction horizons T = 4, 8, 16, 32 for Mamba Policy and
# DP3 on Adroit Pen; the paper quotes SR_1 at T = 4 (53.3 vs 45.0, the Table III numbers). The paper does not say how
# To and Ta were set per horizon. Here To = 2 and Ta = 3 at every horizon: only the length of the denoised sequence
# changes, the policy sees and executes the same steps, and T = 4 is exactly the Table III setting. (The other
# reading, executing the whole predicted future Ta = T − To + 1, changes the control rate too.) T must be divisible
# by 4 for the 3-level UNet. Full budget: train preset `paper` (3000 epochs), 3 seeds, 100 final episodes per seed.
name: horizon
description: "Horizon ablation on Adroit Pen: T = 4, 8, 16, 32 with To = 2, Ta = 3, Mamba Policy vs DP3"
paper: "docs/reference.md §9.5 (paper's horizon figure), SR_1"
metric: SR_1
tasks: [adroit/pen]
methods:
  - {name: mamba_policy_T4, preset: mamba_policy, label: "Mamba Policy, T=4", overrides: [policy.horizon=4, policy.n_obs_steps=2, policy.n_action_steps=3]}
  - {name: mamba_policy_T8, preset: mamba_policy, label: "Mamba Policy, T=8", overrides: [policy.horizon=8, policy.n_obs_steps=2, policy.n_action_steps=3]}
  - {name: mamba_policy_T16, preset: mamba_policy, label: "Mamba Policy, T=16", overrides: [policy.horizon=16, policy.n_obs_steps=2, policy.n_action_steps=3]}
  - {name: mamba_policy_T32, preset: mamba_policy, label: "Mamba Policy, T=32", overrides: [policy.horizon=32, policy.n_obs_steps=2, policy.n_action_steps=3]}
  - {name: dp3_T4, preset: dp3, label: "DP3, T=4", overrides: [policy.horizon=4, policy.n_obs_steps=2, policy.n_action_steps=3]}
  - {name: dp3_T8, preset: dp3, label: "DP3, T=8", overrides: [policy.horizon=8, policy.n_obs_steps=2, policy.n_action_steps=3]}
  - {name: dp3_T16, preset: dp3, label: "DP3, T=16", overrides: [policy.horizon=16, policy.n_obs_steps=2, policy.n_action_steps=3]}
  - {name: dp3_T32, preset: dp3, label: "DP3, T=32", overrides: [policy.horizon=32, policy.n_obs_steps=2, policy.n_action_steps=3]}
seeds: [0, 1, 2]
train_preset: paper
final_eval_episodes: 100
final_eval_envs: 4
budgets:
  # The CPU recipe does not learn Adroit (0 % on door in docs/few-step.md); on MetaWorld stick-push it reaches about
  # 60 % at T = 4 (docs/results.md, the equal-width table), room to move either way. T = 32 is left out for time.
  cpu:
    description: "2-core CPU: MetaWorld stick-push instead of Adroit Pen, T = 4, 8, 16, every UNet at down_dims [64,128,256], train preset cpu cut to 400 optimizer steps, 10 evaluation episodes every 9 epochs, 100 final episodes (the equal-width main table's recipe)"
    tasks: [metaworld/stick-push]
    methods: [mamba_policy_T4, mamba_policy_T8, mamba_policy_T16, dp3_T4, dp3_T8, dp3_T16]
    train_preset: cpu
    overrides: ["policy.down_dims=[64,128,256]", "train.max_steps=400", "train.eval_every=9", "train.eval_episodes=10",
                "train.threads=1"]
    final_eval_episodes: 100
    final_eval_envs: 8
  smoke:
    description: "plumbing check: one seed, tiny nets, 2 epochs with a 2-episode evaluation after each, 4 final episodes"
    train_preset: cpu
    seeds: [0]
    overrides: ["policy.down_dims=[32,64,128]", "train.epochs=2", "train.eval_every=1", "train.eval_episodes=2", "train.checkpoint_every=1"]
    final_eval_episodes: 4
    final_eval_envs: 2
