"""Fast inference (paper §4.4): the predictor and its benchmarks, over the engine of the model-I/O floor.

- :mod:`.predict`   ``llavida predict``;
- :mod:`.bench`     ``llavida bench latency | sampling | answer-tokens``;
- :mod:`.engine`    only the old name of :class:`llavida_core.backbone.Positions`, which plugins subclass.

The engine (prefill + decode loop, the prefix KV cache) and shared-prefix sampling are in
:mod:`llavida_core.modelio` (``engine``, ``generation``): training decodes through them too.
"""
