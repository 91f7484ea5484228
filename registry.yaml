# Manifest of the built-in plugins: which module provides what. tests/test_registry.py keeps it equal to the
# entry points in pyproject.toml and to what each plugin registers, and each backbone's `defaults` equal to
# what the code uses (the backbone's checkpoint id, its load options' dtype and tiler, the recipe's paper
# learning rates in llavida_core/config.py). It is a description, not configuration: configure a run with
# --config; choose plugins with LLAVIDA_LOAD_PLUGINS, --disable-plugin, LLAVIDA_PLUGIN_MODULES. (The GPU
# benchmarks read its module names to find the plugins in a checkout that is not installed.)
plugins:
  core:
    module: llavida_plugins.builtin
    provides:
      - {kind: tiler, name: anyres_2x2_pool2}
      - {kind: tiler, name: identity}
      - {kind: reward, name: l2}
      - {kind: reward, name: collision}
      - {kind: reward, name: format}
      - {kind: reward, name: drivable}
      - {kind: reward, name: pdms}
      - {kind: labeler, name: rule}
      - {kind: labeler, name: model}
  llava_next:
    module: llavida_plugins.llava_next
    provides:
      - {kind: template, name: llava_next}
      - kind: backbone
        name: llava_next
        defaults:
          checkpoint: llava-hf/llama3-llava-next-8b-hf
          dtype: float32
          lr_llm: 5.0e-7
          lr_vision: 5.0e-8
          lr_projector: 5.0e-7
          tiler: anyres_2x2_pool2
  qwen25vl:
    module: llavida_plugins.qwen25vl
    provides:
      - {kind: template, name: qwen25vl}
      - kind: backbone
        name: qwen25vl
        defaults:
          checkpoint: Qwen/Qwen2.5-VL-7B-Instruct
          dtype: float32
          lr_llm: 5.0e-7
          lr_vision: 5.0e-8
          lr_projector: 5.0e-7
          tiler: anyres_2x2_pool2
  internvl:
    module: llavida_plugins.internvl
    provides:
      - {kind: template, name: internvl}
      - kind: backbone
        name: internvl
        defaults:
          checkpoint: OpenGVLab/InternVL3_5-8B-HF
          dtype: float32
          lr_llm: 5.0e-7
          lr_vision: 5.0e-8
          lr_projector: 5.0e-7
          tiler: anyres_2x2_pool2
  perception_gt:
    module: llavida_plugins.perception_gt
    provides:
      - {kind: perception, name: gt}
  perception_bevformer:
    module: llavida_plugins.perception_bevformer
    provides:
      - {kind: perception, name: bevformer}
