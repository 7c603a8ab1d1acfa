"""``t2h inspect FILE``: what an MCAP recording holds (the same as ``t2h record --info FILE``)."""
from __future__ import annotations

import argparse

from t2h.services.recorder.info import report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h inspect", description="Streams, counts, duration, rates, gaps and "
                                "metadata of an MCAP recording (also a truncated one).")
    p.add_argument("file", help="an MCAP file written by `t2h record`")
    p.add_argument("--json", action="store_true", help="as JSON")
    p.add_argument("--render", metavar="PNG", help="also draw the layout's panels from the file into PNG")
    args = p.parse_args(argv)
    rc = report(args.file, as_json=args.json)
    if args.render:
        print(f"rendered {render(args.file, args.render)}")
    return rc


def render(path: str, png: str, robot: str = "panda") -> str:
    """A picture of docs/foxglove-layout.json's panels drawn from the file with matplotlib (for docs,
    where Foxglove itself cannot run): both tactile images and both variation images at the first
    slip event (else at the highest f), f and p, gripper width, autonomy state, slip events marked."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from t2h.schemas import keys
    from t2h.schemas.messages import AutonomyState, HapticFeedback, RobotState, SensorContact, SlipEvent
    from t2h.services.recorder import mcapfile
    from t2h.services.runtime.images import frame_to_array

    series: dict[str, list] = {"f": [], "pl": [], "pr": [], "w": [], "auto": [], "slip": []}
    images: dict[str, list] = {}
    for rec in mcapfile.scan(path):
        spec = keys.spec_of(robot, rec.key)
        if spec is None:
            continue
        if spec in (keys.TACTILE_FRAME, keys.TACTILE_JPEG, keys.TACTILE_VARIATION):
            images.setdefault(rec.key, []).append((rec.log_time, rec))
            continue
        if spec.payload not in (HapticFeedback, SensorContact, RobotState, AutonomyState, SlipEvent):
            continue
        m = rec.decode()
        t = rec.log_time
        if isinstance(m, HapticFeedback):
            series["f"].append((t, m.amplitude))
        elif isinstance(m, SensorContact):
            series["pl" if m.sensor_id == "left" else "pr"].append((t, m.p))
        elif isinstance(m, RobotState):
            series["w"].append((t, m.gripper_width_m * 1000))
        elif isinstance(m, AutonomyState):
            series["auto"].append((t, m.state))
        else:
            series["slip"].append((t, m))
    starts = [v[0][0] for v in series.values() if v] + [v[0][0] for v in images.values()]
    if not starts:
        raise ValueError(f"{path}: nothing to draw")
    t0 = min(starts)
    at = series["slip"][0][0] if series["slip"] else (max(series["f"], key=lambda x: x[1])[0] if series["f"] else t0)
    fig = plt.figure(figsize=(13, 7.5))
    gs = fig.add_gridspec(3, 4, height_ratios=[1.25, 1, 1])

    def nearest(key):
        items = images.get(key)
        if not items:
            return None
        _, rec = min(items, key=lambda x: abs(x[0] - at))
        msg = rec.decode()
        if hasattr(msg, "pixel_format"):
            img = frame_to_array(msg)
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if msg.pixel_format == "bgr8" else img
        return np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width)

    for i, (label, key) in enumerate([("left", "frame"), ("right", "frame"), ("left", "variation"),
                                      ("right", "variation")]):
        ax = fig.add_subplot(gs[0, i])
        k = keys.tactile_variation(robot, label) if key == "variation" else keys.tactile_frame(robot, label)
        img = nearest(k)
        if img is None and key == "frame":
            k = keys.tactile_jpeg(robot, label)
            img = nearest(k)
        if img is not None:
            ax.imshow(img, cmap="gray" if img.ndim == 2 else None)
        else:
            ax.text(0.5, 0.5, "no images", ha="center", va="center")
        ax.set_title("/" + k, fontsize=8)
        ax.axis("off")
    ax = fig.add_subplot(gs[1, :3])
    for name, lab in (("f", "f (haptics/feedback.amplitude)"), ("pl", "p left"), ("pr", "p right")):
        if series[name]:
            ax.plot([(t - t0) / 1e9 for t, _ in series[name]], [v for _, v in series[name]], label=lab, lw=1)
    for t, s in series["slip"]:
        ax.axvline((t - t0) / 1e9, color="tab:red", alpha=0.6)
    ax.axvline((at - t0) / 1e9, color="k", ls=":", lw=1)
    ax.set_ylim(-0.02, 1.02)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("haptic feedback f and p (slip events red)", fontsize=9)
    ax.grid(alpha=0.3)
    ax2 = fig.add_subplot(gs[2, :3], sharex=ax)
    if series["w"]:
        ax2.plot([(t - t0) / 1e9 for t, _ in series["w"]], [v for _, v in series["w"]], color="tab:green")
    ax2.set_ylabel("gripper width [mm]", fontsize=8)
    ax2.set_xlabel("time [s] (log time)")
    ax2.grid(alpha=0.3)
    ax3 = fig.add_subplot(gs[1:, 3])
    states = ["disabled", "idle", "referencing", "monitoring", "stale"]
    if series["auto"]:
        ax3.step([(t - t0) / 1e9 for t, _ in series["auto"]], [states.index(s) for _, s in series["auto"]], where="post")
    ax3.set_yticks(range(len(states)), states, fontsize=8)
    ax3.set_title("autonomy state", fontsize=9)
    ax3.grid(alpha=0.3)
    fig.suptitle(f"{path} rendered from the file with the layout's panels (not a Foxglove screenshot)", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return png
