"""``llavida predict``: a model's answers on a dataset split, one JSON row per sample, with timings.

Rows: ``{"token", "text", "trajectory", "meta_actions", "prefill_ms", "rollout_ms", "output_tokens"}``;
``trajectory`` / ``meta_actions`` are null when the answer does not parse. ``llavida evaluate`` reads the
file as it is (its ``text`` field goes through the one parser). Greedy decoding.

Timings (``time.perf_counter``, CUDA synchronised): ``prefill_ms`` from the encoded prompt to the first
token (prefix-cache copy, vision tower, prompt forward, first token), ``rollout_ms`` the rest. Image
loading and the processor are not timed. With ``batch_size > 1`` a batch is timed as a whole and its times
are divided evenly among its samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from llavida_core.answer import COMPACT_HEADER, DIRECT_TRIGGER, parse_answer
from llavida_core.bounds import MAX_BATCH, MAX_NEW_TOKENS, check_range
from llavida_core.errors import UserError

MODES = ("full", "direct", "compact")
# The assistant turn starts with this text in each mode (prefilled, and part of the written answer).
MODE_PREFIX = {"full": "", "direct": DIRECT_TRIGGER, "compact": COMPACT_HEADER}
DEFAULT_MAX_NEW_TOKENS = {"full": 2048, "direct": 256, "compact": 128}


@dataclass
class PredictOptions:
    mode: str = "full"
    kv_cache: bool = True
    batch_size: int = 1
    max_new_tokens: int | None = None
    timings: bool = True

    def check(self) -> None:
        if self.mode not in MODES:
            raise UserError(f"--mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        check_range(self.batch_size, "--batch-size", 1, MAX_BATCH)
        if self.max_new_tokens is not None:
            check_range(self.max_new_tokens, "--max-new-tokens", 1, MAX_NEW_TOKENS)

    @property
    def new_tokens(self) -> int:
        return self.max_new_tokens or DEFAULT_MAX_NEW_TOKENS[self.mode]


def parse_tokens(values: list[str] | None) -> list[str] | None:
    """``--tokens a,b --tokens c`` -> ``[a, b, c]``; a value ``@FILE`` reads one token per line."""
    if not values:
        return None
    out: list[str] = []
    for v in values:
        if v.startswith("@"):
            path = Path(v[1:])
            if not path.is_file():
                raise UserError(f"--tokens file not found: {path}")
            out.extend(line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip())
        else:
            out.extend(t.strip() for t in v.split(",") if t.strip())
    return out


def select_samples(dataset, split: str, tokens: list[str] | None) -> list:
    """The split's samples in record order, or the named ones in the order given (unknown token: error)."""
    from llavida_core.modelio.samples import load_samples

    samples = load_samples(dataset, split)
    if tokens is None:
        return samples
    by_token = {s.token: s for s in samples}
    missing = [t for t in tokens if t not in by_token]
    if missing:
        raise UserError(f"--tokens: {len(missing)} token(s) not in split {split!r} of {dataset.root}: "
                        f"{', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
    return [by_token[t] for t in dict.fromkeys(tokens)]


# The prefilled text of each mode and the answer formats a model writing it was trained on.
MODE_FORMATS = {"direct": ("canonical",), "compact": ("compact", "cm_fixed")}


@dataclass(frozen=True)
class TrainedWith:
    """How a saved model was trained (its ``llavida_training.json``), hence how ``predict`` runs it by default."""

    where: Path
    backbone: str | None
    answer_format: str
    direct_ratio: float

    @property
    def mode(self) -> str:
        """``compact`` for the one-line formats (the answer starts with ``### traj-cm:``), ``direct`` for a
        canonical model trained on direct-output answers only, else ``full`` (it may reason first)."""
        if self.answer_format in MODE_FORMATS["compact"]:
            return "compact"
        return "direct" if self.direct_ratio >= 1 else "full"

    def describe(self) -> str:
        return f"answer_format {self.answer_format}, direct_ratio {self.direct_ratio:g}"


def trained_with(model) -> TrainedWith | None:
    """The training record of a model directory as :class:`TrainedWith` (None: no record, e.g. a hub id)."""
    from llavida_core.data.options import prompt_of
    from llavida_core.modelio.saved import TRAINING_FILE, training_options

    if model is None or not Path(model).is_dir():
        return None
    info = training_options(model)
    if info is None:
        return None
    where = Path(model) / TRAINING_FILE
    data_options = info.get("data_options") or {}
    try:
        prompt = prompt_of(data_options)
        ratio = float(data_options.get("direct_ratio", 0.0))
    except (ValueError, TypeError) as err:  # pydantic's ValidationError too
        raise UserError(f"{where}: data_options are not valid ({str(err).splitlines()[0]})") from None
    return TrainedWith(where, info.get("backbone"), prompt.answer_format, ratio)


def resolve_mode(mode: str | None, trained: TrainedWith | None) -> str:
    """``--mode``, or the model's own (:attr:`TrainedWith.mode`); a mode whose prefilled text the model never
    writes is one line (``direct`` on a ``cm_fixed`` model parsed nothing and exited 0)."""
    if mode is None:
        return trained.mode if trained is not None else "full"
    if trained is not None and mode in MODE_FORMATS and trained.answer_format not in MODE_FORMATS[mode]:
        raise UserError(f"{trained.where}: the model was trained with {trained.describe()}; --mode {mode} "
                        f"prefills {MODE_PREFIX[mode]!r}, which its answers never start with (leave --mode out: "
                        f"{trained.mode})")
    return mode


def parse_warning(rows: list[dict], mode: str, new_tokens: int, trained: TrainedWith | None,
                  preset: str | None) -> str | None:
    """A line for stderr when fewer than half of the answers parse, with the likely cause; else None."""
    parsed = sum(r["trajectory"] is not None for r in rows)
    if not rows or 2 * parsed >= len(rows):
        return None
    capped = sum(r["output_tokens"] >= new_tokens for r in rows)
    if preset is not None:
        cause = f"--preset {preset} is an untrained model"
    elif trained is not None and mode != trained.mode:
        cause = f"the model was trained with {trained.describe()} (its mode: {trained.mode}), run with --mode {mode}"
    elif capped:
        cause = (f"{capped} answer(s) ran to --max-new-tokens {new_tokens} unfinished (cut short, or a model that "
                 f"has not learned to stop)")
    elif trained is None:
        cause = "the model has no llavida_training.json: is --mode the form of answer it was trained to write?"
    else:
        cause = f"the model (trained with {trained.describe()}) has not learned the answer form"
    return f"warning: only {parsed} of {len(rows)} answers parse: {cause}"


def check_model_options(model_dir, dataset) -> None:
    """Exit 2 when the model was trained with other prompt options (layout, views, ...) than the data, or
    its weight files are not the ones llavida saved."""
    from llavida_core.modelio.saved import check_digests, check_options

    check_options(model_dir, dataset.options)
    check_digests(model_dir)


def encode_prompt(loaded, sample, mode: str):
    from llavida_core.modelio.samples import encode_sample, with_prefix

    enc = encode_sample(loaded, sample, with_answer=False)
    prefix = MODE_PREFIX[mode]
    return with_prefix(enc, loaded.tokenizer, prefix) if prefix else enc


def _row(token: str, text: str, prefill_ms: float | None, rollout_ms: float | None, n_tokens: int) -> dict:
    parsed = parse_answer(text)
    return {
        "token": token,
        "text": text,
        "trajectory": None if parsed.trajectory is None else [[round(float(x), 4), round(float(y), 4)]
                                                              for x, y in parsed.trajectory],
        "meta_actions": None if parsed.meta_actions is None else [list(a) for a in parsed.meta_actions],
        "prefill_ms": None if prefill_ms is None else round(prefill_ms, 3),
        "rollout_ms": None if rollout_ms is None else round(rollout_ms, 3),
        "output_tokens": int(n_tokens),
    }


def predict(loaded, samples: list, options: PredictOptions, *, progress: bool = True) -> list[dict]:
    """Greedy answers of ``loaded`` for ``samples`` as output rows (see the module docstring)."""
    from tqdm.auto import tqdm

    from llavida_core.modelio.engine import PrefixCache, decode_texts, generate

    options.check()
    cache = PrefixCache(loaded) if options.kv_cache else None
    prefix = MODE_PREFIX[options.mode]
    rows: list[dict] = []
    # shown on a terminal and in a log file alike (disable=None hid it whenever stderr was not a TTY)
    bar = tqdm(total=len(samples), desc="predict", unit="sample", disable=not progress, dynamic_ncols=True)
    for start in range(0, len(samples), options.batch_size):
        chunk = samples[start:start + options.batch_size]
        items = [encode_prompt(loaded, s, options.mode) for s in chunk]
        gen = generate(loaded, items, max_new_tokens=options.new_tokens, prefix_cache=cache)
        texts = decode_texts(loaded, gen.tokens)
        n = len(chunk)
        for s, text, length in zip(chunk, texts, gen.lengths):
            rows.append(_row(s.token, prefix + text, gen.prefill_ms / n if options.timings else None,
                             gen.rollout_ms / n if options.timings else None, length))
        bar.update(n)
    bar.close()
    return rows
