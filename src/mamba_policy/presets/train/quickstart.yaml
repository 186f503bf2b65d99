# The quickstart's budget (whole job ≤ 15 min on a 2-core CPU): 20 demos, batch 64, a high learning rate
# with a short warm-up and a cosine decay over 500 steps; two 10-episode checks during training (the
# 50-episode evaluation that follows is the last point of the curve).
demos: 20
epochs: 1000
max_steps: 500
batch_size: 64
lr: 1.0e-3
warmup_steps: 50
eval_every: 8
eval_at_end: false
eval_episodes: 10
eval_envs: 2
checkpoint_every: 0
log_every: 5
