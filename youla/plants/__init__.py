"""Example plants with their own stabilising base controllers."""
from .linear import LinearPlant, LinearStateFeedback
from .pendulum import Pendulum, PendulumController

__all__ = ["LinearPlant", "LinearStateFeedback", "Pendulum", "PendulumController"]
