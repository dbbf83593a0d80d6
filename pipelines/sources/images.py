"""Image helpers the image-folder sources share: header sizes, decoding, RGB conversion.

OpenCV is imported inside the functions that decode, so listing a folder does not load it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines.contracts.errors import CorruptFileError, MissingFileError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"IEND\xaeB`\x82"


def png_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of a PNG from its IHDR header, without decoding.

    Raises :class:`CorruptFileError` when the file is not a PNG (bad signature or header).
    """
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise CorruptFileError(path, f"cannot read: {e}") from e
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise CorruptFileError(
            path, "not a PNG file (bad signature or header); expected a PNG image"
        )
    w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if w == 0 or h == 0:
        raise CorruptFileError(path, f"PNG header says {w}x{h}; expected a non-empty image")
    return w, h


def read_image(path: Path, flags: int | None = None) -> np.ndarray:
    """Decode an image with OpenCV (``IMREAD_UNCHANGED`` by default), as stored (BGR order).

    Raises :class:`MissingFileError` if absent, :class:`CorruptFileError` if undecodable.
    """
    import cv2

    if not path.is_file():
        raise MissingFileError(path, "image not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if flags is None else flags)
    if img is None:
        raise CorruptFileError(path, "cannot decode the image (truncated or corrupt file)")
    return img


def read_png(path: Path, flags: int) -> np.ndarray:
    """Decode a PNG with OpenCV; CorruptFileError naming the file if truncated or broken."""
    import cv2

    try:
        data = path.read_bytes()
    except OSError as e:
        raise CorruptFileError(path, f"cannot read the file: {e}") from e
    if not data.startswith(PNG_SIGNATURE):
        raise CorruptFileError(path, "not a PNG file")
    if PNG_IEND not in data[-64:]:
        raise CorruptFileError(path, "truncated PNG (no IEND chunk at the end)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise CorruptFileError(path, "OpenCV cannot decode this PNG")
    return img


def to_rgb(img: np.ndarray, path: Path) -> np.ndarray:
    """OpenCV-decoded image (grey, BGR or BGRA, 8-bit) -> RGB uint8 (H, W, 3), contiguous."""
    if img.dtype != np.uint8:
        raise CorruptFileError(path, f"expected an 8-bit image, found {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim == 3 and img.shape[2] == 3:
        return np.ascontiguousarray(img[:, :, ::-1])
    if img.ndim == 3 and img.shape[2] == 4:
        return np.ascontiguousarray(img[:, :, 2::-1])
    raise CorruptFileError(path, f"unexpected image shape {img.shape}; expected grey or colour")
