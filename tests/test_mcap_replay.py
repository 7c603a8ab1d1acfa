"""``t2h replay``'s pure parts: which feedback belongs to a frame group, the exact comparison the
regression test relies on (it must see a changed f or a changed slip), the autonomy's copy of a frame
on the other stream (same pixels), the key patterns, and a plain replay's order (a fake session)."""
from __future__ import annotations

import cv2
import numpy as np

from t2h.schemas import keys
from t2h.schemas.codec import decode
from t2h.schemas.messages import HapticFeedback, Header, RobotState, SlipEvent, TactileFrame
from t2h.services.runtime.images import frame_to_array
from t2h.services.tools.replay import (
    Item,
    Replayer,
    Source,
    check,
    feedback_by_group,
    matcher,
    other_stream,
    slip_rows,
)


def fb(seq, stamps, f):
    return HapticFeedback(header=Header(seq=seq, stamp_ns=seq, source="haptics"), amplitude=f, frame_stamps_ns=stamps)


def test_the_feedback_of_a_group_is_the_one_computed_from_exactly_its_frames():
    msgs = [fb(0, {"left": 1, "right": 0}, 0.1),  # left of group 1 with the previous right: not the group's
            fb(1, {"left": 1, "right": 2}, 0.2), fb(2, {"left": 1, "right": 2}, 0.9),  # an idle repeat later
            fb(3, {"left": 3}, 0.3)]
    rows = feedback_by_group(msgs, [{"left": 1, "right": 2}, {"left": 3, "right": 4}, {"left": 3}])
    assert [r["f"] for r in rows] == [0.2, None, 0.3]


def test_check_sees_a_changed_f_a_missing_group_and_a_changed_slip():
    slip = SlipEvent(header=Header(seq=0, stamp_ns=5, source="autonomy"), sensor_id="left", p_bar=0.05, zeta=0.01,
                     slip_count=1)
    base = {"feedback": feedback_by_group([fb(1, {"left": 1, "right": 2}, 0.25)], [{"left": 1, "right": 2}]),
            "slips": slip_rows([slip])}
    assert check(base, base) == []
    changed = {"feedback": [dict(base["feedback"][0], f=0.25000000000000006)], "slips": base["slips"]}
    assert len(check(changed, base)) == 1
    assert "not replayed" in check({"feedback": [], "slips": base["slips"]}, base)[0]
    other = slip_rows([slip.model_copy(update={"p_bar": 0.0500001})])
    assert "slip events differ" in check({"feedback": base["feedback"], "slips": other}, base)[0]


def test_the_autonomys_copy_has_the_pixels_it_would_decode():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (5, 5), 2)
    ok, jpg = cv2.imencode(".jpg", img)
    jf = TactileFrame(header=Header(seq=3, stamp_ns=9, source="sensor"), sensor_id="left", height=48, width=64,
                      encoding="jpeg", data=jpg.tobytes())
    key, raw = other_stream("panda", jf)
    assert key == keys.tactile_frame("panda", "left") and raw.encoding == "raw" and raw.header == jf.header
    assert np.array_equal(frame_to_array(raw), frame_to_array(jf))
    rf = raw
    key2, same = other_stream("panda", rf)
    assert key2 == keys.tactile_jpeg("panda", "left") and same is rf


def test_patterns():
    m = matcher("panda", ["tactile/*/frame", "robot/**"])
    assert m(keys.tactile_frame("panda", "left")) and m(keys.robot_state("panda"))
    assert not m(keys.tactile_jpeg("panda", "left")) and not m(keys.haptic_feedback("panda"))


class FakePub:
    def __init__(self, key, log):
        self.key, self.log = key, log

    def put(self, data):
        self.log.append((self.key, data))

    def undeclare(self):
        pass


class FakeSession:
    def __init__(self):
        self.log = []

    def declare_publisher(self, key, **qos):
        return FakePub(key, self.log)


def test_a_plain_replay_keeps_file_order_and_filters():
    h = Header(seq=0, stamp_ns=1, source="x")
    items = [Item(keys.tactile_frame("panda", "left"), TactileFrame(header=h, sensor_id="left", height=1, width=1,
                                                                     data=b"abc"), 10),
             Item(keys.robot_state("panda"), RobotState(header=h, backend="k", position_m=(0, 0, 0),
                                                        gripper_width_m=0.01), 11),
             Item(keys.haptic_feedback("panda"), fb(0, {}, 0.5), 12),
             Item(keys.tactile_frame("panda", "right"), TactileFrame(header=h, sensor_id="right", height=1, width=1,
                                                                      data=b"def"), 13)]
    session = FakeSession()
    r = Replayer(session, Source("panda", iter(items)), matcher("panda", ["tactile/**", "robot/**"]), 0.0, None, 1.0)
    r.run()
    assert [k for k, _ in session.log] == [items[0].key, items[1].key, items[3].key]
    assert decode(session.log[0][1], TactileFrame) == items[0].msg and r.published == 3


def test_a_recorded_configuration_comes_back_as_the_same_settings():
    from t2h.services.autonomy.config import AutonomySettings
    from t2h.services.haptics.config import HapticsSettings
    from t2h.services.runtime.config import load_settings
    from t2h.services.tools.replay import service_overrides

    for model, section, sets in ((HapticsSettings, "haptics", ['haptics.sensor_serials.left="D20001"',
                                                               "haptics.alpha=500", "haptics.compat=authors-code"]),
                                 (AutonomySettings, "autonomy", ["autonomy.eps_t=0.02", "autonomy.sensors=[\"a\", \"b\"]"])):
        recorded = load_settings(model, None, sets, env={})
        again = load_settings(model, None, service_overrides(section, recorded.model_dump(mode="json")), env={})
        assert getattr(again, section) == getattr(recorded, section)
