"""``compat = "authors-code"`` against a model of the authors' ROS node, on the same frames.

The model below is written from the facts in shared/notes/original-system.md (section 1), in
plain float64 like their Python node: two camera callbacks on 640x480 frames cropped to columns
[100:]; on calibration the reference is the mean of the first N+1 frames *truncated to uint8*
and eta the mean over the next K+1 frames of max(diff); diff = (T - R)/255 + 0.5, values under 0.5
shrunk (d - 0.5)*0.7 + 0.5, then the channel mean of |d - 0.5|; binary = diff >= eta; the product
of the last c binary images; p in percent, under 0.01 set to 0; and each callback *first*
publishes log_100(1 + (p1 + p2)/200) from the p values it has, then processes its frame. (Their
node thresholds sensor 2 with sensor 1's eta; each sensor has its own eta in the model and here,
see docs/algorithms.md.)

Ours is the documented set-up of the mode: the sensor service's crop (``crop_left_px = 100`` on
VGA frames) and the haptics logic with ``compat = "authors-code"``, fed the frames in the same
callback order. The published amplitudes must agree to 1e-6.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from t2h.schemas.messages import Header, SimContact
from t2h.services.haptics.config import HapticsConfig
from t2h.services.haptics.logic import HapticsLogic
from t2h.services.sensor.logic import crop_left
from t2h.services.tactile.gel import SimGel

from .util import FakeClock

SENSORS = ("left", "right")
CROP = 100
PERIOD_NS = 33_333_333  # VGA at 30 fps


class AuthorsNode:
    """The authors' node for two sensors (see the module docstring)."""

    def __init__(self, n: int, k: int, c: int = 2):
        self.n, self.k, self.c = n + 1, k + 1, c  # their loops take N+1 and K+1 frames
        self.cal: dict[str, list[np.ndarray]] = {s: [] for s in SENSORS}
        self.ref: dict[str, np.ndarray] = {}
        self.eta: dict[str, float] = {}
        self.maxima: dict[str, list[float]] = {s: [] for s in SENSORS}
        self.hist: dict[str, list[np.ndarray]] = {s: [] for s in SENSORS}
        self.p = {s: 0.0 for s in SENSORS}  # percent

    @staticmethod
    def diff(frame: np.ndarray, ref: np.ndarray) -> np.ndarray:
        d = (frame[:, 100:].astype(np.float64) - ref) / 255.0 + 0.5
        d = np.where(d < 0.5, (d - 0.5) * 0.7 + 0.5, d)
        return np.abs(d - 0.5).mean(axis=2)

    def callback(self, s: str, frame: np.ndarray) -> float | None:
        """One camera frame (full 640x480); returns the amplitude published first (None while calibrating)."""
        if s not in self.eta:
            if len(self.cal[s]) < self.n:
                self.cal[s].append(frame[:, 100:].astype(np.float64))
                if len(self.cal[s]) == self.n:
                    self.ref[s] = np.mean(self.cal[s], axis=0).astype(np.uint8).astype(np.float64)
            else:
                self.maxima[s].append(float(self.diff(frame, self.ref[s]).max()))
                if len(self.maxima[s]) == self.k:
                    self.eta[s] = float(np.mean(self.maxima[s]))
            return None
        published = math.log(1 + (self.p["left"] + self.p["right"]) / 200, 100)
        b = (self.diff(frame, self.ref[s]) >= self.eta[s]).astype(np.float64)
        v = b
        for prev in self.hist[s]:
            v = v * prev
        self.hist[s] = (self.hist[s] + [b])[-(self.c - 1):]
        p = 100.0 * v.mean()
        self.p[s] = 0.0 if p < 0.01 else p
        return published


def test_authors_code_reproduces_the_authors_node_to_1e6():
    n, k = 5, 10  # N and K as configured (their code takes N+1 and K+1 frames); small to keep the test short
    node = AuthorsNode(n, k)
    logic = HapticsLogic(HapticsConfig(compat="authors-code", n_reference=n, k_noise=k))
    clock = FakeClock()
    gels = {s: SimGel(640, 480, seed=i) for i, s in enumerate(SENSORS)}
    h = Header(seq=0, stamp_ns=0, source="test")
    logic.calibrator.start([], "test", clock())
    ours: list[float] = []
    theirs: list[float] = []
    stamp = 1_700_000_000_000_000_000
    for i in range(n + 1 + k + 1 + 14):
        depth = 0.0 if i < n + k + 2 else 0.0006 + 0.0001 * (i % 5)  # pressed after calibration, varying
        clock.advance_ns(PERIOD_NS)
        stamp += PERIOD_NS
        for s in SENSORS:  # their two callbacks, one after the other
            contact = SimContact(header=h, sensor_id=s, depth_m=depth, radius_m=0.008) if depth else None
            frame = gels[s].render(contact)
            f_theirs = node.callback(s, frame)
            out = logic.receive(s, crop_left(frame, CROP), stamp, clock())
            if f_theirs is not None:
                theirs.append(f_theirs)
                ours.append(out.publish[0].feedback.amplitude)
        logic.calibrator.step(clock())
    assert logic.calibrator.state == "calibrated"
    assert len(ours) == len(theirs) == 28
    assert max(theirs) > 0.02, "the press must be felt in the comparison"  # their amplitude is in [0, 0.15]
    err = np.abs(np.array(ours) - np.array(theirs))
    assert err.max() <= 1e-6, err
    # the eta of each sensor is theirs too (their truncated reference), to float precision
    for s in SENSORS:
        assert logic.tracks[s].eta == pytest.approx(node.eta[s], abs=1e-12)
