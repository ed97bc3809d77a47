"""Episode specifications: what a task's seeded initializer produces and the world executes.

A task turns ``(seed, difficulty)`` into an :class:`EpisodeSpec` (objects, stages, scripted events, the
instruction). The vectorized :class:`~robosteer.envs.memtable.world.World` runs any number of specs at once and
knows nothing task-specific beyond the verbs and event kinds listed here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Object kinds. New tasks add kinds at the end; the renderer and the grasp/press rules key on these.
EMPTY, CUBE, CONTAINER, BUTTON, PAD, BIN, WALL = 0, 1, 2, 3, 4, 5, 6
KIND_NAMES = {CUBE: "cube", CONTAINER: "container", BUTTON: "button", PAD: "pad", BIN: "bin", WALL: "wall"}
GRASPABLE = (CUBE, CONTAINER)
ZONES = (BUTTON, PAD, BIN)  # where a held cube can be put down (``place`` with one of these as the target)

# Stage verbs the world can check, and the actor can execute. ``move``: go to a point (carrying what is
# held) and stay a moment, touching nothing; ``push``: close low beside a cube and slide it along the table.
VERBS = ("press", "pick", "place", "move", "push")

COLORS: dict[str, tuple[int, int, int]] = {
    "red": (220, 40, 40),
    "green": (40, 170, 60),
    "blue": (40, 80, 220),
    "yellow": (235, 200, 30),
    "purple": (150, 60, 190),
    "orange": (245, 130, 20),
}
COLOR_NAMES = list(COLORS)


@dataclass(frozen=True)
class ObjectSpec:
    kind: int
    y: float
    x: float
    half: float
    color: str = ""
    covers: int = -1  # container: slot index of the cube it hides (-1: empty)
    raised: bool = False  # container: starts open (lifted above its cube, contents visible)


@dataclass(frozen=True)
class Stage:
    verb: str  # one of VERBS
    target: int  # object slot
    text: str  # plain-language subgoal, e.g. "lift the container hiding the red cube"
    # other (verb, slot) subgoals that look just as right from the current frame alone (e.g. "press the button"
    # against "pick the cube once more" while counting); the memoryless planner guesses among them
    alternatives: tuple[tuple[str, int], ...] = ()
    any_of: tuple[int, ...] = ()  # pick: any of these slots completes the stage (push: the cube to push)
    key: bool = False  # the frame in which this stage completes carries a fact a later decision needs
    avoid: tuple[int, ...] = ()  # move: carrying the held object into one of these zones fails ('wrong route')
    side: int = 0  # place: the held object must arrive from the left (-1) or the right (+1) of the target
    visits: int = 0  # press: counts only while the slider is on its mark for the visits-th time


@dataclass(frozen=True)
class Event:
    """A scripted world event. ``kind``: 'close' (raised containers lower), 'swap' (two objects trade
    places along arcs, hidden cubes with their containers), 'wait' (nothing happens for ``steps`` steps),
    'highlight' (object ``a`` glows), 'visit' (object ``a`` travels to object ``b`` and back: a demonstration
    in a conditioning video; nothing changes), 'route' (object ``a`` follows ``path`` and comes back the same
    way, slid or carried)."""

    kind: str
    steps: int
    a: int = -1
    b: int = -1
    path: tuple[tuple[float, float], ...] = ()  # 'route': points object ``a`` passes through (out and back)
    lifted: bool = False  # 'route': the object is carried (drawn lifted) rather than slid along the table


@dataclass(frozen=True)
class EpisodeSpec:
    task: str
    seed: int
    difficulty: str
    instruction: str
    objects: tuple[ObjectSpec, ...]
    stages: tuple[Stage, ...]
    gripper: tuple[float, float]
    max_steps: int
    # events run when the stage with this index completes; key -1 runs at reset (a video prologue)
    events: dict[int, tuple[Event, ...]] = field(default_factory=dict)
    video: bool = False  # frames produced by the reset events are a conditioning video
    strict: bool = False  # pressing a button or filling a zone that is not the current target fails
    press_slip: bool = False  # an off-centre press can slide off (the grasp slip model, applied to presses)
    # a slider: (object slot, mark slot, period in steps); the object runs from its position to the mark and
    # back, forever, and every arrival on the mark is counted (StopCube)
    slider: tuple[int, int, int] | None = None
    max_decisions: int = 0  # planner/oracle calls allowed (0: 3 per stage + 2)


def without_swaps(spec: EpisodeSpec) -> EpisodeSpec:
    """The same episode with every swap replaced by a wait of the same length (containers stay put).

    A training curriculum, never an evaluation setting: with the target left in place, reading the keyframe
    buffer pays off on its own, before swap tracking is learned (see docs/architecture.md).
    """
    from dataclasses import replace

    events = {k: tuple(Event("wait", e.steps) if e.kind == "swap" else e for e in evs)
              for k, evs in spec.events.items()}
    return replace(spec, events=events)

