"""Map-aware rewards (docs/recipe.md "Rewards"): ``drivable`` and ``pdms``, composable with ``l2``,
``collision`` and ``format`` for TPO's ranking and GRPO. Both read the sample's map GT (``needs_map``): a
dataset built without the map expansion cannot use them (one line says so)."""

from __future__ import annotations

import numpy as np

from llavida_core.reward import Reward


class DrivableReward(Reward):
    """Minus the share of the plan's steps that leave the road: (boundary-hit steps, as CCR counts them, plus
    steps with an ego-box corner off the drivable area) / 12, in [-1, 0]; 0 for a plan that stays on it."""

    name = "drivable"
    needs_map = True

    def score(self, answer, target):
        if answer.trajectory is None:
            return None
        if target.map is None:
            return 0.0  # no map for this sample: nothing to hold against the plan
        pred = np.asarray(answer.trajectory, dtype=np.float64)
        hits = target.map.curb_steps(pred, np.asarray(target.gt_traj, dtype=np.float64))
        off = target.map.off_drivable_steps(pred)
        return -float(hits.sum() + off.sum()) / (2 * len(pred))


class PDMSReward(Reward):
    """The plan's PDMS-nuScenes in [0, 1] (docs/metrics.md "Map metrics"): NC x DAC x (5 TTC + 5 EP + 2 C) / 12
    against the sample's UniAD occupancy and drivable area."""

    name = "pdms"
    needs_map = True
    needs_occupancy = True

    def score(self, answer, target):
        from llavida_core.evaluation import pdms

        if answer.trajectory is None:
            return None
        pred = np.asarray(answer.trajectory, dtype=np.float64)[None]
        packed = target.occupancy.get("uniad")
        if packed is None:
            raise ValueError("pdms reward: no uniad occupancy for this sample")
        dac = [1.0] if target.map is None else [float(not target.map.off_drivable_steps(pred[0]).any())]
        parts = pdms.pdms_parts(pred, np.asarray(target.gt_traj)[None], np.asarray(target.gt_mask)[None],
                                np.asarray(packed)[None], np.asarray(dac))
        return float(parts["pdms"][0])
