"""Optimal transfers of a TPODS module: indirect (PMP + TPBVP) and direct methods.

Typical use::

    from tpods_vision.trajectory import TrajectoryConfig, problem_from_config, solve
    res = solve(problem_from_config(TrajectoryConfig()))
    t, states, thrusts = res.as_reference(dt=0.1)
"""

from tpods_vision.trajectory.bvp import solve_tpbvp
from tpods_vision.trajectory.direct import direct_result, solve_direct
from tpods_vision.trajectory.problem import TrajectoryConfig, TrajectoryProblem, pose_at_rest
from tpods_vision.trajectory.result import TrajectoryReference, TrajectoryResult
from tpods_vision.trajectory.solve import problem_from_config, solve

__all__ = ["TrajectoryConfig", "TrajectoryProblem", "TrajectoryReference", "TrajectoryResult",
           "direct_result", "pose_at_rest", "problem_from_config", "solve", "solve_direct",
           "solve_tpbvp"]
