"""Per-split statistics of the shards (``meta/stats.json``): streaming moments of the numeric
columns, token histograms with perplexity, validity counts and the trajectory quantization
error of each split (held out for validation / test)."""

from __future__ import annotations

import numpy as np


class Moments:
    """Streaming count / sum / sum of squares / min / max of (n, d) float values (float64)."""

    def __init__(self):
        self.n = 0
        self.s = self.ss = self.lo = self.hi = None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 1:
            x = x[:, None]
        if not len(x):
            return
        if self.s is None:
            d = x.shape[1]
            self.s, self.ss = np.zeros(d), np.zeros(d)
            self.lo, self.hi = np.full(d, np.inf), np.full(d, -np.inf)
        self.n += len(x)
        self.s += x.sum(0)
        self.ss += (x * x).sum(0)
        self.lo = np.minimum(self.lo, x.min(0))
        self.hi = np.maximum(self.hi, x.max(0))

    def merge(self, other: Moments) -> None:
        if other.s is None:
            return
        if self.s is None:
            self.n, self.s, self.ss, self.lo, self.hi = other.n, other.s.copy(), other.ss.copy(), \
                other.lo.copy(), other.hi.copy()
            return
        self.n += other.n
        self.s += other.s
        self.ss += other.ss
        self.lo = np.minimum(self.lo, other.lo)
        self.hi = np.maximum(self.hi, other.hi)

    def to_dict(self, scalar: bool) -> dict:
        if self.s is None:
            return {"count": 0}
        mean = self.s / self.n
        std = np.sqrt(np.maximum(self.ss / self.n - mean ** 2, 0.0))

        def f(a):
            return float(a[0]) if scalar else [float(v) for v in a]

        return {"count": int(self.n), "mean": f(mean), "std": f(std), "min": f(self.lo), "max": f(self.hi)}


class SplitStats:
    """Per-column statistics of one split (meta/stats.json)."""

    MOMENT_COLUMNS = ("speed_mps", "yaw_rate", "gps_lat", "gps_lon", "traj_future", "traj_past", "pose")

    def __init__(self, v_img: int, k: int):
        self.m = {c: Moments() for c in self.MOMENT_COLUMNS}
        self.img_hist = np.zeros(v_img, np.int64)
        self.fut_hist = np.zeros(k, np.int64)
        self.past_hist = np.zeros(k, np.int64)
        self.rows = 0
        self.valid = {"traj_future_valid": 0, "traj_past_valid": 0, "gps": 0}
        self.fut_paths: list[np.ndarray] = []
        self.fut_tok: list[np.ndarray] = []
        self.past_paths: list[np.ndarray] = []
        self.past_tok: list[np.ndarray] = []

    def add(self, r: dict) -> None:
        self.rows += len(r["frame_index"])
        for c in ("speed_mps", "yaw_rate", "pose"):
            self.m[c].add(r[c])
        g = np.isfinite(r["gps_lat"]) & np.isfinite(r["gps_lon"])
        self.m["gps_lat"].add(r["gps_lat"][g])
        self.m["gps_lon"].add(r["gps_lon"][g])
        self.valid["gps"] += int(g.sum())
        fv, pv = r["traj_future_valid"], r["traj_past_valid"]
        self.valid["traj_future_valid"] += int(fv.sum())
        self.valid["traj_past_valid"] += int(pv.sum())
        self.m["traj_future"].add(r["traj_future"][fv])
        self.m["traj_past"].add(r["traj_past"][pv])
        self.img_hist += np.bincount(r["image_tokens"].reshape(-1).astype(np.int64),
                                     minlength=len(self.img_hist))[: len(self.img_hist)]
        ft, pt = r["traj_future_token"], r["traj_past_token"]
        self.fut_hist += np.bincount(ft[ft >= 0].astype(np.int64), minlength=len(self.fut_hist))
        self.past_hist += np.bincount(pt[pt >= 0].astype(np.int64), minlength=len(self.past_hist))
        self.fut_paths.append(r["traj_future"][ft >= 0])
        self.fut_tok.append(ft[ft >= 0])
        self.past_paths.append(r["traj_past"][pt >= 0])
        self.past_tok.append(pt[pt >= 0])

    @staticmethod
    def _hist(h: np.ndarray) -> dict:
        tot = int(h.sum())
        p = h[h > 0] / max(tot, 1)
        return {"count": tot, "used": int((h > 0).sum()), "size": int(len(h)),
                "perplexity": float(np.exp(-(p * np.log(p)).sum())) if tot else 0.0,
                "min": int(np.flatnonzero(h)[0]) if tot else None,
                "max": int(np.flatnonzero(h)[-1]) if tot else None}

    def to_dict(self, quantizer, horizon_s: float) -> dict:
        from models.trajectory_quantizer import mirror, quantization_report

        cols: dict = {}
        for c, m in self.m.items():
            cols[c] = m.to_dict(scalar=c in ("speed_mps", "yaw_rate", "gps_lat", "gps_lon"))
        cols["image_tokens"] = self._hist(self.img_hist)
        cols["traj_future_token"] = {**self._hist(self.fut_hist), "invalid": self.rows - int(self.fut_hist.sum())}
        cols["traj_past_token"] = {**self._hist(self.past_hist), "invalid": self.rows - int(self.past_hist.sum())}
        for c in ("traj_future_valid", "traj_past_valid"):
            cols[c] = {"count": self.rows, "true": self.valid[c],
                       "fraction": self.valid[c] / self.rows if self.rows else 0.0}
        cols["gps_lat"]["null_count"] = cols["gps_lon"]["null_count"] = self.rows - self.valid["gps"]
        quant = {}
        for name, paths, toks, mirrored in (("future", self.fut_paths, self.fut_tok, False),
                                            ("past", self.past_paths, self.past_tok, True)):
            p = np.concatenate(paths) if paths else np.zeros((0, 2 * quantizer.waypoints), np.float32)
            t = np.concatenate(toks) if toks else np.zeros(0, np.int16)
            if len(p):
                quant[name] = quantization_report(mirror(p) if mirrored else p, t, quantizer, horizon_s)
        return {"rows": self.rows, "columns": cols, "trajectory_quantization": quant}
