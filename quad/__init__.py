"""The quadrotor instance: parameters, dynamics, allocation, DFBC, trajectories, NMPC, evaluation."""
from .allocation import BoxAllocator
from .dfbc import DFBC, DFBCGains
from .dynamics import QuadDynamics, hover_state
from .params import MISMATCHES, QuadParams, apply_mismatch
from .trajectories import TRAJECTORIES, Trajectory, feasibility_ratio, lissajous, make_trajectory

__all__ = ["QuadParams", "MISMATCHES", "apply_mismatch", "QuadDynamics", "hover_state", "BoxAllocator",
           "DFBC", "DFBCGains", "Trajectory", "TRAJECTORIES", "make_trajectory", "lissajous", "feasibility_ratio"]
