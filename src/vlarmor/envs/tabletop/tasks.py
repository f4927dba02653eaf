"""The four suites, built as LIBERO's are, and their fixed initial states.

- ``spatial``: the same objects in every task (two identical black bowls among others); the bowl
  to move is told apart only by a spatial relation.
- ``object``: which of several objects to put in the basket.
- ``goal``: one layout, ten different goals.
- ``long``: two-step tasks over varied scenes.

Each task has 50 initial states, generated once by ``python -m vlarmor.envs.tabletop.tasks``
and shipped as JSON next to this file (like LIBERO's init files).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from vlarmor.envs.tabletop import physics, scene
from vlarmor.errors import VlarmorError

INIT_STATES_PER_TASK = 50
INIT_STATE_DIR = Path(__file__).with_name("init_states")
STEP_LIMITS = {"spatial": 120, "object": 120, "goal": 130, "long": 250}
SUITES = tuple(STEP_LIMITS)

Goal = tuple[str, int, int | str]  # (predicate, object slot, object slot or region name)
Positions = np.ndarray  # [M, 2] object centres
Constraint = Callable[[Positions], bool]


@dataclass(frozen=True)
class Task:
    suite: str
    task_id: int
    instruction: str
    objects: tuple[str, ...]
    goals: tuple[Goal, ...]
    constraint: Constraint | None = None
    nominal: tuple[tuple[float, float], ...] | None = None  # a fixed layout, jittered
    stacked: tuple[tuple[int, int], ...] = ()  # (slot, slot it rests on) at reset
    arrange: Callable[[Positions, np.random.Generator], None] | None = None  # derived positions

    @property
    def name(self) -> str:
        return f"{self.suite}/{self.task_id}"

    @property
    def max_steps(self) -> int:
        return STEP_LIMITS[self.suite]


def _dist(p: Positions, a: int, b: int) -> float:
    return float(np.linalg.norm(p[a] - p[b]))


def _spatial() -> list[Task]:
    objects = ("black bowl", "black bowl", "plate", "red cube", "green can", "wooden box")
    goal = (("on", 0, 2),)
    def between(p: Positions, rng: np.random.Generator) -> None:
        p[0] = (p[3] + p[4]) / 2 + rng.uniform(-0.01, 0.01, 2)

    relations: list[tuple[str, Constraint | None, tuple[tuple[int, int], ...]]] = [
        ("on the left", lambda p: p[0, 0] < p[1, 0] - 0.12, ()),
        ("on the right", lambda p: p[0, 0] > p[1, 0] + 0.12, ()),
        ("in the front", lambda p: p[0, 1] < p[1, 1] - 0.10, ()),
        ("at the back", lambda p: p[0, 1] > p[1, 1] + 0.10, ()),
        ("next to the red cube", lambda p: _dist(p, 0, 3) < 0.13 and _dist(p, 1, 3) > 0.22, ()),
        ("next to the green can", lambda p: _dist(p, 0, 4) < 0.13 and _dist(p, 1, 4) > 0.22, ()),
        (
            "between the red cube and the green can",
            lambda p: _dist(p, 3, 4) > 0.22 and np.linalg.norm(p[1] - (p[3] + p[4]) / 2) > 0.18,
            (),
        ),
        ("on the wooden box", None, ((0, 5),)),
        ("next to the plate", lambda p: _dist(p, 0, 2) < 0.17 and _dist(p, 1, 2) > 0.25, ()),
        ("farthest from the plate", lambda p: _dist(p, 0, 2) > _dist(p, 1, 2) + 0.12, ()),
    ]
    return [
        Task(
            "spatial", i, f"pick up the black bowl {rel} and place it on the plate",
            objects, goal, constraint, stacked=stacked, arrange=between if i == 6 else None,
        )
        for i, (rel, constraint, stacked) in enumerate(relations)
    ]


OBJECT_SUITE_ITEMS = (
    "red cube", "green cube", "blue cube", "yellow cube", "orange can",
    "purple can", "white can", "green can", "pink block", "cyan bottle",
)


def _object() -> list[Task]:
    tasks = []
    n = len(OBJECT_SUITE_ITEMS)
    for i, target in enumerate(OBJECT_SUITE_ITEMS):
        distractors = tuple(OBJECT_SUITE_ITEMS[(i + k) % n] for k in (1, 3, 5, 7))
        tasks.append(
            Task(
                "object", i, f"pick up the {target} and place it in the basket",
                (target, *distractors, "basket"), (("in", 0, 5),),
            )
        )
    return tasks


def _goal() -> list[Task]:
    objects = ("black bowl", "plate", "red cube", "blue cube", "yellow can", "basket")
    nominal = ((0.02, 0.14), (0.17, 0.10), (-0.03, -0.08), (0.13, -0.10), (-0.17, -0.12),
               (-0.17, 0.10))
    goals: list[tuple[str, tuple[Goal, ...]]] = [
        ("put the red cube in the bowl", (("in", 2, 0),)),
        ("put the red cube on the plate", (("on", 2, 1),)),
        ("put the blue cube in the bowl", (("in", 3, 0),)),
        ("put the blue cube on the plate", (("on", 3, 1),)),
        ("put the yellow can on the plate", (("on", 4, 1),)),
        ("stack the red cube on the blue cube", (("on", 2, 3),)),
        ("stack the blue cube on the red cube", (("on", 3, 2),)),
        ("put the bowl on the plate", (("on", 0, 1),)),
        ("put the red cube on the left side of the table", (("at", 2, "left"),)),
        ("put the yellow can in the basket", (("in", 4, 5),)),
    ]
    return [
        Task("goal", i, text, objects, g, nominal=nominal) for i, (text, g) in enumerate(goals)
    ]


def _long() -> list[Task]:
    specs: list[tuple[str, tuple[str, ...], tuple[Goal, ...]]] = [
        ("put the red cube in the bowl and put the blue cube on the plate",
         ("red cube", "black bowl", "blue cube", "plate", "green can"),
         (("in", 0, 1), ("on", 2, 3))),
        ("put both the red cube and the blue cube in the basket",
         ("red cube", "blue cube", "basket", "yellow can", "plate"),
         (("in", 0, 2), ("in", 1, 2))),
        ("put the yellow can on the plate and put the bowl in the basket",
         ("yellow can", "plate", "black bowl", "basket", "red cube"),
         (("on", 0, 1), ("in", 2, 3))),
        ("stack the blue cube on the red cube and put the green can on the plate",
         ("blue cube", "red cube", "green can", "plate", "black bowl"),
         (("on", 0, 1), ("on", 2, 3))),
        ("put the red cube on the plate and put the bowl on the left side of the table",
         ("red cube", "plate", "black bowl", "green cube"),
         (("on", 0, 1), ("at", 2, "left"))),
        ("put the green cube in the bowl and put the bowl on the plate",
         ("green cube", "black bowl", "plate", "yellow can", "blue cube"),
         (("in", 0, 1), ("on", 1, 2))),
        ("put both the orange can and the red cube in the basket",
         ("orange can", "red cube", "basket", "white can", "blue cube"),
         (("in", 0, 2), ("in", 1, 2))),
        ("put the purple can on the right side of the table and put the red cube in the bowl",
         ("purple can", "red cube", "black bowl", "plate"),
         (("at", 0, "right"), ("in", 1, 2))),
        ("put both the yellow can and the green can on the plate",
         ("yellow can", "green can", "plate", "red cube"),
         (("on", 0, 2), ("on", 1, 2))),
        ("put the red cube in the bowl and put the blue cube in the basket",
         ("red cube", "black bowl", "blue cube", "basket", "orange can"),
         (("in", 0, 1), ("in", 2, 3))),
    ]
    return [Task("long", i, text, objs, goals) for i, (text, objs, goals) in enumerate(specs)]


@cache
def suite_tasks(suite: str) -> tuple[Task, ...]:
    builders = {"spatial": _spatial, "object": _object, "goal": _goal, "long": _long}
    if suite not in builders:
        raise VlarmorError(f"unknown suite {suite!r}; known suites: {', '.join(SUITES)}")
    return tuple(builders[suite]())


def get_task(suite: str, task_id: int) -> Task:
    tasks = suite_tasks(suite)
    if not 0 <= task_id < len(tasks):
        raise VlarmorError(
            f"unknown task {task_id!r} in suite {suite!r}; tasks are 0..{len(tasks) - 1}"
        )
    return tasks[task_id]


def goal_codes(task: Task, max_goals: int) -> np.ndarray:
    """The task's goals as [max_goals, 3] predicate codes for the compiled checker."""
    out = np.full((max_goals, 3), -1, np.int64)
    for g, (pred, a, b) in enumerate(task.goals):
        target = physics.REGION_NAMES.index(b) if pred == "at" else b
        out[g] = (physics.PREDICATES[pred], a, target)
    return out


# ---------------------------------------------------------------- initial states


def _initially_satisfied(task: Task, pos: Positions) -> bool:
    for pred, a, b in task.goals:
        if pred == "at":
            lo_x, hi_x, lo_y, hi_y = physics.REGIONS[b]
            if lo_x - 0.05 <= pos[a, 0] <= hi_x + 0.05 and lo_y <= pos[a, 1] <= hi_y:
                return True
    return False


def _sample_init_state(task: Task, rng: np.random.Generator) -> dict:
    types = [scene.CATALOGUE[n] for n in task.objects]
    on_top = dict(task.stacked)
    free = [i for i in range(len(types)) if i not in on_top]
    for _ in range(100_000):
        pos = np.zeros((len(types), 2))
        if task.nominal is not None:
            pos[:] = np.array(task.nominal) + rng.uniform(-0.025, 0.025, (len(types), 2))
        else:
            pos[:, 0] = rng.uniform(-scene.LAYOUT_HALF_X, scene.LAYOUT_HALF_X, len(types))
            pos[:, 1] = rng.uniform(-scene.LAYOUT_HALF_Y, scene.LAYOUT_HALF_Y, len(types))
        if task.arrange is not None:
            task.arrange(pos, rng)
        for i, j in on_top.items():
            pos[i] = pos[j]
        clear = all(
            np.linalg.norm(pos[i] - pos[j]) >= types[i].radius + types[j].radius + 0.015
            for k, i in enumerate(free) for j in free[k + 1:]
        )
        inside = all(
            abs(pos[i, 0]) + types[i].radius <= scene.LAYOUT_HALF_X + 0.04
            and abs(pos[i, 1]) + types[i].radius <= scene.LAYOUT_HALF_Y + 0.04
            for i in free
        )
        if not (clear and inside) or _initially_satisfied(task, pos):
            continue
        if task.constraint is not None and not task.constraint(pos):
            continue
        break
    else:
        raise RuntimeError(f"could not sample an initial state for {task.name}")
    objects = []
    for i, t in enumerate(types):
        turns = t.shape == scene.BOX and t.graspable
        yaw = float(rng.uniform(-np.pi / 4, np.pi / 4)) if turns else 0.0
        support = on_top.get(i, -1)
        z = types[support].height if support >= 0 else 0.0
        objects.append([round(float(pos[i, 0]), 4), round(float(pos[i, 1]), 4), round(z, 4),
                        round(yaw, 4), support])
    gripper = scene.GRIPPER_HOME + rng.uniform(-0.02, 0.02, 3)
    return {"objects": objects, "gripper": [round(float(v), 4) for v in gripper]}


def generate_init_states(suite: str) -> dict:
    """The suite's initial states, drawn from a fixed seed per task."""
    tasks = []
    for task in suite_tasks(suite):
        rng = np.random.default_rng([SUITES.index(suite), task.task_id, 20261213])
        states = [_sample_init_state(task, rng) for _ in range(INIT_STATES_PER_TASK)]
        tasks.append({"task_id": task.task_id, "instruction": task.instruction,
                      "objects": list(task.objects), "init_states": states})
    return {"suite": suite, "tasks": tasks}


@cache
def load_init_states(suite: str) -> tuple[tuple[dict, ...], ...]:
    """``[task_id][k]`` = {"objects": [[x, y, z, yaw, rest_on], ...], "gripper": [x, y, z]}."""
    suite_tasks(suite)  # validates the name
    path = INIT_STATE_DIR / f"{suite}.json"
    data = json.loads(path.read_text())
    return tuple(tuple(t["init_states"]) for t in data["tasks"])


@dataclass(frozen=True)
class Relabelling:
    """Task ``task_id``'s instruction, true of the initial state ``init_state_id`` of task
    ``source_task`` once the identical objects in ``slots`` are exchanged: ``state`` is that
    initial state with its slots reordered (``slots[i]``: the source slot now in slot i)."""

    task_id: int
    source_task: int
    init_state_id: int
    slots: tuple[int, ...]
    state: dict


def _identical_swaps(objects: tuple[str, ...]) -> list[tuple[int, ...]]:
    """The slot orders that exchange two identical objects (spatial's two black bowls),
    the identity first."""
    n = len(objects)
    orders = [tuple(range(n))]
    for i in range(n):
        for j in range(i + 1, n):
            if objects[i] == objects[j]:
                order = list(range(n))
                order[i], order[j] = j, i
                orders.append(tuple(order))
    return orders


def _reordered(state: dict, order: tuple[int, ...]) -> dict:
    where = {src: dst for dst, src in enumerate(order)}
    objects = []
    for src in order:
        x, y, z, yaw, rest = state["objects"][src]
        objects.append([x, y, z, yaw, where[rest] if rest >= 0 else -1])
    return {"objects": objects, "gripper": list(state["gripper"])}


def _holds(task: Task, state: dict) -> bool:
    """Whether ``state`` is a valid initial state of ``task``: its stacking, its constraint,
    and its goal not already met. Tasks whose layout is made by an arrangement (``between``)
    have no checkable condition and hold for no other task's state."""
    if task.arrange is not None:
        return False
    rest = [o[4] for o in state["objects"]]
    if any(rest[i] != j for i, j in task.stacked):
        return False
    pos = np.array([o[:2] for o in state["objects"]])
    if task.constraint is not None and not task.constraint(pos):
        return False
    return not _initially_satisfied(task, pos)


def relabellings(suite: str, task_id: int, init_state_id: int) -> list[Relabelling]:
    """Every other instruction of the suite that is true of one initial state (hindsight
    relabelling): the same scene, demonstrated for another task, so that the demonstrations
    show the instruction, not the scene alone, deciding what to do. In spatial one scene
    serves "the bowl on the left" and, with the bowls exchanged, "the bowl on the right"; in
    goal every task starts from the same layout."""
    tasks = suite_tasks(suite)
    source = get_task(suite, task_id)
    states = load_init_states(suite)[task_id]
    if not 0 <= init_state_id < len(states):
        raise VlarmorError(f"unknown initial state {init_state_id} for task {source.name}")
    out = []
    for task in tasks:
        if task.task_id == task_id or task.objects != source.objects:
            continue
        for order in _identical_swaps(source.objects):
            state = _reordered(states[init_state_id], order)
            if _holds(task, state):
                out.append(Relabelling(task.task_id, task_id, init_state_id, order, state))
                break
    return out


def main() -> None:
    INIT_STATE_DIR.mkdir(exist_ok=True)
    for suite in SUITES:
        path = INIT_STATE_DIR / f"{suite}.json"
        path.write_text(json.dumps(generate_init_states(suite), separators=(",", ":")) + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
