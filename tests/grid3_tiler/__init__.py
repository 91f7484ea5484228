"""A third-party tiler plugin (a test package, not shipped): a 3x3 grid plus the base view, 3x3 pooling.

Registered with ``load_registry(extra_plugins=[(grid3_tiler, "grid3")])`` in-process, or with
``LLAVIDA_PLUGIN_MODULES=grid3_tiler`` (and ``tests/`` on ``PYTHONPATH``).
"""

from llavida_core.hookspecs import hookimpl
from llavida_core.tiler import Tiler

GRID3 = Tiler(name="grid3_pool3", grid=(3, 3), base_view=True, pool=3, description="3x3 tiles + base view, 3x3 pool")


@hookimpl
def register_tilers(register):
    register(GRID3)
