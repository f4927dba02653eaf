"""The built-in tabletop benchmark: four LIBERO-like suites, fast enough for a laptop CPU."""

from vlarmor.envs.tabletop.env import (
    SIM_VERSION,
    PatchPose,
    TabletopEnv,
    TabletopVecEnv,
    sample_patch_pose,
)
from vlarmor.envs.tabletop.tasks import SUITES, Task, get_task, suite_tasks

__all__ = [
    "SIM_VERSION", "SUITES", "PatchPose", "Task", "TabletopEnv", "TabletopVecEnv", "get_task",
    "sample_patch_pose", "suite_tasks",
]
