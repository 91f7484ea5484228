# FSDP2 full sharding on one machine with 4 GPUs, bf16; wraps the model's decoder layers
# (transformers' `_no_split_modules`), full state dict on save so the saved model loads with `llavida`.
# NOT exercised on GPUs here (no GPU in our CI); parsed by tests/test_training_config.py.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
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
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_cpu_ram_efficient_loading: true
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
  fsdp_state_dict_type: FULL_STATE_DICT
