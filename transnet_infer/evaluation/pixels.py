"""Depth-completion and surface-normal metrics over masked pixels (the paper's Tables 4 and 5)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError


def _mask_of(mask: Any, shape: tuple[int, ...], argument: str) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != shape:
        raise InputError(argument, f"expected shape {shape}, got {m.shape}")
    return m.astype(bool)


@dataclass(frozen=True)
class DepthMetrics:
    """Pooled depth metrics (docs/SPEC.md §5.8); NaN fields when no pixel was scored.

    rmse_m, mae_m in metres; rel unitless; delta_105, delta_110, delta_125 in percent.
    """

    rmse_m: float
    rel: float
    mae_m: float
    delta_105: float
    delta_110: float
    delta_125: float
    n_pixels: int

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class DepthAccumulator:
    """Pools depth errors over frames: ``add(pred, gt, mask)`` per frame, ``result()`` at the end.

    Scored pixels: inside ``mask`` with a finite ground-truth depth > 0. A predicted depth that is
    not finite or <= 0 on a scored pixel is taken as 0: its absolute error is d, its relative
    error 1, and it fails every delta threshold.
    """

    DELTAS = (1.05, 1.10, 1.25)

    def __init__(self) -> None:
        self._n = 0
        self._sq = 0.0
        self._abs = 0.0
        self._rel = 0.0
        self._delta = [0, 0, 0]

    def add(self, pred: Any, gt: Any, mask: Any) -> None:
        """Accumulate one frame; ``pred`` and ``gt`` (H, W) metres, ``mask`` (H, W) bool."""
        gt = np.asarray(gt, dtype=np.float64)
        if gt.ndim != 2:
            raise InputError("gt", f"expected an (H, W) depth map, got shape {gt.shape}")
        pred = np.asarray(pred, dtype=np.float64)
        if pred.shape != gt.shape:
            raise InputError("pred", f"expected shape {gt.shape} (that of gt), got {pred.shape}")
        m = _mask_of(mask, gt.shape, "mask")
        scored = m & np.isfinite(gt) & (gt > 0)
        d = gt[scored]
        p = pred[scored]
        p = np.where(np.isfinite(p) & (p > 0), p, 0.0)
        err = np.abs(p - d)
        self._n += d.size
        self._sq += float(np.sum(err**2))
        self._abs += float(np.sum(err))
        self._rel += float(np.sum(err / d))
        valid = p > 0
        ratio = np.maximum(p[valid] / d[valid], d[valid] / p[valid])
        for i, thr in enumerate(self.DELTAS):
            self._delta[i] += int(np.count_nonzero(ratio < thr))

    def merge(self, other: DepthAccumulator) -> None:
        """Add the pixels pooled by ``other`` (e.g. one frame's, or another worker's)."""
        self._n += other._n
        self._sq += other._sq
        self._abs += other._abs
        self._rel += other._rel
        self._delta = [a + b for a, b in zip(self._delta, other._delta, strict=True)]

    def state(self) -> dict[str, Any]:
        """The pooled sums, JSON-ready; ``from_state`` restores them (resumable evaluations)."""
        return {"n": self._n, "sq": self._sq, "abs": self._abs, "rel": self._rel, "delta": list(self._delta)}

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> DepthAccumulator:
        acc = cls()
        acc._n, acc._sq, acc._abs, acc._rel = (int(state["n"]), float(state["sq"]), float(state["abs"]),
                                               float(state["rel"]))
        acc._delta = [int(v) for v in state["delta"]]
        return acc

    def result(self) -> DepthMetrics:
        if self._n == 0:
            nan = math.nan
            return DepthMetrics(nan, nan, nan, nan, nan, nan, 0)
        n = self._n
        return DepthMetrics(
            math.sqrt(self._sq / n), self._rel / n, self._abs / n,
            *(100.0 * c / n for c in self._delta), n,
        )


@dataclass(frozen=True)
class NormalMetrics:
    """Pooled normal metrics (docs/SPEC.md §5.9); angles in radians, ``under_*`` in percent."""

    rmse_rad: float
    mae_rad: float
    under_11_25: float
    under_22_5: float
    under_30: float
    n_pixels: int

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class NormalAccumulator:
    """Pools normal angle errors over frames: ``add(pred, gt, mask)``, ``result()``.

    Scored pixels: inside ``mask`` where the ground-truth normal is finite and non-zero. Both
    vectors are normalised; theta = atan2(|p x g|, p . g). A predicted normal that is zero or
    not finite on a scored pixel counts as theta = pi / 2 (no information), failing every
    threshold.
    """

    THRESHOLDS_DEG = (11.25, 22.5, 30.0)

    def __init__(self) -> None:
        self._n = 0
        self._sq = 0.0
        self._sum = 0.0
        self._under = [0, 0, 0]

    def add(self, pred: Any, gt: Any, mask: Any) -> None:
        """Accumulate one frame; ``pred`` and ``gt`` (H, W, 3), ``mask`` (H, W) bool."""
        gt = np.asarray(gt, dtype=np.float64)
        if gt.ndim != 3 or gt.shape[2] != 3:
            raise InputError("gt", f"expected an (H, W, 3) normal map, got shape {gt.shape}")
        pred = np.asarray(pred, dtype=np.float64)
        if pred.shape != gt.shape:
            raise InputError("pred", f"expected shape {gt.shape} (that of gt), got {pred.shape}")
        m = _mask_of(mask, gt.shape[:2], "mask")
        g_norm = np.linalg.norm(gt, axis=2)
        scored = m & np.isfinite(g_norm) & (g_norm > 0)
        g = gt[scored] / g_norm[scored][:, None]
        p = pred[scored]
        p_norm = np.linalg.norm(p, axis=1)
        p_ok = np.isfinite(p_norm) & (p_norm > 0)
        theta = np.full(g.shape[0], math.pi / 2)
        pu = p[p_ok] / p_norm[p_ok][:, None]
        gv = g[p_ok]
        theta[p_ok] = np.arctan2(np.linalg.norm(np.cross(pu, gv), axis=1), np.sum(pu * gv, axis=1))
        self._n += theta.size
        self._sq += float(np.sum(theta**2))
        self._sum += float(np.sum(theta))
        for i, thr in enumerate(self.THRESHOLDS_DEG):
            self._under[i] += int(np.count_nonzero(theta < math.radians(thr)))

    def merge(self, other: NormalAccumulator) -> None:
        """Add the pixels pooled by ``other``."""
        self._n += other._n
        self._sq += other._sq
        self._sum += other._sum
        self._under = [a + b for a, b in zip(self._under, other._under, strict=True)]

    def state(self) -> dict[str, Any]:
        """The pooled sums, JSON-ready; ``from_state`` restores them."""
        return {"n": self._n, "sq": self._sq, "sum": self._sum, "under": list(self._under)}

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> NormalAccumulator:
        acc = cls()
        acc._n, acc._sq, acc._sum = int(state["n"]), float(state["sq"]), float(state["sum"])
        acc._under = [int(v) for v in state["under"]]
        return acc

    def result(self) -> NormalMetrics:
        if self._n == 0:
            nan = math.nan
            return NormalMetrics(nan, nan, nan, nan, nan, 0)
        n = self._n
        return NormalMetrics(math.sqrt(self._sq / n), self._sum / n, *(100.0 * c / n for c in self._under), n)
