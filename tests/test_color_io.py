"""The colour pipeline (jsmoke._color) and the files it feeds (jsmoke._io): each curve at
values worked out by hand, round trips through real files, the target rules (encoding,
alpha, clipped pixels) and their one-line errors."""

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
from jsmoke._io import OutputError, save_image, write_frames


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


def test_atomic_write_alias_and_no_partial_file(tmp_path):
    assert _io._atomic is _io.atomic_write

    def half_written(tmp):
        open(tmp, "w").write("partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        _io.atomic_write(tmp_path / "a.png", half_written)
    assert list(tmp_path.iterdir()) == []
