"""Which pixels a fit compares, and how much each counts: masks and the reference's noise.

A residual weight is per pixel, [K, H, W] (K images, frame-major then view), on the squared
residual. Three sources multiply: the target file's own (alpha, clipped pixels:
`_io.residual_weights`), a mask (`smoke`: where the prepared smoke covers the pixel; or a
file), and the inverse variance of a physically based target's Monte Carlo noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: `--mask smoke` keeps the pixels whose coverage sum, sum kappa f phi over the pixel's
#: fragments (MODEL.md 7.5, density-free), is at least this: about a third of one particle
#: seen through its centre at full life.
SMOKE_COVERAGE = 0.3

#: The per-pixel noise variance is averaged over a 3 x 3 neighbourhood (and the colour
#: channels) before it is inverted: a few batches leave each pixel's own estimate with few
#: degrees of freedom, whose inverse would weigh the luckiest pixels most. It is floored at
#: this share of the median variance, so that a pixel no sample reached cannot take it all.
NOISE_FLOOR_SHARE = 0.05


class MaskError(ValueError):
    """A mask or noise file that cannot be used; one line naming it."""


def smoke_mask(coverage, threshold: float = SMOKE_COVERAGE) -> np.ndarray:
    """float32 [K, H, W], 1 where coverage [K, H, W] >= threshold, else 0."""
    return (np.asarray(coverage) >= threshold).astype(np.float32)


def read_mask(path: str | Path, shape: tuple) -> np.ndarray:
    """A mask file as weights float32 `shape` ([K, H, W]) in [0, 1]: a .npy of (H, W) or
    (K, H, W) floats or booleans, or a PNG/JPEG whose first channel (or alpha, if it has
    one) is the weight (0-255 -> 0-1). One (H, W) mask applies to every image."""
    import imageio.v3 as iio
    p = Path(path)
    if not p.is_file():
        raise MaskError(f"--mask {p}: file not found")
    try:
        if p.suffix.lower() == ".npy":
            a = np.load(p, allow_pickle=False)
            a = a.astype(np.float32)
        elif p.suffix.lower() in (".png", ".jpg", ".jpeg"):
            a = np.asarray(iio.imread(p))
            scale = float(np.iinfo(a.dtype).max) if a.dtype.kind in "ui" else 1.0
            a = a.astype(np.float32) / scale
            if a.ndim == 3:
                a = a[..., 3] if a.shape[-1] == 4 else a[..., 0]
        else:
            raise MaskError(f"--mask {p}: use a .npy, .png or .jpg file, or 'smoke'")
    except MaskError:
        raise
    except Exception as e:
        raise MaskError(f"--mask {p}: cannot read: {type(e).__name__}") from None
    k, h, w = shape
    if a.shape == (h, w):
        a = np.broadcast_to(a, shape)
    if a.shape != tuple(shape):
        raise MaskError(f"--mask {p}: expected shape ({h}, {w}) or ({k}, {h}, {w}), "
                        f"got {tuple(a.shape)}")
    if not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
        raise MaskError(f"--mask {p}: weights must lie in [0, 1]")
    if not np.any(a > 0):
        raise MaskError(f"--mask {p}: every pixel is masked out")
    return np.ascontiguousarray(a, np.float32)


def read_noise(path: str | Path, shape: tuple) -> np.ndarray:
    """A target's per-pixel standard error (what `jsmoke reference` writes beside it), as
    float32 [K, H, W, 3]; (H, W, 3) or (K, H, W, 3) on file. shape: (K, H, W), K None for
    any number of images."""
    p = Path(path)
    try:
        a = np.load(p, allow_pickle=False).astype(np.float32)
    except Exception as e:
        raise MaskError(f"--noise {p}: cannot read: {type(e).__name__}") from None
    k, h, w = shape
    if a.shape == (h, w, 3):
        a = a[None]
    if a.ndim != 4 or a.shape[1:] != (h, w, 3) or (k is not None and a.shape[0] != k):
        want = f"({h}, {w}, 3) or ({'K' if k is None else k}, {h}, {w}, 3)"
        raise MaskError(f"--noise {p}: expected shape {want}, got {tuple(a.shape)}")
    if not np.all(np.isfinite(a)) or a.min() < 0:
        raise MaskError(f"--noise {p}: standard errors must be finite and >= 0")
    return a


def noise_sidecar(target: str | Path) -> Path | None:
    """TARGET.noise.npy beside a target, if there is one."""
    t = Path(target)
    p = t.with_name(f"{t.with_suffix('').name}.noise.npy")
    return p if p.is_file() else None


def inverse_variance(noise) -> np.ndarray:
    """float32 [K, H, W]: 1 / sigma^2 of each pixel from standard errors [K, H, W, 3],
    sigma^2 the channels' mean variance smoothed over 3 x 3 pixels and floored at
    NOISE_FLOOR_SHARE x its median; scaled to mean 1, so that the fit's tolerances keep
    their meaning."""
    from scipy.ndimage import uniform_filter
    var = np.mean(np.square(np.asarray(noise, np.float64)), -1)
    var = uniform_filter(var, size=(1, 3, 3), mode="nearest")
    med = float(np.median(var))
    var = np.maximum(var, NOISE_FLOOR_SHARE * med if med > 0 else 1e-12)
    w = 1.0 / var
    return (w / w.mean()).astype(np.float32)


def noise_rms(noise, weights=None) -> float:
    """The target's noise RMS over the pixels a fit compares (weights > 0): sqrt of the mean
    squared standard error over those pixels and the channels."""
    n2 = np.mean(np.square(np.asarray(noise, np.float64)), -1)
    keep = np.ones(n2.shape, bool) if weights is None else np.asarray(weights) > 0
    return float(np.sqrt(n2[keep].mean()))


def rmse(model, target, weights=None) -> float:
    """Unweighted RMSE over the pixels with weight > 0 and the channels."""
    d2 = np.mean(np.square(np.asarray(model, np.float64) - np.asarray(target, np.float64)), -1)
    keep = np.ones(d2.shape, bool) if weights is None else np.asarray(weights) > 0
    return float(np.sqrt(d2[keep].mean()))
