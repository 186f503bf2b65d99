# A GPU cluster (the default profile): one GPU, 8 CPUs and two days per cell, in the cluster's default partition.
# Copy this file for your cluster and pass it with --cluster-profile PATH (or set fields with --set slurm.KEY=VALUE).
description: "GPU cluster: 1 GPU, 8 CPUs, 48 h per cell, the default partition"
partition: null       # null: the cluster's default partition
cpus_per_task: 8
gpus_per_node: 1
mem_gb: null          # null: the partition's default memory per job
timeout_min: 2880
account: null
qos: null
additional: {}        # any other sbatch option, e.g. {constraint: a100}
