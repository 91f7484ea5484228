"""Fast inference (paper §4.4): the predictor, the prefix KV cache, shared-prefix sampling, benchmarks.

- :mod:`.engine`    prefill + decode loop, :class:`~.engine.PrefixCache` (constant prompt prefix, computed once),
  positions for 1-D rope and Qwen2.5-VL's 3-D mrope;
- :mod:`.sampling`  ``sample_answers`` / ``greedy_answers``: drop-ins for :mod:`llavida_core.training.sampling`
  that prefill each prompt once and expand its cache K ways;
- :mod:`.predict`   ``llavida predict``;
- :mod:`.bench`     ``llavida bench latency | sampling | answer-tokens``.
"""
