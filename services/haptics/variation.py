"""Variation images for live views: Algorithm 1's binary image B of a sensor's latest frame, published
on ``tactile/<sensor>/variation`` at most ``variation_rate_hz``, and only while some subscriber matches
(Zenoh's matching status), so the edge box computes nothing while nobody looks.

B is the frame's own binary image (255 where the difference to the reference image reaches eta), not
the product V of the last c images: it is computed again here from the calibrated detector, which
leaves the detector's state (its history of binary images) untouched.
"""
from __future__ import annotations

import numpy as np

from t2h.schemas import keys
from t2h.schemas.messages import VariationImage


class VariationImages:
    """One matching-status-driven publisher per sensor, rate-limited on the service's monotonic ns."""

    def __init__(self, service, sensors: list[str], rate_hz: float):
        self.service = service
        self.period_ns = round(1e9 / rate_hz) if rate_hz > 0 else None
        self.outs = {s: service.publisher(keys.tactile_variation(service.robot, s), keys.IMAGES)
                     for s in sensors} if self.period_ns else {}
        self._last_ns: dict[str, int] = {}
        self.published = 0

    def offer(self, sensor_id: str, track, image: np.ndarray, stamp_ns: int, now_ns: int) -> bool:
        """The frame ``track`` (the logic's :class:`SensorTrack`) just processed; published if due and
        watched. True if it was published."""
        detector, p = track.detector, track.p
        out = self.outs.get(sensor_id)
        if out is None or detector is None or not detector.ready:
            return False
        last = self._last_ns.get(sensor_id)
        if last is not None and now_ns - last < self.period_ns:
            return False
        if not out.matching():
            return False
        self._last_ns[sensor_id] = now_ns
        b = detector.binary(image)
        h, w = b.shape[:2]
        out.put(VariationImage(header=out.header(stamp_ns), sensor_id=sensor_id, height=h, width=w,
                               p=min(1.0, max(0.0, p)), data=np.ascontiguousarray(b).tobytes()))
        self.published += 1
        return True
