"""Exports of a built dataset: the Agent-Driver GT pickles and LLaVA-style conversation JSON."""

from __future__ import annotations

from pathlib import Path

from llavida_core.data.dataset import load_dataset
from llavida_core.errors import UserError
from llavida_core.io import write_json
from llavida_core.paths import check_output_dir, check_output_file, dataset_inputs

GT_EXPORT_FORMATS = ("agentdriver",)


def export_gt(dataset_dir, output_dir, *, split: str = "val", fmt: str = "agentdriver") -> list[Path]:
    """``gt_traj.pkl``, ``gt_traj_mask.pkl``, ``stp3_gt_seg.pkl``, ``uniad_gt_seg.pkl`` (token -> (1, 6, 2) /
    (1, 6, 200, 200)), through the evaluator's own writer so the two never disagree."""
    if fmt not in GT_EXPORT_FORMATS:
        raise UserError(f"unknown GT export format {fmt!r}; known: {', '.join(GT_EXPORT_FORMATS)}")
    from llavida_core.evaluation.groundtruth import AGENTDRIVER_FILES, export_agentdriver

    check_output_dir(output_dir, inputs=dataset_inputs(dataset_dir), files=AGENTDRIVER_FILES.values())
    return export_agentdriver(load_dataset(dataset_dir).gt(split).ground_truth, output_dir)


def llava_item(record: dict, image_path) -> dict:
    """One record as a LLaVA training item: ``<image>`` placeholders where the image items are; ``image_path``
    is ``Dataset.image_path`` (a tampered record's path outside the dataroot is refused, not exported)."""
    user, assistant = record["conversations"]
    parts, images = [], []
    for item in user["content"]:
        if item["type"] == "image":
            parts.append("<image>\n")
            images.append(str(image_path(record, item["view"])))
        else:
            parts.append(item["text"])
    answer = "".join(i["text"] for i in assistant["content"] if i["type"] == "text")
    return {"id": record["sample_token"], "image": images,
            "conversations": [{"from": "human", "value": "".join(parts)}, {"from": "gpt", "value": answer}]}


def export_llava(dataset_dir, output_file, *, split: str = "train") -> int:
    """LLaVA conversation JSON (a list of ``{id, image: [paths], conversations: [human, gpt]}``)."""
    check_output_file(output_file, inputs=dataset_inputs(dataset_dir))
    ds = load_dataset(dataset_dir)
    items = [llava_item(r, ds.image_path) for r in ds.records(split)]
    write_json(output_file, items, indent=1)
    return len(items)
