"""Q-augmentation (Youla) of any stabilising base controller, for any plant.

u_t = k(x_t, r_t) + Q(x_t − Ĝ(x_{t−1}, u_{t−1}), r_t), with Q a contracting operator (a REN).
See :mod:`youla.interfaces` for the plug-in contracts.
"""
from . import plants
from .controller import ControllerState, DeployedController, StagedDeployedController, YoulaController
from .interfaces import BaseController, Operator, Plant
from .observer import LinearObserver, OutputFeedback
from .operators import (FramedOperator, GroupAverageOperator, LowPassInputOperator, ParallelOperator, RENOperator,
                        ZeroOperator)
from .robustness import (MismatchGainBound, SmallGainReport, linear_mismatch_channel, mismatch_gain_bound,
                         small_gain_check)
from .simulate import Rollout, closed_loop_rollout, constant_plus_noise, gaussian_disturbance
from .train import (RUN_CONTROL_FIELDS, CheckpointError, ResumeMismatch, TrainConfig, Trainer, TrainingDiverged,
                    UnreadableCheckpoint, batch_share, check_resume, config_changes, process_rank_world,
                    sum_over_processes)

__all__ = ["YoulaController", "DeployedController", "StagedDeployedController", "ControllerState", "Plant", "BaseController", "Operator",
           "RENOperator", "ZeroOperator", "ParallelOperator", "FramedOperator", "GroupAverageOperator", "LowPassInputOperator", "closed_loop_rollout", "Rollout",
           "constant_plus_noise", "gaussian_disturbance", "TrainConfig", "Trainer", "CheckpointError", "ResumeMismatch",
           "UnreadableCheckpoint", "TrainingDiverged", "RUN_CONTROL_FIELDS", "config_changes", "check_resume", "process_rank_world",
           "sum_over_processes", "batch_share", "small_gain_check", "mismatch_gain_bound", "linear_mismatch_channel", "MismatchGainBound",
           "SmallGainReport", "plants", "LinearObserver", "OutputFeedback"]
