"""Texture layer: conventions of MODEL.md 5.3 / 5.4, the paper_slope texture of section 8, loaders."""

import math
import os
import sys

import numpy as np
import pytest

try:
    from warp_rheo import textures as tx
except ImportError:  # run from a plain checkout without the repo root on sys.path
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from warp_rheo import textures as tx

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HEIGHT_PNG = os.path.join(REPO, "textures", "paper_slope_height.png")
NORMAL_PNG = os.path.join(REPO, "textures", "paper_slope_normal.png")


# --------------------------------------------------------------------------------------------------
# paper_slope: committed files, the function, and an independent re-derivation from MODEL.md 8


def _paper_slope_by_hand(size=256, h_max=0.3, face=3.0):
    """MODEL.md section 8 written out texel by texel with `math`, sharing no code with warp_rheo."""
    height = np.zeros((size, size), np.uint8)
    normal = np.zeros((size, size, 3), np.uint8)
    s2 = 0.15 * 0.15
    for i in range(size):
        v = 1.0 - (i + 0.5) / size  # row 0 is the top of the image, v = 1 side
        for j in range(size):
            u = (j + 0.5) / size
            e = math.exp(-((u - 0.35) ** 2 + (v - 0.45) ** 2) / (2.0 * s2))
            height[i, j] = round(255.0 * (1.0 - e))
            # z(u', v') = -h_max (1 - g) = -h_max e(u'/face, v'/face)
            dz_du = h_max * e * (u - 0.35) / s2 / face
            dz_dv = h_max * e * (v - 0.45) / s2 / face
            n = (-dz_du, -dz_dv, 1.0)
            ln = math.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
            for k in range(3):
                normal[i, j, k] = min(255, max(1, round(128.0 + 127.0 * n[k] / ln)))
    return height, normal


@pytest.fixture(scope="module")
def paper():
    return tx.paper_slope()


def test_committed_pngs_are_8bit_grey_and_rgb():
    import cv2

    h = cv2.imread(HEIGHT_PNG, cv2.IMREAD_UNCHANGED)
    n = cv2.imread(NORMAL_PNG, cv2.IMREAD_UNCHANGED)
    assert h.dtype == np.uint8 and h.shape == (256, 256)
    assert n.dtype == np.uint8 and n.shape == (256, 256, 3)


def test_committed_pngs_equal_paper_slope(paper):
    height, normal = paper
    assert height.dtype == np.uint8 and height.shape == (256, 256)
    assert normal.dtype == np.uint8 and normal.shape == (256, 256, 3)
    np.testing.assert_array_equal(tx.load_height_map(HEIGHT_PNG), height)
    np.testing.assert_array_equal(tx.load_normal_map(NORMAL_PNG), normal)


def test_committed_normal_png_is_stored_rgb_as_bgr_by_cv2(paper):
    import cv2

    _, normal = paper
    raw = cv2.imread(NORMAL_PNG, cv2.IMREAD_UNCHANGED)  # cv2 gives B, G, R
    np.testing.assert_array_equal(raw[..., ::-1], normal)


def test_paper_slope_matches_direct_rederivation(paper):
    height, normal = paper
    ref_h, ref_n = _paper_slope_by_hand()
    np.testing.assert_array_equal(height, ref_h)
    np.testing.assert_array_equal(normal, ref_n)


@pytest.mark.parametrize(
    "i, j, height, rgb",
    [
        # deepest texel: u = 89.5/256 = 0.3496, v = 1 - 140.5/256 = 0.4512 (g = 3.4e-5); the centre
        # (0.35, 0.45) is a little to +u and -v of it: slope dz/du' = -0.0017, dz/dv' = +0.0052 -> G 127
        (140, 89, 0, (128, 127, 255)),
        # top-left corner: u = 0.002, v = 0.998, far from the dimple: white and flat
        (0, 0, 255, (128, 128, 255)),
        # bottom-left corner (uv origin)
        (255, 0, 255, (128, 128, 255)),
        # one sigma to -u of the centre: u = 0.2012, v = 0.4512, g = 0.38875 -> 99;
        # dz/du' = -0.4043 (surface falls toward +u), nt = (0.3748, -0.0030, 0.9271) -> tilts to +u
        (140, 51, 99, (176, 128, 246)),
        # one sigma to -v: u = 0.3496, v = 1 - 179.5/256 = 0.2988, g = 0.39821 -> 102;
        # dz/dv' = -0.4043 (surface falls toward +v, i.e. UP the image), nt = (0.0010, 0.3748, 0.9271)
        (179, 89, 102, (128, 176, 246)),
    ],
)
def test_paper_slope_hand_computed_texels(paper, i, j, height, rgb):
    h, n = paper
    assert h[i, j] == height
    assert tuple(n[i, j]) == rgb


def test_paper_slope_deepest_point_location(paper):
    height, _ = paper
    u, v = tx.texel_uv(height.shape)
    i, j = np.unravel_index(np.argmin(height), height.shape)
    assert abs(u[j] - 0.35) < 0.05 and abs(v[i] - 0.45) < 0.05
    assert height[i, j] == 0


def test_height_derived_normals_close_to_analytic(paper):
    # MODEL.md 8: differentiating the 8-bit heights costs up to about 6 degrees
    height, normal = paper
    derived = tx.decode_normal(tx.normal_map_from_height(height, 0.3, 3.0, 3.0))
    exact = tx.decode_normal(normal)
    angle = np.degrees(np.arccos(np.clip(np.sum(derived * exact, axis=-1), -1.0, 1.0)))
    assert angle.max() < 7.0
    assert angle.mean() < 1.5


# --------------------------------------------------------------------------------------------------
# Encoding and texel centres


def test_128_decodes_to_exactly_zero():
    nt = tx.decode_normal(np.array([128, 128, 255], np.uint8))
    assert nt.dtype == np.float64
    assert nt.tolist() == [0.0, 0.0, 1.0]
    nt = tx.decode_normal(np.array([[128, 200, 230], [40, 128, 250]], np.uint8))
    assert nt[0, 0] == 0.0 and nt[1, 1] == 0.0


def test_encode_flat_and_extremes():
    assert tx.encode_normal([0.0, 0.0, 1.0]).tolist() == [128, 128, 255]
    assert tx.encode_normal([1.0, -1.0, 0.0]).tolist() == [255, 1, 128]
    assert tx.encode_normal([-2.0, 2.0, 0.0]).tolist() == [1, 255, 128]  # clipped to 1..255
    assert tx.encode_normal(np.zeros((4, 5, 3))).dtype == np.uint8


def test_round_trip_encode_decode():
    rng = np.random.default_rng(0)
    nt = rng.normal(size=(2000, 3))
    nt[:, 2] = np.abs(nt[:, 2])
    nt /= np.linalg.norm(nt, axis=1, keepdims=True)
    back = tx.decode_normal(tx.encode_normal(nt))
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-12)
    # half a step of 1/127 in each component, then renormalised
    angle = np.arccos(np.clip(np.sum(back * nt, axis=1), -1.0, 1.0))
    assert angle.max() < math.sqrt(3) * 0.5 / 127 * 2
    # stored -> decoded -> stored moves a value by at most one step (decode renormalises)
    stored = tx.encode_normal(nt).astype(int)
    assert np.abs(tx.encode_normal(tx.decode_normal(stored)).astype(int) - stored).max() <= 1
    # ... and is exact for the flat normal and the axis normals
    for rgb in ([128, 128, 255], [255, 128, 128], [128, 1, 128]):
        assert tx.encode_normal(tx.decode_normal(np.array(rgb))).tolist() == rgb


def test_decode_accepts_filtered_floats():
    nt = tx.decode_normal(np.array([128.0, 128.0, 191.5]))
    assert nt.tolist() == [0.0, 0.0, 1.0]


def test_texel_uv_centres_and_bottom_left_origin():
    u, v = tx.texel_uv((2, 4, 3))
    np.testing.assert_allclose(u, [0.125, 0.375, 0.625, 0.875])
    np.testing.assert_allclose(v, [0.75, 0.25])  # row 0 (top) is the high-v row


# --------------------------------------------------------------------------------------------------
# normal_map_from_height: tilt and orientation


def _expected_rgb(dz_du, dz_dv):
    n = np.array([-dz_du, -dz_dv, 1.0])
    return tuple(int(c) for c in np.clip(np.rint(128 + 127 * n / np.linalg.norm(n)), 1, 255))


def test_linear_ramp_in_u_gives_constant_tilt():
    h, w, fu, fv, h_max = 6, 10, 2.0, 5.0, 0.3
    x = np.tile(np.arange(w, dtype=np.uint8) * 20, (h, 1))  # brighter (higher) toward +u
    rgb = tx.normal_map_from_height(x, h_max, fu, fv)
    # z rises h_max * 20/255 per texel; a texel is fu / w metres wide
    dz_du = h_max * 20 / 255 / (fu / w)
    expected = _expected_rgb(dz_du, 0.0)
    assert expected[0] < 128  # rising toward +u: tilts toward -u
    assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8
    assert (rgb == expected).all()  # border texels too (one-sided differences are exact on a ramp)


def test_linear_ramp_in_v_gives_constant_tilt():
    h, w, fu, fv, h_max = 8, 3, 2.0, 5.0, 0.3
    # rows go DOWN in v: brighter down the image = brighter toward -v = lower toward +v
    x = np.tile((np.arange(h, dtype=np.uint8) * 30)[:, None], (1, w))
    rgb = tx.normal_map_from_height(x, h_max, fu, fv)
    dz_dv = -h_max * 30 / 255 / (fv / h)
    expected = _expected_rgb(0.0, dz_dv)
    assert expected[1] > 128
    assert (rgb == expected).all()


def test_darker_toward_plus_u_tilts_toward_plus_u():
    x = np.tile(np.linspace(255, 0, 16).round().astype(np.uint8), (16, 1))  # column 0 white, last black
    rgb = tx.normal_map_from_height(x, 0.3, 3.0, 3.0)
    assert (rgb[..., 0] > 128).all()  # R > 128: toward +u (downhill)
    assert (rgb[..., 1] == 128).all()


def test_darker_toward_plus_v_tilts_toward_plus_v():
    x = np.tile(np.linspace(0, 255, 16).round().astype(np.uint8)[:, None], (1, 16))  # top row (high v) black
    rgb = tx.normal_map_from_height(x, 0.3, 3.0, 3.0)
    assert (rgb[..., 1] > 128).all()  # G > 128: toward +v
    assert (rgb[..., 0] == 128).all()


def test_flat_height_map_is_flat():
    rgb = tx.normal_map_from_height(np.full((5, 7), 77, np.uint8), 0.3, 3.0, 3.0)
    assert (rgb == (128, 128, 255)).all()
    assert (tx.normal_map_from_height(np.full((1, 1), 0, np.uint8), 0.3, 3.0, 3.0) == (128, 128, 255)).all()


# --------------------------------------------------------------------------------------------------
# Loaders and save_png


def test_save_and_load_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    grey = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    tx.save_png(tmp_path / "h.png", grey)
    tx.save_png(tmp_path / "n.png", rgb)
    np.testing.assert_array_equal(tx.load_height_map(tmp_path / "h.png"), grey)
    np.testing.assert_array_equal(tx.load_normal_map(str(tmp_path / "n.png")), rgb)


def test_pure_red_stays_red(tmp_path):
    import cv2

    img = np.zeros((2, 2, 3), np.uint8)
    img[..., 0] = 255  # R
    tx.save_png(tmp_path / "red.png", img)
    assert (cv2.imread(str(tmp_path / "red.png"))[..., 2] == 255).all()  # cv2's BGR: R is last
    assert (tx.load_normal_map(tmp_path / "red.png")[..., 0] == 255).all()


def _write(path, img):
    import cv2

    assert cv2.imwrite(str(path), img)
    return path


def _error_cases(tmp_path):
    text = tmp_path / "notes.png"
    text.write_text("not an image\n")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    return {
        "missing": (tx.load_height_map, tmp_path / "missing.png", "not found"),
        "missing normal": (tx.load_normal_map, tmp_path / "missing_n.png", "not found"),
        "directory": (tx.load_height_map, tmp_path, "not a regular file"),
        "16-bit height": (
            tx.load_height_map,
            _write(tmp_path / "h16.png", np.full((4, 4), 40000, np.uint16)),
            "expected 8 bits per channel, got 16-bit",
        ),
        "16-bit normal": (
            tx.load_normal_map,
            _write(tmp_path / "n16.png", np.full((4, 4, 3), 40000, np.uint16)),
            "expected 8 bits per channel, got 16-bit",
        ),
        "3-channel height": (
            tx.load_height_map,
            _write(tmp_path / "rgb.png", np.full((4, 4, 3), 200, np.uint8)),  # grey-equal, still rejected
            "expected 1 channel (grey), got 3",
        ),
        "grey normal": (
            tx.load_normal_map,
            _write(tmp_path / "grey.png", np.full((4, 4), 128, np.uint8)),
            "expected 3 channels (RGB), got 1",
        ),
        "rgba normal": (
            tx.load_normal_map,
            _write(tmp_path / "rgba.png", np.full((4, 4, 4), 255, np.uint8)),
            "expected 3 channels (RGB), got 4",
        ),
        "text height": (tx.load_height_map, text, "not a readable image"),
        "text normal": (tx.load_normal_map, text, "not a readable image"),
        "empty": (tx.load_height_map, empty, "not a readable image"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing",
        "missing normal",
        "directory",
        "16-bit height",
        "16-bit normal",
        "3-channel height",
        "grey normal",
        "rgba normal",
        "text height",
        "text normal",
        "empty",
    ],
)
def test_bad_files_raise_texture_error_naming_the_file(tmp_path, case):
    loader, path, problem = _error_cases(tmp_path)[case]
    with pytest.raises(tx.TextureError) as info:
        loader(path)
    msg = str(info.value)
    assert str(path) in msg
    assert problem in msg
    assert "\n" not in msg
    assert isinstance(info.value, ValueError)


def test_save_png_errors_name_the_file(tmp_path):
    bad_dir = tmp_path / "no_such_dir" / "x.png"
    with pytest.raises(tx.TextureError, match="no_such_dir"):
        tx.save_png(bad_dir, np.zeros((2, 2), np.uint8))
    with pytest.raises(tx.TextureError, match="uint8"):
        tx.save_png(tmp_path / "f.png", np.zeros((2, 2), np.float32))
    with pytest.raises(tx.TextureError, match="shape"):
        tx.save_png(tmp_path / "g.png", np.zeros((2, 2, 4), np.uint8))
