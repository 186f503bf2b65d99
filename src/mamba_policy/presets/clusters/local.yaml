# The single-node SLURM of scripts/slurm-local.sh (or any CPU-only machine): no GPU, one CPU per cell, so a
# 2-core machine runs two cells at a time.
description: "single-node CPU cluster (scripts/slurm-local.sh): no GPU, 1 CPU, 24 h per cell"
partition: null
cpus_per_task: 1
gpus_per_node: 0
mem_gb: null
timeout_min: 1440
account: null
qos: null
additional: {}
