# The demo recipe profile (what `llavida train --preset tiny` uses), as a file to copy and edit.
# tests/test_training_config.py keeps it equal to the built-in profile (llavida_core/config.py);
# regenerate with: python -c "from llavida_core.config import export_profile; print(export_profile('demo'), end='')"
# Sized for 2 CPU cores: few synthetic scenes, the front view, schema_first, direct compact answers, the ego
# history as cm steps, the brief instruction, at most 3 objects in the prompt, an lr that lets a randomly
# initialised model learn, small K and tau, token caps.
# The paper's values stay the defaults (with --model). Use: llavida train ... --config configs/demo.yaml
profile: demo
data:
  version: v1.0-trainval
  synthetic:
    scenes: 40
    density: 6
    image_size:
    - 112
    - 63
  options:
    layout: schema_first
    views: front
    direct_ratio: 1.0
    max_objects: 3
    answer_format: compact
    history_format: cm_steps
    instruction: brief
sft:
  lr_llm: 0.002
  lr_vision: 0.002
  lr_projector: 0.002
  lr_scheduler: cosine
  warmup_ratio: 0.03
  epochs: 50
  max_steps: 800
  per_device_batch: 2
  global_batch: 2
  save_steps: 400
  save_total_limit: 2
  logging_steps: 25
  select: val_l2
  select_max_samples: 32
tpo:
  lr_llm: 0.0001
  lr_projector: 0.0001
  epochs: 1
  per_device_batch: 2
  global_batch: 4
  k: 4
  temperature: 1.0
  max_new_tokens: 80
  sample_batch: 8
  max_prompts: 96
  save_steps: 50
  logging_steps: 5
eval:
  max_new_tokens: 80
  batch_size: 16
  direct_prefill: false
  max_samples: 120
