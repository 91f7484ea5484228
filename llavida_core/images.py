"""Camera images: a cheap check when a dataset is built, the full decode (as one-line errors) when one is used.

Limits (docs/guarantees.md "Images"): at most ``MAX_IMAGE_PIXELS`` pixels (read from the header, before any
decoding: a few-kilobyte PNG can declare gigapixels), at least ``MIN_IMAGE_SIDE`` pixels a side, and a mode of
``IMAGE_MODES`` (converted to RGB as before); CMYK, 16-bit, palette or float images are refused rather than
silently recoloured or clipped.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

from llavida_core.errors import UserError

MAX_IMAGE_PIXELS = 4096 * 4096  # 16.8 MP: over 11 nuScenes camera images (1600 x 900)
MIN_IMAGE_SIDE = 8
IMAGE_MODES = ("RGB", "RGBA", "L")
# what PIL raises for a damaged file (it has no one exception type for it)
_DAMAGED = (OSError, SyntaxError, ValueError, EOFError, IndexError, struct.error)


def _first_line(err: Exception) -> str:
    return (str(err).splitlines() or [type(err).__name__])[0]


def _opened(path: Path):
    """``path`` opened by PIL with its header checked (format, size, mode); nothing decoded yet."""
    from PIL import Image

    if not path.is_file():
        raise UserError(f"camera image not found: {path}")
    if path.stat().st_size == 0:
        raise UserError(f"camera image {path}: the file is empty")
    try:
        with warnings.catch_warnings():  # our own bound below is far lower than PIL's warning
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
    except Image.DecompressionBombError:
        raise UserError(f"camera image {path}: over the limit of {MAX_IMAGE_PIXELS} pixels (a decompression "
                        f"bomb?)") from None
    except _DAMAGED as err:
        raise UserError(f"camera image {path}: not an image that can be read ({_first_line(err)})") from None
    w, h = im.size  # checked here whatever PIL's own limit says (the devkit raises it to 1.6e11 pixels)
    problem = (f"{w}x{h} pixels is over the limit of {MAX_IMAGE_PIXELS}" if w * h > MAX_IMAGE_PIXELS
               else f"{w}x{h} pixels is under {MIN_IMAGE_SIDE} a side" if min(w, h) < MIN_IMAGE_SIDE
               else f"mode {im.mode} is not one of {', '.join(IMAGE_MODES)}" if im.mode not in IMAGE_MODES
               else None)
    if problem:
        im.close()
        raise UserError(f"camera image {path}: {problem}")
    return im


def check_image_file(path) -> None:
    """The build-time check: readable header, size and mode within the limits, ``verify()`` passes (PNG
    checksums; a JPEG's entropy data is only decoded when the image is used)."""
    path = Path(path)
    im = _opened(path)
    with im:
        try:
            im.verify()
        except _DAMAGED as err:
            raise UserError(f"camera image {path}: damaged ({_first_line(err)})") from None


def load_rgb(path):
    """The decoded image of ``path`` in RGB; a damaged or truncated file is a UserError naming it."""
    path = Path(path)
    im = _opened(path)
    with im:
        try:
            im.load()
        except _DAMAGED as err:
            raise UserError(f"camera image {path}: cannot be decoded ({_first_line(err)}); the file is damaged or "
                            f"truncated") from None
        return im.convert("RGB")
