"""Image helpers: colour order, depth units, labels, the docs/SPEC.md §1.6 normal encoding, bad files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from transnet_infer.errors import DatasetError, InputError
from transnet_infer.io import images as imageio


def _png(path, image):
    assert cv2.imwrite(str(path), image)
    return path


# ---------------------------------------------------------------- colour


def test_read_color_returns_rgb_from_a_bgr_file(tmp_path):
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 10, 20, 30  # blue, green, red as cv2 stores them
    rgb = imageio.read_color(_png(tmp_path / "c.png", bgr))
    assert rgb.dtype == np.uint8 and rgb.shape == (4, 5, 3)
    assert (rgb[..., 0] == 30).all() and (rgb[..., 1] == 20).all() and (rgb[..., 2] == 10).all()


def test_read_color_drops_alpha(tmp_path):
    bgra = np.dstack([np.full((3, 3), v, np.uint8) for v in (1, 2, 3, 255)])
    np.testing.assert_array_equal(imageio.read_color(_png(tmp_path / "c.png", bgra))[0, 0], [3, 2, 1])


def test_write_color_round_trip_against_cv2(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (6, 7, 3), dtype=np.uint8)
    imageio.write_color(tmp_path / "c.png", rgb)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "c.png"))[..., ::-1], rgb)
    np.testing.assert_array_equal(imageio.read_color(tmp_path / "c.png"), rgb)


@pytest.mark.parametrize(
    "image",
    [np.zeros((4, 4, 3), np.uint16), np.zeros((4, 4), np.uint8)],
    ids=["16-bit", "grey"],
)
def test_read_color_rejects_wrong_depth_or_channels(tmp_path, image):
    path = _png(tmp_path / "c.png", image)
    with pytest.raises(DatasetError, match="8-bit RGB") as info:
        imageio.read_color(path)
    assert info.value.path == str(path)


# ---------------------------------------------------------------- depth


def test_read_depth_converts_by_the_given_unit(tmp_path):
    raw = np.array([[0, 1, 1000], [4000, 65535, 12345]], np.uint16)
    path = _png(tmp_path / "d.png", raw)
    unit = 1 / 4000
    depth = imageio.read_depth(path, unit)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, raw.astype(np.float64) / 4000, rtol=1e-7)
    assert depth[0, 0] == 0 and depth[1, 0] == pytest.approx(1.0)
    np.testing.assert_array_equal(imageio.read_depth_raw(path), raw)


def test_write_depth_rounds_to_units_and_marks_invalid_as_zero(tmp_path):
    unit = 0.001
    depth = np.array([[0.5, 1.23449, np.nan], [-1.0, np.inf, 0.0004]])
    imageio.write_depth(tmp_path / "d.png", depth, unit)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[500, 1234, 0], [0, 0, 0]])


@given(st.lists(st.floats(0.01, 6.0), min_size=1, max_size=20), st.sampled_from([1e-3, 1 / 4000, 1e-4]))
def test_depth_metres_raw_round_trip_within_half_a_unit(values, unit):
    depth = np.array([values])
    back = imageio.depth_to_metres(imageio.metres_to_raw(depth, unit), unit)
    assert np.all(np.abs(back - depth) <= unit / 2 + 1e-6)


def test_metres_to_raw_rejects_overflow_and_bad_units():
    with pytest.raises(InputError, match="uint16"):
        imageio.metres_to_raw(np.array([[70.0]]), 0.001)
    for unit in (0, -1e-3, float("nan"), "mm"):
        with pytest.raises(InputError) as info:
            imageio.depth_to_metres(np.zeros((2, 2), np.uint16), unit)
        assert info.value.argument == "unit"


def test_read_depth_rejects_8_bit_and_colour(tmp_path):
    for name, image in [("a.png", np.zeros((3, 3), np.uint8)), ("b.png", np.zeros((3, 3, 3), np.uint16))]:
        path = _png(tmp_path / name, image)
        with pytest.raises(DatasetError, match="16-bit single-channel") as info:
            imageio.read_depth(path, 0.001)
        assert info.value.path == str(path)


# ---------------------------------------------------------------- labels


def test_read_label_keeps_16_bit_ids_and_accepts_equal_channels(tmp_path):
    label = np.array([[0, 3, 300], [65535, 1, 0]], np.uint16)
    got = imageio.read_label(_png(tmp_path / "l.png", label))
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, label.astype(np.int32))
    grey3 = np.dstack([np.array([[0, 5], [7, 0]], np.uint8)] * 3)
    np.testing.assert_array_equal(imageio.read_label(_png(tmp_path / "g.png", grey3)), [[0, 5], [7, 0]])


def test_read_label_rejects_true_colour(tmp_path):
    colour = np.zeros((2, 2, 3), np.uint8)
    colour[0, 0] = (1, 2, 3)
    with pytest.raises(DatasetError, match="single-channel"):
        imageio.read_label(_png(tmp_path / "l.png", colour))


def test_write_label_picks_bit_depth(tmp_path):
    imageio.write_label(tmp_path / "a.png", np.array([[0, 255]]))
    imageio.write_label(tmp_path / "b.png", np.array([[0, 256]]))
    assert cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint8
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_UNCHANGED), [[0, 256]])


# ---------------------------------------------------------------- normals


unit_vectors = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)


@settings(max_examples=200)
@given(st.lists(unit_vectors, min_size=1, max_size=16))
def test_normals_round_trip_within_quantisation(vectors):
    n = np.array([vectors], np.float64)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    encoded = imageio.encode_normals(n)
    # The docs/SPEC.md §1.6 formula, computed independently.
    np.testing.assert_array_equal(encoded, np.rint((n + 1) / 2 * 255).astype(np.uint8))
    decoded = imageio.decode_normals(encoded)
    np.testing.assert_allclose(np.linalg.norm(decoded, axis=2), 1.0, atol=1e-6)
    # Each channel is off by at most half a step (1/255), so the vector by sqrt(3)/255.
    angle = np.arccos(np.clip((decoded * n).sum(axis=2), -1, 1))
    assert angle.max() < 2 * np.sqrt(3) / 255


def test_missing_normals_encode_and_decode_as_zero():
    n = np.array([[[0.0, 0.0, 0.0], [np.nan, 0.0, 1.0], [0.0, 0.0, -2.0]]])
    encoded = imageio.encode_normals(n)
    np.testing.assert_array_equal(encoded[0, :2], 0)
    np.testing.assert_array_equal(encoded[0, 2], [128, 128, 0])  # normalised before encoding
    decoded = imageio.decode_normals(encoded)
    np.testing.assert_array_equal(decoded[0, :2], 0)
    np.testing.assert_allclose(decoded[0, 2], [0, 0, -1], atol=0.01)


def test_normal_file_round_trip_and_channel_order(tmp_path):
    n = np.zeros((2, 3, 3))
    n[0, 0] = (1, 0, 0)
    n[0, 1] = (0, 0, -1)
    n[1, 2] = (0, -0.6, -0.8)
    imageio.write_normals(tmp_path / "n.png", n)
    # On disk the x channel is red, i.e. the last channel of cv2's BGR.
    assert tuple(cv2.imread(str(tmp_path / "n.png"))[0, 0]) == (128, 128, 255)
    got = imageio.read_normals(tmp_path / "n.png")
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, n, atol=0.01)
    assert not got[1, 0].any()


def test_read_normals_rejects_pixels_that_encode_no_unit_vector(tmp_path):
    image = np.full((2, 2, 3), 128, np.uint8)  # decodes to a vector of length ~0.007
    with pytest.raises(DatasetError, match="unit vector"):
        imageio.read_normals(_png(tmp_path / "n.png", image))


# ---------------------------------------------------------------- broken files


def test_truncated_png_is_named_as_truncated(tmp_path):
    path = _png(tmp_path / "d.png", np.random.default_rng(1).integers(0, 65535, (40, 40)).astype(np.uint16))
    data = path.read_bytes()
    for cut in (len(data) - 12, len(data) // 2, 20):
        path.write_bytes(data[:cut])
        with pytest.raises(DatasetError, match="truncated") as info:
            imageio.read_depth_raw(path)
        assert info.value.path == str(path)


def test_missing_and_undecodable_files(tmp_path):
    with pytest.raises(DatasetError, match="missing file"):
        imageio.read_color(tmp_path / "absent.png")
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(DatasetError, match="not a decodable image"):
        imageio.read_color(tmp_path / "junk.png")
