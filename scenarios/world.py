"""The simulated workspace: one PyBullet client, a table, and the scene's objects.

World frame: origin at the centre of the table top, z up; the workspace is
`shared.geometry.workspace.Workspace`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from scenarios.bullet import EGLUnavailable, connect, pybullet, quiet_fd
from scenarios.prisms import PrismSpec
from scenarios.ycb import YcbLibrary
from shared.base.errors import UserError
from shared.geometry import Pose
from shared.geometry.workspace import Workspace

if TYPE_CHECKING:
    from scenarios.gripper import Gripper

TIME_STEP = 1.0 / 240.0
TABLE_HALF_EXTENTS = (0.75, 0.75, 0.025)
TABLE_RGBA = (0.36, 0.34, 0.32, 1.0)
PRISM_DENSITY = 400.0  # kg / m^3 (wood-like)
TABLE_ID = 255  # per-pixel id of the table in rendered id images
PROBE_RADIUS = 1e-4  # m: surface_distance's probe sphere


@dataclass
class SceneObject:
    """One object of the scene; `index` is its position in the scene record (pixel id index + 1)."""

    index: int
    body: int
    kind: str  # "prism" or "ycb"
    name: str  # prism shape or YCB object name


@dataclass
class World:
    workspace: Workspace = field(default_factory=Workspace)
    renderer: str = "tiny"  # "tiny" (CPU rasteriser) or "egl" (plugin, loaded before any body)

    def __post_init__(self) -> None:
        if self.renderer not in ("tiny", "egl"):
            raise UserError(f"unknown renderer {self.renderer!r}; valid renderers: tiny, egl")
        try:
            self.p = connect(egl=self.renderer == "egl")
        except EGLUnavailable as e:
            raise UserError(f"{e}; use --renderer tiny") from None
        self.objects: list[SceneObject] = []
        self.reset()

    def reset(self) -> None:
        """Empty the world (fresh simulation, table only)."""
        p = self.p
        p.resetSimulation()
        p.setTimeStep(TIME_STEP)
        p.setGravity(0, 0, -9.81)
        p.setPhysicsEngineParameter(numSolverIterations=100, deterministicOverlappingPairs=1)
        col = p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS)
        vis = p.createVisualShape(pybullet.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS, rgbaColor=TABLE_RGBA)
        self.table = p.createMultiBody(0.0, col, vis, basePosition=[0, 0, -TABLE_HALF_EXTENTS[2]])
        p.changeDynamics(self.table, -1, lateralFriction=1.0)
        self.objects = []
        self.gripper: Gripper | None = None  # loaded by the first grasp
        self._probe: int | None = None  # surface_distance's sphere, made on first use

    time_step = TIME_STEP

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.p.stepSimulation()

    def close(self) -> None:
        with quiet_fd(1):  # the EGL plugin says goodbye on stdout
            self.p.disconnect()

    # --- objects -------------------------------------------------------------------------
    def add_prism(self, spec: PrismSpec, pose: Pose) -> SceneObject:
        p = self.p
        half = [list(c.half_extents) for c in spec.parts]
        centres = [list(c.centre) for c in spec.parts]
        col = p.createCollisionShapeArray(
            [pybullet.GEOM_BOX] * len(half), halfExtents=half, collisionFramePositions=centres
        )
        vis = p.createVisualShapeArray(
            [pybullet.GEOM_BOX] * len(half),
            halfExtents=half,
            visualFramePositions=centres,
            rgbaColors=[list(spec.rgba)] * len(half),
        )
        volume = sum(8 * np.prod(c.half_extents) for c in spec.parts)
        body = p.createMultiBody(
            PRISM_DENSITY * volume, col, vis, basePosition=list(pose.position), baseOrientation=list(pose.quaternion)
        )
        p.changeDynamics(body, -1, lateralFriction=1.0, rollingFriction=0.0, spinningFriction=0.001)
        return self._register(body, "prism", spec.shape)

    def add_ycb(self, library: YcbLibrary, name: str, pose: Pose) -> SceneObject:
        p = self.p
        model, asset = library.model(name), library.asset(name)
        # The body frame is the centre of mass (what PyBullet reports as the base pose).
        offset = [-v for v in model.inertial_position]
        col = p.createCollisionShape(
            pybullet.GEOM_MESH,
            fileName=str(model.collision_mesh),
            meshScale=list(model.scale),
            collisionFramePosition=offset,
        )
        vis = p.createVisualShape(
            pybullet.GEOM_MESH,
            fileName=str(asset.mesh),
            meshScale=list(model.scale),
            rgbaColor=list(asset.rgba),
            visualFramePosition=offset,
        )
        body = p.createMultiBody(
            model.mass, col, vis, basePosition=list(pose.position), baseOrientation=list(pose.quaternion)
        )
        if asset.texture is not None:
            p.changeVisualShape(body, -1, textureUniqueId=p.loadTexture(str(asset.texture)))
        p.changeDynamics(
            body,
            -1,
            lateralFriction=model.lateral_friction,
            rollingFriction=model.rolling_friction,
            spinningFriction=0.001,
        )
        return self._register(body, "ycb", name)

    def _register(self, body: int, kind: str, name: str) -> SceneObject:
        obj = SceneObject(index=len(self.objects), body=body, kind=kind, name=name)
        self.objects.append(obj)
        return obj

    def remove_object(self, index: int) -> None:
        """Take object `index` out of the scene (it keeps its index; others keep theirs)."""
        obj = self.object(index)
        self.p.removeBody(obj.body)
        self.objects = [o for o in self.objects if o.index != index]

    def object(self, index: int) -> SceneObject:
        for o in self.objects:
            if o.index == index:
                return o
        raise KeyError(f"no object {index} in the world")

    def object_by_body(self, body: int) -> SceneObject | None:
        return next((o for o in self.objects if o.body == body), None)

    def pose(self, body: int) -> Pose:
        pos, orn = self.p.getBasePositionAndOrientation(body)
        return Pose(np.array(pos), np.array(orn))

    def surface_distance(self, position: np.ndarray) -> float:
        """Distance from `position` to the nearest object's surface (0 inside or touching; inf
        with no objects): PyBullet's closest points to a 0.1 mm probe sphere, plus its radius."""
        if not self.objects:
            return float("inf")
        if self._probe is None:
            self._probe = self.p.createCollisionShape(pybullet.GEOM_SPHERE, radius=PROBE_RADIUS)
        at = [float(v) for v in position]
        best = float("inf")
        for o in self.objects:
            points = self.p.getClosestPoints(
                bodyA=o.body,
                bodyB=-1,
                distance=min(best, 10.0),
                collisionShapeB=self._probe,
                collisionShapePositionB=at,
            )
            best = min([best, *(pt[8] + PROBE_RADIUS for pt in points)])
        return max(0.0, best)

    def aabb(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.p.getAABB(body)
        return np.array(lo), np.array(hi)

    def at_rest(self, lin_tol: float = 0.01, ang_tol: float = 0.1) -> bool:
        for o in self.objects:
            lin, ang = self.p.getBaseVelocity(o.body)
            if np.linalg.norm(lin) > lin_tol or np.linalg.norm(ang) > ang_tol:
                return False
        return True

    def settle(self, max_steps: int = 960, check_every: int = 24) -> int:
        """Step until every object is at rest (or max_steps); returns the steps taken."""
        steps = 0
        while steps < max_steps:
            self.step(check_every)
            steps += check_every
            if self.at_rest():
                break
        return steps
