"""Shared machinery of the transformers-based backbone plugins.

- :mod:`.base`       ``HFBackbone`` / ``HFLoadedBackbone``: loading, presets, inspection, encoding, save.
- :mod:`.encoding`   conversation + images → model inputs with per-token span ids; collation.
- :mod:`.tokenizer`  deterministic, cached byte-level BPE training on generated driving text.
- :mod:`.pooling`    tiler token budgets and 2x2 average pooling of vision-token grids.
- :mod:`.loading`    offline-safe source resolution, vendored configs, meta-device builds.

Importing this package is light (no torch / transformers): plugin modules import it at CLI start.
See docs/writing-a-backbone-plugin.md.
"""
