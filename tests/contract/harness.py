"""What the contract suite needs to drive any device or double.

Each ``tests/contract/factories_*.py`` module exports ``FACTORIES``: a list of
:class:`DeviceFactory`. A factory builds a fresh, closed device plus a
:class:`Harness` that knows how to let time pass and how to pull the plug for
that particular device (close the pty, fault the stub library, shut the bus).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

from hapbridge.drivers.base import HapticDevice


@dataclass
class Harness:
    """Per-device test controls.

    Attributes
    ----------
    advance : callable(dt_s)
        Let ``dt_s`` of device time pass (fake clock advance, or real sleep).
    disconnect : callable()
        Make the device go away the way it does in the lab.
    cleanup : callable()
        Release whatever the double holds (threads, ptys, libraries).
    period_s : float
        The device's nominal period.
    """

    advance: Callable[[float], None] = time.sleep
    disconnect: Callable[[], None] = lambda: None
    cleanup: Callable[[], None] = lambda: None
    period_s: float = 0.001


@dataclass
class DeviceFactory:
    name: str
    make: Callable[[], tuple[HapticDevice, Harness]]
    marks: list = field(default_factory=list)
