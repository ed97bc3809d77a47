"""MetaWorld: from a generated video to end-effector actions, by the recipe of "Learning to Act from Actionless
Videos through Dense Correspondences" (AVDC, section 3.3).

* **Where the object is now** comes from the simulator, as in AVDC: MuJoCo's depth and the object's
  segmentation mask from the current camera (:meth:`robosteer.envs.metaworld.MetaWorldEnv.depth_and_mask`).
* **How it moves** comes from the video: dense optical flow between consecutive frames (OpenCV's Farneback;
  AVDC uses GMFlow, a learned flow network with no offline weights here), points sampled on the object's mask
  carried along by the flow, and for each frame a RANSAC fit of the object's rigid motion in 3D to the tracked
  points' 2D positions (reprojection error, Gauss-Newton on a rotation about the points' centre plus a
  translation, damped so that what one view cannot see stays still).
* **The plan**: the grasp point (the mask's medoid at its median depth), then the grasp point carried through
  every frame's rigid motion: one 3D subgoal per generated frame.
* **The controller** (AVDC's rules): above the grasp point, down to it, close the gripper (``grasp`` mode) or
  keep it closed and start 8 cm behind the motion (``push`` mode, subgoals 3 cm lower), then the subgoals in
  turn, ``move`` with gain 20, a subgoal reached within 4 cm (grasp) or 12 cm (push).

A video in which the object cannot be tracked (no mask, too few inliers) gives no plan: counted as invalid,
never a crash.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robosteer.errors import RobosteerError

# AVDC's modes for the tasks it lists; other tasks: grasp when the plan lifts the object by more than LIFT_M
MODES = {"door-open-v3": "push", "door-close-v3": "push", "button-press-v3": "push",
         "button-press-topdown-v3": "push", "faucet-open-v3": "push", "faucet-close-v3": "push",
         "handle-press-v3": "push", "basketball-v3": "grasp", "shelf-place-v3": "grasp", "hammer-v3": "grasp",
         "assembly-v3": "grasp"}
LIFT_M = 0.1
N_SAMPLES = 500  # points sampled on the mask (AVDC: 500)
RANSAC_TRIES = 30
RANSAC_PX = 0.75  # inlier reprojection error, in pixels of a 64 px frame (scaled with the frame)
MIN_INLIERS = 8
GAIN = 20.0  # MetaWorld's move(..., p=20)
ABOVE = 0.2  # approach height over the grasp point
PUSH_BACK, PUSH_DOWN = 0.08, 0.03
REACH_GRASP, REACH_PUSH = 0.04, 0.12


def _need_cv2() -> Any:
    try:
        import cv2
    except ImportError:
        raise RobosteerError("MetaWorld video-to-action needs OpenCV: pip install 'opencv-python>=4.8,<5' "
                             "(bash scripts/setup-sims.sh metaworld installs it)") from None
    return cv2


def optical_flow(video: np.ndarray) -> np.ndarray:
    """Dense flow between consecutive frames of ``video`` ``[F, S, S, 3]`` uint8: float32 ``[F - 1, S, S, 2]``
    (per pixel the (col, row) displacement to the next frame), OpenCV's Farneback on grey frames upsampled 2x
    (small frames have too few pixels for its pyramid)."""
    cv2 = _need_cv2()
    video = np.asarray(video)
    s = video.shape[1]
    up = 2
    grey = [cv2.resize(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY), (s * up, s * up),
                       interpolation=cv2.INTER_LINEAR) for f in video]
    out = np.empty((len(video) - 1, s, s, 2), np.float32)
    for k in range(len(video) - 1):
        fl = cv2.calcOpticalFlowFarneback(grey[k], grey[k + 1], None, pyr_scale=0.5, levels=3, winsize=9,
                                          iterations=5, poly_n=5, poly_sigma=1.1, flags=0)
        out[k] = cv2.resize(fl, (s, s), interpolation=cv2.INTER_AREA) / up
    return out


def bilinear(field: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``field`` ``[S, S, C]`` read at pixel positions ``uv`` ``[P, 2]`` (col, row), clamped to the frame."""
    s = field.shape[0]
    x = np.clip(uv[:, 0], 0, s - 1)
    y = np.clip(uv[:, 1], 0, s - 1)
    x0 = np.minimum(np.floor(x).astype(int), s - 2)
    y0 = np.minimum(np.floor(y).astype(int), s - 2)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    top = field[y0, x0] * (1 - ax) + field[y0, x0 + 1] * ax
    bot = field[y0 + 1, x0] * (1 - ax) + field[y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bot * ay


def rotation(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation matrix of rotation vector ``w``."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def transform(params: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The 4x4 world transform of ``params`` = (rotation vector, translation): a rotation about ``centre``."""
    r = rotation(params[:3])
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = centre - r @ centre + params[3:]
    return t


def apply(t: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ t[:3, :3].T + t[:3, 3]


def _fit(camera: Any, points: np.ndarray, uv: np.ndarray, centre: np.ndarray, iters: int = 8,
         damping: float = 1e-2) -> np.ndarray:
    """Gauss-Newton (Levenberg-damped) for the rigid motion taking ``points`` to pixels ``uv``."""
    p = np.zeros(6)
    eps = 1e-5
    scale = np.array([1.0, 1.0, 1.0, 0.01, 0.01, 0.01])  # radians vs metres: comparable pixel effects

    def resid(q):
        return (camera.to_pixels(apply(transform(q, centre), points))[0] - uv).ravel()

    r = resid(p)
    for _ in range(iters):
        jac = np.empty((len(r), 6))
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps * scale[j]
            jac[:, j] = (resid(p + d) - r) / (eps * scale[j])
        a = jac.T @ jac
        step = np.linalg.solve(a + damping * np.diag(np.diag(a) + 1e-9) + 1e-6 * np.eye(6), -jac.T @ r)
        q = p + step
        rq = resid(q)
        if (rq ** 2).sum() < (r ** 2).sum():
            p, r = q, rq
        else:
            damping *= 10
    return p


def fit_rigid(camera: Any, points: np.ndarray, uv: np.ndarray, rng: np.random.Generator,
              tries: int = RANSAC_TRIES, threshold: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC over 4-point samples for the rigid motion (4x4, world frame) that takes 3D ``points`` ``[P, 3]``
    to pixels ``uv`` ``[P, 2]``, refitted on the best sample's inliers; returns (transform, inlier mask)."""
    thr = RANSAC_PX * camera.size / 64 if threshold is None else threshold
    centre = points.mean(0)
    best = np.zeros(len(points), bool)
    for _ in range(tries):
        pick = rng.choice(len(points), size=min(4, len(points)), replace=False)
        p = _fit(camera, points[pick], uv[pick], centre, iters=4)
        err = np.linalg.norm(camera.to_pixels(apply(transform(p, centre), points))[0] - uv, axis=1)
        inl = err < thr
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 4:
        return np.eye(4), best
    p = _fit(camera, points[best], uv[best], centre, iters=10)
    return transform(p, centre), best


@dataclass
class WaypointPlan:
    grasp: np.ndarray | None  # [3] world
    subgoals: list[np.ndarray]  # one per generated frame
    mode: str  # grasp | push
    reason: str
    inliers: list[int] = field(default_factory=list)

    @property
    def valid(self) -> bool:
        return self.grasp is not None and len(self.subgoals) > 0


def plan_from_video(env: Any, video: np.ndarray, rng: np.random.Generator) -> WaypointPlan:
    """The plan of episode ``env`` (a :class:`~robosteer.envs.metaworld.MetaWorldEnv` at the video's frame
    size) from ``video`` ``[F, S, S, 3]`` uint8, whose first frame is the current frame."""
    video = np.asarray(video)
    size = video.shape[1]
    mode = MODES.get(env.task, "")
    depth, mask = env.depth_and_mask(size)
    camera = env.camera_model(size)
    if not mask.any():
        return WaypointPlan(None, [], mode or "push", "the object is not in view")
    on = np.stack(np.nonzero(mask)[::-1], 1).astype(np.float64)  # (col, row)
    uv = on[rng.integers(0, len(on), N_SAMPLES)] + rng.uniform(-0.5, 0.5, (N_SAMPLES, 2))
    d = bilinear(depth[..., None], uv)[:, 0]
    # the grasp point: the samples' medoid at the median depth of the samples near it
    dist = np.linalg.norm(uv[:, None] - uv[None], axis=-1)
    g2 = uv[np.argmin(dist.sum(1))]
    near = np.linalg.norm(uv - g2, axis=1) < max(1.5, 5.0 * size / 240)
    grasp = camera.from_pixels(g2[None], np.array([np.median(d[near])]))[0]
    points = camera.from_pixels(uv, d)
    flows = optical_flow(video)
    subgoals, counts = [grasp.copy()], []
    cur = grasp.copy()
    for fl in flows:
        uv2 = uv + bilinear(fl, uv)
        t, inl = fit_rigid(camera, points, uv2, rng)
        counts.append(int(inl.sum()))
        if inl.sum() < MIN_INLIERS:
            return WaypointPlan(None, [], mode or "push", f"too few points follow the flow ({int(inl.sum())})", counts)
        points = apply(t, points[inl])
        uv = camera.to_pixels(points)[0]
        cur = apply(t, cur[None])[0]
        subgoals.append(cur.copy())
    sg = np.array(subgoals)
    if not mode:
        mode = "grasp" if sg[:, 2].max() - grasp[2] > LIFT_M else "push"
    moved = float(np.linalg.norm(sg[-1] - sg[0]))
    plan = WaypointPlan(grasp.copy(), [s.copy() for s in sg[1:]], mode, f"{mode}: object moves {moved * 100:.1f} cm",
                        counts)
    if mode == "push":
        plan.subgoals = [s - np.array([0, 0, PUSH_DOWN]) for s in plan.subgoals]
        direction = np.zeros(2)
        for s in plan.subgoals:
            v = s[:2] - plan.grasp[:2]
            n = float(np.linalg.norm(v))
            if n > 1e-9:
                direction = v / n
            if n > 0.1:
                break
        plan.grasp[:2] -= direction * PUSH_BACK
    return plan


class WaypointController:
    """AVDC's controller for one episode: ``act(hand_pos) -> action [4]`` following a :class:`WaypointPlan`."""

    def __init__(self, plan: WaypointPlan):
        self.plan = plan
        self.grasp = plan.grasp
        self.subgoals = list(plan.subgoals)
        self.grasped = False

    def _target(self, pos: np.ndarray) -> np.ndarray:
        reach = REACH_PUSH if self.plan.mode == "push" else REACH_GRASP
        if not self.grasped and np.linalg.norm(pos[:2] - self.grasp[:2]) > 0.02:
            return self.grasp + np.array([0.0, 0.0, ABOVE])
        if not self.grasped and abs(pos[2] - self.grasp[2]) > 0.04:
            return self.grasp
        if not self.grasped:
            self.grasped = True
            return self.grasp
        if np.linalg.norm(pos - self.subgoals[0]) > reach:
            return self.subgoals[0]
        if len(self.subgoals) > 1:
            self.subgoals.pop(0)
        return self.subgoals[0]

    def act(self, hand: np.ndarray) -> np.ndarray:
        hand = np.asarray(hand, np.float64)
        delta = GAIN * (self._target(hand) - hand)
        near = not self.grasped and abs(hand[2] - self.grasp[2]) < 0.08
        effort = 0.8 if (self.grasped or self.plan.mode == "push" or near) else -0.8
        return np.clip(np.concatenate([delta, [effort]]), -1.0, 1.0)


__all__ = ["MODES", "WaypointController", "WaypointPlan", "bilinear", "fit_rigid", "optical_flow", "plan_from_video",
           "rotation", "transform"]
