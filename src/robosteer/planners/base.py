"""The planner interface: a policy over text given images, batched over many requests at once."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from robosteer.registry import Registry


@dataclass
class PlannerRequest:
    """One decision point of one episode.

    ``window``/``keyframes`` are uint8 [256, 256, 3] frames (oldest first) with their subsampled indices.
    ``aux`` carries what only scripted baselines may read: the oracle's subgoal and keyframe positions
    (privileged) and the look-alike candidates of the current frame (what a detector on the current frame
    alone would find). Learned planners must ignore it.
    """

    task: str
    instruction: str
    window: list[Any]  # list[Frame]
    keyframes: list[Any]  # list[Frame]
    seed: int
    decision: int  # index of this planner call within the episode
    aux: dict[str, Any] = field(default_factory=dict)


@dataclass
class Completion:
    text: str
    token_ids: list[int] = field(default_factory=list)
    logprobs: list[float] = field(default_factory=list)


class Planner:
    """Base class. ``grounded`` is False for a planner that gives the actor no subgoal at all."""

    name = "planner"
    grounded = True
    frame_size: int | None = None  # the frame size (px) the planner reads, if it pools every frame to one: env
    # worker processes send frames at that size (None: as rendered)

    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]:
        raise NotImplementedError

    @staticmethod
    def check_sampling(sample: bool, temperature: float) -> None:
        if sample and temperature <= 0:
            raise ValueError(f"temperature must be > 0 when sampling, got {temperature}")


@runtime_checkable
class TrainablePlanner(Protocol):
    """What SFT and RL need from a planner beyond ``generate``; the model backends (``tiny``, ``hf``) implement
    it through :class:`robosteer.planners.scoring.TeacherForced`. Shapes: B requests, T completion tokens, V the
    vocabulary, D ``feature_dim``."""

    model: Any  # the torch module: train() for the learner's pass, eval() for rollouts
    feature_dim: int  # width of ``features`` (PPO's value head reads it)

    def generate(self, requests: list[PlannerRequest], sample: bool = False, temperature: float = 1.0,
                 seeds: list[int] | None = None) -> list[Completion]: ...

    def completion_ids(self, text: str) -> list[int]: ...  # token ids of a target text (SFT)

    def token_stats(self, requests: list[PlannerRequest], seqs: list[list[int]]) -> dict[str, Any]:
        ...  # teacher-forced logits [B, T, V], targets [B, T] (-1 padded), mask [B, T], with gradient

    def logprobs(self, requests: list[PlannerRequest], completions: list[Any], temperature: float = 1.0) -> Any:
        ...  # [B, T] log-probabilities of the completions' tokens, with gradient

    def features(self, requests: list[PlannerRequest]) -> Any: ...  # [B, D] pooled state at the last prompt token

    def trainable_parameters(self) -> list[Any]: ...

    def freeze(self, part: str) -> "TrainablePlanner": ...  # stop training a named part (none | encoder | ...)

    def reference_for(self, source: str, device: Any = None) -> Any:
        ...  # the frozen KL reference of the checkpoint ``source`` (an object with ``logprobs``)

    def sampler_state(self) -> Any: ...  # the unseeded sampler's generator state (saved in checkpoints)

    def set_sampler_state(self, state: Any) -> None: ...

    def to(self, device: Any) -> "TrainablePlanner": ...

    def save(self, directory: Any) -> Any: ...


def require_trainable(planner: Any, source: str) -> TrainablePlanner:
    """``planner`` as a :class:`TrainablePlanner`, or one clear error naming ``source``."""
    if not isinstance(planner, TrainablePlanner):
        from robosteer.errors import RobosteerError

        raise RobosteerError(f"planner from {source or 'the base model'} ({type(planner).__name__}) has no trainable "
                             f"policy; training needs a model backend (tiny or hf)")
    return planner


PLANNERS: Registry[type[Planner]] = Registry("planner")


def register_planner(name: str):
    def deco(cls: type[Planner]) -> type[Planner]:
        cls.name = name
        return PLANNERS.register(name)(cls)

    return deco


# Backends whose module imports heavy dependencies (torch, transformers) register on first use.
LAZY_BACKENDS = {"tiny": "robosteer.planners.tiny", "hf": "robosteer.planners.hf.planner"}


def _import_backend(name: str) -> None:
    import importlib

    if name in LAZY_BACKENDS and name not in PLANNERS:
        importlib.import_module(LAZY_BACKENDS[name])


def write_planner_config(directory: Any, meta: dict[str, Any]) -> None:
    """``directory/config.json`` (it names the backend ``load_planner`` builds), written atomically."""
    import json
    from pathlib import Path

    d = Path(directory)
    tmp = d / "config.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2))
    tmp.replace(d / "config.json")


def read_planner_config(directory: Any, backend: str) -> dict[str, Any]:
    """The checkpoint's config.json; ValueError when it holds another backend."""
    import json
    from pathlib import Path

    d = Path(directory)
    meta = json.loads((d / "config.json").read_text())
    if meta.get("backend") != backend:
        raise ValueError(f"{d} holds a {meta.get('backend')!r} planner, not {backend!r}")
    return meta


def load_planner(path: str) -> Planner:
    """A trained planner from a checkpoint folder, ``ckpt:`` prefix optional (``config.json`` names its
    backend)."""
    import json
    import os
    from pathlib import Path

    from robosteer.errors import RobosteerError

    d = Path(path[len("ckpt:"):] if path.startswith("ckpt:") else path)
    cfg = d / "config.json"
    if not cfg.is_file():
        raise RobosteerError(f"checkpoint not found: {d} (expected a folder with config.json, e.g. runs/NAME/last)")
    try:
        backend = json.loads(cfg.read_text())["backend"]
    except (ValueError, KeyError):
        raise RobosteerError(f"{cfg} is not a planner checkpoint config (no 'backend')") from None
    _import_backend(backend)
    cls = PLANNERS.get(backend)
    try:
        planner = cls.load(d)  # type: ignore[attr-defined]
    except (OSError, ValueError, RuntimeError) as e:
        raise RobosteerError(f"cannot load {d}: {e}") from None
    device = os.environ.get("ROBOSTEER_DEVICE")  # e.g. "cuda": where a loaded torch planner runs
    if device and hasattr(planner, "to"):
        planner.to(device)
    return planner


def make_planner(name: str, **kwargs: Any) -> Planner:
    """``oracle``, ``memoryless``, ``none``, a fresh backend (``tiny``) or ``ckpt:PATH``."""
    if name.startswith("ckpt:"):
        return load_planner(name)
    _import_backend(name)
    if name not in PLANNERS:
        from robosteer.errors import RobosteerError
        from robosteer.registry import did_you_mean

        choices = sorted(set(PLANNERS.names()) | set(LAZY_BACKENDS)) + ["ckpt:PATH"]
        raise RobosteerError(f"unknown planner {name!r}{did_you_mean(name, choices)}")
    return PLANNERS.get(name)(**kwargs)
