"""The model-I/O floor: what training and inference both stand on (neither imports the other).

- :mod:`.samples`     records -> :class:`~.samples.Sample` -> encoded prompts (``encode_sample``, ``with_prefix``);
- :mod:`.saved`       saved models: a stage's model with ``llavida_training.json`` (options, sha256 digests) and the
  Trainer's ``checkpoint-N`` folders (the one scan);
- :mod:`.engine`      prefill + decode loop with the prefix KV cache (every answer llavida generates);
- :mod:`.generation`  batched greedy and shared-prefix sampled answers over the engine.

It imports the backbone interface (``llavida_core.backbone``, ``backbones/``) and the leaf modules below it,
never ``training/`` or ``inference/`` (tests/test_layering.py).
"""
