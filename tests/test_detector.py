"""Algorithms 1 and 2 on synthetic images: the vectorised kernel against the paper and the float reference."""
from __future__ import annotations

import math

import numpy as np
import pytest

from t2h.services.tactile import reference as ref
from t2h.services.tactile.detector import (
    Calibration,
    ReferenceAccumulator,
    VariationDetector,
    authors_amplitude,
    feedback_amplitude,
)

H, W = 60, 80


def gel(rng, sigma=3.0, base=None):
    base = np.full((H, W, 3), 120, np.uint8) if base is None else base
    noise = rng.normal(0, sigma, base.shape)
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def press(img, x0, y0, x1, y1, delta):
    out = img.astype(np.int16)
    out[y0:y1, x0:x1] += delta
    return np.clip(out, 0, 255).astype(np.uint8)


def calibrated(rng, n=10, k=100, c=2, compat="paper", sigma=3.0):
    cal = Calibration(n, k, c, compat)
    frames = []
    while True:
        f = gel(rng, sigma)
        frames.append(f)
        if cal.add(f):
            return cal.detector, frames[: cal.n], frames[cal.n:]


# ---- f = log10(1 + alpha p) / log10(1 + alpha) ------------------------------------------------
@pytest.mark.parametrize("p, alpha, want", [
    (0.0, 1000, 0.0),
    (1.0, 1000, 1.0),
    (0.01, 1000, math.log10(11) / math.log10(1001)),  # 0.34699...
    (0.1, 1000, math.log10(101) / math.log10(1001)),
    (0.5, 10, math.log10(6) / math.log10(11)),
    (2.0, 1000, 1.0),   # clamped
    (-1.0, 1000, 0.0),  # clamped
])
def test_amplitude_at_known_p(p, alpha, want):
    assert feedback_amplitude(p, alpha) == pytest.approx(want, abs=1e-12)


def test_amplitude_known_value_and_monotone():
    assert feedback_amplitude(0.01) == pytest.approx(0.34710, abs=1e-4)
    ps = np.linspace(0, 1, 101)
    fs = [feedback_amplitude(p) for p in ps]
    assert all(b > a for a, b in zip(fs, fs[1:]))
    # larger alpha: steeper at small p
    assert feedback_amplitude(0.01, 10000) > feedback_amplitude(0.01, 1000) > feedback_amplitude(0.01, 10)


def test_authors_amplitude():
    assert authors_amplitude([0.0, 0.0]) == 0.0
    assert authors_amplitude([1.0, 1.0]) == pytest.approx(math.log(2, 100))  # 0.1505
    assert authors_amplitude([0.2, 0.0]) == pytest.approx(math.log(1.1, 100))
    assert authors_amplitude([]) == 0.0


# ---- R and eta --------------------------------------------------------------------------------
def test_reference_is_mean_of_n_frames_exactly():
    frames = [np.full((H, W, 3), v, np.uint8) for v in (10, 11, 11, 12)]
    acc = ReferenceAccumulator(4)
    for f in frames:
        done = acc.add(f)
    assert done and acc.count == 4
    assert np.array_equal(acc.sum, np.full((H, W, 3), 44, np.uint16))  # R = 44 / 4 = 11
    assert acc.add(frames[0]) and acc.count == 4  # extra frames are ignored
    assert np.array_equal(acc.sum, np.full((H, W, 3), 44, np.uint16))


def test_eta_from_known_frames():
    # Reference = 100 everywhere; each of the K frames has one pixel off by (d, d, d): max Dbar = d/255.
    cal = Calibration(n=2, k=4)
    for _ in range(2):
        cal.add(np.full((H, W, 3), 100, np.uint8))
    for d in (3, 6, 9, 12):
        f = np.full((H, W, 3), 100, np.uint8)
        f[5, 7] = 100 + d
        done = cal.add(f)
    assert done
    assert cal.detector.eta == pytest.approx(np.mean([3, 6, 9, 12]) / 255.0)


def test_eta_matches_float_reference():
    rng = np.random.default_rng(7)
    det, ref_frames, noise_frames = calibrated(rng)
    R = ref.reference_image(ref_frames)
    assert det.eta == pytest.approx(ref.noise_threshold(noise_frames, R), abs=1e-12)


def test_calibration_counts_and_progress():
    cal = Calibration(10, 100)
    assert cal.total == 110
    rng = np.random.default_rng(0)
    for i in range(109):
        assert not cal.add(gel(rng))
    assert cal.progress == pytest.approx(109 / 110)
    assert cal.add(gel(rng)) and cal.done and cal.detector.ready
    cal_a = Calibration(10, 100, compat="authors-code")
    assert (cal_a.n, cal_a.k) == (11, 101)


# ---- Algorithm 1 ------------------------------------------------------------------------------
def test_no_contact_gives_zero():
    rng = np.random.default_rng(1)
    det, _, _ = calibrated(rng)
    ps = [det.step(gel(rng)) for _ in range(50)]
    # eta is the *mean* of the per-frame maxima, so a noisy pixel may exceed it in one frame; the
    # c=2 product keeps only pixels over eta twice in a row: essentially nothing.
    assert max(ps) < 1e-3


def test_growing_contact_area_gives_growing_f():
    rng = np.random.default_rng(2)
    det, _, _ = calibrated(rng)
    fs = []
    for size in (4, 8, 16, 24, 40):
        base = press(np.full((H, W, 3), 120, np.uint8), 10, 10, 10 + size, 10 + min(size, 40), 40)
        det.reset_history()
        det.step(gel(rng, base=base))
        p = det.step(gel(rng, base=base))
        fs.append(feedback_amplitude(p))
    assert all(b > a for a, b in zip(fs, fs[1:])), fs
    assert fs[0] > 0.0


def test_c_frame_product_ignores_one_frame_flicker():
    rng = np.random.default_rng(3)
    det, _, _ = calibrated(rng, c=2)
    assert det.step(gel(rng)) == pytest.approx(0, abs=1e-3)
    flicker = press(gel(rng), 0, 0, W, H, 60)  # whole image flashes for one frame
    assert det.step(flicker) == pytest.approx(0, abs=1e-3)  # seen once only: V = B_k * B_{k-1} = 0
    assert det.step(gel(rng)) == pytest.approx(0, abs=1e-3)
    steady = press(np.full((H, W, 3), 120, np.uint8), 0, 0, W // 2, H, 60)
    det.step(gel(rng, base=steady))
    assert det.step(gel(rng, base=steady)) == pytest.approx(0.5, abs=0.02)  # seen twice: counted
    det1, _, _ = calibrated(np.random.default_rng(3), c=1)
    assert det1.step(flicker) > 0.9  # with c=1 the flicker counts


def test_darker_and_brighter_count_alike_in_paper_mode():
    rng = np.random.default_rng(4)
    det, _, _ = calibrated(rng, sigma=0.0)  # no noise: eta = 0 ... use a fixed eta instead
    det.set_eta(10 / 255)
    base = np.full((H, W, 3), 120, np.uint8)
    brighter = press(base, 0, 0, W // 4, H, 12)
    darker = press(base, 0, 0, W // 4, H, -12)
    det.reset_history()
    pb = det.step(brighter)
    det.reset_history()
    pd = det.step(darker)
    assert pb == pd == pytest.approx(0.25)


def test_authors_code_variant_on_known_inputs():
    det = VariationDetector(c=1, compat="authors-code")
    acc = ReferenceAccumulator(1)
    acc.add(np.full((H, W, 3), 120, np.uint8))
    det.set_reference(acc)
    det.set_eta(10 / 255)
    base = np.full((H, W, 3), 120, np.uint8)
    # brighter by 12: |d| = 12/255 >= 10/255 -> counted; darker by 12: 0.7 * 12 = 8.4 < 10 -> not counted
    assert det.step(press(base, 0, 0, W // 4, H, 12)) == pytest.approx(0.25)
    assert det.step(press(base, 0, 0, W // 4, H, -12)) == 0.0
    # darker by 15: 0.7 * 15 = 10.5 >= 10 -> counted
    assert det.step(press(base, 0, 0, W // 4, H, -15)) == pytest.approx(0.25)
    # p under 0.01 % is zeroed: one pixel of 4800 is 0.0208 % (kept); use a bigger image for 1 pixel
    big = VariationDetector(c=1, compat="authors-code")
    acc = ReferenceAccumulator(1)
    acc.add(np.full((240, 320, 3), 120, np.uint8))
    big.set_reference(acc)
    big.set_eta(10 / 255)
    one = np.full((240, 320, 3), 120, np.uint8)
    one[0, 0] = 200
    assert big.step(one) == 0.0  # 1/76800 = 0.0013 % < 0.01 %
    paper = VariationDetector(c=1)
    paper.set_reference(acc)
    paper.set_eta(10 / 255)
    assert paper.step(one) == pytest.approx(1 / 76800)


@pytest.mark.parametrize("compat", ["paper", "authors-code"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_matches_float_reference(compat, seed):
    """The integer kernel and the straightforward float implementation give the same p and f."""
    rng = np.random.default_rng(seed)
    dets, refs, etas = [], [], []
    for s in range(2):
        det, ref_frames, _ = calibrated(rng, compat=compat)
        dets.append(det)
        refs.append(ref.reference_image(ref_frames, compat))
        etas.append(det.eta)
    model = ref.ReferenceT2H(refs, etas, c=2, compat=compat)
    for i in range(12):
        frames = []
        for s in range(2):
            x = int(rng.integers(0, W - 20))
            frames.append(press(gel(rng), x, 5, x + int(rng.integers(5, 20)), 40, int(rng.integers(-40, 40))))
        ps = [d.step(f) for d, f in zip(dets, frames)]
        ps_ref, f_ref = model.step(frames)
        assert ps == ps_ref
        f = authors_amplitude(ps) if compat == "authors-code" else feedback_amplitude(sum(ps) / 2)
        assert f == pytest.approx(f_ref, abs=1e-12)


def test_grayscale_and_shape_checks():
    det = VariationDetector(c=1)
    acc = ReferenceAccumulator(1)
    acc.add(np.full((H, W), 50, np.uint8))
    det.set_reference(acc)
    det.set_eta(0.1)
    img = np.full((H, W), 50, np.uint8)
    img[:, : W // 2] = 100
    assert det.step(img) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        det.step(np.zeros((H + 1, W), np.uint8))
    with pytest.raises(ValueError):
        det.step(np.zeros((H, W), np.float32))
    with pytest.raises(ValueError):
        det.set_eta(1.5)
    with pytest.raises(ValueError):
        ReferenceAccumulator(0)
