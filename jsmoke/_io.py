"""Writing frames and reading fitting targets: PNG, JPEG, GIF, MP4, OpenEXR and raw arrays.

Out: a raw `.npy` and an `.exr` hold the float linear RGB as rendered. An 8-bit file (PNG,
JPEG, GIF, MP4) holds round(255 * display(C)), `jsmoke._color`'s exposure, tone map and
encoding, when `write_frames` is given a `ColorSettings`; without one, round(255 * sat(C)) of
the linear colour, as jsmoke always wrote (MODEL.md section 4). Files are written to a
temporary name beside the target and renamed (`atomic_write`), so a failed write leaves no
partial file.

In: `read_target` turns a file into a `Target`: linear RGB, an optional per-pixel weight from
an alpha channel, and which pixels a quantised file clipped at its top code value, so that a
fit compares the model with what the file can say (`model_clip`, `residual_weights`).

OpenEXR goes through the ffmpeg that imageio-ffmpeg ships (its `exr` encoder and decoder):
no imageio plugin here writes EXR without downloading a library (FreeImage).
"""

from __future__ import annotations

import functools
import os
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._color import ColorSettings, decode
from ._color import to_8bit as _display_8bit

ANIMATION = (".gif", ".mp4")
HDR = (".exr",)
STILL = (".png", ".jpg", ".jpeg") + HDR
TARGET_KINDS = (".npy", ".png", ".jpg", ".jpeg", ".exr")
TARGET_ENCODINGS = ("auto", "linear", "srgb")

# Float targets may dip this far below 0 (round-off in an external renderer or a denoiser)
# and are kept as they are; anything lower is not light and is refused.
NEGATIVE_TOLERANCE = 1e-3

JPEG_QUALITY = 95  # Pillow's default, 75, leaves block artefacts visible on smooth smoke


class OutputError(ValueError):
    """An output path that cannot be written; one line."""


class TargetError(OutputError):
    """A fitting target that cannot be used, naming the file; one line.

    An OutputError so that the CLI's handler, which catches those, reports it in one line.
    """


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


def _exr_header(data: bytes, p: Path) -> tuple[dict, list]:
    """The attributes an EXR reader needs: ({name: raw bytes}, [(channel, pixel type)])."""
    if data[:4] != b"\x76\x2f\x31\x01":
        raise TargetError(f"{p}: cannot read target: not an OpenEXR file")
    flags = int.from_bytes(data[4:8], "little") >> 8
    if flags & 0x18:  # deep data (0x800) or multi-part (0x1000)
        raise TargetError(f"{p}: cannot read target: multi-part or deep EXR is not supported")
    attrs, pos = {}, 8

    def cstring(at):
        end = data.index(b"\0", at)
        return data[at:end].decode("latin-1"), end + 1

    while True:
        name, pos = cstring(pos)
        if not name:
            break
        _, pos = cstring(pos)
        size = int.from_bytes(data[pos:pos + 4], "little", signed=True)
        attrs[name], pos = data[pos + 4:pos + 4 + size], pos + 4 + size
    channels, blob, at = [], attrs.get("channels", b""), 0
    while at < len(blob) and blob[at] != 0:
        end = blob.index(b"\0", at)
        ptype = int.from_bytes(blob[end + 1:end + 5], "little")
        channels.append((blob[at:end].decode("latin-1"), ptype))
        at = end + 17  # pixel type, pLinear + 3 reserved, x and y sampling
    return attrs, channels


def _read_exr(p: Path) -> np.ndarray:
    """An EXR file -> float32 (H, W, 3) RGB or (H, W, 4) straight (un-premultiplied) RGBA.

    Asks ffmpeg for the decoder's own planar format (half or float), for the reason given
    in `_encode_exr`; half is widened to float32 here, exactly. EXR stores RGB premultiplied
    by A (ffmpeg's decoder hands it over so); dividing it out gives the colour a PNG would
    hold, which is what `Target` means by RGB beside a weight (0 where A is 0).
    """
    reason = _exr_unavailable()
    if reason:
        raise TargetError(f"{p}: cannot read .exr: {reason}")
    data = p.read_bytes()
    attrs, channels = _exr_header(data, p)
    names = sorted(c for c, _ in channels)
    if names not in (["B", "G", "R"], ["A", "B", "G", "R"]):
        raise TargetError(f"{p}: target EXR must hold channels R, G, B (and A), "
                          f"got {', '.join(names) or 'none'}")
    types = {t for _, t in channels}
    if types not in ({1}, {2}):
        raise TargetError(f"{p}: target EXR channels must all be half or all float "
                          f"(pixel types {sorted(types)})")
    half = types == {1}
    alpha = len(names) == 4
    fmt = ("gbrap" if alpha else "gbrp") + ("f16le" if half else "f32le")
    raw = _ffmpeg(["-f", "exr_pipe", "-i", f"file:{p.resolve()}", "-f", "rawvideo",
                   "-pix_fmt", fmt, "-"])
    planes = np.frombuffer(raw, "<f2" if half else "<f4").astype(np.float32)
    for window in ("dataWindow", "displayWindow"):
        x0, y0, x1, y1 = np.frombuffer(attrs.get(window, b"\0" * 16)[:16], "<i4")
        w, h = int(x1 - x0 + 1), int(y1 - y0 + 1)
        if w > 0 and h > 0 and planes.size == len(names) * w * h:
            img = np.moveaxis(planes.reshape(len(names), h, w), 0, -1)
            if not alpha:
                return img[..., [2, 0, 1]]
            a = img[..., 3:]
            rgb = np.where(a > 0, img[..., [2, 0, 1]] / np.where(a > 0, a, 1), 0)
            return np.concatenate([rgb, a], -1)
    raise TargetError(f"{p}: cannot read target: decoded EXR size does not match its header")


def _read_png16(p: Path, width: int, height: int, channels: int) -> np.ndarray:
    """A 16-bit RGB(A) PNG -> uint16 (H, W, channels). Pillow would keep only the top 8 bits
    of each value; ffmpeg's PNG decoder gives all 16, in its own big-endian format."""
    fmt = "rgb48be" if channels == 3 else "rgba64be"
    raw = _ffmpeg(["-f", "png_pipe", "-i", f"file:{p.resolve()}", "-f", "rawvideo",
                   "-pix_fmt", fmt, "-"])
    return np.frombuffer(raw, ">u2").reshape(height, width, channels).astype(np.uint16)


def _read_image(p: Path) -> np.ndarray:
    """A PNG or JPEG -> its integer code values (H, W, 3 or 4), uint8 or uint16."""
    from PIL import Image

    with open(p, "rb") as f:
        head = f.read(26)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        bits, color_type = head[24], head[25]
        if bits == 16 and color_type in (2, 6):  # RGB, RGBA
            w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
            return _read_png16(p, w, h, 3 if color_type == 2 else 4)
    with Image.open(p) as im:
        if im.mode == "P":
            im = im.convert("RGBA" if "transparency" in im.info else "RGB")
        if im.mode not in ("RGB", "RGBA"):
            bands = len(im.getbands())
            raise TargetError(f"{p}: target must have 3 (RGB) or 4 (RGBA) channels, got "
                              f"{bands} ({im.mode} image)")
        return np.asarray(im)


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
    PENDING.add(tmp)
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
    finally:
        PENDING.discard(tmp)


#: Temporary files `atomic_write` has not renamed yet: what an interrupted process that
#: exits at once (the CLI on Ctrl-C) removes so that nothing partial is left.
PENDING: set = set()


def remove_pending():
    for tmp in list(PENDING):
        try:
            os.unlink(tmp)
        except OSError:
            pass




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
    p = Path(path)
    arr = np.asarray(frames)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise OutputError(f"{p}: frames must be (H, W, 3) or (F, H, W, 3) RGB, got shape "
                          f"{tuple(np.shape(frames))}")
    stream_frames(p, iter(arr), arr.shape[0], fps, color)


def stream_frames(path: str | Path, frames, count: int, fps: float = 30.0,
                  color: ColorSettings | None = None):
    """`write_frames` for `count` frames (H, W, 3) that an iterable yields one at a time (the
    frame loop's, as they are drawn), each encoded as it comes: an MP4's frames go to the
    encoder one by one and are not kept; a GIF keeps their 8-bit values until the end (its
    encoder takes them together), not the float frames. The file appears only once the
    last frame is in (`atomic_write`): an error or an interrupt on the way leaves `path` as
    it was. Raises OutputError, one line."""
    import imageio.v3 as iio

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in STILL + ANIMATION:
        raise OutputError(f"{p}: unsupported output type {suffix or '(none)'}; "
                          f"use one of {', '.join(STILL + ANIMATION)}")
    if suffix in STILL and count > 1:
        raise OutputError(f"{p}: {count} frames need an animation (.gif or .mp4)")

    def checked():
        n = 0
        for f in frames:
            a = np.asarray(f)
            if a.ndim != 3 or a.shape[-1] != 3:
                raise OutputError(f"{p}: a frame must be (H, W, 3) RGB, got shape "
                                  f"{tuple(a.shape)}")
            n += 1
            if n > count:
                raise OutputError(f"{p}: more than the {count} frame(s) announced")
            yield a
        if n < count:
            raise OutputError(f"{p}: {n} of the {count} frame(s) announced")

    def even(data):   # yuv420p wants even sizes; pad by edge replication rather than crop
        h, w = data.shape[:2]
        return np.pad(data, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")

    def mp4(t):
        import imageio.v2 as iio2

        # imageio-ffmpeg; macro_block_size=1 keeps the frame size (even sizes suffice for
        # yuv420p, see `even`) instead of resizing to multiples of 16
        w = iio2.get_writer(t, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1)
        try:
            for a in checked():
                w.append_data(even(to_8bit(a, color)))
        finally:
            w.close()

    if suffix in HDR and _exr_unavailable():      # before any frame is drawn
        raise OutputError(f"{p}: cannot write .exr: {_exr_unavailable()}")
    try:
        if suffix in STILL:
            (a,) = list(checked())
        if suffix in HDR:
            try:
                blob = _encode_exr(np.asarray(a, np.float32))
            except RuntimeError as e:
                raise OutputError(f"{p}: cannot write: {e}") from None
            atomic_write(p, lambda t: Path(t).write_bytes(blob))
        elif suffix == ".png":
            atomic_write(p, lambda t: iio.imwrite(t, to_8bit(a, color)))
        elif suffix in (".jpg", ".jpeg"):
            atomic_write(p, lambda t: iio.imwrite(t, to_8bit(a, color), quality=JPEG_QUALITY))
        elif suffix == ".gif":
            atomic_write(p, lambda t: iio.imwrite(
                t, np.stack([to_8bit(a, color) for a in checked()]), duration=1000.0 / fps,
                loop=0))
        elif suffix == ".mp4":
            atomic_write(p, mp4)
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


# --- fitting targets -----------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Target:
    """A fitting target as read from one file. Leading shape `...` is () or (F,).

    image:    float32 (..., H, W, 3), linear RGB (decoded per `encoding`).
    mask:     float32 (..., H, W) in [0, 1], the file's alpha channel, or None (no alpha).
              Used as a per-pixel weight of the squared residual, not as coverage: RGB is
              the straight colour, as a PNG stores it (an EXR's premultiplied RGB is
              divided by its A on reading).
    clipped:  bool (..., H, W), pixels with any of R, G, B at the file's top code value
              (255, 65535), or None for a float file. Only the top: a model value of any
              size above 1 gives that code, so the pixel says only "at least 1"; at the
              bottom, 0 is a quantisation step like any other (linear light is >= 0).
    clipped_count: how many pixels `clipped` marks (0 for a float file).
    quantised: True for integer code values (8- or 16-bit image, integer .npy).
    code_max: 255 or 65535 for a quantised file, else None.
    encoding: "srgb" or "linear", what was undone to get `image`.
    source_dtype: the file's sample type ("uint8", "uint16", "float32", ...).
    """

    path: str
    image: np.ndarray
    mask: np.ndarray | None
    clipped: np.ndarray | None
    clipped_count: int
    quantised: bool
    code_max: int | None
    encoding: str
    source_dtype: str

    @property
    def pixels(self) -> int:
        return int(np.prod(self.image.shape[:-1]))

    def summary(self) -> str:
        """One line for a log: size, type, encoding, clipped pixels, alpha."""
        h, w = self.image.shape[-3:-1]
        frames = f"{self.image.shape[0]} x " if self.image.ndim == 4 else ""
        text = f"{self.path}: {frames}{w}x{h} {self.source_dtype}, {self.encoding}"
        if self.quantised:
            share = 100.0 * self.clipped_count / max(self.pixels, 1)
            text += (f", {self.clipped_count} of {self.pixels} pixels ({share:.1f}%) clipped at "
                     f"{self.code_max}")
        if self.mask is not None:
            text += ", alpha as weight"
        return text

    # Until the CLI reads `.image`: its load_targets treats read_target's result as the
    # image array (shape, ndim, t[None], np.asarray). Remove once it is rewired.
    @property
    def shape(self) -> tuple:
        return self.image.shape

    @property
    def ndim(self) -> int:
        return self.image.ndim

    def __getitem__(self, index):
        return self.image[index]

    def __array__(self, dtype=None, copy=None):
        return self.image if dtype is None else self.image.astype(dtype)


def read_target(path: str | Path, encoding: str = "auto") -> Target:
    """Read a fitting target: .npy, .png, .jpg/.jpeg or .exr, one image (H, W, C) or a stack
    (F, H, W, C), C = 3 (RGB) or 4 (RGBA: alpha becomes `Target.mask`).

    Code values: uint8 and uint16 (any file) are divided by 255 / 65535; floats are taken as
    they are. Then `encoding` is undone on R, G, B (never on alpha):
      "auto"   sRGB for integer data (an 8- or 16-bit image is display-referred; what
               `write_frames` writes with the default ColorSettings), linear for floats
               (what --raw and .exr hold);
      "linear" nothing (an integer image is only scaled: jsmoke's 8-bit output before
               ColorSettings, or color=None);
      "srgb"   the sRGB curve, also on a float array.
    Float data must be finite and >= -NEGATIVE_TOLERANCE (kept unchanged when slightly
    negative), a float alpha within [0, 1]. Raises TargetError, one line naming the file.
    """
    p = Path(path)
    if encoding not in TARGET_ENCODINGS:
        raise TargetError(f"{p}: target encoding must be one of {', '.join(TARGET_ENCODINGS)}, "
                          f"got {encoding!r}")
    if not p.is_file():
        raise TargetError(f"{p}: target file not found")
    suffix = p.suffix.lower()
    if suffix not in TARGET_KINDS:
        raise TargetError(f"{p}: unsupported target type {suffix or '(none)'}; "
                          f"use one of {', '.join(TARGET_KINDS)}")
    try:
        if suffix == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif suffix in HDR:
            arr = _read_exr(p)
        else:
            arr = _read_image(p)
    except TargetError:
        raise
    except Exception as e:  # numpy, Pillow and ffmpeg raise many kinds
        raise TargetError(f"{p}: cannot read target: {type(e).__name__}: {_one_line(e)}") from None
    arr = np.asarray(arr)
    if arr.ndim not in (3, 4) or arr.shape[-1] not in (3, 4):
        raise TargetError(f"{p}: target must be (H, W, 3) or (F, H, W, 3) RGB, or RGBA with 4 "
                          f"channels, got shape {tuple(arr.shape)}")
    if arr.dtype in (np.uint8, np.uint16):
        code_max = int(np.iinfo(arr.dtype).max)
        clipped = np.any(arr[..., :3] == code_max, axis=-1)
        values = arr.astype(np.float32) / np.float32(code_max)
    elif arr.dtype.kind == "f":
        code_max, clipped = None, None
        values = arr.astype(np.float32)
        if not np.all(np.isfinite(values)):
            raise TargetError(f"{p}: target holds NaN or inf (as float32)")
        low = float(values[..., :3].min())
        if low < -NEGATIVE_TOLERANCE:
            raise TargetError(f"{p}: target holds negative values (down to {low:.3g}); "
                              "linear RGB is >= 0")
        if values.shape[-1] == 4 and not (0.0 <= values[..., 3].min()
                                          and values[..., 3].max() <= 1.0):
            raise TargetError(f"{p}: target alpha must lie in [0, 1]")
    else:
        raise TargetError(f"{p}: target sample type {arr.dtype} is not supported; use float "
                          "(linear), uint8 or uint16")
    quantised = code_max is not None
    used = ("srgb" if quantised else "linear") if encoding == "auto" else encoding
    return Target(path=str(p), image=decode(values[..., :3], used),
                  mask=values[..., 3] if values.shape[-1] == 4 else None,
                  clipped=clipped, clipped_count=int(clipped.sum()) if quantised else 0,
                  quantised=quantised, code_max=code_max, encoding=used,
                  source_dtype=str(arr.dtype))


def model_clip(image, target: Target):
    """The model's linear RGB (..., H, W, 3), numpy or JAX (traceable: the choice depends on
    the target only), as the target's file would have held it: clipped to [0, 1] for a
    quantised target (an 8- or 16-bit file cannot hold more, in either encoding, and sRGB
    maps [0, 1] onto [0, 1]); unchanged for a float target.

    Clipping the model zeroes its gradient where it exceeds 1; where the target is clipped
    too, `residual_weights` drops the pixel anyway.
    """
    return image.clip(0.0, 1.0) if target.quantised else image


def residual_weights(target: Target) -> np.ndarray | None:
    """Per-pixel weights float32 (..., H, W) of the squared residual, or None for all ones.

    weight = alpha (when the file has alpha) x 0 at clipped pixels (1 elsewhere). A clipped
    pixel says only that the true value is >= 1, so it is left out rather than pulling the
    model down to 1. The fit minimises 0.5 sum w (model_clip(model) - image)^2, i.e. the
    residual sqrt(w)[..., None] * (model_clip(model, target) - target.image).
    """
    w = None if target.mask is None else target.mask.astype(np.float32)
    if target.clipped_count:
        keep = (~target.clipped).astype(np.float32)
        w = keep if w is None else w * keep
    return w
