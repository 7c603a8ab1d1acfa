"""The haptics service's variation images for live views (services/haptics/variation.py): published
only while a subscriber matches, at most ``variation_rate_hz`` (on the logic's monotonic ns), and
they are exactly Algorithm 1's binary image B of the frame, from the calibrated detector, whose own
state is left untouched (the feedback does not change because someone looks)."""
from __future__ import annotations

import numpy as np

from t2h.schemas.messages import Header, SimContact
from t2h.services.haptics.variation import VariationImages
from t2h.services.tactile.detector import Calibration
from t2h.services.tactile.gel import SimGel


class FakeOutput:
    def __init__(self):
        self.matched = False
        self.sent = []
        self.seq = 0

    def matching(self) -> bool:
        return self.matched

    def header(self, stamp_ns):
        self.seq += 1
        return Header(seq=self.seq - 1, stamp_ns=stamp_ns, source="haptics")

    def put(self, msg) -> None:
        self.sent.append(msg)


class FakeService:
    robot = "panda"

    def __init__(self):
        self.outs = {}

    def publisher(self, key, qos):
        return self.outs.setdefault(key, FakeOutput())


class Track:
    def __init__(self, detector, p=0.0):
        self.detector, self.p = detector, p


def calibrated(gel):
    cal = Calibration(n=5, k=5)
    while not cal.add(gel.render(None)):
        pass
    return cal.detector


def test_only_while_watched_at_most_the_rate_and_exactly_b():
    gel = SimGel(64, 48, seed=3)
    det = calibrated(gel)
    svc = FakeService()
    var = VariationImages(svc, ["left"], rate_hz=5.0)
    out = next(iter(svc.outs.values()))
    press = SimContact(header=Header(seq=0, stamp_ns=0, source="w"), sensor_id="left", depth_m=0.001, radius_m=0.01)
    img = gel.render(press)
    t = 1_000_000_000
    assert not var.offer("left", Track(det, 0.2), img, 7, t)  # nobody subscribed: nothing computed
    out.matched = True
    assert var.offer("left", Track(det, 0.2), img, 7, t)
    assert not var.offer("left", Track(det, 0.2), img, 8, t + 199_999_999)  # within 1/5 s
    assert var.offer("left", Track(det, 0.2), img, 9, t + 200_000_000)
    msg = out.sent[0]
    assert (msg.header.stamp_ns, msg.width, msg.height, msg.p) == (7, 64, 48, 0.2)
    b = np.frombuffer(msg.data, np.uint8).reshape(48, 64)
    assert np.array_equal(b, det.binary(img)[:, :]) and set(np.unique(b)) <= {0, 255} and b.any()


def test_the_detector_gives_the_same_p_whether_watched_or_not():
    gel_a, gel_b = SimGel(64, 48, seed=4), SimGel(64, 48, seed=4)
    det_a, det_b = calibrated(gel_a), calibrated(gel_b)
    svc = FakeService()
    var = VariationImages(svc, ["left"], rate_hz=60.0)
    next(iter(svc.outs.values())).matched = True
    press = SimContact(header=Header(seq=0, stamp_ns=0, source="w"), sensor_id="left", depth_m=0.0008, radius_m=0.01)
    for i in range(10):
        fa, fb = gel_a.render(press), gel_b.render(press)
        pa = det_a.step(fa)
        var.offer("left", Track(det_a, pa), fa, i, i * 100_000_000)
        assert pa == det_b.step(fb)
    assert var.published == 10


def test_rate_zero_declares_nothing():
    svc = FakeService()
    var = VariationImages(svc, ["left", "right"], rate_hz=0.0)
    assert not svc.outs and not var.offer("left", Track(None), np.zeros((2, 2, 3), np.uint8), 0, 0)
