# DeepSpeed ZeRO-3 on one machine with 4 GPUs, bf16 (needs the optional extra: pip install 'llavida[deepspeed]').
# Gradient accumulation and clipping come from the run config through the Trainer.
# NOT exercised on GPUs here (no GPU in our CI); parsed by tests/test_training_config.py.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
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
deepspeed_config:
  zero_stage: 3
  zero3_init_flag: true
  zero3_save_16bit_model: true
  offload_optimizer_device: none
  offload_param_device: none
