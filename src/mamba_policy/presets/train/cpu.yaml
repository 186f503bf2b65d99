# A reduced budget for a laptop CPU: fewer, larger-lr steps; evaluation less often.
epochs: 300
batch_size: 64
lr: 1.0e-3
warmup_steps: 50
eval_every: 100
eval_episodes: 20
eval_envs: 2
checkpoint_every: 50
