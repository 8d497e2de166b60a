"""Writing and reading frames: PNG, GIF, MP4 and raw float arrays, atomically.

An 8-bit file holds round(255 * sat(C)) of the linear colour (MODEL.md section 4); a raw
`.npy` holds the float linear RGB as rendered. Files are written to a temporary name beside
the target and renamed, so a failed write leaves no partial file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

ANIMATION = (".gif", ".mp4")
STILL = (".png",)


class OutputError(ValueError):
    """An output path that cannot be written; one line."""


def to_8bit(img) -> np.ndarray:
    return np.round(255.0 * np.clip(np.asarray(img, np.float64), 0.0, 1.0)).astype(np.uint8)


def check_writable(path: str | Path, frames: int = 1, kinds=STILL + ANIMATION) -> Path:
    """Fail early (before any rendering) on an output that cannot be written."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in kinds:
        raise OutputError(f"{p}: unsupported output type {suffix or '(none)'}; "
                          f"use one of {', '.join(kinds)}")
    if suffix in STILL and frames > 1:
        raise OutputError(f"{p}: {frames} frames need an animation (.gif or .mp4), or --frames 1")
    d = p.parent if str(p.parent) else Path(".")
    if d.exists() and not d.is_dir():
        raise OutputError(f"{p}: cannot write: {d} is not a folder")
    if not d.is_dir():
        raise OutputError(f"{p}: cannot write: folder {d} does not exist")
    if not os.access(d, os.W_OK):
        raise OutputError(f"{p}: cannot write: folder {d} is not writable")
    if p.is_dir():
        raise OutputError(f"{p}: cannot write: is a folder")
    return p


def atomic_write(path: Path, write):
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=path.suffix, dir=path.parent or ".")
    os.close(fd)
    try:
        write(tmp)
        # mkstemp makes the file private (0600); give it the mode a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_frames(path: str | Path, frames, fps: float = 30.0):
    """frames [H, W, 3] or [F, H, W, 3] linear RGB floats -> PNG / GIF / MP4."""
    import imageio.v3 as iio

    p = Path(path)
    arr = np.asarray(frames)
    if arr.ndim == 3:
        arr = arr[None]
    data = to_8bit(arr)
    suffix = p.suffix.lower()
    try:
        if suffix == ".png":
            atomic_write(p, lambda t: iio.imwrite(t, data[0]))
        elif suffix == ".gif":
            atomic_write(p, lambda t: iio.imwrite(t, data, duration=1000.0 / fps, loop=0))
        elif suffix == ".mp4":
            # yuv420p wants even sizes; pad by edge replication rather than crop
            h, w = data.shape[1:3]
            pad = ((0, 0), (0, h % 2), (0, w % 2), (0, 0))
            data = np.pad(data, pad, mode="edge")
            import imageio.v2 as iio2

            # imageio-ffmpeg; macro_block_size=1 keeps the frame size (even sizes suffice
            # for yuv420p, see the padding above) instead of resizing to multiples of 16
            atomic_write(p, lambda t: iio2.mimwrite(t, data, format="FFMPEG", fps=fps,
                                               codec="libx264", macro_block_size=1))
        else:
            raise OutputError(f"{p}: unsupported output type {suffix}")
    except OSError as e:
        raise OutputError(f"{p}: cannot write: {e.strerror or e}") from None


def write_raw(path: str | Path, frames):
    p = Path(path)
    if p.suffix.lower() != ".npy":
        raise OutputError(f"{p}: --raw writes a .npy file")
    arr = np.asarray(frames, np.float32)
    try:
        atomic_write(p, lambda t: np.save(t, arr))
    except OSError as e:
        raise OutputError(f"{p}: cannot write: {e.strerror or e}") from None


def read_target(path: str | Path) -> np.ndarray:
    """A fitting target: .npy float linear RGB (H, W, 3) or (F, H, W, 3), or an 8-bit image
    (PNG), returned as float32 in [0, 1] (the file's values / 255, taken as linear)."""
    import imageio.v3 as iio

    p = Path(path)
    if not p.is_file():
        raise OutputError(f"{p}: target file not found")
    try:
        if p.suffix.lower() == ".npy":
            arr = np.load(p, allow_pickle=False)
        else:
            arr = iio.imread(p)
            if arr.dtype == np.uint8:
                arr = arr.astype(np.float32) / 255.0
            elif arr.dtype == np.uint16:
                arr = arr.astype(np.float32) / 65535.0
    except Exception as e:  # imageio / numpy raise many kinds
        raise OutputError(f"{p}: cannot read target: {type(e).__name__}: {e}") from None
    arr = np.asarray(arr, np.float32)
    if arr.ndim == 3 and arr.shape[-1] == 4:
        arr = arr[..., :3]
    if arr.ndim not in (3, 4) or arr.shape[-1] != 3:
        raise OutputError(f"{p}: target must be (H, W, 3) or (F, H, W, 3) RGB, got shape "
                          f"{tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise OutputError(f"{p}: target holds NaN or inf")
    return arr
