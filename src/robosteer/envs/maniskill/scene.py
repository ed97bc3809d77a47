"""The table scene robosteer's own ManiSkill3 tasks share: ManiSkill's table and a Panda facing a 256x256
front camera (RGB, depth as camera-frame positions, per-actor segmentation), and the map from MemTable's
256 px table onto a 0.5 m x 0.6 m patch in front of the robot (so a MemTable episode spec lays a physics
scene out). A task's scene adds its own actors through :func:`register_table_scene`.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from robosteer.envs.maniskill.adapter import TaskAdapter
from robosteer.envs.maniskill.vec_env import import_maniskill

IMG = 256
TABLE_X = 0.5  # metres of table the 256 px rows span (world x, rows grow toward the robot)
TABLE_Y = 0.6  # metres the 256 px columns span (world y)
UPRIGHT_Q = [0.7071068, 0.0, 0.7071068, 0.0]  # a cylinder's axis (x) turned to world z
CAMERA = "front"


def table_to_world(y: float, x: float) -> tuple[float, float]:
    """World (x, y) of MemTable table pixel (y, x)."""
    return (128.0 - y) / IMG * TABLE_X, (x - 128.0) / IMG * TABLE_Y


def register_table_scene(env_id: str, load: Callable[[Any, Any], None]) -> None:
    """Register ``env_id`` (once): the shared table, robot and camera, plus the actors ``load(env, scene)``
    builds (it stores them on ``env``)."""
    gym, sapien, torch = import_maniskill()
    if env_id in gym.registry:
        return
    from mani_skill.envs.sapien_env import BaseEnv
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils
    from mani_skill.utils.registration import register_env
    from mani_skill.utils.scene_builder.table import TableSceneBuilder

    @register_env(env_id, max_episode_steps=100_000)
    class TableScene(BaseEnv):
        SUPPORTED_ROBOTS = ["panda"]

        def __init__(self, *args: Any, **kwargs: Any):
            super().__init__(*args, robot_uids="panda", **kwargs)

        @property
        def _default_sensor_configs(self):
            pose = sapien_utils.look_at(eye=[0.28, 0.0, 0.72], target=[-0.05, 0.0, 0.0])
            return [CameraConfig(CAMERA, pose, IMG, IMG, math.radians(48), 0.01, 10)]

        def _load_agent(self, options: dict):
            super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

        def _load_scene(self, options: dict):
            self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=0.0)
            self.table_scene.build()
            load(self, self.scene)

        def _initialize_episode(self, env_idx: Any, options: dict):
            self.table_scene.initialize(env_idx)

        def evaluate(self) -> dict:
            return {}

        def _get_obs_extra(self, info: dict) -> dict:
            return {}

        def compute_dense_reward(self, obs: Any, action: Any, info: dict) -> Any:
            return torch.zeros(1)

        def compute_normalized_dense_reward(self, obs: Any, action: Any, info: dict) -> Any:
            return torch.zeros(1)

    TableScene.__name__ = TableScene.__qualname__ = env_id.split("-")[0] + "Scene"


class TableSceneAdapter(TaskAdapter):
    """An adapter whose scene is the shared table (:func:`register_table_scene` of ``env_id`` with ``load``):
    the front camera, the waiting point, and each verb's fallback height for back-projection (``plane``)."""

    camera = CAMERA
    image_size = IMG
    verbs = ("press", "pick", "place")
    home = (-0.3, 0.0, 0.3)  # out of most of the camera's view
    plane: dict[str, float] = {}

    @staticmethod
    def load(env: Any, scene: Any) -> None:
        raise NotImplementedError

    def register_env(self) -> None:
        register_table_scene(self.env_id, type(self).load)

    def plane_z(self, verb: str) -> float | None:
        return self.plane.get(verb)


def box_actor(scene: Any, name: str, parts: list[tuple[tuple[float, float, float], tuple[float, float, float]]],
              rgb: tuple[float, float, float], density: float = 150.0, kinematic: bool = False) -> Any:
    """An actor of boxes (``(centre, half-size)`` in the actor's frame, collision and visual), parked off the
    table."""
    _, sapien, _ = import_maniskill()
    b = scene.create_actor_builder()
    mat = sapien.render.RenderMaterial(base_color=[*rgb, 1.0])
    for centre, half in parts:
        pose = sapien.Pose(list(centre))
        b.add_box_collision(pose, list(half), density=density)
        b.add_box_visual(pose, list(half), material=mat)
    b.initial_pose = sapien.Pose([2, 0, 0])
    return b.build_kinematic(name=name) if kinematic else b.build(name=name)


def set_color(actor: Any, rgb: Any) -> None:
    """Recolour every visual shape of ``actor`` (``rgb`` in 0..1 or 0..255)."""
    rgb = np.asarray(rgb, np.float32)
    if rgb.max() > 1.0:
        rgb = rgb / 255.0
    for comp in actor._objs[0].components:
        if hasattr(comp, "render_shapes"):
            for shape in comp.render_shapes:
                for part in getattr(shape, "parts", [shape]):
                    part.material.set_base_color([*rgb.tolist(), 1.0])


__all__ = ["CAMERA", "IMG", "TABLE_X", "TABLE_Y", "UPRIGHT_Q", "TableSceneAdapter", "box_actor", "register_table_scene", "set_color",
           "table_to_world"]
