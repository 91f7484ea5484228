"""Deterministic byte-level BPE tokenizers for the ``test`` / ``tiny`` presets, trained offline.

Real tokenizers cannot be downloaded in CI, so each preset trains a small byte-level BPE on generated
driving text (numbers with two decimals, brackets, the action names, the prompt words of appendix B).
The backbone then wraps the (vocab, merges) pair in its real tokenizer class (``Qwen2Tokenizer``,
``PreTokenizedFast`` for LLaMA-3) and adds its real special tokens.

Training is deterministic (fixed corpus, single-threaded merge order by count then bytes) and cached
on disk under ``$LLAVIDA_CACHE/tokenizers/<hash>.json`` (default ``~/.cache/llavida``), keyed by the
corpus, vocabulary size and pre-tokenizer regex, so repeated preset builds cost milliseconds.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
from pathlib import Path

from llavida_core.answer import LATERAL, LONGITUDINAL, format_answer
from llavida_core.io import write_text

# Pre-tokenizer regexes of the real models (a BPE's merges only make sense with its own split).
QWEN2_SPLIT_REGEX = (r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"""
                     r"""|\s*[\r\n]+|\s+(?!\S)|\s+""")
LLAMA3_SPLIT_REGEX = (r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}{1,3}| ?[^\s\p{L}\p{N}]+[\r\n]*"""
                      r"""|\s*[\r\n]+|\s+(?!\S)|\s+""")

CORPUS_VERSION = 1  # bump when the generated corpus changes (invalidates the cache)

# Appendix B's human message (constant parts), so prompt words get merges of their own.
APPENDIX_B_PROMPT = (
    "You are provided with six synchronized camera images captured from the ego-vehicle "
    "in the following order: rear, rear-left, rear-right, front, front-left, and front-right. "
    "The current state information of the ego-vehicle is: {ego}. "
    "The current perceived notable objects are listed here: {perception}. "
    "<task> First, formulate a concise context that integrates scene perception and short-term motion prediction. "
    "You should provide approximate 2-D Bird-Eye-View coordinates for every notable object's future waypoints "
    "in 3 seconds in your reasoning process. The higher the ego velocity is, the more distant objects you should "
    "consider. Then, based on perception and prediction, provide your chain-of-thought reasoning about the current "
    "driving scene, integrating potential effects of the notable objects, road and contextual factors, semantic "
    "grounding, and the driver's mental picture. After that, derive an appropriate driving decision sequence for "
    "3 seconds ahead (one decision per second) and return it exactly as a list of lists in the format "
    "[['<LATERAL>', '<LONGITUDINAL>'], ['<LATERAL>', '<LONGITUDINAL>'], ['<LATERAL>', '<LONGITUDINAL>']]. "
    "Finally, based on all context and the derived driving decisions, plan a safe, feasible 3-second trajectory "
    "of 6 waypoints and return it exactly as a list of waypoint tuples in the format "
    "[(x1,y1), (x2,y2), (x3,y3), (x4,y4), (x5,y5), (x6,y6)] (one waypoint per 0.5 s). </task> "
    "<meta action pool> Permissible lateral actions: VEER_LEFT | VEER_RIGHT | CHANGE_LANE_LEFT | CHANGE_LANE_RIGHT "
    "| STRAIGHT | TURN_LEFT | TURN_RIGHT. Permissible longitudinal actions: ACCELERATE | MAINTAIN | DECELERATE | "
    "BRAKE_TO_STOP. </meta action pool> <coordinate instruction> Coordinates: X-axis is lateral (left/right), "
    "Y-axis is longitudinal (forward). You are at (0,0). Units: meters. </coordinate instruction>"
)

_CLASSES = ("car", "truck", "bus", "pedestrian", "bicycle", "motorcycle", "barrier", "traffic_cone",
            "construction_vehicle", "trailer")
_WORDS = ("the ego vehicle is moving slowly on a straight road under clear weather, a pedestrian is crossing "
          "ahead so the driver should decelerate and keep a safe distance; the car in front is parked at the "
          "intersection, turn left after the traffic light, rainy night, wet road, speed limit, lane change")
# Scene vocabulary for the reasoning text (sampled into sentences below).
_SCENE = ("sunny cloudy overcast foggy snowy dusk dawn daytime nighttime highway urban suburban residential "
          "parking lot roundabout crosswalk sidewalk median shoulder curb junction merge ramp tunnel bridge "
          "construction zone work zone cones barriers flashing signal stop sign yield green red yellow amber "
          "oncoming opposite adjacent leading following overtaking queued stationary accelerating braking "
          "cyclist scooter delivery van taxi ambulance police emergency school zone children waiting "
          "visibility glare shadows reflections puddles gravel asphalt markings dashed solid double lanes "
          "narrow wide curve bend uphill downhill gentle sharp caution hazard risk collision clearance gap "
          "headway behind beside toward away from likely probably expected intend intention yielding "
          "prepare continue remain keep maintain slow down speed up smoothly cautiously carefully steadily "
          "because therefore however although while since unless until meanwhile currently approximately "
          "meters seconds velocity heading position distance within around about near far close left right")


def _sentences(rng: random.Random, k: int) -> str:
    words = _SCENE.split()
    return " ".join(" ".join(rng.choice(words) for _ in range(rng.randint(5, 12))).capitalize() + "."
                    for _ in range(k))


def driving_corpus(n: int = 400, seed: int = 0) -> list[str]:
    """Generated driving text: prompts, ego states, object lists and canonical answers."""
    rng = random.Random(seed)

    def num() -> float:
        return round(rng.uniform(-40.0, 40.0), 2)

    lines = [APPENDIX_B_PROMPT, _WORDS, " ".join(LATERAL + LONGITUDINAL), " ".join(_CLASSES)]
    for _ in range(n):
        traj = [(num() / 10, abs(num())) for _ in range(6)]
        acts = [(rng.choice(LATERAL), rng.choice(LONGITUDINAL)) for _ in range(3)]
        objs = ", ".join(f"{rng.choice(_CLASSES)} at ({num()}, {num()}) moving ({num() / 10}, {num() / 10}) m/s"
                         for _ in range(rng.randint(1, 3)))
        ego = (f"speed {abs(num()) / 4:.2f} m/s, acceleration {num() / 10:.2f} m/s^2, yaw rate {num() / 100:.2f} "
               f"rad/s, history [{', '.join(f'({num() / 10}, {num()})' for _ in range(4))}], "
               f"mission goal {rng.choice(('FORWARD', 'TURN LEFT', 'TURN RIGHT'))}")
        lines.append(f"The current state information of the ego-vehicle is: {ego}. "
                     f"The current perceived notable objects are listed here: {objs}.")
        lines.append(format_answer(traj, acts, prediction=objs, reasoning=_sentences(rng, 3), direct=rng.random() < 0.3))
    return lines


def _cache_dir() -> Path:
    root = os.environ.get("LLAVIDA_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "llavida")
    return Path(root) / "tokenizers"


def train_bpe(vocab_size: int, *, split_regex: str = QWEN2_SPLIT_REGEX, corpus_size: int = 400,
              seed: int = 0) -> tuple[dict[str, int], list[tuple[str, str]]]:
    """Train (or read from the cache) a byte-level BPE: ``(vocab, merges)`` without special tokens.

    ``vocab_size`` counts the 256 byte symbols plus merges; special tokens are added by the caller.
    """
    corpus = driving_corpus(corpus_size, seed)
    key = hashlib.sha256(json.dumps([CORPUS_VERSION, vocab_size, split_regex, corpus]).encode()).hexdigest()[:16]
    path = _cache_dir() / f"bpe-{key}.json"
    if path.is_file():
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            return data["vocab"], [tuple(m) for m in data["merges"]]
        except (ValueError, KeyError):
            pass  # a corrupt cache entry is rebuilt below
    vocab, merges = _train(corpus, vocab_size, split_regex)
    try:
        write_text(path, json.dumps({"vocab": vocab, "merges": merges}))
    except OSError:
        pass  # a read-only cache only costs speed
    return vocab, merges


def _bpe_pieces(text: str, ranks: dict[tuple[str, str], int]) -> list[str]:
    """``text`` split by byte-level BPE with merge ``ranks`` (for ASCII text, whose byte symbols are itself)."""
    pieces = list(text)
    while len(pieces) > 1:
        pairs = [(ranks.get((a, b), len(ranks)), i) for i, (a, b) in enumerate(zip(pieces, pieces[1:]))]
        rank, i = min(pairs)
        if rank == len(ranks):
            break
        pieces[i:i + 2] = [pieces[i] + pieces[i + 1]]
    return pieces


def with_whole_numbers(vocab: dict[str, int], merges: list[tuple[str, str]], digits: int = 3):
    """``(vocab, merges)`` extended so every string of 1..``digits`` digits is one token, as in the real
    LLaMA-3 vocabulary (its pre-tokenizer cuts numbers into groups of up to three digits, and each group is
    a token there). A small BPE learns only the groups its corpus repeats, so a number would otherwise come
    out as one token or two, by chance. Merges are appended (lowest rank): shorter numbers first, each
    joining the pieces the merges so far leave, left to right."""
    vocab, merges = dict(vocab), list(merges)
    ranks = {m: i for i, m in enumerate(merges)}
    for width in range(2, digits + 1):
        for n in range(10 ** width):
            pieces = _bpe_pieces(f"{n:0{width}d}", ranks)
            while len(pieces) > 1:
                pair = (pieces[0], pieces[1])
                ranks[pair] = len(merges)
                merges.append(pair)
                vocab.setdefault(pair[0] + pair[1], len(vocab))
                pieces = [pair[0] + pair[1], *pieces[2:]]
    return vocab, merges


def _train(corpus: list[str], vocab_size: int, split_regex: str):
    # Deterministic: one thread, and the trainer breaks count ties by the pair's bytes.
    os.environ.setdefault("RAYON_NUM_THREADS", "1")
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(split_regex), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=1, show_progress=False, special_tokens=[],
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(corpus, trainer=trainer)
    model = json.loads(tok.to_str())["model"]
    merges = [tuple(m.split(" ", 1)) if isinstance(m, str) else tuple(m) for m in model["merges"]]
    return dict(model["vocab"]), merges


def qwen2_tokenizer(size: dict, *, extra_special_tokens: dict, special_tokens, chat_template: str):
    """A ``Qwen2Tokenizer`` (the real class of Qwen2.5-VL and InternVL-3.5's Qwen3 LM) over a locally trained
    BPE, with ChatML's end/pad tokens, the model's own special tokens and its chat template."""
    from tokenizers import AddedToken
    from transformers import Qwen2Tokenizer

    vocab, merges = train_bpe(size["vocab"], split_regex=QWEN2_SPLIT_REGEX, corpus_size=size["corpus"])
    tok = Qwen2Tokenizer(vocab=dict(vocab), merges=list(merges), unk_token=None, eos_token="<|im_end|>",
                         pad_token="<|endoftext|>", extra_special_tokens=dict(extra_special_tokens))
    tok.add_tokens([AddedToken(t, special=True) for t in special_tokens])
    tok.chat_template = chat_template
    return tok
