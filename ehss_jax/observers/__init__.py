"""State observers for output feedback from the rod position alone (thesis chapters 5, 6)."""

from ._base import AbstractObserver, Sensor, copy_model
from .adaptive import AdaptiveHighGainObserver, AdaptiveThesisObserver
from .backstepping import HighGainObserver, ThesisObserver, high_gain_gains

__all__ = [
    "AbstractObserver",
    "Sensor",
    "copy_model",
    "ThesisObserver",
    "HighGainObserver",
    "high_gain_gains",
    "AdaptiveThesisObserver",
    "AdaptiveHighGainObserver",
]
