# DDP on one machine with 4 GPUs (the paper's 4 x A100), bf16.
# NOT exercised on GPUs here; CI runs the same command as a 2-process CPU job under torchrun.
# Use:  accelerate launch --config_file configs/accelerate/ddp.yaml -m llavida_core.cli train --backbone ... --model ...
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 4
machine_rank: 0
gpu_ids: all
mixed_precision: bf16
main_training_function: main
rdzv_backend: static
same_network: true
use_cpu: false
debug: false
