"""Settings of ``t2h haptics`` (table ``[haptics]``). Defaults are the paper's parameters."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, field_validator

from t2h.services.runtime.config import Frozen, SensorIds, ServiceSettings


class HapticsConfig(Frozen):
    sensors: SensorIds = Field(default_factory=lambda: ["left", "right"], description="sensor ids to combine")
    alpha: float = Field(1000.0, gt=0, description="gain alpha of f = log10(1+alpha p)/log10(1+alpha) [-] (paper: 1000)")
    n_reference: int = Field(10, ge=1, le=85, description="frames averaged into the reference image R [frames] (paper: N=10)")
    k_noise: int = Field(100, ge=1, le=100000, description="frames used to tune the noise threshold eta [frames] (paper: K=100)")
    c: int = Field(2, ge=1, le=16, description="consecutive binary images multiplied into V [frames] (paper: c=2)")
    compat: Literal["paper", "authors-code"] = Field(
        "paper", description="'paper' = Algorithms 1-2 as published; 'authors-code' = the public code's variant "
                             "(its timing too: one feedback per frame, carrying the p of the frames before it)")
    pairing: Literal["pairs", "latest"] = Field(
        "pairs", description="'pairs' = one feedback per frame pair (the sensors' frames within half a frame period "
                             "of each other by acquisition stamp; a late sensor is used with its newest frame and "
                             "listed in late_sensors); 'latest' = one feedback per frame of any sensor with every "
                             "sensor's newest p (sensors at different rates, or without a common clock)")
    pair_wait_ms: float = Field(
        0.0, ge=0, le=600000, description="how long an incomplete frame pair waits for its other sensors after its "
                                          "first frame arrived [ms]; 0 = half a frame period (real time; a replay "
                                          "in lockstep waits longer: arrival times there mean nothing)")
    opencv_threads: int = Field(
        1, ge=0, le=64, description="OpenCV worker threads for Algorithm 1 (0 = OpenCV's default pool; 1 = no pool: "
                                    "a frame is too small to split, a pool costs CPU without lowering latency)")
    input: Literal["raw", "jpeg"] = Field("raw", description="which tactile stream to read: raw or jpeg")
    frame_max_age_ms: float = Field(
        100.0, gt=0, description="a sensor with no frame for this long is stale: p=0, flagged [ms]")
    hand: Literal["left", "right"] = Field("right", description="controller that vibrates (paper: right)")
    frequency: float = Field(1.0, ge=0, le=1, description="vibration frequency, normalised [0,1] (authors: 1)")
    idle_rate_hz: float = Field(20.0, gt=0, le=1000, description="feedback rate when no frames arrive [Hz]")
    status_rate_hz: float = Field(10.0, gt=0, le=100, description="max calibration-progress rate [Hz]")
    calibrate_on_start: bool = Field(False, description="calibrate as soon as frames arrive (else wait for B)")
    calibration_timeout_s: float = Field(
        5.0, gt=0, description="calibration fails if a sensor sends no frame for this long [s]")
    publish_contact: bool = Field(True, description="publish per-sensor p on tactile/<sensor>/contact")
    variation_rate_hz: float = Field(5.0, ge=0, le=60, description="variation images for live views, at most this "
                                     "rate and only while someone subscribes [Hz]; 0 = never")
    slip_pattern: bool = Field(
        False, description="signal each autonomy slip event as a distinct pulse pattern (false = the paper)")
    slip_pattern_ms: float = Field(300.0, gt=0, le=5000, description="duration of the slip pattern [ms]")
    slip_pulse_ms: float = Field(60.0, gt=0, le=1000, description="on/off period of the slip pattern's pulses [ms]")
    # ---- the calibration kept across restarts (store.py) and the guard against a pressed gel
    calibration_store: str = Field(
        "auto", description="file keeping the calibration across restarts: 'auto' = $XDG_STATE_HOME/t2h/"
                            "calibration-<robot>-<instance>.npz, '' = keep nothing, else a path")
    sensor_serials: dict[str, str] = Field(
        default_factory=dict, description="sensor id -> device serial (e.g. DIGIT D20001), stored with the "
                                          "calibration: a stored calibration of another device is refused")
    calibration_guard: Literal["refuse", "flag", "off"] = Field(
        "refuse", description="a calibration requested while the gripper holds something (robot state grasped, "
                              "or contact p over guard_contact_p): refuse it, or run it flagged")
    guard_contact_p: float = Field(0.02, gt=0, le=1, description="contact p above which a sensor counts as "
                                                                 "pressed for the calibration guard [0,1]")
    robot_state_max_age_ms: float = Field(
        500.0, gt=0, description="an older robot state is not used by the calibration guard [ms]")

    @field_validator("sensor_serials")
    @classmethod
    def _serials(cls, v: dict[str, str]) -> dict[str, str]:
        for sid, serial in v.items():
            if len(serial) > 64:
                raise ValueError(f"serial of {sid} is longer than 64 characters")
        return v


class HapticsSettings(ServiceSettings):
    section: ClassVar[str] = "haptics"
    haptics: HapticsConfig = Field(default_factory=HapticsConfig)
