"""The small value types every message and every settings model shares (one definition each).

Annotated with their pydantic bounds, so a model field typed ``Vec3`` refuses NaN/inf; pure code
uses the same names as plain type hints.
"""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

#: A single key chunk: robot, sensor, service and instance ids.
Id = Annotated[str, Field(pattern=r"^[a-z0-9_]{1,64}$")]
#: A value in [0, 1] (amplitudes, ratios, trigger travel).
Unit = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
#: Any finite float.
Finite = Annotated[float, Field(allow_inf_nan=False)]
#: x, y, z (m, m/s, rad/s ... the field name says which).
Vec3 = tuple[Finite, Finite, Finite]
#: A quaternion x, y, z, w.
Quat = tuple[Finite, Finite, Finite, Finite]
Hand = Literal["left", "right"]

ZERO3: Vec3 = (0.0, 0.0, 0.0)
IDENTITY_XYZW: Quat = (0.0, 0.0, 0.0, 1.0)
