"""The 13 nuScenes tables: fixed vocabularies, deterministic tokens and a streaming JSON writer."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

TABLE_NAMES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
               "sample_annotation", "sample_data", "scene", "sensor", "visibility")

# The v1.0 category table (with the lidarseg index), in nuScenes' order.
CATEGORIES = (
    ("noise", 0), ("animal", 1), ("human.pedestrian.adult", 2), ("human.pedestrian.child", 3),
    ("human.pedestrian.construction_worker", 4), ("human.pedestrian.personal_mobility", 5),
    ("human.pedestrian.police_officer", 6), ("human.pedestrian.stroller", 7), ("human.pedestrian.wheelchair", 8),
    ("movable_object.barrier", 9), ("movable_object.debris", 10), ("movable_object.pushable_pullable", 11),
    ("movable_object.trafficcone", 12), ("static_object.bicycle_rack", 13), ("vehicle.bicycle", 14),
    ("vehicle.bus.bendy", 15), ("vehicle.bus.rigid", 16), ("vehicle.car", 17), ("vehicle.construction", 18),
    ("vehicle.emergency.ambulance", 19), ("vehicle.emergency.police", 20), ("vehicle.motorcycle", 21),
    ("vehicle.trailer", 22), ("vehicle.truck", 23), ("flat.driveable_surface", 24), ("flat.other", 25),
    ("flat.sidewalk", 26), ("flat.terrain", 27), ("static.manmade", 28), ("static.other", 29),
    ("static.vegetation", 30), ("vehicle.ego", 31),
)
ATTRIBUTES = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)
# nuScenes' own visibility tokens are the strings "1".."4".
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))
LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")


def token(*parts) -> str:
    """A deterministic 32-hex token of its parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def category_token(name: str) -> str:
    return token("category", name)


def attribute_token(name: str) -> str:
    return token("attribute", name)


def sensor_token(channel: str) -> str:
    return token("sensor", channel)


def static_tables(channels_modalities) -> dict[str, list]:
    return {
        "category": [{"token": category_token(n), "name": n, "description": f"synthetic {n}", "index": i}
                     for n, i in CATEGORIES],
        "attribute": [{"token": attribute_token(n), "name": n, "description": d} for n, d in ATTRIBUTES],
        "visibility": [{"token": t, "level": lv, "description": f"visibility of whole object is {lv[1:]}%"}
                       for t, lv in VISIBILITY],
        "sensor": [{"token": sensor_token(c), "channel": c, "modality": m} for c, m in channels_modalities],
    }


def dumps(record) -> str:
    return json.dumps(record, separators=(",", ":"), allow_nan=False)


class TableWriter:
    """Writes each table as a JSON list, one record a line, without holding the records in memory."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._files = {}
        self._counts = {}
        for name in TABLE_NAMES:
            # Held open across scenes on purpose (streaming); close() or abort() ends them.
            f = open(self.folder / f"{name}.json", "w", encoding="utf-8")  # noqa: SIM115
            f.write("[")
            self._files[name] = f
            self._counts[name] = 0

    def add(self, table: str, record: dict) -> None:
        f = self._files[table]
        f.write("\n" if self._counts[table] == 0 else ",\n")
        f.write(dumps(record))
        self._counts[table] += 1

    def extend(self, table: str, records) -> None:
        for r in records:
            self.add(table, r)

    def counts(self) -> dict[str, int]:
        return dict(self._counts)

    def close(self) -> None:
        for f in self._files.values():
            f.write("\n]\n")
            f.close()
        self._files = {}

    def abort(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}
