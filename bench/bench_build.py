"""Benchmark of `llavida build-dataset`: keyframes per second per stage, and the projected nuScenes build.

    python bench/bench_build.py --scenes 85 --density 34 --workers 2 [--root DIR] [--json OUT.json]

Makes a synthetic trainval-format set (tables and CAN bus, no images: the build then skips the image check) at
nuScenes-like density (~34 annotations per keyframe, as v1.0-trainval: 1.17 M annotations / 34 149 keyframes),
builds it with the default options and the template annotator, and projects each stage to 34 149 keyframes.
With several workers the stage seconds are summed over processes (CPU-side) and the wall time is the build's.
Results go to docs/benchmarks.md ("Dataset build").
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

NUSCENES_KEYFRAMES = 34149  # v1.0-trainval: 28 130 train + 6 019 val


def _cpu_s() -> float:
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=85, help="synthetic scenes (850 = trainval size)")
    ap.add_argument("--density", type=int, default=34, help="annotations per keyframe (nuScenes: ~34)")
    ap.add_argument("--root", type=Path, default=None, help="reuse / keep the synthetic set here")
    ap.add_argument("--json", type=Path, default=None, help="write the result JSON here")
    ap.add_argument("--workers", type=int, default=2, help="build processes (the aim: 2 cores)")
    args = ap.parse_args()

    from llavida_core.data.builder import build_dataset
    from llavida_core.data.options import BuildOptions
    from llavida_core.data.synth import synthesize

    work = Path(tempfile.mkdtemp(prefix="llavida-bench-build-"))
    root = args.root or work / "nuscenes"
    try:
        t0 = time.perf_counter()
        if not (root / "v1.0-trainval" / "scene.json").is_file():
            synthesize(root, scenes=args.scenes, version="v1.0-trainval", density=args.density, images=False)
        synth_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        cpu0 = _cpu_s()
        summary = build_dataset(root, "v1.0-trainval", work / "DS", options=BuildOptions(check_images=False),
                                progress=False, workers=args.workers)
        wall = time.perf_counter() - t0
        cpu = _cpu_s() - cpu0
        n = summary["keyframes"]
        stages = {}
        for stage, sec in summary["seconds"].items():
            stages[stage] = {"seconds": round(sec, 3), "keyframes_per_s": round(n / sec, 1) if sec else None,
                             "projected_s": round(sec * NUSCENES_KEYFRAMES / n, 1)}
        result = {
            "scenes": args.scenes, "density": args.density, "workers": args.workers, "keyframes": n, "records": summary["splits"],
            "synthesis_s": round(synth_s, 1), "build_wall_s": round(wall, 2),
            "keyframes_per_s": round(n / wall, 1),
            "projected_nuscenes_build_s": round(wall * NUSCENES_KEYFRAMES / n, 1),
            # CPU seconds of the build (all processes): on a loaded machine the wall time overstates the work
            "build_cpu_s": round(cpu, 2),
            "projected_nuscenes_cpu_s": round(cpu * NUSCENES_KEYFRAMES / n, 1),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "stages": stages,
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                        "processor": platform.processor() or platform.machine()},
            "table_bytes": sum(p.stat().st_size for p in (root / "v1.0-trainval").glob("*.json")),
        }
        text = json.dumps(result, indent=2)
        print(text)
        if args.json:
            args.json.write_text(text + "\n")
    finally:
        shutil.rmtree(work / "DS", ignore_errors=True)
        if args.root is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
