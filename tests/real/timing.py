"""Wall-clock stamps of the commands the twin receives, for the pacing tests."""

from __future__ import annotations

import time

from more.sim.twin import TwinArm


def stamp_servo_commands(twin: TwinArm) -> list[float]:
    """From now on, ``time.monotonic()`` of every ``set_servo_cartesian`` the twin gets."""
    sent: list[float] = []
    real_send = twin.set_servo_cartesian

    def timed_send(*a: object, **k: object) -> int:
        sent.append(time.monotonic())
        return real_send(*a, **k)

    twin.set_servo_cartesian = timed_send
    return sent
