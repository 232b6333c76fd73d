# Lightning DDP: `devices` processes (CPU: gloo; GPUs: nccl), each a shard of every epoch's batches.
name: ddp
accelerator: cpu
devices: 2
strategy: ddp
num_nodes: 1
precision: 32-true
log_every_n_steps: 50
enable_model_summary: false
