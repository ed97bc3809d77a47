"""The MemTable world: N episodes stepped as numpy arrays in one call.

Geometry is the image plane of the 256x256 front camera: positions are pixel ``(y, x)``. The gripper moves at a
bounded speed; closing it over an object grasps it (containers, cubes) or presses it (buttons); opening it
releases what it holds. Task progress is a stage machine (press / pick / place on a target slot) with scripted
events (containers closing, containers swapping) fired when stages complete.

Determinism: every per-step computation is elementwise IEEE arithmetic (no transcendental functions: the arcs
of a swap come from a table built with :mod:`math`), and all randomness is drawn from per-episode generators at
events, so an episode is bit-identical alone or inside any batch.
"""

from __future__ import annotations

import math

import numpy as np

from robosteer.envs.memtable.spec import (
    BIN,
    BUTTON,
    CONTAINER,
    CUBE,
    EMPTY,
    GRASPABLE,
    KIND_NAMES,
    VERBS,
    WALL,
    ZONES,
    EpisodeSpec,
    Event,
)

ONGOING, SUCCESS, FAIL, TIMEOUT = 0, 1, 2, 3
STATUS_NAMES = ("ongoing", "success", "fail", "timeout")

GRIPPER_SPEED = 6.0  # px per step along each axis (bounded gripper speed)
RAISE_PX = 14.0  # how high an open container hovers above its cube
PLACE_TOL = 8.0  # px: a container released farther than this from its slot is misplaced (fail)
SLIP_BASE = 0.009  # slip probability of a perfectly centred grasp
SLIP_GAIN = 0.6  # extra slip probability at (offset / half-size) = 1, quadratic in the offset
EVENT_KINDS = {"close": 1, "swap": 2, "wait": 3, "highlight": 4, "visit": 5, "route": 6}
LOW_GRIP = 0.5  # a grip command in (0, LOW_GRIP] closes low: the gripper pushes instead of grasping
NEAR_PX = 26.0  # place with a side: the held object 'arrives' when it enters this box around the target

_ARC_STEPS = 64
# Smooth 0->1 progress and a 0->1->0 bump, tabulated once so no per-step transcendental call is needed.
_EASE = np.array([0.5 - 0.5 * math.cos(math.pi * i / _ARC_STEPS) for i in range(_ARC_STEPS + 1)])
_BUMP = np.array([math.sin(math.pi * i / _ARC_STEPS) for i in range(_ARC_STEPS + 1)])


def episode_rng(seed: int, stream: str) -> np.random.Generator:
    """An independent generator per (episode seed, purpose): layout, env noise, actor noise, planner."""
    tag = int.from_bytes(stream.encode()[:8].ljust(8, b"\0"), "little")
    return np.random.default_rng([int(seed) & 0xFFFFFFFFFFFFFFFF, tag])


class World:
    """Vectorized state of ``len(specs)`` episodes. Arrays are ``[N, ...]``; ``M`` object slots, ``S`` stages."""

    def __init__(self, specs: list[EpisodeSpec]):
        if not specs:
            raise ValueError("World needs at least one episode spec")
        self.specs = list(specs)
        n = len(specs)
        m = max(len(s.objects) for s in specs)
        s_max = max(len(s.stages) for s in specs)
        self.n, self.m = n, m
        self.kind = np.zeros((n, m), np.int8)
        self.pos = np.zeros((n, m, 2))
        self.home = np.zeros((n, m, 2))  # container slot on the table
        self.half = np.ones((n, m))
        self.color = [[""] * m for _ in range(n)]
        self.covers = np.full((n, m), -1, np.int64)
        self.raise_ = np.zeros((n, m))  # container hover height, px (0: closed on the table)
        self.pressed = np.zeros((n, m), np.int64)  # button: steps since pressed (0: never)
        self.lit = np.zeros((n, m), bool)  # glowing now (a 'highlight' event)
        self.inside = np.zeros((n, m), bool)  # cube put into a bin: out of sight and out of reach
        self.key_pending = np.zeros(n, bool)  # a key stage completed since the last recorded frame
        self.strict = np.array([s.strict for s in specs], bool)
        self.pushing = np.full(n, -1, np.int64)  # cube slid along by a low-closed gripper (-1: none)
        self.lifted = np.zeros((n, m), bool)  # drawn lifted: a held cube, or one carried in a video
        self.entry_side = np.zeros(n, np.int64)  # side (-1 left, +1 right) of the held object's last arrival
        self.near = np.zeros(n, bool)
        self.route: list[np.ndarray | None] = [None] * n
        self.visits = np.zeros(n, np.int64)  # slider arrivals on its mark
        self.on_mark = np.zeros(n, bool)
        self.slider = [s.slider for s in specs]
        self.has_slider = np.array([s.slider is not None for s in specs], bool)
        self.slider_p = np.zeros((n, 2, 2))  # start, mark
        self.press_slip = np.array([s.press_slip for s in specs], bool)
        self.gpos = np.zeros((n, 2))
        self.gclosed = np.zeros(n, bool)
        self.held = np.full(n, -1, np.int64)
        self.t = np.zeros(n, np.int64)
        self.status = np.zeros(n, np.int8)
        self.reason = [""] * n
        self.stage = np.zeros(n, np.int64)
        self.n_stages = np.array([len(s.stages) for s in specs], np.int64)
        self.stage_verb = np.full((n, s_max), -1, np.int64)
        self.stage_target = np.full((n, s_max), -1, np.int64)
        self.max_steps = np.array([s.max_steps for s in specs], np.int64)
        # animation of the running event
        self.anim = np.zeros(n, np.int8)
        self.anim_t = np.zeros(n, np.int64)
        self.anim_len = np.ones(n, np.int64)
        self.swap_ab = np.zeros((n, 2), np.int64)
        self.swap_p0 = np.zeros((n, 2, 2))
        self.swap_perp = np.zeros((n, 2))
        self.queue: list[list[Event]] = [[] for _ in range(n)]
        self.env_rng = [episode_rng(s.seed, "env") for s in specs]
        for i, spec in enumerate(specs):
            for j, o in enumerate(spec.objects):
                self.kind[i, j] = o.kind
                self.pos[i, j] = (o.y, o.x)
                self.home[i, j] = (o.y, o.x)
                self.half[i, j] = o.half
                self.color[i][j] = o.color
                self.covers[i, j] = o.covers
                self.raise_[i, j] = RAISE_PX if o.raised else 0.0
            for k, st in enumerate(spec.stages):
                self.stage_verb[i, k] = VERBS.index(st.verb)
                self.stage_target[i, k] = st.target
            self.gpos[i] = spec.gripper
            if spec.slider is not None:
                obj, mark, _period = spec.slider
                self.slider_p[i] = (self.pos[i, obj], self.pos[i, mark])
            self.queue[i].extend(spec.events.get(-1, ()))
            self._start_next_event(i)

    # ------------------------------------------------------------------ queries
    @property
    def busy(self) -> np.ndarray:
        """[N] bool: a scripted event is running (the robot waits)."""
        return self.anim != 0

    @property
    def done(self) -> np.ndarray:
        return self.status != ONGOING

    def progress(self) -> np.ndarray:
        """[N] completed fraction of the stages, in [0, 1]."""
        return self.stage / np.maximum(self.n_stages, 1)

    def covered(self, rows: "np.ndarray | slice" = slice(None)) -> np.ndarray:
        """[N, M] bool (or the given rows): cube slots hidden under a closed, unheld container."""
        kind, covers = self.kind[rows], self.covers[rows]
        closed = (kind == CONTAINER) & (self.raise_[rows] == 0)
        closed &= np.arange(self.m)[None, :] != self.held[rows][:, None]
        hidden = self.inside[rows].copy()
        r, c = np.nonzero(closed & (covers >= 0))
        hidden[r, covers[r, c]] = True
        return hidden

    def key_frame(self) -> np.ndarray:
        """[N] bool: the frame shows a fact a later decision needs (a reveal, or a swap in motion)."""
        reveal = ((self.kind == CONTAINER) & (self.raise_ > 0) & (self.covers >= 0)).any(axis=1)
        shown = (self.anim == EVENT_KINDS["swap"]) | (self.anim == EVENT_KINDS["visit"]) | self.lit.any(axis=1)
        return reveal | shown | self.key_pending

    # ------------------------------------------------------------------ events
    def _start_next_event(self, i: int) -> None:
        self.anim[i] = 0
        if not self.queue[i]:
            return
        ev = self.queue[i].pop(0)
        self.anim[i] = EVENT_KINDS[ev.kind]
        self.anim_t[i] = 0
        self.anim_len[i] = max(1, ev.steps)
        if ev.kind in ("swap", "visit"):
            a, b = ev.a, ev.b
            self.swap_ab[i] = (a, b)
            self.swap_p0[i, 0] = self.home[i, a]
            self.swap_p0[i, 1] = self.home[i, b] if ev.kind == "swap" else self.pos[i, b]
            d = self.swap_p0[i, 1] - self.swap_p0[i, 0]
            self.swap_perp[i] = (-0.35 * d[1], 0.35 * d[0])  # arc bulge: 35% of the distance, sideways
        elif ev.kind == "highlight":
            self.lit[i, ev.a] = True
        elif ev.kind == "route":
            self.swap_ab[i] = (ev.a, -1)
            self.route[i] = np.array([tuple(self.home[i, ev.a])] + [tuple(p) for p in ev.path], float)
            self.lifted[i, ev.a] = ev.lifted

    def _finish_event(self, i: int) -> None:
        kind = int(self.anim[i])
        if kind == EVENT_KINDS["close"]:
            self.raise_[i][self.kind[i] == CONTAINER] = 0.0
        elif kind == EVENT_KINDS["swap"]:
            a, b = self.swap_ab[i]
            ha, hb = self.home[i, a].copy(), self.home[i, b].copy()
            self.home[i, a], self.home[i, b] = hb, ha
            self.pos[i, a], self.pos[i, b] = hb, ha
            for c in (a, b):  # hidden cubes travel with their container
                if self.covers[i, c] >= 0:
                    self.pos[i, self.covers[i, c]] = self.pos[i, c]
        elif kind == EVENT_KINDS["highlight"]:
            self.lit[i] = False
        elif kind in (EVENT_KINDS["visit"], EVENT_KINDS["route"]):
            a = self.swap_ab[i, 0]
            self.pos[i, a] = self.home[i, a]
            self.lifted[i, a] = False
            self.route[i] = None
        self._start_next_event(i)

    def _animate(self, act: np.ndarray) -> None:
        idx = np.nonzero(act & (self.anim != 0))[0]
        if idx.size == 0:
            return
        self.anim_t[idx] += 1
        frac_i = np.minimum((self.anim_t[idx] * _ARC_STEPS) // self.anim_len[idx], _ARC_STEPS)
        is_close = self.anim[idx] == EVENT_KINDS["close"]
        close = idx[is_close]
        if close.size:
            h = RAISE_PX * (1.0 - _EASE[frac_i[is_close]])
            cont = self.kind[close] == CONTAINER
            self.raise_[close] = np.where(cont & (self.raise_[close] > 0), h[:, None], self.raise_[close])
        sw = self.anim[idx] == EVENT_KINDS["swap"]
        if sw.any():
            j = idx[sw]
            e, bump = _EASE[frac_i[sw]][:, None], _BUMP[frac_i[sw]][:, None]
            p0, p1 = self.swap_p0[j, 0], self.swap_p0[j, 1]
            self.pos[j, self.swap_ab[j, 0]] = p0 + (p1 - p0) * e + self.swap_perp[j] * bump
            self.pos[j, self.swap_ab[j, 1]] = p1 + (p0 - p1) * e - self.swap_perp[j] * bump
        vi = self.anim[idx] == EVENT_KINDS["visit"]
        if vi.any():  # out along the arc and back: the bump profile is 0 -> 1 -> 0
            j = idx[vi]
            bump = _BUMP[frac_i[vi]][:, None]
            p0, p1 = self.swap_p0[j, 0], self.swap_p0[j, 1]
            self.pos[j, self.swap_ab[j, 0]] = p0 + (p1 - p0) * bump
        for j in idx[self.anim[idx] == EVENT_KINDS["route"]]:  # along the polyline and back, equal time per leg
            pts = self.route[j]
            frac = min(1.0, float(self.anim_t[j]) / float(self.anim_len[j]))
            u = (2.0 * frac if frac <= 0.5 else 2.0 * (1.0 - frac)) * (len(pts) - 1)
            k = min(int(u), len(pts) - 2)
            self.pos[j, self.swap_ab[j, 0]] = pts[k] + (pts[k + 1] - pts[k]) * (u - k)
        for i in idx[self.anim_t[idx] >= self.anim_len[idx]]:
            self._finish_event(int(i))

    # ------------------------------------------------------------------ stepping
    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """Advance the episodes where ``active`` (default: all ongoing) by one step.

        actions: float [N, 3] -- ``dy, dx`` in [-1, 1] (times the gripper speed) and ``grip`` (> 0 closes).
        Returns the [N] bool mask of episodes that stepped.
        """
        act = ~self.done if active is None else (np.asarray(active, bool) & ~self.done)
        if not act.any():
            return act
        busy = self.anim != 0
        mv = act & ~busy  # the robot waits while a scripted event runs
        a = np.asarray(actions, float)
        delta = np.clip(a[:, :2], -1.0, 1.0) * GRIPPER_SPEED
        self.gpos = np.where(mv[:, None], np.clip(self.gpos + delta, 0.0, 255.0), self.gpos)
        want = a[:, 2] > 0
        low = want & (a[:, 2] <= LOW_GRIP)
        close_evt = mv & want & ~self.gclosed
        open_evt = mv & ~want & self.gclosed
        self.gclosed = np.where(mv, want, self.gclosed)
        holding = np.nonzero(mv & (self.held >= 0))[0]
        if holding.size:
            self.pos[holding, self.held[holding]] = self.gpos[holding]
        pushing = np.nonzero(mv & (self.pushing >= 0))[0]
        if pushing.size:
            self.pos[pushing, self.pushing[pushing]] = self.gpos[pushing]
        for i in np.nonzero(mv & ((self.held >= 0) | (self.pushing >= 0)))[0]:
            self._carry(int(i))
        for i in np.nonzero(open_evt)[0]:
            self._release(int(i))
        for i in np.nonzero(close_evt)[0]:
            self._close(int(i), bool(low[i]))
        self._slide(act)
        self.pressed[act] += self.pressed[act] > 0
        self._animate(act)
        self.t[act] += 1
        late = act & (self.status == ONGOING) & (self.t >= self.max_steps)
        for i in np.nonzero(late)[0]:
            self._end(int(i), TIMEOUT, "timeout")
        return act

    def _stage(self, i: int):
        k = int(self.stage[i])
        return self.specs[i].stages[k] if k < self.n_stages[i] else None

    def _carry(self, i: int) -> None:
        """Checks while an object is carried or pushed: walls, the route's zones, the side of arrival."""
        obj = int(self.held[i] if self.held[i] >= 0 else self.pushing[i])
        d = np.abs(self.pos[i] - self.pos[i, obj])
        touch = (d <= (self.half[i] + self.half[i, obj])[:, None]).all(axis=1)
        if self.strict[i] and (touch & (self.kind[i] == WALL)).any():
            self._end(i, FAIL, "hit wall")
            return
        st = self._stage(i)
        if st is None:
            return
        if st.verb == "move":
            zone_in = (d <= self.half[i][:, None]).all(axis=1)
            if zone_in[st.target]:
                self._advance(i)
            elif any(zone_in[z] for z in st.avoid):
                self._end(i, FAIL, "wrong route")
        elif st.verb == "place" and st.side:
            dy, dx = self.pos[i, obj] - self.pos[i, st.target]
            near = abs(dy) <= NEAR_PX and abs(dx) <= NEAR_PX
            if near and not self.near[i]:
                self.entry_side[i] = -1 if dx < 0 else 1
            self.near[i] = near

    def _slide(self, act: np.ndarray) -> None:
        """Move each slider along its track (a triangle wave in time) and count its arrivals on the mark."""
        for i in np.nonzero(act & self.has_slider & ~self.done)[0]:  # no Python loop in tasks without one
            obj, mark, period = self.slider[i]
            half = period / 2.0
            ph = float(self.t[i] % period)
            u = ph / half if ph <= half else (period - ph) / half
            p0, p1 = self.slider_p[i]
            self.pos[i, obj] = p0 + (p1 - p0) * u
            on = bool((np.abs(self.pos[i, obj] - self.pos[i, mark]) <= self.half[i, mark]).all())
            if on and not self.on_mark[i]:
                self.visits[i] += 1
                self.key_pending[i] = True
            self.on_mark[i] = on

    def _end(self, i: int, status: int, reason: str) -> None:
        if self.status[i] == ONGOING:
            self.status[i] = status
            self.reason[i] = reason

    def _current(self, i: int) -> tuple[str, int]:
        k = self.stage[i]
        if k >= self.n_stages[i]:
            return "", -1
        return VERBS[self.stage_verb[i, k]], int(self.stage_target[i, k])

    def _advance(self, i: int) -> None:
        k = int(self.stage[i])
        self.stage[i] = k + 1
        if self.stage[i] >= self.n_stages[i]:
            self._end(i, SUCCESS, "success")
            return
        if self.specs[i].stages[k].key:
            self.key_pending[i] = True
        self.queue[i].extend(self.specs[i].events.get(k, ()))
        if self.anim[i] == 0:
            self._start_next_event(i)

    def object_under(self, i: int, kinds: tuple[int, ...]) -> int:
        """Slot of the nearest object of ``kinds`` whose footprint contains the gripper, or -1."""
        d = np.abs(self.pos[i] - self.gpos[i])
        inside = (d <= self.half[i][:, None]).all(axis=1) & np.isin(self.kind[i], kinds)
        inside &= ~self.covered(np.array([i]))[0]
        if self.held[i] >= 0:
            inside[self.held[i]] = False
        if not inside.any():
            return -1
        dist = ((self.pos[i] - self.gpos[i]) ** 2).sum(axis=1)
        return int(np.where(inside, dist, np.inf).argmin())

    def _close(self, i: int, low: bool = False) -> None:
        verb, target = self._current(i)
        if low:
            self._close_low(i, verb)
            return
        button = self.object_under(i, (BUTTON,))
        if button >= 0 and verb != "press" and self.object_under(i, GRASPABLE) >= 0:
            button = -1  # a cube lying on a button: closing grasps the cube
        if button >= 0 and self.held[i] < 0:
            self.pressed[i, button] = 1
            if verb == "press" and button == target:
                if self.press_slip[i] and self._slips(i, button):
                    self._end(i, FAIL, "slipped")
                    return
                need = self._stage(i).visits
                if need and not (self.on_mark[i] and self.visits[i] == need):
                    self._end(i, FAIL, "pressed at the wrong time")
                    return
                self._advance(i)
            elif self.strict[i]:
                self._end(i, FAIL, "wrong button" if verb == "press" else "pressed too early")
            return
        obj = self.object_under(i, GRASPABLE)
        if obj < 0:
            return  # closed on nothing: the subgoal simply did not happen
        if verb == "pick" and obj in self._stage(i).any_of:
            target = obj
        if not (verb == "pick" and obj == target):
            if verb in ("press", "push") and self.strict[i]:
                self._end(i, FAIL, "wrong action" if verb == "press" else "wrong method")
                self.held[i] = obj
                return
            self._end(i, FAIL, 'wrong container' if self.kind[i, obj] == CONTAINER else 'wrong cube')
            self.held[i] = obj
            self.raise_[i, obj] = 0.0
            return
        rng = self.env_rng[i]
        if self._slips(i, obj):
            ang = rng.random() * 2.0 * math.pi
            r = 14.0 + 8.0 * rng.random()
            self.pos[i, obj] += (r * math.sin(ang), r * math.cos(ang))
            self.pos[i, obj] = np.clip(self.pos[i, obj], 0.0, 255.0)
            self.raise_[i, obj] = 0.0
            self._end(i, FAIL, "slipped")
            return
        self.held[i] = obj
        self.raise_[i, obj] = 0.0
        self._advance(i)

    def _close_low(self, i: int, verb: str) -> None:
        """A low close: next to a cube it starts pushing it (a push stage's cube), else it does nothing; in a
        strict task pushing when the stage wants something else fails ('wrong method')."""
        obj = self.object_under(i, (CUBE,))
        if obj < 0:
            return
        st = self._stage(i)
        if verb == "push" and st is not None and obj in st.any_of:
            if self._slips(i, obj):
                self._end(i, FAIL, "slipped")
                return
            self.pushing[i] = obj
        elif self.strict[i]:
            self._end(i, FAIL, "wrong method")

    def _slips(self, i: int, obj: int) -> bool:
        """Draw whether a grasp (or press) of ``obj`` slips: more likely the farther off-centre it is."""
        offset = float(np.hypot(*(self.pos[i, obj] - self.gpos[i])))
        p_slip = SLIP_BASE + SLIP_GAIN * (offset / self.half[i, obj]) ** 2
        return bool(self.env_rng[i].random() < p_slip)

    def _release(self, i: int) -> None:
        if self.pushing[i] >= 0:
            obj, self.pushing[i] = int(self.pushing[i]), -1
            verb, target = self._current(i)
            zone = self.object_under(i, ZONES)
            if verb == "push" and zone == target:
                self.pos[i, obj] = self.home[i, obj] = self.pos[i, zone]
                self._advance(i)
            else:
                self._end(i, FAIL, "wrong place" if zone >= 0 else "misplaced")
            return
        obj = int(self.held[i])
        if obj < 0:
            return
        self.held[i] = -1
        verb, target = self._current(i)
        if self.kind[i, obj] == CUBE:
            self._release_cube(i, obj, verb, target)
            return
        if self.kind[i, obj] == CONTAINER:
            slot = self.home[i, obj]
            if float(np.abs(self.pos[i, obj] - slot).max()) <= PLACE_TOL:
                self.pos[i, obj] = slot
                if self.covers[i, obj] >= 0:
                    self.pos[i, self.covers[i, obj]] = slot
                if verb == "place" and obj == target:
                    self._advance(i)
                return
            self._end(i, FAIL, "misplaced")

    def _release_cube(self, i: int, obj: int, verb: str, target: int) -> None:
        """A cube let go: onto the target zone (snapped to its centre; into a bin, out of sight) advances a
        ``place`` stage; onto another zone of a strict task, or anywhere else, fails."""
        zone = self.object_under(i, ZONES)
        st = self._stage(i)
        if zone >= 0 and verb == "place" and zone == target and st.side and self.entry_side[i] != st.side:
            self._end(i, FAIL, "wrong side")
            return
        if zone >= 0 and verb == "place" and zone == target:
            self.pos[i, obj] = self.pos[i, zone]
            self.home[i, obj] = self.pos[i, zone]
            if self.kind[i, zone] == BIN:
                self.inside[i, obj] = True
            self._advance(i)
            return
        self._end(i, FAIL, "wrong place" if zone >= 0 else "misplaced")

    # ------------------------------------------------------------------ oracle and perception
    def oracle_target(self, i: int) -> tuple[str, str, float, float] | None:
        """(verb, object name, y, x) of the current stage in pixel space, or None when finished."""
        verb, target = self._current(i)
        if target < 0:
            return None
        target = self._oracle_slot(i, verb, target)
        prep = self._preparation(i)
        if prep is not None:
            return prep
        y, x = self.home[i, target] if verb == "place" else self.pos[i, target]
        return verb, self._subgoal_object(i, verb, target), float(y), float(x)

    def _preparation(self, i: int) -> tuple[str, str, float, float] | None:
        """The ``move`` an expert makes before the stage's own subgoal, or None: wait over the button until the
        slider's right arrival (timed press); go over the cube before pushing it; go to the required side of
        the target before putting the held object in."""
        st = self._stage(i)
        if st is None:
            return None
        if st.verb == "press" and st.visits:
            if self.on_mark[i] and self.visits[i] == st.visits:
                return None
            y, x = self.pos[i, st.target]
            return "move", "button", float(y), float(x)
        if st.verb == "push" and self.pushing[i] < 0 and st.any_of:
            cube = st.any_of[0]
            if self.object_under(i, (CUBE,)) != cube:
                y, x = self.pos[i, cube]
                return "move", "cube", float(y), float(x)
        if st.verb == "place" and st.side:
            y, x = self.side_point(i)
            if not (self.near[i] and self.entry_side[i] == st.side) and float(np.hypot(*(self.gpos[i] - (y, x)))) > 8.0:
                return "move", "cube", y, x
        return None

    def side_point(self, i: int) -> tuple[float, float]:
        """Where a side-constrained place starts its last approach: beside the target on the required side."""
        st = self._stage(i)
        y, x = self.pos[i, st.target]
        return float(y), float(min(max(x + st.side * (NEAR_PX + 10.0), 0.0), 255.0))

    def _subgoal_object(self, i: int, verb: str, target: int) -> str:
        """The object a subgoal names: the target's kind, except that putting a cube down on a zone (pad, bin,
        button) names the cube: ``place cube at <pad>``."""
        kind = int(self.kind[i, target])
        return "cube" if verb in ("place", "move", "push") and kind in ZONES else KIND_NAMES[kind]

    def _oracle_slot(self, i: int, verb: str, target: int) -> int:
        """The stage's target, or for an any-of pick the one of its slots still on the table nearest the gripper
        (a choice the frame grounds, so SFT labels are learnable; ties go to the lower slot)."""
        st = self._stage(i)
        opts = st.any_of if st is not None else ()
        if verb != "pick" or not opts:
            return target
        free = [j for j in opts if not self.inside[i, j] and j != self.held[i]]
        if not free:
            return target
        d = [float(((self.pos[i, j] - self.gpos[i]) ** 2).sum()) for j in free]
        return free[int(np.argmin(d))]

    def alternatives(self, i: int) -> list[tuple[str, str, float, float]]:
        """(verb, object, y, x) of the other subgoals the current frame cannot tell from the right one."""
        k = int(self.stage[i])
        if k >= self.n_stages[i]:
            return []
        out = []
        st = self.specs[i].stages[k]
        if st.verb == "press" and st.visits:  # waiting or pressing now: the frame cannot say which arrival this is
            y, x = self.pos[i, st.target]
            waiting = self._preparation(i) is not None
            out.append(("press" if waiting else "move", "button", float(y), float(x)))
        for verb, j in st.alternatives:
            if verb == "pick" and (self.inside[i, j] or j == self.held[i]):  # that one is gone: another like it
                free = [q for q in range(self.m) if self.kind[i, q] == self.kind[i, j] and not self.inside[i, q]
                        and q != self.held[i]]
                if not free:
                    continue
                j = free[0]
            y, x = self.home[i, j] if (verb == "place" and self.kind[i, j] == CONTAINER) else self.pos[i, j]
            out.append((verb, self._subgoal_object(i, verb, j), float(y), float(x)))
        return out

    def appearance(self, i: int, j: int, covered: np.ndarray | None = None) -> str:
        """What the current frame shows of slot ``j`` (equal strings look alike); '' if not visible."""
        k = int(self.kind[i, j])
        cov = self.covered(np.array([i]))[0] if covered is None else covered
        if k == EMPTY or (k == CUBE and cov[j]):
            return ""
        if k == CONTAINER:
            if self.held[i] == j:
                return "container:lifted"
            if self.raise_[i, j] > 0:
                c = self.covers[i, j]
                return f"container:open:{self.color[i][c] if c >= 0 else 'empty'}"
            return "container"
        if k == CUBE:
            return f"cube:{self.color[i][j]}" + (":lit" if self.lit[i, j] else "")
        if k == BUTTON:
            return "button:pressed" if self.pressed[i, j] else "button"
        return KIND_NAMES[k] + (":lit" if self.lit[i, j] else "")

    def lookalikes(self, i: int) -> list[tuple[float, float]]:
        """Pixel (y, x) of every visible object that looks like the current stage's target, target included."""
        verb, target = self._current(i)
        if target < 0:
            return []
        target = self._oracle_slot(i, verb, target)
        cov = self.covered(np.array([i]))[0]
        want = self.appearance(i, target, cov)
        if verb == "place":
            return [tuple(self.home[i, target])]
        return [tuple(self.pos[i, j]) for j in range(self.m) if want and self.appearance(i, j, cov) == want]

    def visible_objects(self, i: int) -> list[tuple[str, float, float]]:
        """(appearance, y, x) of every object the current frame shows."""
        cov = self.covered(np.array([i]))[0]
        out = []
        for j in range(self.m):
            ap = self.appearance(i, j, cov)
            if ap:
                out.append((ap, float(self.pos[i, j, 0]), float(self.pos[i, j, 1])))
        return out
