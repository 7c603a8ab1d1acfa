"""The tactile calibration kept on the edge box, so a restarted haptics service keeps the feel.

What is stored, per sensor: the reference image R (as the exact integer sum of its N frames, the
detector's own form), the noise threshold eta, the image size, the sensor's id and device serial
(``haptics.sensor_serials``), and the parameters it was made with (N, K, c, compat). One file for
the service (``haptics.calibration_store``; ``"auto"`` = ``$XDG_STATE_HOME/t2h/calibration-<robot>-
<instance>.npz``), an ``.npz`` archive (numpy arrays + one JSON metadata entry, loaded without
pickle), written atomically after every finished calibration.

Validated when loaded (:func:`decode`), refused with a message that says why: another robot or
format, sensors that are not the configured ones, another device serial, other parameters, an
array that cannot be a reference of its size, an eta outside [0, 1]. The image size is checked
again against the first frame each sensor sends (:meth:`.logic.HapticsLogic.on_frame`): a sensor
whose resolution changed since is refused too and waits for a new calibration.
"""
from __future__ import annotations

import io
import json
import math
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from t2h.schemas.messages import MAX_IMAGE_SIDE
from t2h.services.runtime.state import atomic_write_bytes, state_path
from t2h.services.tactile.detector import MAX_N, ReferenceAccumulator, VariationDetector

from .config import HapticsConfig

FORMAT = "t2h.calibration"
VERSION = 1
#: A stored file larger than this is refused unread (two VGA references are ~3.7 MB uncompressed).
MAX_FILE_BYTES = 64 * 1024 * 1024
MAX_META_BYTES = 64 * 1024


class StoreError(ValueError):
    """A stored calibration that cannot be used here; the message says why."""


@dataclass(frozen=True)
class StoredSensor:
    """One sensor's calibration as stored: R as the integer sum of ``n`` frames, and eta."""

    sensor_id: str
    serial: str
    shape: tuple[int, ...]  # (height, width, channels) of the frames it was made from
    n: int
    eta: float
    rsum: np.ndarray  # uint16, ``shape``

    def detector(self, c: int, compat: str) -> VariationDetector:
        """A ready detector (R and eta) for this sensor."""
        acc = ReferenceAccumulator(self.n)
        acc.sum = self.rsum.copy()
        acc.count = self.n
        det = VariationDetector(c=c, compat=compat)
        det.set_reference(acc)
        det.set_eta(self.eta)
        return det


@dataclass(frozen=True)
class StoredCalibration:
    calibration_id: int
    saved_unix_s: float
    sensors: dict[str, StoredSensor]


def default_name(robot: str, instance: str) -> str:
    return f"calibration-{robot}-{instance}.npz"


def store_path(cfg: HapticsConfig, robot: str, instance: str) -> Path | None:
    """Where this service keeps its calibration (None: ``calibration_store = ""``, keep nothing)."""
    return state_path(cfg.calibration_store, default_name(robot, instance))


def _params(cfg: HapticsConfig) -> dict:
    return {"n_reference": cfg.n_reference, "k_noise": cfg.k_noise, "c": cfg.c, "compat": cfg.compat}


def encode(cfg: HapticsConfig, robot: str, calibration_id: int, sensors: list[StoredSensor],
           saved_unix_s: float | None = None) -> bytes:
    """The file's bytes."""
    meta = {"format": FORMAT, "version": VERSION, "robot": robot, "calibration_id": int(calibration_id),
            "saved_unix_s": time.time() if saved_unix_s is None else float(saved_unix_s), "params": _params(cfg),
            "sensors": {s.sensor_id: {"serial": s.serial, "shape": list(s.shape), "n": s.n, "eta": s.eta}
                        for s in sensors}}
    buf = io.BytesIO()
    arrays = {f"rsum_{s.sensor_id}": np.ascontiguousarray(s.rsum, np.uint16) for s in sensors}
    np.savez_compressed(buf, meta=np.frombuffer(json.dumps(meta).encode("utf-8"), np.uint8), **arrays)
    return buf.getvalue()


def decode(data: bytes, cfg: HapticsConfig, robot: str) -> StoredCalibration:
    """Parse and validate a stored calibration for this service's settings; :class:`StoreError` says
    what does not fit."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        members = {i.filename: i for i in zf.infolist()}
        meta_info = members.get("meta.npy")
        if meta_info is None or meta_info.file_size > MAX_META_BYTES:
            raise StoreError("no metadata (or an oversized one)")
        with zf.open(meta_info) as f:
            meta = json.loads(np.load(f, allow_pickle=False).tobytes().decode("utf-8"))
    except StoreError:
        raise
    except (OSError, ValueError, KeyError, UnicodeDecodeError, zipfile.BadZipFile, EOFError) as exc:
        raise StoreError(f"not a calibration file ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise StoreError(f"not a {FORMAT} v{VERSION} file")
    if meta.get("robot") != robot:
        raise StoreError(f"made for robot {meta.get('robot')!r}, this is {robot!r}")
    if meta.get("params") != _params(cfg):
        raise StoreError(f"made with {meta.get('params')}, configured {_params(cfg)}")
    entries = meta.get("sensors")
    if not isinstance(entries, dict) or sorted(entries) != sorted(cfg.sensors):
        got = sorted(entries) if isinstance(entries, dict) else entries
        raise StoreError(f"made for sensors {got}, configured {sorted(cfg.sensors)}")
    sensors: dict[str, StoredSensor] = {}
    for sid, e in entries.items():
        want_serial = cfg.sensor_serials.get(sid, "")
        try:
            serial, shape, n, eta = str(e["serial"]), tuple(int(v) for v in e["shape"]), int(e["n"]), float(e["eta"])
        except (KeyError, TypeError, ValueError):
            raise StoreError(f"sensor {sid}: incomplete entry") from None
        if serial != want_serial:
            raise StoreError(f"sensor {sid}: made with device {serial or '(no serial)'}, "
                             f"configured {want_serial or '(no serial)'}")
        if len(shape) != 3 or not (1 <= shape[0] <= MAX_IMAGE_SIDE and 1 <= shape[1] <= MAX_IMAGE_SIDE
                                   and shape[2] in (1, 3)):
            raise StoreError(f"sensor {sid}: image size {shape} is not a tactile frame's")
        if not 1 <= n <= MAX_N or not (math.isfinite(eta) and 0.0 <= eta <= 1.0):
            raise StoreError(f"sensor {sid}: N={n} or eta={eta} out of range")
        rsum = _array(zf, members, f"rsum_{sid}.npy", 2 * shape[0] * shape[1] * shape[2])
        if rsum is None or rsum.dtype != np.uint16 or rsum.shape != shape:
            raise StoreError(f"sensor {sid}: reference image missing or not {shape} uint16")
        if int(rsum.max(initial=0)) > 255 * n:
            raise StoreError(f"sensor {sid}: reference sum exceeds {n} frames of 8-bit pixels")
        sensors[sid] = StoredSensor(sid, serial, shape, n, eta, rsum)
    try:
        cal_id, saved = int(meta.get("calibration_id", 0)), float(meta.get("saved_unix_s", 0.0))
    except (TypeError, ValueError):
        raise StoreError("bad calibration id or time") from None
    return StoredCalibration(max(0, cal_id), saved, sensors)


def _array(zf: zipfile.ZipFile, members: dict, name: str, nbytes: int) -> np.ndarray | None:
    """One stored array, read only if its uncompressed size fits the size its metadata declares
    (a compressed archive must not inflate into more than that)."""
    info = members.get(name)
    if info is None or info.file_size > nbytes + 1024:
        return None
    try:
        with zf.open(info) as f:
            return np.load(f, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None


def save(path: Path, data: bytes) -> None:
    atomic_write_bytes(path, data)


def load(path: Path, cfg: HapticsConfig, robot: str) -> StoredCalibration | None:
    """The stored calibration, None if there is no file; :class:`StoreError` if it cannot be used."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise StoreError(f"cannot read {path}: {exc}") from None
    if size > MAX_FILE_BYTES:
        raise StoreError(f"{path} is {size} bytes (more than {MAX_FILE_BYTES})")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise StoreError(f"cannot read {path}: {exc}") from None
    return decode(data, cfg, robot)
