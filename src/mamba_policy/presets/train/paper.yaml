# The paper's training settings (docs/reference.md §2.1, §2.4): 3000 epochs of batch 128, AdamW 1e-4,
# cosine with 500 warm-up steps, EMA, an evaluation of 20 episodes every 200 epochs.
epochs: 3000
batch_size: 128
lr: 1.0e-4
warmup_steps: 500
eval_every: 200
eval_episodes: 20
checkpoint_every: 200
