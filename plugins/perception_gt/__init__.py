"""Built-in plugin ``perception_gt``: the ``gt`` perception provider (objects from the nuScenes annotations).

Used for training data: class, BEV position, velocity, yaw, size, 2 s history and — unlike a detector — the
3 s future of every annotated object, in the current keyframe's BEV frame. Critical-object selection within
L(v) = L0 + kappa * |v| is the core's (:func:`llavida_core.perception.select_key_objects`).
"""

from llavida_core.hookspecs import hookimpl
from llavida_core.perception import PerceptionProvider


class GTPerception(PerceptionProvider):
    name = "gt"
    provides_future = True

    def objects(self, context, sample_token: str):
        # imported here: plugin modules stay light (every CLI call imports them)
        from llavida_core.data.objects import gt_objects

        return gt_objects(context.scene, context.index_of(sample_token),
                          all_categories=getattr(context.options, "all_categories", False))


@hookimpl
def register_perception(register):
    register(GTPerception())
