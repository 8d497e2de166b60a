"""The colour pipeline (jsmoke._color) and the files it feeds (jsmoke._io): each curve at
values worked out by hand, round trips through real files, the target rules (encoding,
alpha, clipped pixels) and their one-line errors."""

import os
import struct
import zlib

import imageio.v3 as iio
import numpy as np
import pytest

from jsmoke import _io
from jsmoke._color import (
    ColorSettings,
    aces,
    display,
    expose,
    linear_to_srgb,
    reinhard,
    srgb_to_linear,
    to_8bit,
)
from jsmoke._io import (
    OutputError,
    TargetError,
    model_clip,
    read_target,
    residual_weights,
    save_image,
    write_frames,
)

# half a code value of an 8-bit file, in encoded units, and float32 round-off on top
HALF_STEP_8 = 0.5 / 255 + 1e-6


def png_by_hand(path, codes: np.ndarray, bits: int):
    """A minimal PNG (no Pillow): codes (H, W, C) uint8/uint16, C = 1..4 (grey, grey+alpha,
    RGB, RGBA), filter 0 on every row. Pillow cannot write 16-bit RGB, hence this."""
    h, w, c = codes.shape
    color_type = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    rows = codes.astype(">u2" if bits == 16 else "u1")
    raw = b"".join(b"\0" + rows[y].tobytes() for y in range(h))

    def chunk(kind, data):
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data)))

    ihdr = struct.pack(">IIBBBBB", w, h, bits, color_type, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def one_line_error(exc_info, path):
    msg = str(exc_info.value)
    assert "\n" not in msg and str(path) in msg, msg
    return msg


# --- curves --------------------------------------------------------------------------------

def test_srgb_known_values():
    # 1.055 * 0.5**(1/2.4) - 0.055 = 0.7353570; 1.055 * 0.2**(1/2.4) - 0.055 = 0.4845292;
    # below the knee 12.92 x: 0.001 -> 0.01292
    enc = linear_to_srgb(np.float32([0.5, 0.2, 0.001, 0.0, 1.0]))
    np.testing.assert_allclose(enc, [0.735357, 0.4845292, 0.01292, 0.0, 1.0], atol=1e-6)
    assert enc.dtype == np.float32
    # the knee: 0.0031308 <-> 0.04045, both segments meet there (no jump across it)
    below, above = linear_to_srgb(np.float32([0.0031307, 0.0031309]))
    assert abs(below - 0.04045) < 2e-6 and abs(above - 0.04045) < 2e-6
    # ((0.05 + 0.055) / 1.055)**2.4 = 0.00393594; 0.04045 / 12.92 = 0.0031308
    dec = srgb_to_linear(np.float32([0.05, 0.04045, 0.735357, 0.01292]))
    np.testing.assert_allclose(dec, [0.00393594, 0.0031308, 0.5, 0.001], atol=1e-6)


def test_srgb_round_trip_over_unit_interval():
    # two wrong curves that invert each other pass a round trip: the values are the test
    # above's; this one fails on a mismatched pair (a toe slope 12.92 on one side only)
    x = np.linspace(0.0, 1.0, 100_001, dtype=np.float32)
    assert np.abs(srgb_to_linear(linear_to_srgb(x)) - x).max() <= 1e-6
    assert np.abs(linear_to_srgb(srgb_to_linear(x)) - x).max() <= 1e-6


def test_reinhard_values():
    np.testing.assert_allclose(reinhard(np.float32([1.0, 3.0, 0.0, -0.5])),
                               [0.5, 0.75, 0.0, 0.0], atol=1e-7)


def test_aces_values_monotone_and_bounded():
    # x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14): at 1, 2.54 / 3.16 = 0.8037975;
    # at 0.18, 0.086724 / 0.324932 = 0.2668989
    np.testing.assert_allclose(aces(np.float32([0.0, 1.0, 0.18])), [0.0, 0.8037975, 0.2668989],
                               atol=1e-6)
    y = aces(np.linspace(0.0, 20.0, 20_001, dtype=np.float32))
    assert np.all(np.diff(y) >= 0) and y.max() <= 1.0 and y[-1] == 1.0


def test_exposure_in_stops():
    x = np.float32([[0.1, 0.3, 0.7]])
    np.testing.assert_array_equal(expose(x, 1.0), 2 * x)
    np.testing.assert_array_equal(expose(x, -2.0), x / 4)
    lin = ColorSettings(exposure=1.0, tonemap="clip", encoding="linear")
    np.testing.assert_allclose(display(x, lin), [[0.2, 0.6, 1.0]], atol=1e-7)


def test_display_order_exposure_tonemap_encoding():
    # exposure +1 takes 0.5 to 1, Reinhard takes 1 to 0.5, sRGB takes 0.5 to 0.735357,
    # 255 x that = 187.516 -> 188. Any other order gives another number.
    s = ColorSettings(exposure=1.0, tonemap="reinhard", encoding="srgb")
    img = np.full((2, 3, 3), 0.5, np.float32)
    np.testing.assert_allclose(display(img, s), 0.735357, atol=1e-6)
    assert to_8bit(img, s).dtype == np.uint8 and np.all(to_8bit(img, s) == 188)


@pytest.mark.parametrize("kwargs, needle", [
    (dict(tonemap="filmic"), "tonemap must be one of clip, reinhard, aces"),
    (dict(encoding="gamma"), "encoding must be one of srgb, linear"),
    (dict(exposure=float("nan")), "exposure must be finite"),
    (dict(exposure="1"), "exposure must be a number"),
])
def test_color_settings_validation(kwargs, needle):
    with pytest.raises(ValueError) as e:
        ColorSettings(**kwargs)
    assert needle in str(e.value) and "\n" not in str(e.value)


# --- writing -------------------------------------------------------------------------------

def test_write_frames_without_color_is_byte_identical_to_linear_8bit(tmp_path):
    """color=None must keep what jsmoke wrote before: round(255 * sat(C)), no encoding."""
    rng = np.random.default_rng(3)
    img = rng.uniform(-0.2, 1.3, (9, 14, 3)).astype(np.float32)
    write_frames(tmp_path / "new.png", img)
    before = np.round(255.0 * np.clip(img.astype(np.float64), 0.0, 1.0)).astype(np.uint8)
    iio.imwrite(tmp_path / "before.png", before)
    assert (tmp_path / "new.png").read_bytes() == (tmp_path / "before.png").read_bytes()
    # linear encoding with the clip tone map is the same thing, spelled as settings
    write_frames(tmp_path / "lin.png", img, color=ColorSettings(encoding="linear"))
    assert (tmp_path / "lin.png").read_bytes() == (tmp_path / "before.png").read_bytes()


def test_write_frames_srgb_code_values(tmp_path):
    # linear 0.5 -> 0.735357 -> 188; 0.2 -> 0.484529 -> 124; 0 -> 0; 2 (clip) -> 255
    img = np.float32([[[0.5, 0.2, 0.0], [2.0, 0.5, 0.2]]])
    write_frames(tmp_path / "a.png", img, color=ColorSettings())
    np.testing.assert_array_equal(iio.imread(tmp_path / "a.png"),
                                  [[[188, 124, 0], [255, 188, 124]]])


def test_write_frames_refuses_what_it_cannot_write(tmp_path):
    img = np.zeros((4, 5, 3), np.float32)
    for frames, name, needle in [
        (np.zeros((4, 5, 4)), "a.png", "must be (H, W, 3) or (F, H, W, 3)"),
        (np.zeros((2, 4, 5, 3)), "a.png", "2 frames need an animation"),
        (img, "a.bmp", "unsupported output type .bmp"),
    ]:
        with pytest.raises(OutputError) as e:
            write_frames(tmp_path / name, frames)
        assert needle in one_line_error(e, tmp_path / name)
    with pytest.raises(OutputError, match="an image must be"):
        save_image(tmp_path / "b.png", img[None])
    with pytest.raises(OutputError, match="unsupported image type .gif"):
        save_image(tmp_path / "b.gif", img)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_atomic_write_leaves_no_partial_file(tmp_path):
    def half_written(tmp):
        with open(tmp, "w") as f:
            f.write("partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        _io.atomic_write(tmp_path / "a.png", half_written)
    assert list(tmp_path.iterdir()) == []


# --- reading targets -----------------------------------------------------------------------

def test_png_srgb_round_trip_within_quantisation(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.uniform(0.0, 0.95, (16, 24, 3)).astype(np.float32)
    bright = rng.random((16, 24)) < 0.1
    img[bright, 1] = rng.uniform(1.05, 1.3, bright.sum())  # over the top of the file
    save_image(tmp_path / "t.png", img, color=ColorSettings())
    t = read_target(tmp_path / "t.png")
    assert (t.encoding, t.quantised, t.source_dtype, t.code_max) == ("srgb", True, "uint8", 255)
    assert t.image.dtype == np.float32 and t.image.shape == img.shape and t.mask is None
    np.testing.assert_array_equal(t.clipped, bright)
    assert t.clipped_count == int(bright.sum()) > 0
    kept = ~bright
    err = np.abs(linear_to_srgb(t.image) - linear_to_srgb(np.clip(img, 0, 1)))[kept]
    assert err.max() <= HALF_STEP_8
    assert f"{t.clipped_count} of 384 pixels" in t.summary()


def test_linear_encoding_only_scales_an_integer_image(tmp_path):
    codes = np.array([[[188, 124, 0], [255, 1, 64]]], np.uint8)
    iio.imwrite(tmp_path / "t.png", codes)
    np.testing.assert_array_equal(read_target(tmp_path / "t.png", "linear").image,
                                  codes.astype(np.float32) / 255)


def test_rgba_png_alpha_is_the_mask(tmp_path):
    rng = np.random.default_rng(1)
    codes = rng.integers(0, 255, (6, 7, 4), dtype=np.uint8)  # 0..254: nothing clipped
    codes[..., 3] = np.arange(42, dtype=np.uint8).reshape(6, 7) * 6
    codes[0, 0] = [10, 20, 30, 128]
    codes[2, 3, 0] = 255  # one clipped pixel
    iio.imwrite(tmp_path / "t.png", codes)
    t = read_target(tmp_path / "t.png")
    # alpha is coverage, never sRGB-decoded: 128 -> 0.50196, not 0.2158
    np.testing.assert_array_equal(t.mask, codes[..., 3].astype(np.float32) / 255)
    assert abs(t.mask[0, 0] - 128 / 255) < 1e-7
    np.testing.assert_allclose(t.image, srgb_to_linear(codes[..., :3] / 255.0), atol=1e-7)
    w = residual_weights(t)
    assert w[2, 3] == 0 and t.clipped_count == 1
    expected = t.mask.copy()
    expected[2, 3] = 0
    np.testing.assert_array_equal(w, expected)


@pytest.mark.parametrize("bits", [8, 16])
def test_png_16bit_keeps_all_bits(tmp_path, bits):
    top = 2 ** bits - 1
    codes = np.array([[[1000 % top, 3, top], [top // 3, 77, 0]]], np.uint16)
    png_by_hand(tmp_path / "t.png", codes, bits)
    t = read_target(tmp_path / "t.png", encoding="linear")
    assert t.code_max == top and t.source_dtype == ("uint16" if bits == 16 else "uint8")
    np.testing.assert_array_equal(t.image, codes.astype(np.float32) / top)
    np.testing.assert_array_equal(t.clipped, [[True, False]])
    rgba = np.concatenate([codes, np.full((1, 2, 1), top // 2, np.uint16)], -1)
    png_by_hand(tmp_path / "a.png", rgba, bits)
    ta = read_target(tmp_path / "a.png", encoding="linear")
    np.testing.assert_array_equal(ta.mask, np.full((1, 2), (top // 2) / top, np.float32))


def test_integer_npy_scaled_by_its_range(tmp_path):
    np.save(tmp_path / "u8.npy", np.full((2, 2, 3), 188, np.uint8))
    # ((188/255 + 0.055) / 1.055)**2.4 = 0.502887
    np.testing.assert_allclose(read_target(tmp_path / "u8.npy").image, 0.502887, atol=1e-6)
    np.testing.assert_allclose(read_target(tmp_path / "u8.npy", "linear").image, 188 / 255,
                               atol=1e-7)
    np.save(tmp_path / "u16.npy", np.full((3, 2, 2, 3), 16384, np.uint16))
    t = read_target(tmp_path / "u16.npy", "linear")
    assert t.image.shape == (3, 2, 2, 3) and t.clipped.shape == (3, 2, 2) and t.quantised
    np.testing.assert_allclose(t.image, 16384 / 65535, atol=1e-7)


def test_float_npy_taken_as_it_is(tmp_path):
    rng = np.random.default_rng(2)
    arr = rng.uniform(0.0, 3.0, (2, 5, 6, 3)).astype(np.float32)
    arr[0, 0, 0] = [-1e-4, 0.0, 1.0]  # round-off below 0 is allowed and kept
    np.save(tmp_path / "t.npy", arr)
    t = read_target(tmp_path / "t.npy")
    np.testing.assert_array_equal(t.image, arr)
    assert (t.encoding, t.quantised, t.clipped, t.clipped_count, t.mask) == (
        "linear", False, None, 0, None)
    assert residual_weights(t) is None and model_clip(arr, t) is arr
    np.save(tmp_path / "e.npy", np.float64([[[0.735357, 0.04045, 0.0]]]))
    np.testing.assert_allclose(read_target(tmp_path / "e.npy", "srgb").image,
                               [[[0.5, 0.0031308, 0.0]]], atol=1e-6)


def test_float_npy_rgba_alpha_is_the_mask(tmp_path):
    arr = np.zeros((3, 4, 4), np.float32)
    arr[..., 3] = 0.25
    np.save(tmp_path / "t.npy", arr)
    t = read_target(tmp_path / "t.npy")
    assert t.image.shape == (3, 4, 3)
    np.testing.assert_array_equal(t.image, 0.0)    # the alpha is not a colour channel
    np.testing.assert_array_equal(residual_weights(t), np.full((3, 4), 0.25, np.float32))


def test_clipped_pixels_counted_and_model_clipped(tmp_path):
    codes = np.full((10, 12, 3), 128, np.uint8)
    clipped = [(0, 0, 0), (3, 4, 1), (9, 11, 2), (5, 5, 0), (7, 2, 1)]
    for y, x, c in clipped:
        codes[y, x, c] = 255
    codes[5, 5, 1:] = 255  # all three channels of one pixel: still one pixel
    codes[1, 1] = 254      # one code below the top: not clipped
    codes[2, 2] = 0        # the bottom is not a clip
    np.save(tmp_path / "t.npy", codes)
    t = read_target(tmp_path / "t.npy")
    assert t.clipped_count == 5
    assert sorted(zip(*np.nonzero(t.clipped))) == sorted((y, x) for y, x, _ in clipped)
    w = residual_weights(t)
    assert w.dtype == np.float32 and w.sum() == 10 * 12 - 5 and w[5, 5] == 0
    model = np.float32([[-0.2, 0.5, 1.7]])
    np.testing.assert_array_equal(model_clip(model, t), [[0.0, 0.5, 1.0]])


def test_model_clip_traces_in_jax(tmp_path):
    import jax
    import jax.numpy as jnp

    np.save(tmp_path / "t.npy", np.zeros((1, 1, 3), np.uint8))
    t = read_target(tmp_path / "t.npy")
    g = jax.grad(lambda x: jnp.sum(model_clip(x, t) ** 2))(jnp.float32([0.5, 1.5, -1.0]))
    np.testing.assert_allclose(np.asarray(g), [1.0, 0.0, 0.0])


def test_target_reads_as_its_image_for_the_current_cli(tmp_path):
    np.save(tmp_path / "t.npy", np.ones((4, 5, 3), np.float32) / 2)
    t = read_target(tmp_path / "t.npy")
    assert t.shape == (4, 5, 3) and t.ndim == 3 and t[None].shape == (1, 4, 5, 3)
    np.testing.assert_array_equal(np.asarray(t, np.float32), t.image)


def test_jpeg_round_trip(tmp_path):
    # a grey ramp: JPEG's chroma subsampling and the steep sRGB toe would blur a colour one
    y, x = np.mgrid[0:32, 0:48].astype(np.float32)
    img = np.repeat((0.2 + 0.3 * x / 47 + 0.1 * y / 31)[..., None], 3, -1)
    save_image(tmp_path / "t.jpg", img, color=ColorSettings())
    t = read_target(tmp_path / "t.jpg")
    assert t.encoding == "srgb" and t.quantised
    err = np.abs(linear_to_srgb(t.image) - linear_to_srgb(img))
    assert err.max() < 3 / 255  # lossy, but a smooth image at quality 95 stays close


def _bad_files(tmp_path):
    iio.imwrite(tmp_path / "la.png", np.zeros((4, 4, 2), np.uint8))
    np.save(tmp_path / "nan.npy", np.full((4, 4, 3), np.nan, np.float32))
    np.save(tmp_path / "two.npy", np.zeros((4, 4, 2), np.float32))
    np.save(tmp_path / "neg.npy", np.full((4, 4, 3), -0.5, np.float32))
    np.save(tmp_path / "int.npy", np.zeros((4, 4, 3), np.int32))
    np.save(tmp_path / "alpha.npy", np.full((4, 4, 4), 2.0, np.float32))
    (tmp_path / "junk.png").write_bytes(b"not a png at all")
    (tmp_path / "t.tif").write_bytes(b"II*\0")
    return [
        ("la.png", "auto", "must have 3 (RGB) or 4 (RGBA) channels, got 2"),
        ("nan.npy", "auto", "target holds NaN or inf"),
        ("two.npy", "auto", "target must be (H, W, 3) or (F, H, W, 3) RGB"),
        ("neg.npy", "auto", "negative values (down to -0.5)"),
        ("int.npy", "auto", "sample type int32 is not supported"),
        ("alpha.npy", "auto", "alpha must lie in [0, 1]"),
        ("junk.png", "auto", "cannot read target"),
        ("t.tif", "auto", "unsupported target type .tif"),
        ("nothere.png", "auto", "target file not found"),
        ("nan.npy", "gamma", "target encoding must be one of auto, linear, srgb"),
    ]


def test_bad_targets_one_line_errors(tmp_path):
    for name, encoding, needle in _bad_files(tmp_path):
        with pytest.raises(TargetError) as e:
            read_target(tmp_path / name, encoding)
        assert needle in one_line_error(e, tmp_path / name)
        assert isinstance(e.value, ValueError) and isinstance(e.value, OutputError)


# --- OpenEXR -------------------------------------------------------------------------------

# imageio-ffmpeg's own ffmpeg build has the codec: under CI=true a missing one fails the
# tests instead of skipping them
needs_exr = pytest.mark.skipif(
    not _io.exr_available() and os.environ.get("CI", "").lower() != "true",
    reason="imageio-ffmpeg's ffmpeg has no EXR codec here")


@needs_exr
def test_exr_float32_round_trip_ignores_color(tmp_path):
    rng = np.random.default_rng(4)
    img = rng.uniform(0.0, 5.0, (5, 7, 3)).astype(np.float32)  # odd sizes, values > 1
    img[0, 0] = [1.0 / 3.0, 1e4, 1e-7]                           # not representable as half
    _io.check_writable(tmp_path / "t.exr")
    write_frames(tmp_path / "t.exr", img, color=ColorSettings(exposure=3, tonemap="aces"))
    t = read_target(tmp_path / "t.exr")
    assert (t.encoding, t.quantised, t.source_dtype, t.mask) == ("linear", False, "float32", None)
    np.testing.assert_array_equal(t.image, img)


@needs_exr
def test_exr_half_and_alpha_read_exactly(tmp_path):
    """ffmpeg's own pixel-format conversion clips float to [0, 1]: the reader must avoid it.
    An EXR's RGB is premultiplied by A (ffmpeg's encoder multiplies straight input); the
    reader divides it out. Alpha 0.5 keeps both steps exact in half."""
    h, w = 3, 4
    rgba = np.random.default_rng(5).uniform(0, 6, (h, w, 4)).astype(np.float16)
    rgba[..., 3] = np.float16(0.5)
    planar = np.ascontiguousarray(np.moveaxis(rgba.astype(np.float32)[..., [1, 2, 0, 3]], -1, 0))
    blob = _io._ffmpeg(["-f", "rawvideo", "-pix_fmt", "gbrapf32le", "-s", f"{w}x{h}", "-i", "-",
                        "-c:v", "exr", "-format", "half", "-pix_fmt", "gbrapf32le",
                        "-frames:v", "1", "-f", "image2pipe", "-"], planar.tobytes())
    (tmp_path / "h.exr").write_bytes(blob)
    t = read_target(tmp_path / "h.exr")
    assert t.image.max() > 1.0
    np.testing.assert_array_equal(t.image, rgba[..., :3].astype(np.float32))
    np.testing.assert_array_equal(t.mask, np.full((h, w), 0.5, np.float32))


def test_exr_unavailable_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setattr(_io, "_exr_unavailable", lambda: "no OpenEXR encoder and decoder")
    img = np.zeros((2, 2, 3), np.float32)
    for call in (lambda p: write_frames(p, img), lambda p: _io.check_writable(p)):
        with pytest.raises(OutputError) as e:
            call(tmp_path / "t.exr")
        assert "cannot write .exr: no OpenEXR" in one_line_error(e, tmp_path / "t.exr")
    (tmp_path / "r.exr").write_bytes(b"v/1\x01")
    with pytest.raises(TargetError) as e:
        read_target(tmp_path / "r.exr")
    assert "cannot read .exr" in one_line_error(e, tmp_path / "r.exr")
    assert not (tmp_path / "t.exr").exists()
