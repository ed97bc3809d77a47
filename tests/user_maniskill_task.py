"""A user's own ManiSkill3 memory task and its robosteer adapter, as a researcher would write them (used by
tests/test_maniskill_adapter.py through ``--task user_maniskill_task:RememberButton``).

Task: two identical grey buttons on the table; a red marker cube sits on one of them in the opening frames,
then is taken away. Press the button it marked. Randomizations: the buttons' places and which one is marked
(from the seed). Success: the marked button pressed; pressing the other fails the episode ("wrong button").
"""

from __future__ import annotations

import math

import numpy as np

from robosteer.coords import Subgoal
from robosteer.envs.maniskill.adapter import TaskAdapter
from robosteer.envs.memtable.spec import BUTTON, CUBE, EpisodeSpec, ObjectSpec, Stage

ENV_ID = "UserRememberButton-v1"
R, H = 0.03, 0.012  # button radius and height (m)


def register_scene() -> None:
    import sapien
    import torch
    from mani_skill.envs.sapien_env import BaseEnv
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils
    from mani_skill.utils.building import actors
    from mani_skill.utils.registration import register_env
    from mani_skill.utils.scene_builder.table import TableSceneBuilder

    @register_env(ENV_ID, max_episode_steps=10_000)
    class RememberButtonScene(BaseEnv):
        SUPPORTED_ROBOTS = ["panda"]

        def __init__(self, *args, **kwargs):
            super().__init__(*args, robot_uids="panda", **kwargs)

        @property
        def _default_sensor_configs(self):
            pose = sapien_utils.look_at(eye=[0.3, 0.0, 0.7], target=[-0.05, 0.0, 0.0])
            return [CameraConfig("overhead", pose, 256, 256, math.radians(50), 0.01, 10)]

        def _load_agent(self, options):
            super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

        def _load_scene(self, options):
            self.table = TableSceneBuilder(self, robot_init_qpos_noise=0.0)
            self.table.build()
            self.buttons = [actors.build_cylinder(self.scene, radius=R, half_length=H / 2, color=[0.5, 0.5, 0.5, 1],
                                                  name=f"button{i}", body_type="kinematic",
                                                  initial_pose=sapien.Pose([2, i, 0])) for i in range(2)]
            self.marker = actors.build_cube(self.scene, half_size=0.015, color=[1, 0, 0, 1], name="marker",
                                            body_type="kinematic", initial_pose=sapien.Pose([2, -1, 0]))

        def _initialize_episode(self, env_idx, options):
            self.table.initialize(env_idx)

        def evaluate(self):
            return {}

        def compute_dense_reward(self, obs, action, info):
            return torch.zeros(1)

        def compute_normalized_dense_reward(self, obs, action, info):
            return torch.zeros(1)


class RememberButton(TaskAdapter):
    """Press the button the marker showed (see the module docstring)."""

    env_id, camera, verbs, oracle_stages = ENV_ID, "overhead", ("press",), frozenset()
    UPRIGHT = [0.7071068, 0.0, 0.7071068, 0.0]

    def register_env(self):
        register_scene()

    def make_spec(self, seed, difficulty):
        target = int(np.random.default_rng([seed, 7]).integers(2))
        objs = (ObjectSpec(BUTTON, 128, 80, 10), ObjectSpec(BUTTON, 128, 176, 10), ObjectSpec(CUBE, 0, 0, 5))
        return EpisodeSpec(self.name, seed, difficulty, "press the button the red cube marked", objs,
                           (Stage("press", target, "press the marked button"),), (200.0, 128.0), 200,
                           max_decisions=3)

    def plane_z(self, verb):
        return H

    def begin(self, ep):
        rng = np.random.default_rng([ep.spec.seed, 8])
        xy = [(float(rng.uniform(-0.12, 0.0)), float(s * 0.12 + rng.uniform(-0.04, 0.04))) for s in (-1, 1)]
        for b, (x, y) in zip(ep.u.buttons, xy):
            ep.set_pose(b, x, y, H / 2, self.UPRIGHT)
        tx, ty = xy[ep.spec.stages[0].target]
        ep.set_pose(ep.u.marker, tx, ty, H + 0.016)
        ep.state = {"xy": xy, "marked": True, "pressed": -1}

    def prologue(self, ep):
        ep.wait(1.0, 10)  # the marker shows
        ep.set_pose(ep.u.marker, 2.0, -1.0, 0.0)
        ep.state["marked"] = False
        ep.wait(1.0, 10)  # and is gone before the first decision

    def key_frame(self, ep):
        return bool(ep.state and ep.state["marked"])

    def execute(self, ep, sg, pt):
        ep.move((pt[0], pt[1], 0.08), -1.0)
        ep.move((pt[0], pt[1], H + 0.004), -1.0, tol=0.006, limit=40)
        ep.move((pt[0], pt[1], 0.1), -1.0)
        if ep.running and ep.state["pressed"] == ep.spec.stages[0].target:
            ep.complete()

    def watch(self, ep):
        tcp = ep.tcp()
        for k, (x, y) in enumerate(ep.state["xy"]):
            if np.hypot(tcp[0] - x, tcp[1] - y) < R and tcp[2] < H + 0.012:
                ep.state["pressed"] = k
                if k != ep.spec.stages[0].target:
                    ep.fail("wrong button")

    def oracle(self, ep):
        y, x = ep.centroid(ep.u.buttons[ep.spec.stages[0].target])
        return Subgoal("press", "button", round(y, 1), round(x, 1), "pixel")

    def lookalikes(self, ep):
        return [c for c in (ep.centroid(b) for b in ep.u.buttons) if c is not None]
