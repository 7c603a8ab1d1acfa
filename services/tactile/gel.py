"""The simulated DIGIT gel: renders DIGIT-like tactile images of a contact state (pure: no timing, no Zenoh).

Shared by the ``sim`` sensor driver (which publishes its frames), the benchmarks and the tests.

The image model, briefly:
- background: the gel lit by three coloured LEDs from three sides (smooth colour gradients), a
  static low-frequency texture of the elastomer, and per-frame sensor noise (a seeded bank of
  noise fields drawn in random order, never the same twice in a row);
- contact: an object of curvature radius r pressed to depth d deforms the gel with the height map
  ``h = max(0, d - rho^2 / 2r)`` (sphere), its 1-D analogue (cylinder) or a flat face with soft
  edges (box). The LEDs light the deformation's slopes: each channel changes with the slope along
  its LED's direction, plus a general brightening with depth. Contact area and intensity therefore
  both grow with depth;
- slip: the imprint is drawn shifted by ``shift_m`` (the object moving in the fingers).

Deterministic with a seed (the noise sequence and texture).
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from t2h.schemas.messages import SimContact

#: Physical size of a DIGIT's sensing surface that the image covers, per pixel at QVGA width 320.
GEL_WIDTH_M = 0.0192


class SimGel:
    """Renders frames; pure (no timing, no Zenoh), so tests and benchmarks can use it directly."""

    def __init__(self, width: int = 320, height: int = 240, seed: int = 0, noise_sigma: float = 2.0,
                 bank_size: int = 24, gain: float = 1.0):
        self.width, self.height = width, height
        self.rng = np.random.default_rng(seed)
        self.px_per_m = width / GEL_WIDTH_M
        self.gain = gain
        self.background = self._background()
        noise = self.rng.normal(0.0, noise_sigma, (bank_size, height, width, 3))
        base = self.background.astype(np.float32)
        self.bank = [np.clip(base + n, 0, 255).astype(np.uint8) for n in noise.astype(np.float32)]
        self._last = -1

    def _background(self) -> np.ndarray:
        h, w = self.height, self.width
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        xn, yn = x / (w - 1), y / (h - 1)
        # B from the left, G from the bottom, R from the right: the DIGIT's three LEDs.
        b = 120 + 70 * np.exp(-((xn - 0.0) ** 2) / 0.35) + 10 * yn
        g = 105 + 70 * np.exp(-((yn - 1.0) ** 2) / 0.35)
        r = 95 + 75 * np.exp(-((xn - 1.0) ** 2) / 0.35)
        img = np.stack([b, g, r], axis=2)
        vignette = 1.0 - 0.18 * ((xn - 0.5) ** 2 + (yn - 0.5) ** 2) * 2
        img *= vignette[:, :, None]
        texture = self.rng.normal(0.0, 1.0, (h // 8 + 1, w // 8 + 1)).astype(np.float32)
        texture = cv2.resize(texture, (w, h), interpolation=cv2.INTER_CUBIC)
        texture = cv2.GaussianBlur(texture, (0, 0), 3)
        img += 6.0 * texture[:, :, None]
        return np.clip(img, 0, 255).astype(np.uint8)

    def _noisy(self) -> np.ndarray:
        n = len(self.bank)
        if n == 1:
            idx = 0
        else:
            idx = int(self.rng.integers(0, n - 1))
            if idx >= self._last:
                idx += 1  # never the same noise field twice in a row: a real sensor never repeats
        self._last = idx
        return self.bank[idx]

    def height_map(self, contact: SimContact) -> tuple[np.ndarray, int, int] | None:
        """Gel deformation [px of depth-equivalent] in its bounding box, with the box's origin."""
        d_px = contact.depth_m * self.px_per_m
        if d_px <= 1e-3:
            return None
        r_px = max(contact.radius_m * self.px_per_m, 1.0)
        a_px = math.sqrt(2 * r_px * d_px)  # contact radius of a sphere pressed to depth d
        cx = self.width / 2 + contact.shift_m[0] * self.px_per_m
        cy = self.height / 2 + contact.shift_m[1] * self.px_per_m
        if contact.shape == "sphere":
            hx = hy = a_px
        elif contact.shape == "cylinder":  # axis along x, across the finger
            hx, hy = self.width * 0.45, a_px
        else:  # box: a flat face, size given by the radius
            hx = hy = min(r_px, self.width * 0.45)
        pad = 4
        x0, x1 = int(max(0, cx - hx - pad)), int(min(self.width, cx + hx + pad + 1))
        y0, y1 = int(max(0, cy - hy - pad)), int(min(self.height, cy + hy + pad + 1))
        if x1 - x0 < 2 or y1 - y0 < 2:  # off the gel (or a 1-px sliver at its edge: nothing to shade)
            return None
        y, x = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        dx, dy = x - cx, y - cy
        if contact.shape == "sphere":
            h = d_px - (dx * dx + dy * dy) / (2 * r_px)
        elif contact.shape == "cylinder":
            h = d_px - (dy * dy) / (2 * r_px)
            h -= np.maximum(0, np.abs(dx) - hx + 6) ** 2 / 6.0  # rounded ends
        else:
            edge = np.maximum(np.abs(dx) - hx, np.abs(dy) - hy)
            h = d_px - np.maximum(edge + 3, 0) ** 2 / 3.0
        return np.maximum(h, 0.0), x0, y0

    def render(self, contact: SimContact | None) -> np.ndarray:
        frame = self._noisy()
        if contact is None:
            return frame.copy()
        hm = self.height_map(contact)
        if hm is None:
            return frame.copy()
        h, x0, y0 = hm
        out = frame.copy()
        gy, gx = np.gradient(h)
        # LED directions (B from the left, G from below, R from the right) light the slopes.
        k = 40.0 * self.gain
        glow = 38.0 * self.gain * (1.0 - np.exp(-h / 4.0))  # general brightening, saturating with depth
        delta = np.stack([-k * gx + glow, k * gy + glow, k * gx + glow], axis=2)
        roi = out[y0:y0 + h.shape[0], x0:x0 + h.shape[1]].astype(np.float32)
        out[y0:y0 + h.shape[0], x0:x0 + h.shape[1]] = np.clip(roi + delta, 0, 255).astype(np.uint8)
        return out
