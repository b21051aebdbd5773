"""Simulation: the robot in MuJoCo, gymnasium environments for both policies, scripted behaviours.

Importing registers ``gapperc/GapBehaviour-v0`` and ``gapperc/BehaviourSelection-v0``.
"""
import gymnasium as gym

from gapperc.sim.envs import BehaviourSelectionEnv, GapBehaviourEnv
from gapperc.sim.physics import CONTROL_DT, DriveParams, RobotSim
from gapperc.sim.scripted import Context, go_to_goal, scripted_gap

for _id, _entry in (("gapperc/GapBehaviour-v0", "gapperc.sim.envs:GapBehaviourEnv"),
                    ("gapperc/BehaviourSelection-v0", "gapperc.sim.envs:BehaviourSelectionEnv")):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, disable_env_checker=True)

__all__ = ["BehaviourSelectionEnv", "CONTROL_DT", "Context", "DriveParams", "GapBehaviourEnv", "RobotSim",
           "go_to_goal", "scripted_gap"]
