# The demo recipe profile (what `llavida train --preset tiny` uses), as a file to copy and edit.
# tests/test_training_config.py keeps it equal to the built-in profile (llavida_core/config.py);
# regenerate with: python -c "from llavida_core.config import export_profile; print(export_profile('demo'), end='')"
# Sized for 2 CPU cores: 120 synthetic scenes (only the front camera drawn), the front view, schema_first,
# direct cm_fixed answers with the ego history and velocity in the same fixed-width cm steps, the brief
# instruction, at most 2 objects in the prompt, batch 4 x 2000 steps at an lr that lets a randomly initialised
# model learn, TPO on parsed pairs with an SFT term, token caps.
# The paper's values stay the defaults (with --model). Use: llavida train ... --config configs/demo.yaml
profile: demo
data:
  version: v1.0-trainval
  synthetic:
    scenes: 120
    density: 6
    image_size:
    - 112
    - 63
    render: front
  options:
    prompt:
      layout: schema_first
      views: front
      answer_format: cm_fixed
      history_format: cm_fixed
      instruction: brief
    direct_ratio: 1.0
    max_objects: 2
sft:
  lr_llm: 0.002
  lr_vision: 0.002
  lr_projector: 0.002
  lr_scheduler: cosine
  warmup_ratio: 0.03
  epochs: 50
  max_steps: 2000
  per_device_batch: 4
  global_batch: 4
  save_steps: 1000
  save_total_limit: 2
  logging_steps: 50
  select: val_l2
  select_max_samples: 32
  select_subset: spread
tpo:
  lr_llm: 3.0e-05
  lr_projector: 3.0e-05
  epochs: 3
  per_device_batch: 2
  global_batch: 4
  k: 8
  temperature: 0.7
  max_new_tokens: 100
  sample_batch: 8
  max_prompts: 96
  unparsed: skip
  min_gap_m: 0.2
  rpo_alpha: 1.0
  rejected: greedy
  save_steps: 50
  logging_steps: 5
grpo:
  lr_llm: 3.0e-05
  lr_projector: 3.0e-05
  epochs: 2
  per_device_batch: 4
  global_batch: 4
  group_size: 8
  temperature: 0.7
  max_new_tokens: 100
  max_prompts: 96
  save_steps: 12
  logging_steps: 4
eval:
  max_new_tokens: 100
  batch_size: 16
  direct_prefill: false
  max_samples: 120
  subset: spread
backbones:
  llava_next:
    sft:
      lr_llm: 0.004
      lr_vision: 0.004
      lr_projector: 0.004
