"""Algorithm 1 (tactile variation detection) and the calibration of R and eta, for one sensor.

This is the one implementation shared by the haptics service (Algorithm 2) and the autonomy service
(Algorithm 3): the autonomy uses it with its slippage reference image instead of the background.

Exact integer arithmetic, no float64 temporaries. The reference image R is the mean of N frames; we
keep it as the integer *sum* ``Rsum`` of the N frames, so that

    Dbar = mean_c |T_c - R_c| / 255 = sum_c |N*T_c - Rsum_c| / (3 * 255 * N)

is an integer ``S`` over a constant (N <= 85 keeps S below 2**16), and ``Dbar >= eta`` becomes the
comparison ``S >= thr`` with ``thr`` derived from eta once. The integers are held in float32, which
represents every integer below 2**24 exactly: the result is the integer result, bit for bit, and
OpenCV's vectorised float paths do the per-pixel channel sum (``cv2.transform``) several times
faster than any integer path it offers. :mod:`t2h.services.tactile.reference` is the
straightforward float implementation the tests compare against (same p, bit for bit).

``compat="authors-code"`` reproduces the authors' public code: the reference is the per-pixel mean
truncated to uint8 (their reference image is an 8-bit image), darker-than-reference pixels are
weighted x0.7 (exact as 10*brighter + 7*darker), and a variation ratio under 0.01 % is set to 0.
See docs/algorithms.md for every difference.

Threads: the kernel is a handful of passes over one image; splitting them over OpenCV's thread
pool costs more CPU in hand-offs than it saves on this size (the services call
:func:`set_opencv_threads` with their ``opencv_threads`` setting, 1 by default).
"""
from __future__ import annotations

import collections
import math
from typing import Literal

import cv2
import numpy as np

Compat = Literal["paper", "authors-code"]
MAX_N = 85
#: Size of the kernel's float intermediate per row strip [bytes]: small enough to stay in the L2 cache.
STRIP_BYTES = 256 * 1024


def set_opencv_threads(n: int) -> None:
    """OpenCV's worker threads for this process (0: OpenCV's default pool, one per core)."""
    cv2.setNumThreads(int(n) if n > 0 else -1)


def _frame_view(frame: np.ndarray) -> np.ndarray:
    if frame.dtype != np.uint8 or frame.ndim not in (2, 3):
        raise ValueError(f"tactile frame must be uint8 HxW or HxWxC, got {frame.dtype} {frame.shape}")
    return frame if frame.ndim == 3 else frame[:, :, None]


class ReferenceAccumulator:
    """Sum of N frames (the reference image R = sum / N, kept exact as an integer sum)."""

    def __init__(self, n: int):
        if not 1 <= n <= MAX_N:
            raise ValueError(f"reference frame count N must be in 1..{MAX_N}")
        self.n = n
        self.count = 0
        self.sum: np.ndarray | None = None

    def add(self, frame: np.ndarray) -> bool:
        """Add one frame; True once N frames are in."""
        f = _frame_view(frame)
        if self.sum is None:
            self.sum = np.zeros(f.shape, np.uint16)
        elif self.sum.shape != f.shape:
            raise ValueError(f"frame shape changed during reference: {self.sum.shape} -> {f.shape}")
        if self.count < self.n:
            cv2.add(self.sum, f, dst=self.sum, dtype=cv2.CV_16U)
            self.count += 1
        return self.count >= self.n

    @property
    def done(self) -> bool:
        return self.count >= self.n


class VariationDetector:
    """Algorithm 1 for one sensor: R, eta and the last c binary images ``B``."""

    def __init__(self, c: int = 2, compat: Compat = "paper"):
        if c < 1:
            raise ValueError("c must be >= 1")
        self.c = c
        self.compat = compat
        self.n = 0
        self.rsum: np.ndarray | None = None
        self.eta: float | None = None
        self._thr = 0
        self._history: collections.deque[np.ndarray] = collections.deque(maxlen=max(c - 1, 0) or None)
        self._bufs: dict[str, np.ndarray] = {}
        self._ring: list[np.ndarray] = []  # the c binary images, written in turn
        self._ring_i = 0

    # ---- state ------------------------------------------------------------------------------
    def set_reference(self, acc: ReferenceAccumulator) -> None:
        if not acc.done or acc.sum is None:
            raise ValueError("reference accumulator is not complete")
        h, w, ch = acc.sum.shape
        if self.compat == "authors-code":
            # Their reference image is 8-bit: the mean truncated (not rounded) to uint8. From here on
            # R itself is the reference, i.e. N = 1.
            self.n = 1
            self.rsum = (acc.sum // acc.n).astype(np.uint8)
            self._ref8 = self.rsum.reshape(h, w * ch)
        else:
            self.n = acc.n
            self.rsum = acc.sum.copy()
            self._ref32 = self.rsum.reshape(h, w * ch).astype(np.float32)
        self._ones = np.ones((1, ch), np.float32)
        self._bufs.clear()
        self._history.clear()
        if self.eta is not None:
            self.set_eta(self.eta)

    def set_eta(self, eta: float) -> None:
        if not 0.0 <= eta <= 1.0 or math.isnan(eta):
            raise ValueError("eta must be in [0, 1]")
        self.eta = float(eta)
        if self.rsum is not None:
            self._thr = self._threshold(eta)

    @property
    def ready(self) -> bool:
        return self.rsum is not None and self.eta is not None

    def reset_history(self) -> None:
        self._history.clear()

    def _scale(self) -> int:
        """Denominator turning the integer sum S into Dbar: Dbar = S / scale."""
        ch = self.rsum.shape[2]
        return ch * 255 * self.n * (10 if self.compat == "authors-code" else 1)

    def _threshold(self, eta: float) -> int:
        """Smallest integer S with S / scale >= eta, using the same float comparison as the reference."""
        scale = self._scale()
        t = max(0, math.ceil(eta * scale))
        while t > 0 and (t - 1) / scale >= eta:
            t -= 1
        while t / scale < eta:
            t += 1
        return t

    # ---- kernel -----------------------------------------------------------------------------
    def _buf(self, name: str, shape: tuple, dtype=np.float32) -> np.ndarray:
        b = self._bufs.get(name)
        if b is None or b.shape != shape:
            b = self._bufs[name] = np.empty(shape, dtype)
        return b

    def _kernel(self, frame: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
        """Row strip by row strip (the float intermediate stays in the L2 cache: a VGA frame's whole
        intermediate would be 3.7 MB): S, then either S into the full S image (``mask`` None) or
        B = S >= thr into ``mask`` (HxW uint8), so S itself never leaves the cache."""
        if self.rsum is None:
            raise RuntimeError("no reference image")
        f = _frame_view(frame)
        if f.shape != self.rsum.shape:
            raise ValueError(f"frame shape {f.shape} does not match the reference {self.rsum.shape}")
        h, w, ch = f.shape
        rows = max(1, min(h, STRIP_BYTES // (w * ch * 4)))
        d_full = self._buf("d", (rows, w * ch))
        s_full = self._buf("s", (h, w)) if mask is None else None
        s_strip = self._buf("ss", (rows, w)) if mask is not None and ch > 1 else None
        thr = float(self._thr)
        flat = f.reshape(h, w * ch)
        for y0 in range(0, h, rows):
            y1 = min(h, y0 + rows)
            d = d_full[: y1 - y0]
            if self.compat == "authors-code":
                # 10*max(T-R, 0) + 7*max(R-T, 0) per channel: saturating uint8 differences, weighted in float
                r = self._ref8[y0:y1]
                cv2.addWeighted(cv2.subtract(flat[y0:y1], r), 10.0, cv2.subtract(r, flat[y0:y1]), 7.0, 0.0,
                                dst=d, dtype=cv2.CV_32F)
            else:
                cv2.multiply(flat[y0:y1], self.n, dst=d, dtype=cv2.CV_32F)  # N*T
                cv2.absdiff(d, self._ref32[y0:y1], dst=d)  # |N*T - Rsum|
            if ch == 1:
                sd = d
            else:
                sd = s_full[y0:y1] if s_full is not None else s_strip[: y1 - y0]
                cv2.transform(d.reshape(y1 - y0, w, ch), self._ones, dst=sd)  # sum over the channels
            if s_full is not None:
                if ch == 1:
                    s_full[y0:y1] = d
            else:
                cv2.compare(sd, thr, cv2.CMP_GE, dst=mask[y0:y1])
        return s_full if mask is None else mask

    def diff_sum(self, frame: np.ndarray) -> np.ndarray:
        """Image S (HxW, float32 holding exact integers) with Dbar = S / scale."""
        return self._kernel(frame, None)

    def max_dbar(self, frame: np.ndarray) -> float:
        """max over pixels of Dbar (used to tune eta)."""
        s = self.diff_sum(frame)
        return float(cv2.minMaxLoc(s)[1]) / self._scale()

    def binary(self, frame: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """B: uint8 mask, 255 where Dbar >= eta (into ``out`` if given)."""
        if self.eta is None:
            raise RuntimeError("no noise threshold")
        f = _frame_view(frame)
        return self._kernel(f, np.empty(f.shape[:2], np.uint8) if out is None else out)

    def step(self, frame: np.ndarray) -> float:
        """Algorithm 1: p (fraction of pixels that changed in the last c frames); updates the history."""
        f = _frame_view(frame)
        # c mask buffers in turn: the one written now is never one of the c - 1 in the history
        ring = self._ring
        if not ring or ring[0].shape != f.shape[:2]:
            ring = self._ring = [np.empty(f.shape[:2], np.uint8) for _ in range(self.c)]
            self._ring_i = 0
            self._history.clear()
        b = self.binary(f, ring[self._ring_i])
        self._ring_i = (self._ring_i + 1) % self.c
        v = b
        for prev in self._history:
            v = cv2.bitwise_and(v, prev)
        count = cv2.countNonZero(v)
        if self.c > 1:
            self._history.append(b)
        p = count / v.size
        if self.compat == "authors-code" and p * 100.0 < 0.01:
            p = 0.0  # the authors' code zeroes p under 0.01 percent
        return p


class Calibration:
    """Reference image from N frames, then eta = mean over K frames of max(Dbar) (Section IV-A).

    The K frames follow the N reference frames (as in the authors' code: the reference must exist
    before a difference can be taken). ``compat="authors-code"`` uses N+1 and K+1 frames like it.
    """

    def __init__(self, n: int = 10, k: int = 100, c: int = 2, compat: Compat = "paper"):
        if k < 1:
            raise ValueError("K must be >= 1")
        if compat == "authors-code":
            n, k = n + 1, k + 1
        self.n, self.k = n, k
        self.acc = ReferenceAccumulator(n)
        self.detector = VariationDetector(c=c, compat=compat)
        self._max_sum = 0.0
        self._k_seen = 0

    @property
    def total(self) -> int:
        return self.n + self.k

    @property
    def frames(self) -> int:
        return self.acc.count + self._k_seen

    @property
    def progress(self) -> float:
        return self.frames / self.total

    @property
    def done(self) -> bool:
        return self._k_seen >= self.k

    def add(self, frame: np.ndarray) -> bool:
        """Feed one frame; True when calibration is complete (``detector`` is then ready)."""
        if self.done:
            return True
        if not self.acc.done:
            if self.acc.add(frame):
                self.detector.set_reference(self.acc)
            return False
        self._max_sum += self.detector.max_dbar(frame)
        self._k_seen += 1
        if self.done:
            self.detector.set_eta(min(1.0, self._max_sum / self.k))
            return True
        return False


def feedback_amplitude(p: float, alpha: float = 1000.0) -> float:
    """Algorithm 2, line 7: f = log10(1 + alpha p) / log10(1 + alpha), p in [0, 1]."""
    if alpha <= 0:
        raise ValueError("alpha must be > 0")
    p = min(1.0, max(0.0, p))
    return math.log10(1.0 + alpha * p) / math.log10(1.0 + alpha)


def authors_amplitude(p_values: list[float]) -> float:
    """The authors' code: log_100(1 + (p1 + p2)/200) with p in percent, i.e. in [0, log_100(2)]."""
    if not p_values:
        return 0.0
    mean_fraction = sum(p_values) / len(p_values)  # (p1 + p2)/200 with percent == mean fraction
    return math.log(1.0 + min(1.0, max(0.0, mean_fraction)), 100.0)
