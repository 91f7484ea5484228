"""A third-party meta-action labeler (a test package, not shipped): every interval gets the labels of its options.

Registered with ``load_registry(extra_plugins=[(toy_labeler, "toy_labeler")])`` in-process, or with
``LLAVIDA_PLUGIN_MODULES=toy_labeler`` (and ``tests/`` on ``PYTHONPATH``) in a subprocess. ``broken`` labels
every interval with a word outside llavida's label sets, to check that the builder refuses it.
"""

from pydantic import BaseModel, ConfigDict

from llavida_core.hookspecs import hookimpl
from llavida_core.labeler import MetaActionLabeler, MetaActions


class ToyOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")

    lateral: str = "VEER_LEFT"
    longitudinal: str = "ACCELERATE"
    broken: bool = False


class ToyLabeler(MetaActionLabeler):
    name = "toy"
    options = ToyOptions

    def label(self, window):
        opts = self.settings or ToyOptions()
        lat = "WOBBLE" if opts.broken else opts.lateral
        per = [[lat, opts.longitudinal]] * 3
        cum = [["STRAIGHT", opts.longitudinal]] * 3  # distinct from per: the verifier must see these
        return MetaActions(per, cum, window.mask())


@hookimpl
def register_labelers(register):
    register(ToyLabeler())
