"""Label encoding of the ``labels`` config: one 128x256 PNG per frame and label kind."""

from __future__ import annotations

import numpy as np

from pipelines.contracts.errors import DatasetError

LABEL_INPUTS = ("depth", "segmentation", "importance")
# file each label stage writes (N, 128, 256) and the labels column it fills
LABEL_FILES = {
    "depth": ("depth_128x256.npy", "depth_png"),  # float16 metres, 0 = invalid → uint16 mm PNG
    "segmentation": ("semantic_128x256.npy", "semantic_png"),  # uint8 class ids → uint8 PNG
    "importance": ("importance.npy", "importance_png"),  # float16 in [0, 1] → uint8 PNG (x 255)
}


def _png(arr: np.ndarray, level: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, int(level)])
    if not ok:
        raise DatasetError(f"could not encode a {arr.dtype} {arr.shape} label as PNG")
    return buf.tobytes()


def label_png(kind: str, arr: np.ndarray, level: int = 6) -> bytes:
    """One 128x256 label as PNG: depth m → uint16 mm (0 = invalid), semantic uint8, importance x255 uint8."""
    a = np.asarray(arr)
    if kind == "depth":
        d = a.astype(np.float64)
        mm = np.where(np.isfinite(d) & (d > 0), np.clip(np.round(d * 1000.0), 0, 65535), 0).astype(np.uint16)
        return _png(mm, level)
    if kind == "segmentation":
        return _png(a.astype(np.uint8), level)
    if kind == "importance":
        m = np.nan_to_num(a.astype(np.float64), nan=0.0)
        return _png(np.clip(np.round(m * 255.0), 0, 255).astype(np.uint8), level)
    raise DatasetError(f"unknown label kind {kind!r}; known: {', '.join(LABEL_INPUTS)}")


def labels_table(rid: str, fi: np.ndarray, arrays: dict[str, np.ndarray], schema, level: int):
    """The label rows of one recording: ``arrays`` {kind: (n, 128, 256)} of the label stages it has."""
    import pyarrow as pa

    n = len(fi)
    cols = {"depth_png": None, "semantic_png": None, "importance_png": None}
    for kind, arr in arrays.items():
        cols[LABEL_FILES[kind][1]] = [label_png(kind, arr[i], level) for i in range(n)]
    arrays_ = [pa.array([rid] * n, type=pa.string()), pa.array(fi.astype(np.int32))]
    for c in ("depth_png", "semantic_png", "importance_png"):
        arrays_.append(pa.array(cols[c] if cols[c] is not None else [None] * n, type=pa.binary()))
    return pa.Table.from_arrays(arrays_, schema=schema)
