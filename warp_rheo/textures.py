"""Texture images for the textured contact (docs/model.md §5, steps 3 and 4; section 8).

Conventions (docs/model.md §5.3 and 5.4), shared by everything that reads or writes a texture:

- ``uv = (0, 0)`` is the **bottom-left** corner of the image as stored in the file (OpenGL / USD
  ``UsdUVTexture``). Image row ``i`` (0 = top) of an ``H``-row image has its texel centres at
  ``v = 1 - (i + 0.5) / H``; column ``j`` of a ``W``-column image at ``u = (j + 0.5) / W``.
- Height map: 8-bit grey ``x``; the surface is lowered by ``h_max (255 - x) / 255``, so 255 (white)
  is the rest surface and 0 (black) is ``h_max`` below it.
- Normal map: 8-bit RGB, tangent space, R along +u, G along +v (OpenGL convention, "Y up"),
  B along the face normal. ``nt = normalize((rgb - 128) / 127)`` so that 128 decodes to exactly 0;
  ``rgb = clip(round(128 + 127 nt), 1, 255)``.

Arrays returned here are in **image order** (row 0 = top, v = 1 side), as stored in the file, and
normal maps in **RGB** channel order (cv2 reads and writes BGR; the conversion happens only in
:func:`load_normal_map` and :func:`save_png`).

Loader policy: a height map must be a single-channel 8-bit image and a normal map a three-channel
8-bit image. Anything else is rejected with :class:`TextureError` rather than converted: a
3-channel image given as a height map is rejected even when R = G = B, and a 4-channel (RGBA) normal
map is rejected rather than having its alpha dropped, because tools pack other data (often height)
into alpha and silently discarding it would hide a mistake. EXIF orientation is ignored: texels are
used exactly as stored.

No Warp import: this module is host-side NumPy and OpenCV only (cv2 is imported inside functions).
"""

from __future__ import annotations

import os

import numpy as np

from .errors import UserError

__all__ = [
    "TextureError",
    "decode_normal",
    "encode_normal",
    "load_height_map",
    "load_normal_map",
    "normal_map_from_height",
    "paper_slope",
    "save_png",
    "texel_uv",
]


class TextureError(UserError):
    """A texture file could not be used; the message names the file and the problem in one line."""


# --------------------------------------------------------------------------------------------------
# Loading and saving


def _read_image(path, what: str) -> np.ndarray:
    """Read ``path`` unchanged (bit depth, channel count, no EXIF rotation) as cv2 gives it (BGR[A])."""
    import cv2

    path = os.fspath(path)
    if not os.path.exists(path):
        raise TextureError(f"{what} '{path}': file not found")
    if not os.path.isfile(path):
        raise TextureError(f"{what} '{path}': not a regular file")
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise TextureError(f"{what} '{path}': cannot read file ({exc.strerror or exc})") from exc
    # imdecode (rather than imread) separates "cannot open" from "not an image" and copes with any path.
    img = None
    if data:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise TextureError(f"{what} '{path}': not a readable image file")
    return img


def _channels(img: np.ndarray) -> int:
    return 1 if img.ndim == 2 else int(img.shape[2])


def _check_8bit(img: np.ndarray, what: str, path) -> None:
    if img.dtype != np.uint8:
        bits = img.dtype.itemsize * 8
        kind = "float" if np.issubdtype(img.dtype, np.floating) else "integer"
        raise TextureError(
            f"{what} '{os.fspath(path)}': expected 8 bits per channel, got {bits}-bit {kind} ({img.dtype})"
        )


def load_height_map(path) -> np.ndarray:
    """Load an 8-bit grey height map.

    Args:
        path: image file (any format OpenCV decodes; PNG expected).

    Returns:
        uint8 array, shape [H, W], in image order (row 0 = top, i.e. v near 1).

    Raises:
        TextureError: the file is missing or unreadable, is not an image, is not 8-bit, or does not
            have exactly 1 channel (a 3-channel image is rejected even if it is grey).
    """
    img = _read_image(path, "height map")
    _check_8bit(img, "height map", path)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2:
        raise TextureError(f"height map '{os.fspath(path)}': expected 1 channel (grey), got {_channels(img)}")
    return np.ascontiguousarray(img)


def load_normal_map(path) -> np.ndarray:
    """Load an 8-bit RGB tangent-space normal map.

    Args:
        path: image file (any format OpenCV decodes; PNG expected).

    Returns:
        uint8 array, shape [H, W, 3], in image order (row 0 = top), channels **RGB** (R = +u, G = +v).

    Raises:
        TextureError: the file is missing or unreadable, is not an image, is not 8-bit, or does not
            have exactly 3 channels (grey and RGBA images are rejected).
    """
    import cv2

    img = _read_image(path, "normal map")
    _check_8bit(img, "normal map", path)
    n = _channels(img)
    if n != 3:
        hint = " (RGBA: remove the alpha channel)" if n == 4 else ""
        raise TextureError(f"normal map '{os.fspath(path)}': expected 3 channels (RGB), got {n}{hint}")
    return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def save_png(path, img) -> None:
    """Write an 8-bit image as PNG, byte-for-byte reproducible for the same pixels.

    Args:
        path: output file (its folder must exist).
        img: uint8 array, shape [H, W] (grey) or [H, W, 3] (**RGB**, written as a colour PNG).

    Raises:
        TextureError: the array is not uint8 grey/RGB, or the file cannot be encoded or written.
    """
    import cv2

    path = os.fspath(path)
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise TextureError(f"png '{path}': expected a uint8 image, got {img.dtype}")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3))) or img.size == 0:
        raise TextureError(f"png '{path}': expected shape (H, W) or (H, W, 3), got {img.shape}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise TextureError(f"png '{path}': OpenCV could not encode the image")
    try:
        with open(path, "wb") as f:
            f.write(buf.tobytes())
    except OSError as exc:
        raise TextureError(f"png '{path}': cannot write file ({exc.strerror or exc})") from exc


# --------------------------------------------------------------------------------------------------
# Encoding


def decode_normal(rgb) -> np.ndarray:
    """Decode stored normal-map values to unit tangent-space normals (docs/model.md §5.4).

    ``nt = normalize((rgb - 128) / 127)``; a component of 128 decodes to exactly 0.

    Args:
        rgb: stored values, shape [..., 3], RGB order; uint8 texels or floats (e.g. bilinearly
            filtered texels: MODEL.md filters first, then decodes).

    Returns:
        float64 array, shape [..., 3]: (along +u, along +v, along the face normal). A texel that
        decodes to the zero vector (only (128, 128, 128), which :func:`encode_normal` never writes)
        gives (0, 0, 1), i.e. flat.
    """
    d = (np.asarray(rgb, dtype=np.float64) - 128.0) / 127.0
    if d.shape[-1:] != (3,):
        raise ValueError(f"decode_normal: expected shape (..., 3), got {d.shape}")
    length = np.linalg.norm(d, axis=-1, keepdims=True)
    zero = length[..., 0] == 0.0
    out = d / np.where(length == 0.0, 1.0, length)
    out[zero] = (0.0, 0.0, 1.0)
    return out


def encode_normal(nt) -> np.ndarray:
    """Encode tangent-space normals as stored 8-bit values: ``clip(round(128 + 127 nt), 1, 255)``.

    Args:
        nt: unit normals, shape [..., 3] (not re-normalised here).

    Returns:
        uint8 array, same shape. Rounding is NumPy's (half to even); ties do not occur for unit normals
        in practice.
    """
    nt = np.asarray(nt, dtype=np.float64)
    return np.clip(np.rint(128.0 + 127.0 * nt), 1, 255).astype(np.uint8)


def texel_uv(shape) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates of texel centres (docs/model.md §5.3).

    Args:
        shape: image shape ``(H, W)`` or ``(H, W, C)``.

    Returns:
        ``(u, v)``: float64 arrays, shape [W] and [H]: column ``j`` at ``u = (j + 0.5) / W``, row ``i``
        (0 = top) at ``v = 1 - (i + 0.5) / H`` (so ``v`` decreases down the image).
    """
    h, w = int(shape[0]), int(shape[1])
    u = (np.arange(w, dtype=np.float64) + 0.5) / w
    v = 1.0 - (np.arange(h, dtype=np.float64) + 0.5) / h
    return u, v


def _normals_from_slopes(dz_du: np.ndarray, dz_dv: np.ndarray) -> np.ndarray:
    """Unit tangent-space normals ``normalize(-dz/du', -dz/dv', 1)`` of a surface ``z(u', v')``."""
    n = np.stack([-dz_du, -dz_dv, np.ones_like(dz_du)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def normal_map_from_height(height_u8, h_max: float, face_size_u: float, face_size_v: float) -> np.ndarray:
    """Derive a tangent-space normal map from an 8-bit height map, by finite differences.

    The lowered surface is ``z = -h_max (255 - x) / 255`` [m] over a face of rest size
    ``face_size_u × face_size_v`` [m], sampled at the texel centres (texel pitch ``face_size_u / W`` in
    ``u'`` and ``face_size_v / H`` in ``v'``). Slopes are central differences in metres (one-sided at the
    border); ``v`` grows **up** the image, so the row difference changes sign. Then
    ``nt = normalize(-dz/du', -dz/dv', 1)``, encoded with :func:`encode_normal`.

    For the paper's texture prefer :func:`paper_slope`, which differentiates the continuous surface:
    the 8-bit heights add up to several degrees of quantisation error.

    Args:
        height_u8: uint8 array, shape [H, W], image order (row 0 = top).
        h_max: [m] depth of grey 0 below the rest surface.
        face_size_u: [m] rest extent of the face along u.
        face_size_v: [m] rest extent of the face along v.

    Returns:
        uint8 array, shape [H, W, 3], RGB (R = +u, G = +v).
    """
    x = np.asarray(height_u8)
    if x.ndim != 2:
        raise ValueError(f"normal_map_from_height: expected a (H, W) height map, got shape {x.shape}")
    h, w = x.shape
    z = -float(h_max) * (255.0 - x.astype(np.float64)) / 255.0
    du = float(face_size_u) / w  # [m] texel pitch along u'
    dv = float(face_size_v) / h  # [m] texel pitch along v'
    # A single texel row/column has no slope in that direction (np.gradient needs two samples).
    dz_du = np.gradient(z, du, axis=1) if w > 1 else np.zeros_like(z)
    # Row i+1 is one texel LOWER in v, so dz/dv' = -(dz/drow) / dv.
    dz_dv = -np.gradient(z, dv, axis=0) if h > 1 else np.zeros_like(z)
    return encode_normal(_normals_from_slopes(dz_du, dz_dv))


# --------------------------------------------------------------------------------------------------
# The test texture of docs/model.md §8

_PAPER_SLOPE_CENTRE = (0.35, 0.45)  # (u, v) of the deepest point
_PAPER_SLOPE_SIGMA = 0.15  # Gaussian width in uv units


def paper_slope(size: int = 256, h_max: float = 0.3, face_size: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """The test texture ``paper_slope`` of docs/model.md §8.

    ``g(u, v) = 1 - exp(-((u - 0.35)^2 + (v - 0.45)^2) / (2 * 0.15^2))`` sampled at the texel centres
    (:func:`texel_uv`); height map ``round(255 g)``; normal map from the analytic derivative of the
    continuous lowered surface ``z(u', v') = -h_max (1 - g)`` with ``u' = face_size u``,
    ``v' = face_size v`` [m]: ``nt = normalize(-dz/du', -dz/dv', 1)``, encoded with :func:`encode_normal`.

    Args:
        size: texels per side (MODEL.md: 256).
        h_max: [m] height scale (MODEL.md: 0.3).
        face_size: [m] rest size of the textured face (MODEL.md: 3.0 = 5 × 0.6).

    Returns:
        ``(height, normal)``: uint8 arrays, shape [size, size] and [size, size, 3] (RGB), image order.
    """
    u, v = texel_uv((size, size))
    uu, vv = np.meshgrid(u, v)  # [H, W]: row i has v[i], column j has u[j]
    cu, cv = _PAPER_SLOPE_CENTRE
    s2 = _PAPER_SLOPE_SIGMA**2
    e = np.exp(-((uu - cu) ** 2 + (vv - cv) ** 2) / (2.0 * s2))
    g = 1.0 - e
    height = np.clip(np.rint(255.0 * g), 0, 255).astype(np.uint8)
    # z = -h_max (1 - g) = -h_max e;  dz/du = -h_max de/du = h_max e (u - cu) / s2;  du/du' = 1 / face_size.
    dz_du = float(h_max) * e * (uu - cu) / s2 / float(face_size)
    dz_dv = float(h_max) * e * (vv - cv) / s2 / float(face_size)
    normal = encode_normal(_normals_from_slopes(dz_du, dz_dv))
    return height, normal
