"""The frozen low-level actor of the embedded stack: executes grounded subgoals at the control level.

``pick/place/press/move/push <object> at <y, x>`` becomes a motion program (approach at bounded speed, then
close, hold or open; ``move`` approaches carrying what is held and waits a moment; ``push`` closes low where
it is, which grips a cube beside it for sliding, approaches, and opens). Execution noise mirrors a real
grounded VLA: the target is jittered by a Gaussian of ``jitter_px`` per subgoal (drawn from the episode's own
generator), and the world makes an off-centre grasp slip now and then
(:data:`robosteer.envs.memtable.world.SLIP_GAIN`). Together they put the oracle planner at ~90-95% on the
Permanence tasks, as GroundSG + oracle is in "Memory-Augmented VLM Planners for Long-Horizon VLA Control via
RL".

Given no grounded subgoal (the ``none`` planner), the actor reaches for a random visible object of a kind the
instruction names, with ``ungrounded_jitter_px`` of noise: a language-only policy that has to guess.
"""

from __future__ import annotations

import numpy as np

from robosteer.coords import Subgoal
from robosteer.envs.memtable.spec import VERBS
from robosteer.envs.memtable.world import GRIPPER_SPEED, LOW_GRIP, World, episode_rng

IDLE, APPROACH, CLOSE, HOLD, OPEN, PRECLOSE = 0, 1, 2, 3, 4, 5
HOLD_STEPS = 3
ACTOR_VERBS = VERBS


class GroundedActor:
    """Batched over the N episodes of a :class:`World`. ``begin`` a subgoal per episode, then ``act``."""

    def __init__(self, jitter_px: float = 2.5, ungrounded_jitter_px: float = 6.0):
        self.jitter_px = jitter_px
        self.ungrounded_jitter_px = ungrounded_jitter_px

    def reset(self, world: World) -> None:
        n = world.n
        self.rng = [episode_rng(s.seed, "actor") for s in world.specs]
        self.phase = np.zeros(n, np.int64)
        self.verb = np.zeros(n, np.int64)
        self.target = np.zeros((n, 2))
        self.timer = np.zeros(n, np.int64)

    @property
    def done(self) -> np.ndarray:
        return self.phase == IDLE

    def begin(self, world: World, i: int, subgoal: Subgoal | None) -> bool:
        """Start executing ``subgoal`` (pixel space) in episode ``i``; ``None`` acts on the instruction alone.
        Returns False (and stays idle) for a verb the actor does not know."""
        rng = self.rng[i]
        if subgoal is None:
            cand = [o for o in world.visible_objects(i) if o[0].split(":")[0] in world.specs[i].instruction.lower()]
            cand = [o for o in cand if not o[0].endswith("lifted")]
            if not cand:
                return False
            ap, y, x = cand[int(rng.integers(len(cand)))]
            verb = "press" if ap.startswith("button") else ("place" if world.held[i] >= 0 else "pick")
            sigma = self.ungrounded_jitter_px
        else:
            if subgoal.verb not in ACTOR_VERBS:
                return False
            verb, (y, x) = subgoal.verb, subgoal.pixel_yx
            sigma = self.jitter_px
        dy, dx = rng.normal(0.0, sigma, size=2)
        self.target[i] = (min(max(y + dy, 0.0), 255.0), min(max(x + dx, 0.0), 255.0))
        self.verb[i] = ACTOR_VERBS.index(verb)
        self.phase[i] = PRECLOSE if verb == "push" else APPROACH
        self.timer[i] = 0
        return True

    def abort(self, mask: np.ndarray) -> None:
        self.phase[mask] = IDLE

    def act(self, world: World) -> np.ndarray:
        """Control-level actions [N, 3] (dy, dx, grip) for the current state; advances the motion programs."""
        n = world.n
        actions = np.zeros((n, 3))
        place = self.verb == ACTOR_VERBS.index("place")
        move = self.verb == ACTOR_VERBS.index("move")
        push = self.verb == ACTOR_VERBS.index("push")
        carrying = (world.held >= 0) | (world.pushing >= 0)
        keep = np.where(world.pushing >= 0, LOW_GRIP, 1.0)  # a pushing gripper stays low
        pre = self.phase == PRECLOSE  # push: close low here first, then approach
        self.phase = np.where(pre, APPROACH, self.phase)
        delta = self.target - world.gpos
        app = (self.phase == APPROACH) & ~pre
        # approach with the gripper open (closed when carrying something to place or move, low when pushing);
        # a pick or press may only close once the gripper is open, so a closing edge exists
        grip = np.where(app, np.where(place | push | (move & carrying), np.where(push, LOW_GRIP, keep), -1.0),
                        np.where(world.gclosed, keep, -1.0))
        grip = np.where(pre, LOW_GRIP, grip)
        arrived = app & (np.abs(delta).max(axis=1) < 0.5) & (place | push | move | ~world.gclosed)
        moving = app & ~arrived
        actions[:, :2] = np.where(moving[:, None], np.clip(delta / GRIPPER_SPEED, -1.0, 1.0), 0.0)
        # after arriving: place and push open, pick and press close, move waits
        self.phase = np.where(arrived, np.where(place | push, OPEN, np.where(move, HOLD, CLOSE)), self.phase)
        close = self.phase == CLOSE
        grip = np.where(close, 1.0, grip)
        hold = self.phase == HOLD
        hold_grip = np.where(move, np.where(carrying, keep, -1.0), 1.0)
        grip = np.where(hold, np.where(self.verb == ACTOR_VERBS.index("press"), -1.0, hold_grip), grip)
        opening = self.phase == OPEN
        grip = np.where(opening, -1.0, grip)
        actions[:, 2] = grip
        # transitions for the next step
        self.timer = np.where(hold, self.timer + 1, 0)
        nxt = self.phase.copy()
        nxt[close] = HOLD
        nxt[hold & (self.timer >= HOLD_STEPS)] = IDLE
        nxt[opening] = IDLE
        nxt[world.done] = IDLE
        self.phase = np.where(world.busy, self.phase, nxt)
        return actions
