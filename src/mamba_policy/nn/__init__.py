"""Neural networks: sequence mixers, UNet blocks, the conditional 1-D UNet and the observation encoder."""
