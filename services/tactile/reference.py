"""A straightforward float implementation of Algorithms 1 and 2, written from the paper's text.

Slow on purpose (float64 everywhere, one obvious numpy step per line of the paper). It is the
yardstick: the benchmark measures the vectorised kernel against it in the same run, and the tests
check that both give the same p and f.
"""
from __future__ import annotations

import math

import numpy as np


def reference_image(frames: list[np.ndarray], compat: str = "paper") -> np.ndarray:
    """R: the simple average of N frames (the authors' code: that average truncated to uint8)."""
    mean = np.mean(np.stack([f.astype(np.float64) for f in frames]), axis=0)
    if compat == "authors-code":
        return mean.astype(np.uint8).astype(np.float64)  # their reference is an 8-bit image
    return mean


def dbar(frame: np.ndarray, ref: np.ndarray, compat: str = "paper") -> np.ndarray:
    """Lines 1-2 of Algorithm 1: channel average of |T - R|, normalised to [0, 1]."""
    t = frame.astype(np.float64)
    if t.ndim == 2:
        t = t[:, :, None]
    r = ref if ref.ndim == 3 else ref[:, :, None]
    if compat == "authors-code":
        d = (t - r) / 255.0
        d = np.where(d < 0, d * 0.7, d)  # darker pixels count x0.7
        # integer-exact version of the same: sum_c w_c |N T - Rsum| / (3 * 255 * N * 10) with w = 10 | 7
        return np.abs(d).sum(axis=2) / t.shape[2]
    return np.abs(t - r).sum(axis=2) / (t.shape[2] * 255.0)


def noise_threshold(frames: list[np.ndarray], ref: np.ndarray, compat: str = "paper") -> float:
    """eta = (1/K) sum_i max(Dbar_i)."""
    return float(np.mean([dbar(f, ref, compat).max() for f in frames]))


def variation_ratio(frame: np.ndarray, history: list[np.ndarray], ref: np.ndarray, eta: float,
                    compat: str = "paper") -> tuple[float, np.ndarray]:
    """Algorithm 1: returns p and the binary image B of this frame."""
    b = (dbar(frame, ref, compat) >= eta).astype(np.float64)
    v = b.copy()
    for prev in history:
        v = v * prev  # Hadamard product
    p = float(v.sum()) / v.size
    if compat == "authors-code" and p * 100 < 0.01:
        p = 0.0
    return p, b


def amplitude(p: float, alpha: float = 1000.0) -> float:
    return math.log10(1 + alpha * p) / math.log10(1 + alpha)


class ReferenceT2H:
    """Algorithm 2 for any number of sensors, float all the way."""

    def __init__(self, refs: list[np.ndarray], etas: list[float], c: int = 2, alpha: float = 1000.0,
                 compat: str = "paper"):
        self.refs, self.etas, self.c, self.alpha, self.compat = refs, etas, c, alpha, compat
        self.lists: list[list[np.ndarray]] = [[] for _ in refs]

    def step(self, frames: list[np.ndarray]) -> tuple[list[float], float]:
        ps = []
        for s, frame in enumerate(frames):
            p, b = variation_ratio(frame, self.lists[s], self.refs[s], self.etas[s], self.compat)
            ps.append(p)
            self.lists[s] = (self.lists[s] + [b])[-(self.c - 1):] if self.c > 1 else []
        if self.compat == "authors-code":
            f = math.log(1 + sum(ps) / len(ps), 100)
        else:
            f = amplitude(sum(ps) / len(ps), self.alpha)
        return ps, f
