"""TPO preference pairs (§3.4): rank K sampled answers by the reward (distance = minus it), y+ = the best,
y- = the worst.

An unparseable answer ranks worst (its distance is None, written as null). A prompt is dropped when no
sample parses or when d(y+) = d(y-) (nothing to prefer). Each kept pair is checked that its chosen
trajectory survives the truncation training applies (the official code cut answers to 90 words, which
can drop the trajectory).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from llavida_core.answer import parse_answer

PAIR_FIELDS = ("sample_token", "prompt", "images", "chosen", "rejected", "chosen_d", "rejected_d", "k",
               "num_parsed", "seed")


def truncate_words(text: str, max_words: int | None) -> str:
    """The first ``max_words`` whitespace-separated words (the official code's answer cut)."""
    if max_words is None:
        return text
    words = text.split()
    return text if len(words) <= max_words else " ".join(words[:max_words])


def survives_truncation(text: str, max_words: int | None) -> bool:
    """True when the truncated answer still parses to the same trajectory."""
    if max_words is None:
        return True
    full = parse_answer(text).trajectory
    cut = parse_answer(truncate_words(text, max_words)).trajectory
    return full is not None and cut is not None and np.array_equal(full, cut)


@dataclass
class Choice:
    chosen: int | None
    rejected: int | None
    drop: str | None  # why the prompt gives no pair ("no_parse", "tie"), else None


def choose_against(distances: list[float | None], rejected_d: float | None, *, unparsed: str = "worst",
                   min_gap: float | None = None) -> Choice:
    """y+ = the best sample, y- = a fixed answer (the greedy one, index ``len(distances)``) with distance
    ``rejected_d`` (None: unparsed, kept only when ``unparsed="worst"``); dropped unless y+ beats it by
    ``min_gap`` (any margin when None): ``"no_parse"``, ``"greedy_best"``."""
    parsed = [i for i, d in enumerate(distances) if d is not None]
    if not parsed:
        return Choice(None, None, "no_parse")
    best = min(parsed, key=lambda i: (distances[i], i))
    if rejected_d is None:
        return Choice(best, len(distances), None) if unparsed == "worst" else Choice(None, None, "no_parse")
    if rejected_d - distances[best] < (min_gap or 0.0) or rejected_d == distances[best]:
        return Choice(None, None, "greedy_best")
    return Choice(best, len(distances), None)


def choose(distances: list[float | None], *, unparsed: str = "worst", min_gap: float | None = None) -> Choice:
    """Indices of y+ (smallest distance) and y- (largest; an unparsed answer counts as +inf).

    Ties resolve to the first index, so the choice is deterministic. ``unparsed="skip"`` never uses an
    unparseable answer as y- (a named variant, not the paper's ranking); ``min_gap`` drops a pair whose two
    distances differ by less (``"small_gap"``, also a named variant).
    """
    parsed = [i for i, d in enumerate(distances) if d is not None]
    if not parsed:
        return Choice(None, None, "no_parse")
    best = min(parsed, key=lambda i: (distances[i], i))
    unparsed_idx = [i for i, d in enumerate(distances) if d is None]
    if unparsed == "worst" and unparsed_idx:
        return Choice(best, unparsed_idx[0], None)
    worst = max(parsed, key=lambda i: (distances[i], -i))
    if distances[worst] == distances[best]:
        return Choice(None, None, "tie")
    if min_gap is not None and distances[worst] - distances[best] < min_gap:
        return Choice(None, None, "small_gap")
    return Choice(best, worst, None)


def score_samples(reward, texts: list[str], target) -> list[float | None]:
    """Each text's distance under a :class:`~llavida_core.reward.ComposedReward` (minus its score: with ``l2``
    alone the paper's d); None: unscorable."""
    out = []
    for t in texts:
        d = reward.distance(parse_answer(t), target)
        out.append(None if d is None or not np.isfinite(d) else float(d))
    return out


def build_pair(sample, texts: list[str], distances: list[float | None], *, seed: int, unparsed: str = "worst",
               max_answer_words: int | None = None, min_gap: float | None = None,
               greedy: tuple[str, float | None] | None = None) -> tuple[dict | None, str | None]:
    """A pairs.jsonl row for one prompt, or ``(None, reason)`` when it is dropped.

    ``greedy`` = (text, distance) of the reference's greedy answer makes it y- (``tpo.rejected: greedy``).
    """
    if greedy is None:
        c = choose(distances, unparsed=unparsed, min_gap=min_gap)
    else:
        c = choose_against(distances, greedy[1], unparsed=unparsed, min_gap=min_gap)
    if c.drop:
        return None, c.drop
    k = len(texts)
    texts, distances = (texts, distances) if greedy is None else ([*texts, greedy[0]], [*distances, greedy[1]])
    chosen = texts[c.chosen]
    if not survives_truncation(chosen, max_answer_words):
        return None, "truncated"
    row = {
        "sample_token": sample.token,
        "prompt": sample.messages,
        "images": list(sample.image_paths),
        "chosen": chosen,
        "rejected": texts[c.rejected],
        "chosen_d": distances[c.chosen],
        "rejected_d": distances[c.rejected],
        "k": k,
        "num_parsed": sum(d is not None for d in distances[:k]),
        "seed": seed,
    }
    return row, None


def summarize(rows: list[dict], drops: dict[str, int], prompts: int) -> dict:
    """The report's ``pairs`` block (+ drop reasons): gap over pairs where both sides parse."""
    gaps = [r["rejected_d"] - r["chosen_d"] for r in rows if r["rejected_d"] is not None]
    return {
        "count": len(rows),
        "dropped": int(sum(drops.values())),
        "mean_gap_m": float(np.mean(gaps)) if gaps else None,
        "rejected_unparsed": sum(r["rejected_d"] is None for r in rows),
        "prompts": prompts,
        "drop_reasons": dict(sorted(drops.items())),
        "mean_chosen_d": float(np.mean([r["chosen_d"] for r in rows])) if rows else None,
    }


def write_pairs(path, rows: list[dict]) -> None:
    from llavida_core.io import write_jsonl

    for r in rows:
        missing = [f for f in PAIR_FIELDS if f not in r]
        if missing:
            raise ValueError(f"pair row lacks {missing}")
    write_jsonl(path, [{f: r[f] for f in PAIR_FIELDS} for r in rows])


def read_pairs(path) -> list[dict]:
    from llavida_core.errors import UserError
    from llavida_core.io import read_jsonl

    rows = read_jsonl(path, "pairs file")
    for i, r in enumerate(rows, 1):
        missing = [f for f in PAIR_FIELDS if f not in r]
        if missing:
            raise UserError(f"{path}:{i}: pair lacks field(s) {', '.join(missing)}")
    return rows
