"""Example plants with their own stabilising base controllers."""
from .linear import LinearDynamicFeedback, LinearPlant, LinearStateFeedback
from .pendulum import Pendulum, PendulumController

__all__ = ["LinearPlant", "LinearStateFeedback", "LinearDynamicFeedback", "Pendulum", "PendulumController"]
