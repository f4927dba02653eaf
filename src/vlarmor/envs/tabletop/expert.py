"""A scripted expert with privileged state: pick, carry, place, one goal after another.

Closed loop: every step it re-reads the simulator state and heads for the current waypoint, so
optional action noise (for more varied demonstrations) is corrected as it goes. Three kinds of
noise, all DART-style (the label stays the expert's command): small Gaussian jitter on every
step; occasional bursts of a few steps in one random direction, which take the gripper
centimetres off the expert's path so that the demonstrations show how to come back; and
occasional early closes, a few steps of closing the fingers, holding still, on the way down to an
object and out of any object's reach, so that the demonstrations show fingers closed on nothing
opening again. A policy that closes too early has otherwise never seen what to do next.
"""

from __future__ import annotations

import numpy as np

from vlarmor.envs.tabletop import physics, scene
from vlarmor.envs.tabletop.env import TabletopVecEnv
from vlarmor.envs.tabletop.tasks import goal_codes

APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT, DONE = range(9)
CLEAR_HEIGHT = 0.13  # carried objects' bottoms stay above the tallest object
TOLERANCE = 0.004
MAX_CLOSE_STEPS = 8
# within this of its target in x and y, StateExpert corrects sideways at its height instead of
# going back up (noise would otherwise send it up from every near miss)
SLIDE = 0.06


class ScriptedExpert:
    """Actions for every environment of a ``TabletopVecEnv``; ``reset(env_ids)`` after resets."""

    def __init__(self, env: TabletopVecEnv, noise: float = 0.0, seed: int = 0,
                 perturb: float = 0.0, early_close: float = 0.0) -> None:
        if not noise >= 0.0:
            raise ValueError(f"expert noise must be >= 0, got {noise!r}")
        if not 0.0 <= perturb <= 1.0:
            raise ValueError(f"expert perturbation rate must be in [0, 1], got {perturb!r}")
        if not 0.0 <= early_close <= 1.0:
            raise ValueError(f"expert early-close rate must be in [0, 1], got {early_close!r}")
        self.env = env
        self.noise = float(noise)
        self.perturb = float(perturb)
        self.early_close = float(early_close)
        self.rng = np.random.default_rng(seed)
        self._cat = scene.catalogue_arrays()
        n = env.num_envs
        self.goal = np.zeros(n, np.int64)
        self.phase = np.zeros(n, np.int64)
        self.timer = np.zeros(n, np.int64)
        self.place = np.zeros((n, 3))  # target centre x, y and support height of the goal
        self.burst_left = np.zeros(n, np.int64)
        self.burst_dir = np.zeros((n, 3))
        self.closing_left = np.zeros(n, np.int64)

    def reset(self, env_ids=None) -> None:
        ids = range(self.env.num_envs) if env_ids is None else env_ids
        for e in ids:
            self.goal[e], self.phase[e], self.timer[e] = 0, APPROACH, 0
            self.burst_left[e] = self.closing_left[e] = 0

    def act(self) -> np.ndarray:
        return self.act_and_label()[0]

    def act_and_label(self) -> tuple[np.ndarray, np.ndarray]:
        """(actions to execute, with the noise; the expert's own commands, without it).
        Training on the commands from the states the noisy actions reach is DART."""
        s = self.env.state()
        commands = np.zeros((self.env.num_envs, 4))
        for e in range(self.env.num_envs):
            commands[e] = self._act_one(e, s)
        actions = commands.copy()
        if self.noise > 0:
            actions[:, :3] += self.rng.normal(0.0, self.noise, (self.env.num_envs, 3))
        if self.perturb > 0:
            n = self.env.num_envs
            # no burst while releasing: carried off as the fingers open, the object would
            # drop off target with nothing left to correct
            start = (self.burst_left == 0) & (self.rng.random(n) < self.perturb) & (
                self.phase != RELEASE)
            self.burst_left[start] = self.rng.integers(2, 6, start.sum())
            self.burst_dir[start] = self.rng.uniform(-1.0, 1.0, (start.sum(), 3))
            on = self.burst_left > 0
            actions[on, :3] = self.burst_dir[on]
            self.burst_left[on] -= 1
        if self.early_close > 0:
            n = self.env.num_envs
            may = (self.burst_left == 0) & (self.closing_left == 0) & np.isin(
                self.phase, (APPROACH, DESCEND)) & ~self._within_reach(s)
            start = may & (self.rng.random(n) < self.early_close)
            self.closing_left[start] = self.rng.integers(1, 5, start.sum())
            on = self.closing_left > 0
            actions[on] = (0.0, 0.0, 0.0, 1.0)
            self.closing_left[on] -= 1
        return np.clip(actions, -1.0, 1.0), np.clip(commands, -1.0, 1.0)

    def moving(self) -> np.ndarray:
        """[N] the object slot the expert is moving or about to move (its last goal's once
        done)."""
        return np.array([task.goals[min(g, len(task.goals) - 1)][1]
                         for task, g in zip(self.env.tasks, self.goal, strict=True)])

    def _within_reach(self, s: dict) -> np.ndarray:
        """[N] whether closing fingers, held still, might grasp some object: the physics' grasp
        window (``physics.step``) widened by a centimetre."""
        grip, pos, cats = s["grip_pos"], s["obj_pos"], s["obj_cat"]
        half = self._cat["half"][np.maximum(cats, 0)]  # [N, O, 3]
        graspable = (cats >= 0) & ((self._cat["flags"][np.maximum(cats, 0)] & scene.GRASPABLE) > 0)
        d = grip[:, None] - pos
        xy, margin = scene.GRASP_XY + 0.01, 0.01
        near = (np.abs(d[..., 0]) < xy) & (np.abs(d[..., 1]) < xy) & (
            d[..., 2] > -scene.GRASP_BELOW - margin) & (
            d[..., 2] < scene.GRASP_UP * half[..., 2] + margin)
        return (graspable & near).any(1) | (s["held"] >= 0)

    # ----------------------------------------------------------------------------------
    def _act_one(self, e: int, s: dict) -> np.ndarray:
        task = self.env.tasks[e]
        grip = s["grip_pos"][e]
        if self.goal[e] >= len(task.goals):
            self.phase[e] = DONE
        if self.phase[e] == DONE:
            return np.array([0.0, 0.0, 0.0, -1.0])
        pred, a, b = task.goals[self.goal[e]]
        obj = s["obj_pos"][e, a]
        cat = s["obj_cat"][e, a]
        height = self._cat["half"][cat, 2]
        held = s["held"][e] == a
        phase = self.phase[e]
        grip_cmd = 1.0 if phase in (CLOSE, LIFT, CARRY, LOWER) else -1.0
        # where the fingertips sit relative to the object's base while holding it
        grasp_dz = min(0.35 * height, 0.015)
        target = grip.copy()
        if phase == APPROACH:
            target = np.array([obj[0], obj[1], obj[2] + grasp_dz + 0.08])
        elif phase == DESCEND:
            target = np.array([obj[0], obj[1], obj[2] + grasp_dz])
        elif phase == CLOSE:
            self.timer[e] += 1
            if held:
                self.phase[e] = LIFT
                self.place[e] = self._place_target(e, s, pred, a, b)
            elif self.timer[e] > MAX_CLOSE_STEPS:
                self.phase[e], self.timer[e] = APPROACH, 0
        elif phase in (LIFT, CARRY, LOWER):
            if not held:  # dropped: start this goal again
                self.phase[e] = APPROACH
                return np.array([0.0, 0.0, 0.0, -1.0])
            offset = obj[2] - grip[2]  # object base below the fingertips (negative)
            carry_z = CLEAR_HEIGHT - offset
            px, py, top = self.place[e]
            if phase == LIFT:
                target = np.array([grip[0], grip[1], carry_z])
            elif phase == CARRY:
                target = np.array([px, py, carry_z])
            else:
                target = np.array([px, py, top + 0.012 - offset])
        elif phase == RELEASE:  # open, holding still, until the object slips out
            if not held:
                self.phase[e], self.timer[e] = RETREAT, 0
        elif phase == RETREAT:
            self.timer[e] += 1
            target = np.array([grip[0], grip[1], grip[2] + 0.05])
            if self.timer[e] >= 3:
                self.goal[e] += 1
                self.phase[e], self.timer[e] = APPROACH, 0
        if phase in (APPROACH, DESCEND, LIFT, CARRY, LOWER) and self.phase[e] == phase:
            err = target - grip
            tol = TOLERANCE if phase in (DESCEND, LOWER, CARRY) else 2 * TOLERANCE
            # the fingers must be wide open before they close on an object (after an early
            # close they are still opening)
            ready = phase != DESCEND or s["grip_width"][e] >= scene.GRIPPER_MAX_WIDTH - 1e-9
            if np.abs(err).max() < tol and ready:
                self.phase[e] = {APPROACH: DESCEND, DESCEND: CLOSE, LIFT: CARRY,
                                 CARRY: LOWER, LOWER: RELEASE}[phase]
                self.timer[e] = 0
        return self._towards(target, grip, grip_cmd)

    @staticmethod
    def _towards(target: np.ndarray, grip: np.ndarray, grip_cmd: float) -> np.ndarray:
        delta = np.clip((target - grip) / scene.MAX_DELTA, -1.0, 1.0)
        return np.array([delta[0], delta[1], delta[2], grip_cmd])

    def _place_target(self, e: int, s: dict, pred: str, a: int, b) -> np.ndarray:
        """Where to put object ``a``: a free spot on/in ``b`` or inside a region."""
        pos, cats, rest = s["obj_pos"][e], s["obj_cat"][e], s["rest_on"][e]
        others = [q for q in range(len(cats)) if cats[q] >= 0 and q != a]
        if pred in ("on", "in"):
            cb = cats[b]
            container = bool(self._cat["flags"][cb] & scene.CONTAINER)
            top = pos[b, 2] + (scene.CONTAINER_FLOOR if container else self._cat["half"][cb, 2])
            reach = 0.0 if self._cat["half"][cb, 0] < 0.045 else 0.45 * self._cat["half"][cb, 0]
            occupants = [q for q in others if rest[q] == b]
            candidates = [pos[b, :2]] + [
                pos[b, :2] + reach * np.array([np.cos(t), np.sin(t)])
                for t in np.linspace(0, 2 * np.pi, 8, endpoint=False)
            ]
            spot = max(candidates, key=lambda c: _clearance(c, pos, occupants))
            return np.array([spot[0], spot[1], top])
        if pred == "at":
            lo_x, hi_x, lo_y, hi_y = physics.REGIONS[b]
            lo_y, hi_y = max(lo_y, -scene.LAYOUT_HALF_Y), min(hi_y, scene.LAYOUT_HALF_Y)
            xs = np.linspace(lo_x + 0.04, hi_x - 0.04, 5)
            ys = np.linspace(lo_y + 0.03, hi_y - 0.03, 7)
            grid = [np.array([x, y]) for x in xs for y in ys]
            spot = max(grid, key=lambda c: _clearance(c, pos, others))
            return np.array([spot[0], spot[1], 0.0])
        side = -1.0 if pred == "left_of" else 1.0
        spot = pos[b, :2] + np.array([side * 0.1, 0.0])
        return np.array([spot[0], spot[1], 0.0])


def _clearance(point: np.ndarray, pos: np.ndarray, objects: list[int]) -> float:
    if not objects:
        return 1.0
    return float(min(np.linalg.norm(point - pos[q, :2]) for q in objects))


class StateExpert(ScriptedExpert):
    """The scripted expert with its goal and phase read from the state at every step instead of
    remembered: the first goal that does not hold yet, and from where the gripper, its fingers
    and the object are, whether to approach, descend, close, lift, carry, lower or release.

    ``ScriptedExpert`` is a phase machine: its command depends on the history that brought it
    to a state. That is fine for driving, and wrong for labelling states it did not drive into
    (DAgger): where a policy has brought the fingers down to the object, the phase machine is
    still approaching and asks to go back up and open. This one's command is a function of the
    state alone, so it labels any state the same way. It does not retreat after a release (a
    retreat is a memory of having released); it heads for the next object's waypoint instead.
    """

    def _act_one(self, e: int, s: dict) -> np.ndarray:
        task = self.env.tasks[e]
        grip = s["grip_pos"][e]
        codes = goal_codes(task, len(task.goals))
        held = s["held"][e]
        # a goal holds as if nothing were held, unless its own object is: a cube put in the
        # bowl stays put in it while the next goal carries the bowl away
        holds = np.zeros((1, len(codes)), np.bool_)
        physics.goals_hold(codes[None], s["obj_pos"][e : e + 1], s["rest_on"][e : e + 1],
                           np.full(1, -1, np.int64), physics.REGION_ARRAY, holds)
        for g in range(len(task.goals)):
            if not holds[0, g] or held == task.goals[g][1]:
                break
        else:
            self.goal[e], self.phase[e] = len(task.goals), DONE
            return np.array([0.0, 0.0, 0.0, -1.0])
        self.goal[e] = g
        pred, a, b = task.goals[g]
        if held >= 0 and held != a:  # the wrong object: let it go where it is
            self.phase[e] = RELEASE
            return np.array([0.0, 0.0, 0.0, -1.0])
        obj = s["obj_pos"][e, a]
        half = self._cat["half"][s["obj_cat"][e, a]]
        near = 1.5 * TOLERANCE  # looser than the phase machine's, so that noise does not flip it
        if held == a:
            px, py, top = self._place_target(e, s, pred, a, b)
            offset = obj[2] - grip[2]
            release_z = top + 0.012 - offset
            xy_err = max(abs(px - grip[0]), abs(py - grip[1]))
            if xy_err < near and abs(release_z - grip[2]) < near:
                self.phase[e] = RELEASE
                return np.array([0.0, 0.0, 0.0, -1.0])
            carry_z = CLEAR_HEIGHT - offset
            if xy_err < near:
                self.phase[e], target = LOWER, np.array([px, py, release_z])
            elif xy_err < SLIDE:
                self.phase[e] = CARRY
                target = np.array([px, py, np.clip(grip[2], release_z, carry_z)])
            elif obj[2] < CLEAR_HEIGHT - 2 * TOLERANCE:
                self.phase[e], target = LIFT, np.array([grip[0], grip[1], carry_z])
            else:
                self.phase[e], target = CARRY, np.array([px, py, carry_z])
            return self._towards(target, grip, 1.0)
        grasp_z = obj[2] + min(0.35 * half[2], 0.015)
        xy_err = max(abs(obj[0] - grip[0]), abs(obj[1] - grip[1]))
        if xy_err < near and abs(grasp_z - grip[2]) < near:
            # closing grasps the object when the fingers pass its width: above it, close;
            # already narrower (closed on nothing), open first
            self.phase[e] = CLOSE
            width = 2.0 * min(half[0], half[1])
            return np.array([0.0, 0.0, 0.0, 1.0 if s["grip_width"][e] > width else -1.0])
        above = grasp_z + 0.08
        if xy_err < 0.01:
            self.phase[e], target = DESCEND, np.array([obj[0], obj[1], grasp_z])
        else:
            z = np.clip(grip[2], grasp_z, above) if xy_err < SLIDE else above
            self.phase[e], target = APPROACH, np.array([obj[0], obj[1], z])
        return self._towards(target, grip, -1.0)


EXPERTS = {"phase": ScriptedExpert, "state": StateExpert}
