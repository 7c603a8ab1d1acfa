"""``digit``: a real DIGIT tactile sensor, through OpenCV's V4L2 backend.

A DIGIT is a UVC camera (USB ``2833:0209``, model ``DIGIT``) whose USB serial number (``D20001``...)
names the sensor. The driver finds its ``/dev/videoN`` from that serial, the way udev sees it:

- ``<sysfs>/class/video4linux/videoN``: ``name``, ``index`` (0 = the capture node; a UVC camera
  also has a metadata node, index 1, which cannot stream images), ``dev`` (``major:minor``), and
  ``device/..`` = the USB device with ``idVendor``, ``idProduct``, ``serial``, ``product``;
- ``<udev>/data/c<major>:<minor>``: lines ``E:ID_SERIAL_SHORT=D20001``, ``E:ID_VENDOR_ID=2833``,
  ``E:ID_MODEL_ID=0209``, ``E:ID_MODEL=DIGIT``, ``E:ID_V4L_CAPABILITIES=:capture:`` and the
  ``S:`` symlinks (``v4l/by-id/...``).

Either source is enough (udev first); both roots are constructor arguments so tests run on a
fake tree. ``t2h sensor --list`` lists what is found.

Modes (the DIGIT's firmware): QVGA 320x240 at 60 or 30 fps (default 60, as digit-interface),
VGA 640x480 at 30 or 15 fps (VGA glitches on some hosts). Another rate is refused up front, and
after opening the negotiated size is checked: a camera that gives something else is an error that
says what it gave.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from dataclasses import dataclass, field

from .base import DriverError
from .capture import CaptureDriver

log = logging.getLogger("t2h.sensor.digit")

DIGIT_VENDOR_ID = "2833"
DIGIT_PRODUCT_ID = "0209"
DIGIT_MODEL = "DIGIT"
#: resolution name -> ((width, height) [px], frame rates the DIGIT offers at it [Hz]; first = default)
MODES: dict[str, tuple[tuple[int, int], tuple[int, ...]]] = {
    "QVGA": ((320, 240), (60, 30)),
    "VGA": ((640, 480), (30, 15)),
}


@dataclass(frozen=True)
class VideoNode:
    """One ``/dev/videoN`` as sysfs and udev describe it."""

    device: str
    name: str = ""
    index: int | None = None
    capture: bool = True
    vendor_id: str | None = None
    product_id: str | None = None
    serial: str | None = None
    model: str | None = None
    links: tuple[str, ...] = field(default_factory=tuple)

    @property
    def is_digit(self) -> bool:
        usb = (self.vendor_id or "").lower() == DIGIT_VENDOR_ID and (self.product_id or "").lower() == DIGIT_PRODUCT_ID
        return usb or (self.model or "").strip() == DIGIT_MODEL

    def label(self) -> str:
        usb = f"{self.vendor_id or '????'}:{self.product_id or '????'}"
        return f"{self.serial or '(no serial)'} at {self.device} [{usb} {self.model or self.name or '?'}]"


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read().strip()
    except OSError:
        return None


def _udev_properties(udev_root: str, major_minor: str | None) -> tuple[dict[str, str], list[str]]:
    """``E:`` properties and ``S:`` symlinks of a character device in udev's database."""
    if not major_minor:
        return {}, []
    text = _read(os.path.join(udev_root, "data", f"c{major_minor}"))
    props: dict[str, str] = {}
    links: list[str] = []
    for line in (text or "").splitlines():
        if line.startswith("E:") and "=" in line:
            key, _, value = line[2:].partition("=")
            props[key] = value
        elif line.startswith("S:"):
            links.append("/dev/" + line[2:])
    return props, links


def _usb_attributes(node_dir: str) -> dict[str, str]:
    """idVendor, idProduct, serial, product of the USB device a video node belongs to."""
    here = os.path.realpath(os.path.join(node_dir, "device"))
    for _ in range(4):  # device -> the USB interface; its parent is the USB device
        if os.path.exists(os.path.join(here, "idVendor")):
            out = {}
            for attr in ("idVendor", "idProduct", "serial", "product"):
                v = _read(os.path.join(here, attr))
                if v is not None:
                    out[attr] = v
            return out
        parent = os.path.dirname(here)
        if parent == here:
            break
        here = parent
    return {}


def _node_number(name: str) -> int:
    digits = name[len("video"):]
    return int(digits) if digits.isdigit() else 1 << 30


def list_video_nodes(sysfs_root: str = "/sys", udev_root: str = "/run/udev") -> list[VideoNode]:
    """Every ``/dev/videoN`` the kernel knows, capture and non-capture, in N order."""
    cls = os.path.join(sysfs_root, "class", "video4linux")
    try:
        names = sorted((n for n in os.listdir(cls) if n.startswith("video")), key=_node_number)
    except OSError:
        return []
    nodes = []
    for name in names:
        node_dir = os.path.join(cls, name)
        uevent = {}
        for line in (_read(os.path.join(node_dir, "uevent")) or "").splitlines():
            k, _, v = line.partition("=")
            uevent[k] = v
        if "MAJOR" in uevent and "MINOR" in uevent:
            major_minor = f"{uevent['MAJOR']}:{uevent['MINOR']}"
        else:
            major_minor = _read(os.path.join(node_dir, "dev"))
        props, links = _udev_properties(udev_root, major_minor)
        usb = _usb_attributes(node_dir)
        index_txt = _read(os.path.join(node_dir, "index"))
        index = int(index_txt) if index_txt and index_txt.isdigit() else None
        caps = props.get("ID_V4L_CAPABILITIES")
        capture = (index in (None, 0)) and (caps is None or ":capture:" in caps)
        nodes.append(VideoNode(
            device="/dev/" + uevent.get("DEVNAME", name),
            name=_read(os.path.join(node_dir, "name")) or "",
            index=index,
            capture=capture,
            vendor_id=props.get("ID_VENDOR_ID") or usb.get("idVendor"),
            product_id=props.get("ID_MODEL_ID") or usb.get("idProduct"),
            serial=props.get("ID_SERIAL_SHORT") or usb.get("serial"),
            model=props.get("ID_MODEL") or usb.get("product"),
            links=tuple(links),
        ))
    return nodes


def find_digits(sysfs_root: str = "/sys", udev_root: str = "/run/udev") -> list[VideoNode]:
    """The capture nodes of every connected DIGIT (one per sensor), in device order."""
    return [n for n in list_video_nodes(sysfs_root, udev_root) if n.capture and n.is_digit]


def _listing(digits: list[VideoNode]) -> str:
    return "; ".join(d.label() for d in digits) if digits else "none"


class DigitDriver(CaptureDriver):
    """A DIGIT by serial number (preferred: survives re-plugging) or by device path."""

    kind = "digit"

    def __init__(self, sensor_id: str, clock, serial: str | None = None, device: str | None = None,
                 resolution: str = "QVGA", fps: float | None = None, sysfs_root: str = "/sys",
                 udev_root: str = "/run/udev"):
        if resolution not in MODES:
            raise ValueError(f"sensor {sensor_id}: DIGIT resolution must be one of {', '.join(MODES)}, "
                             f"got {resolution!r}")
        (width, height), rates = MODES[resolution]
        if fps is None:
            fps = float(rates[0])
        if not any(abs(fps - r) < 0.5 for r in rates):
            offered = " or ".join(str(r) for r in rates)
            raise ValueError(f"sensor {sensor_id}: a DIGIT at {resolution} ({width}x{height}) runs at {offered} fps, "
                             f"not {fps:g}; set sensor.default.fps (or sensor.per_sensor.{sensor_id}.fps) to "
                             "one of those")
        super().__init__(sensor_id, clock, fps=float(fps), resize=None)
        self.serial = serial
        self.device = device
        self.resolution = resolution
        self.size = (width, height)
        self.sysfs_root = sysfs_root
        self.udev_root = udev_root
        self.resolved: str | None = None

    def describe(self) -> str:
        return f"digit:{self.sensor_id} ({self.serial or self.device or 'any DIGIT'})"

    def find_device(self) -> str:
        """The device path of this sensor's DIGIT; DriverError (listing what exists) if not found."""
        if self.device:
            if self.serial:
                real = os.path.realpath(self.device)
                for d in find_digits(self.sysfs_root, self.udev_root):
                    if os.path.realpath(d.device) == real and d.serial and d.serial != self.serial:
                        raise DriverError(f"{self.describe()}: {self.device} is DIGIT {d.serial}, not {self.serial}")
            return self.device
        digits = find_digits(self.sysfs_root, self.udev_root)
        if self.serial:
            for d in digits:
                if d.serial == self.serial:
                    return d.device
            hint = ("" if digits else " (no video capture device with USB id 2833:0209: plugged in? "
                    "`lsusb -d 2833:` lists DIGITs)")
            raise DriverError(f"{self.describe()}: no DIGIT with serial {self.serial}; DIGITs found: "
                              f"{_listing(digits)}{hint}")
        if len(digits) == 1:
            return digits[0].device
        if not digits:
            raise DriverError(f"{self.describe()}: no DIGIT found (no video capture device with USB id 2833:0209; "
                              "plugged in? `lsusb -d 2833:` lists DIGITs)")
        raise DriverError(f"{self.describe()}: {len(digits)} DIGITs connected, say which one with "
                          f"sensor.per_sensor.{self.sensor_id}.serial: {_listing(digits)}")

    # ---- CaptureDriver hooks --------------------------------------------------------------
    def _resolve(self) -> str:
        self.resolved = self.find_device()
        return self.resolved

    def _configure(self, cap, live: bool) -> None:
        import cv2

        self._request_size(cap, *self.size)
        cap.set(cv2.CAP_PROP_FPS, self.fps)

    def _check(self, cap, live: bool) -> None:
        self._require_size(*self.size, what=f"DIGIT {self.resolution}")
        self._warn_fps(self.fps)


def modes_text() -> str:
    """The DIGIT's resolution modes (its firmware's), as ``t2h sensor --list`` prints them."""
    return ", ".join(f"{name} {w}x{h} at {'/'.join(str(r) for r in rates)} fps" for name, ((w, h), rates) in MODES.items())


def list_main(argv: list[str] | None = None) -> int:
    """Print the DIGITs (serial, device, resolution modes; with ``--all``, every video node) found here."""
    p = argparse.ArgumentParser(prog="t2h sensor --list",
                                description="List the DIGIT tactile sensors connected to this machine: serial, "
                                            "device, resolution modes (from sysfs and udev).")
    p.add_argument("--all", action="store_true", help="list every video node, not only DIGIT capture nodes")
    p.add_argument("--sysfs", default="/sys", help=argparse.SUPPRESS)
    p.add_argument("--udev", default="/run/udev", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    nodes = list_video_nodes(args.sysfs, args.udev)
    shown = nodes if args.all else [n for n in nodes if n.capture and n.is_digit]
    if not shown:
        what = "no DIGIT found" if not args.all else "no video devices found"
        print(f"{what} (no video capture device with USB id {DIGIT_VENDOR_ID}:{DIGIT_PRODUCT_ID}; plugged in? "
              f"`lsusb -d {DIGIT_VENDOR_ID}:` lists DIGITs)", file=sys.stderr)
        return 1
    for n in shown:
        by_id = next((link for link in n.links if "/by-id/" in link), "")
        usb = f"usb={n.vendor_id or '-'}:{n.product_id or '-'}"
        if n.capture and n.is_digit:
            print(f"DIGIT serial={n.serial or '-':10} {n.device:12} modes: {modes_text()}  {usb}"
                  f"{'  ' + by_id if by_id else ''}")
        else:
            print(f"{'capture' if n.capture else 'other':5} {n.device:12} {usb} {n.name}{'  ' + by_id if by_id else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(list_main())
