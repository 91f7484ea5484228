"""Check an accelerate DeepSpeed config with DeepSpeed's own loader, on any machine (no GPU needed).

accelerate turns ``deepspeed_config`` of ``configs/accelerate/deepspeed_zero3.yaml`` into a DeepSpeed JSON
config (``DeepSpeedPlugin``) whose ``auto`` values the Trainer fills from its arguments; this fills them the
way the Trainer would for the given recipe batch and hands the result to ``deepspeed.runtime.config
.DeepSpeedConfig``, which validates every section (unknown keys refused). Needs the optional extra; on a
machine without CUDA install it as ``DS_BUILD_OPS=0 pip install --no-build-isolation deepspeed`` (its setup
imports torch; pip's build isolation would fetch a second torch).

Usage (from the repository root)::

    python bench/deepspeed_config_check.py [configs/accelerate/deepspeed_zero3.yaml] \\
        [--per-device-batch 1] [--global-batch 4] [--max-grad-norm 1.0]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# deepspeed_config keys the launcher reads (not DeepSpeedPlugin fields)
LAUNCHER_KEYS = {"deepspeed_multinode_launcher", "deepspeed_hostfile", "deepspeed_exclusion_filter",
                 "deepspeed_inclusion_filter"}


def _fail(msg: str):
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def deepspeed_dict(config_file, *, per_device_batch: int, global_batch: int, max_grad_norm: float) -> dict:
    """The DeepSpeed JSON config accelerate builds from ``config_file``, its ``auto`` values filled as the
    Trainer fills them (micro batch, accumulation over the config's processes, clipping)."""
    import dataclasses

    from accelerate.commands.config.config_args import load_config_from_file
    from accelerate.utils import DeepSpeedPlugin

    cfg = load_config_from_file(str(config_file))
    opts = {k: v for k, v in dict(cfg.deepspeed_config).items() if k not in LAUNCHER_KEYS}
    known = {f.name for f in dataclasses.fields(DeepSpeedPlugin)}
    unknown = sorted(set(opts) - known)
    if unknown:  # accelerate passes deepspeed_config through unchecked: a typo would fall back to a default
        _fail(f"{config_file}: deepspeed_config has no key {unknown[0]!r}")
    plugin = DeepSpeedPlugin(**opts)
    processes = int(cfg.num_processes)
    if global_batch % (per_device_batch * processes):
        _fail(f"global batch {global_batch} is not a multiple of {per_device_batch} x {processes} processes")
    filled = {"train_micro_batch_size_per_gpu": per_device_batch,
              "gradient_accumulation_steps": global_batch // (per_device_batch * processes),
              "gradient_clipping": max_grad_norm}
    # train_batch_size is left out: DeepSpeed derives it as micro x accumulation x its world size (1 when
    # checked outside a launch, the config's num_processes under one)
    out = {k: filled.get(k, v) if v == "auto" else v for k, v in plugin.deepspeed_config.items()
           if k != "train_batch_size"}
    if cfg.mixed_precision == "bf16":
        out["bf16"] = {"enabled": True}
    return json.loads(json.dumps(out, default=str).replace("Infinity", "1e9"))  # steps_per_print: inf


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "accelerate" / "deepspeed_zero3.yaml"))
    ap.add_argument("--per-device-batch", type=int, default=1)
    ap.add_argument("--global-batch", type=int, default=4)
    ap.add_argument("--max-grad-norm", type=float, default=1.0)
    args = ap.parse_args(argv)
    if importlib.util.find_spec("deepspeed") is None:
        _fail("deepspeed is not installed (pip install 'llavida[deepspeed]'; without CUDA: "
              "DS_BUILD_OPS=0 pip install --no-build-isolation deepspeed)")
    ds = deepspeed_dict(args.config, per_device_batch=args.per_device_batch, global_batch=args.global_batch,
                        max_grad_norm=args.max_grad_norm)
    import deepspeed
    from deepspeed.runtime.config import DeepSpeedConfig

    try:
        checked = DeepSpeedConfig(ds)
    except Exception as err:  # DeepSpeed's pydantic validation: name the problem in one line
        _fail(f"{args.config}: DeepSpeed {deepspeed.__version__} refuses it: {' '.join(str(err).split())[:300]}")
    print(json.dumps({"config": str(args.config), "deepspeed": deepspeed.__version__,
                      "zero_stage": checked.zero_optimization_stage, "train_batch_size": checked.train_batch_size,
                      "micro_batch": checked.train_micro_batch_size_per_gpu,
                      "gradient_accumulation_steps": checked.gradient_accumulation_steps,
                      "bf16": bool(getattr(checked.bfloat16_config, "enabled", False)), "json": ds}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
