"""Writing and reading frames: PNG, JPEG, GIF, MP4, OpenEXR and raw float arrays, atomically.

Out: a raw `.npy` and an `.exr` hold the float linear RGB as rendered. An 8-bit file (PNG,
JPEG, GIF, MP4) holds round(255 * display(C)), `jsmoke._color`'s exposure, tone map and
encoding, when `write_frames` is given a `ColorSettings`; without one, round(255 * sat(C)) of
the linear colour, as jsmoke always wrote (MODEL.md section 4). Files are written to a
temporary name beside the target and renamed (`atomic_write`), so a failed write leaves no
partial file.

OpenEXR goes through the ffmpeg that imageio-ffmpeg ships (its `exr` encoder):
no imageio plugin here writes EXR without downloading a library (FreeImage).
"""

from __future__ import annotations

import functools
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ._color import ColorSettings
from ._color import to_8bit as _display_8bit

ANIMATION = (".gif", ".mp4")
HDR = (".exr",)
STILL = (".png", ".jpg", ".jpeg") + HDR

JPEG_QUALITY = 95  # Pillow's default, 75, leaves block artefacts visible on smooth smoke


class OutputError(ValueError):
    """An output path that cannot be written; one line."""


def _one_line(text: str) -> str:
    lines = [s.strip() for s in str(text).splitlines() if s.strip()]
    return lines[-1] if lines else "(no message)"


def to_8bit(img, color: ColorSettings | None = None) -> np.ndarray:
    """Linear RGB (..., 3) -> uint8 (..., 3). Without `color`: round(255 * sat(C)) of the
    linear values (no encoding), computed in float64; with it, `jsmoke._color.to_8bit`."""
    if color is not None:
        return _display_8bit(img, color)
    return np.round(255.0 * np.clip(np.asarray(img, np.float64), 0.0, 1.0)).astype(np.uint8)


# --- ffmpeg (OpenEXR, 16-bit PNG) ----------------------------------------------------------

def _ffmpeg(args: list, data: bytes | None = None) -> bytes:
    """Run imageio-ffmpeg's ffmpeg; its stdout, or RuntimeError with ffmpeg's last line."""
    import imageio_ffmpeg

    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-loglevel", "error", "-nostdin"]
    r = subprocess.run(cmd + args, input=data, capture_output=True)
    if r.returncode != 0:
        raise RuntimeError(f"ffmpeg: {_one_line(r.stderr.decode(errors='replace'))}")
    return r.stdout


@functools.cache
def _exr_unavailable() -> str | None:
    """Why EXR can't be written and read here, or None when it can (asked once)."""
    try:
        found = set()
        for kind in ("-encoders", "-decoders"):
            for line in _ffmpeg([kind]).decode(errors="replace").splitlines():
                words = line.split()
                if len(words) > 1 and words[1] == "exr":
                    found.add(kind)
    except Exception as e:  # no binary, cannot run it
        return f"imageio-ffmpeg's ffmpeg cannot be run ({_one_line(e)})"
    if found != {"-encoders", "-decoders"}:
        return "imageio-ffmpeg's ffmpeg has no OpenEXR encoder and decoder"
    return None


def exr_available() -> bool:
    """Whether `.exr` files can be written and read on this machine."""
    return _exr_unavailable() is None


def _encode_exr(img: np.ndarray) -> bytes:
    """One float32 linear RGB image (H, W, 3) -> the bytes of a ZIP-compressed float32 EXR.

    ffmpeg's EXR codec works on planar G, B, R; giving it that layout in and out means no
    pixel-format conversion, which would go through 16-bit integers and clip to [0, 1].
    """
    h, w = img.shape[:2]
    planar = np.ascontiguousarray(np.moveaxis(img[..., [1, 2, 0]], -1, 0), "<f4")
    return _ffmpeg(["-f", "rawvideo", "-pix_fmt", "gbrpf32le", "-s", f"{w}x{h}", "-i", "-",
                    "-c:v", "exr", "-format", "float", "-compression", "zip16",
                    "-pix_fmt", "gbrpf32le", "-frames:v", "1", "-f", "image2pipe", "-"],
                   planar.tobytes())


# --- writing -------------------------------------------------------------------------------

def check_writable(path: str | Path, frames: int = 1, kinds=STILL + ANIMATION) -> Path:
    """Fail early (before any rendering) on an output that cannot be written."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in kinds:
        raise OutputError(f"{p}: unsupported output type {suffix or '(none)'}; "
                          f"use one of {', '.join(kinds)}")
    if suffix in STILL and frames > 1:
        raise OutputError(f"{p}: {frames} frames need an animation (.gif or .mp4), or --frames 1")
    if suffix in HDR and _exr_unavailable():
        raise OutputError(f"{p}: cannot write .exr: {_exr_unavailable()}")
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


def atomic_write(path: str | Path, write):
    """Call `write(tmp)` with a temporary path beside `path` (same suffix, so writers that go
    by the extension pick the right format), then rename it to `path`. On any failure the
    temporary file is removed and `path` is left as it was."""
    path = Path(path)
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


_atomic = atomic_write  # the name the CLI used; remove once it calls atomic_write


def write_frames(path: str | Path, frames, fps: float = 30.0,
                 color: ColorSettings | None = None):
    """Write linear RGB float frames (H, W, 3) or (F, H, W, 3) to PNG / JPEG / EXR (one frame)
    or GIF / MP4 (any number), by the path's suffix.

    8-bit outputs hold `to_8bit(frames, color)`: with a ColorSettings, exposure, tone map and
    encoding (`jsmoke._color.display`); with None, round(255 * sat(C)) of the linear values,
    byte for byte what this function always wrote. An EXR holds float32 linear RGB as given
    (`color` does not apply: the file is for further processing, not for display).
    `fps` is for GIF and MP4 only. Raises OutputError, one line.
    """
    import imageio.v3 as iio

    p = Path(path)
    arr = np.asarray(frames)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise OutputError(f"{p}: frames must be (H, W, 3) or (F, H, W, 3) RGB, got shape "
                          f"{tuple(np.shape(frames))}")
    suffix = p.suffix.lower()
    if suffix not in STILL + ANIMATION:
        raise OutputError(f"{p}: unsupported output type {suffix or '(none)'}; "
                          f"use one of {', '.join(STILL + ANIMATION)}")
    if suffix in STILL and arr.shape[0] > 1:
        raise OutputError(f"{p}: {arr.shape[0]} frames need an animation (.gif or .mp4)")
    try:
        if suffix in HDR:
            reason = _exr_unavailable()
            if reason:
                raise OutputError(f"{p}: cannot write .exr: {reason}")
            try:
                blob = _encode_exr(np.asarray(arr[0], np.float32))
            except RuntimeError as e:
                raise OutputError(f"{p}: cannot write: {e}") from None
            atomic_write(p, lambda t: Path(t).write_bytes(blob))
            return
        data = to_8bit(arr, color)
        if suffix == ".png":
            atomic_write(p, lambda t: iio.imwrite(t, data[0]))
        elif suffix in (".jpg", ".jpeg"):
            atomic_write(p, lambda t: iio.imwrite(t, data[0], quality=JPEG_QUALITY))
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
    except OSError as e:
        raise OutputError(f"{p}: cannot write: {e.strerror or e}") from None


def save_image(path: str | Path, img, color: ColorSettings | None = None):
    """Write one linear RGB float image (H, W, 3) to a .png / .jpg / .exr; `color` as in
    `write_frames`. Raises OutputError, one line."""
    p = Path(path)
    arr = np.asarray(img)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise OutputError(f"{p}: an image must be (H, W, 3) RGB, got shape {tuple(arr.shape)}")
    if p.suffix.lower() not in STILL:
        raise OutputError(f"{p}: unsupported image type {p.suffix or '(none)'}; "
                          f"use one of {', '.join(STILL)}")
    write_frames(p, arr, color=color)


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
