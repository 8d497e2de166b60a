"""The display colour pipeline: exposure, tone mapping and sRGB encoding of linear RGB.

The renderer's output is linear RGB radiance (MODEL.md section 4) and stays so in memory, in
raw `.npy` files and in `.exr` files. Only an 8-bit image (PNG, JPEG, GIF, MP4) goes through
this pipeline, in this order:

    linear C  --exposure-->  C * 2**stops  --tonemap-->  [0, 1]  --encoding-->  [0, 1]
    --to_8bit-->  round(255 * value)

and `srgb_to_linear` undoes the encoding when an sRGB file is read back as a fitting target
(`jsmoke._io.read_target`). Tone mapping is not undone there: see `ColorSettings`.

All functions take and return numpy float32 arrays of shape (..., 3), channels linear (or
encoded, where said) R, G, B; they are per-channel, so any leading shape works.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TONEMAPS = ("clip", "reinhard", "aces")
ENCODINGS = ("srgb", "linear")

# IEC 61966-2-1 (sRGB): the linear segment below these, the 2.4 power above. The two
# thresholds are the standard's (12.92 * 0.0031308 = 0.040449936, not exactly 0.04045); the
# curves meet to 1e-8, well under a float32 ulp at that size.
_SRGB_LINEAR_MAX = 0.0031308
_SRGB_ENCODED_MAX = 0.04045

# Narkowicz 2015, "ACES Filmic Tone Mapping Curve": saturate(x(ax + b) / (x(cx + d) + e))
_ACES = (2.51, 0.03, 2.43, 0.59, 0.14)


def _f32(img) -> np.ndarray:
    return np.asarray(img, np.float32)


def expose(img, stops: float) -> np.ndarray:
    """Exposure in photographic stops: linear RGB (..., 3) -> img * 2**stops (+1 doubles)."""
    return _f32(img) * np.float32(2.0 ** stops)


def saturate(img) -> np.ndarray:
    """The "clip" tone map: each channel clamped to [0, 1] (what 8-bit output did before)."""
    return np.clip(_f32(img), 0.0, 1.0)


def reinhard(img) -> np.ndarray:
    """Reinhard's x / (1 + x), per channel, on linear RGB (..., 3) -> [0, 1).

    Per channel rather than on luminance: it needs no choice of primaries and never leaves
    [0, 1), at the price of desaturating bright colours towards white, harmless for grey
    smoke. Negative input (no light is negative; only a round-off) is taken as 0.
    """
    x = np.maximum(_f32(img), 0.0)
    return x / (1.0 + x)


def aces(img) -> np.ndarray:
    """The ACES filmic curve as fitted by Narkowicz (2015), per channel, -> [0, 1].

    saturate(x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14)): 0 at 0, increasing for x >= 0,
    reaching 1 at x ~ 11.2 (the ratio tends to 2.51 / 2.43 > 1, hence the clamp). Applied to
    the exposed value as it is; Narkowicz suggests pre-scaling by 0.6 to match the full ACES
    RRT+ODT, which here is `exposure = log2(0.6) = -0.74`. Negative input is taken as 0.
    """
    a, b, c, d, e = _ACES
    x = np.maximum(_f32(img), 0.0)
    return np.clip(x * (a * x + b) / (x * (c * x + d) + e), 0.0, 1.0)


def tonemap(img, kind: str) -> np.ndarray:
    """Linear RGB (..., 3), exposed -> display-referred linear values in [0, 1]; `kind` is
    one of TONEMAPS."""
    if kind == "clip":
        return saturate(img)
    if kind == "reinhard":
        return reinhard(img)
    if kind == "aces":
        return aces(img)
    raise ValueError(f"tonemap must be one of {', '.join(TONEMAPS)}, got {kind!r}")


def linear_to_srgb(img) -> np.ndarray:
    """The sRGB encoding (IEC 61966-2-1): linear (..., 3) -> encoded (..., 3).

    12.92 x for x <= 0.0031308, else 1.055 x**(1/2.4) - 0.055. Meant for [0, 1] -> [0, 1];
    above 1 the power segment continues, below 0 the linear one, so `srgb_to_linear` stays
    its inverse everywhere.
    """
    x = _f32(img)
    power = 1.055 * np.power(np.maximum(x, _SRGB_LINEAR_MAX), 1.0 / 2.4) - 0.055
    return np.where(x <= _SRGB_LINEAR_MAX, 12.92 * x, power).astype(np.float32)


def srgb_to_linear(img) -> np.ndarray:
    """The sRGB decoding, inverse of `linear_to_srgb`: encoded (..., 3) -> linear (..., 3).

    x / 12.92 for x <= 0.04045, else ((x + 0.055) / 1.055)**2.4.
    """
    v = _f32(img)
    power = np.power((np.maximum(v, _SRGB_ENCODED_MAX) + 0.055) / 1.055, 2.4)
    return np.where(v <= _SRGB_ENCODED_MAX, v / 12.92, power).astype(np.float32)


def encode(img, encoding: str) -> np.ndarray:
    """Display-referred linear [0, 1] -> the file's code values: `encoding` "srgb" or
    "linear" (unchanged)."""
    if encoding == "srgb":
        return linear_to_srgb(img)
    if encoding == "linear":
        return _f32(img)
    raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")


def decode(img, encoding: str) -> np.ndarray:
    """A file's code values (..., 3) -> linear: the inverse of `encode`."""
    if encoding == "srgb":
        return srgb_to_linear(img)
    if encoding == "linear":
        return _f32(img)
    raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")


@dataclass(frozen=True)
class ColorSettings:
    """How linear RGB becomes an 8-bit image.

    exposure: stops; the image is scaled by 2**exposure before tone mapping (0 = as rendered).
    tonemap:  "clip" (clamp to [0, 1]), "reinhard" (x / (1 + x) per channel) or "aces"
              (Narkowicz's fit).
    encoding: "srgb" (the IEC 61966-2-1 curve; what viewers assume of a PNG) or "linear"
              (code value = linear value, jsmoke's output before this module).

    Reading such a file back as a fitting target undoes the encoding only (`read_target`'s
    `encoding`): a target written with exposure != 0 or a tone map other than "clip" is not
    the linear image any more, and comparing the model with it needs the same settings on
    the model side.
    """

    exposure: float = 0.0
    tonemap: str = "clip"
    encoding: str = "srgb"

    def __post_init__(self):
        if isinstance(self.exposure, bool) or not isinstance(self.exposure, (int, float)):
            raise ValueError(f"exposure must be a number of stops, got {self.exposure!r}")
        if not math.isfinite(self.exposure):
            raise ValueError(f"exposure must be finite, got {self.exposure}")
        if self.tonemap not in TONEMAPS:
            raise ValueError(f"tonemap must be one of {', '.join(TONEMAPS)}, "
                             f"got {self.tonemap!r}")
        if self.encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, "
                             f"got {self.encoding!r}")


def display(img, settings: ColorSettings) -> np.ndarray:
    """Linear RGB (..., 3) -> code values float32 (..., 3) in [0, 1]: exposure, tone map,
    encoding, in that order."""
    shown = tonemap(expose(img, settings.exposure), settings.tonemap)
    return encode(shown, settings.encoding)


def to_8bit(img, settings: ColorSettings) -> np.ndarray:
    """Linear RGB (..., 3) -> uint8 (..., 3): round(255 * display(img, settings)).

    The product is rounded in float64, as `jsmoke._io.to_8bit` does, so that linear
    encoding with the clip tone map gives the same bytes as that function for float32 input.
    """
    v = display(img, settings).astype(np.float64)
    return np.round(255.0 * v).astype(np.uint8)
