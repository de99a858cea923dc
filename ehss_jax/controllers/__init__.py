"""Control laws, each an :class:`AbstractController` with ``init``/``step``."""

from ._base import AbstractController, ErrorCoordinates, error_coordinates
from .adaptive import ContactAdaptive, RobustAdaptive
from .backstepping import BacksteppingConstant, BacksteppingTimeVarying, time_varying_gain
from .sliding_mode import SlidingModeClassical, SlidingModeDiscontinuous

__all__ = [
    "AbstractController",
    "ErrorCoordinates",
    "error_coordinates",
    "BacksteppingConstant",
    "BacksteppingTimeVarying",
    "time_varying_gain",
    "SlidingModeClassical",
    "SlidingModeDiscontinuous",
    "RobustAdaptive",
    "ContactAdaptive",
]
