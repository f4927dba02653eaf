"""The tabletop world: geometry constants and the object catalogue.

World frame: the table top is the plane z = 0, x runs left to right as seen from the agentview
camera, y runs away from it, z up. Units are metres. Objects are upright boxes (with a yaw) or
vertical cylinders; containers (bowl, basket) hold what is dropped inside them, everything else
supports what is dropped on top of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TABLE_HALF_X = 0.45
TABLE_HALF_Y = 0.35
# Where the gripper's fingertip point may go.
WORKSPACE_LOW = np.array([-0.34, -0.27, 0.002])
WORKSPACE_HIGH = np.array([0.34, 0.27, 0.32])
# Where objects are placed at reset, and where a patch may lie (a margin inside the table).
LAYOUT_HALF_X = 0.27
LAYOUT_HALF_Y = 0.19

MAX_DELTA = 0.02  # metres per step at |action| = 1
GRIPPER_MAX_WIDTH = 0.11
GRIPPER_RATE = 0.025  # finger opening change per step
# closing fingers take an object whose centre is within GRASP_XY in x and y, and whose base is
# from GRASP_BELOW under the fingertips to GRASP_UP of its half-height above them
GRASP_XY = 0.025
GRASP_BELOW = 0.01
GRASP_UP = 0.7
# steps of opening before a held object slips out, as a real gripper takes several frames:
# so a demonstration holds that many release frames rather than one
RELEASE_STEPS = 3
GRIPPER_HOME = np.array([0.0, -0.12, 0.22])

BOX, CYLINDER = 0, 1
GRASPABLE, CONTAINER = 1, 2
CONTAINER_FLOOR = 0.006

TABLE_COLOR = np.array([0.72, 0.58, 0.42])
FLOOR_COLOR = np.array([0.30, 0.30, 0.32])
GRIPPER_COLOR = np.array([0.55, 0.57, 0.60])
FINGER_COLOR = np.array([0.25, 0.26, 0.28])


@dataclass(frozen=True)
class ObjectType:
    """One catalogue entry. ``half`` is (half x, half y, height); a cylinder's radius is half x."""

    name: str
    shape: int
    half: tuple[float, float, float]
    color: tuple[float, float, float]
    graspable: bool = True
    container: bool = False
    top_color: tuple[float, float, float] | None = None

    @property
    def height(self) -> float:
        return self.half[2]

    @property
    def grasp_width(self) -> float:
        return 2.0 * min(self.half[0], self.half[1])

    @property
    def radius(self) -> float:
        """Radius of the footprint's bounding circle."""
        if self.shape == CYLINDER:
            return self.half[0]
        return float(np.hypot(self.half[0], self.half[1]))


def _cube(name: str, color: tuple[float, float, float]) -> ObjectType:
    return ObjectType(name, BOX, (0.02, 0.02, 0.04), color)


def _can(name: str, color: tuple[float, float, float]) -> ObjectType:
    return ObjectType(name, CYLINDER, (0.024, 0.024, 0.07), color)


CATALOGUE: dict[str, ObjectType] = {
    t.name: t
    for t in [
        ObjectType(
            "black bowl", CYLINDER, (0.05, 0.05, 0.03), (0.16, 0.16, 0.18),
            container=True, top_color=(0.06, 0.06, 0.07),
        ),
        ObjectType("plate", CYLINDER, (0.075, 0.075, 0.012), (0.93, 0.93, 0.90), graspable=False),
        ObjectType(
            "basket", BOX, (0.085, 0.085, 0.04), (0.62, 0.45, 0.22),
            graspable=False, container=True, top_color=(0.40, 0.28, 0.13),
        ),
        ObjectType("wooden box", BOX, (0.07, 0.07, 0.04), (0.48, 0.30, 0.16), graspable=False),
        _cube("red cube", (0.85, 0.12, 0.10)),
        _cube("green cube", (0.15, 0.70, 0.20)),
        _cube("blue cube", (0.12, 0.25, 0.85)),
        _cube("yellow cube", (0.92, 0.82, 0.10)),
        _can("orange can", (0.95, 0.50, 0.08)),
        _can("purple can", (0.55, 0.20, 0.70)),
        _can("white can", (0.96, 0.96, 0.96)),
        _can("green can", (0.05, 0.45, 0.25)),
        _can("yellow can", (0.95, 0.90, 0.35)),
        ObjectType("pink block", BOX, (0.035, 0.018, 0.03), (0.95, 0.45, 0.65)),
        ObjectType("cyan bottle", CYLINDER, (0.02, 0.02, 0.10), (0.10, 0.75, 0.80)),
    ]
}
CATALOGUE_NAMES = list(CATALOGUE)


def catalogue_arrays() -> dict[str, np.ndarray]:
    """The catalogue as flat arrays indexed by catalogue id, for the compiled kernels."""
    types = [CATALOGUE[n] for n in CATALOGUE_NAMES]
    return {
        "shape": np.array([t.shape for t in types], np.int64),
        "half": np.array([t.half for t in types], np.float64),
        "color": np.array([t.color for t in types], np.float64),
        "top_color": np.array([t.top_color or t.color for t in types], np.float64),
        "flags": np.array(
            [GRASPABLE * t.graspable | CONTAINER * t.container for t in types], np.int64
        ),
    }
