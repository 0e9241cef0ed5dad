"""One ``Scene`` interface over two physics backends.

- :class:`PybulletScene`: rigid bodies and NeoHookean FEM deformables (pybullet, DIRECT).
- :class:`SapienScene`: rigid bodies on SAPIEN's PhysX CPU system, no visual components
  (SAPIEN's renderer needs a Vulkan GPU, which these machines lack).

Frames and units: the world frame is the robot base, z up, the table top is the
plane z = 0. Poses are 4x4 ``T_world_body`` float64 matrices in metres.

Tools are position-controlled: the caller sets each tool part's target pose every
physics step. SAPIEN moves a kinematic actor to it; pybullet pins a 1 kg body to
it with a stiff fixed constraint. Objects are dynamic. Backends register themselves in
:data:`BACKENDS`, so generation code selects one by name without an if/elif factory.
"""

from __future__ import annotations

import abc
import functools
import math
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from more.core.errors import MoreError
from more.core.io import quiet_stdout
from more.sim.assets import DeformAsset, RigidAsset, ToolPart

TABLE_HALF_EXTENT_M = 1.0
"""The table is a 2 m x 2 m slab whose top face is z = 0."""
TABLE_HALF_THICKNESS_M = 0.05
KINEMATIC_MASS_KG = 1.0
KINEMATIC_MAX_FORCE_N = 2000.0
"""pybullet tool parts are pinned to their targets by constraints this strong."""


@dataclass(frozen=True)
class SoftParams:
    """NeoHookean material of a deformable object (SI units)."""

    youngs_modulus: float  # Pa
    poisson_ratio: float
    damping: float  # pybullet's NeoHookeanDamping (s)
    mass: float  # kg
    friction: float

    @property
    def lame(self) -> tuple[float, float]:
        """(mu, lambda), the Lamé parameters pybullet's NeoHookean model takes."""
        e, nu = self.youngs_modulus, self.poisson_ratio
        return e / (2.0 * (1.0 + nu)), e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def pose_to_pos_quat(T: np.ndarray) -> tuple[list[float], list[float]]:
    """4x4 -> (position, quaternion xyzw) lists."""
    T = np.asarray(T, dtype=np.float64)
    return T[:3, 3].tolist(), list(_quat_of(np.ascontiguousarray(T[:3, :3]).tobytes()))


@functools.lru_cache(maxsize=4096)
def _quat_of(rotation: bytes) -> tuple[float, ...]:
    """scipy's quaternion of a rotation matrix's exact bits, remembered: tools keep their
    orientation along a path, and one ``Rotation.from_matrix`` (which orthogonalises its
    input) costs about 0.25 ms, as much as ten rigid physics steps."""
    R = np.frombuffer(rotation, dtype=np.float64).reshape(3, 3)
    return tuple(Rotation.from_matrix(R).as_quat().tolist())


@functools.cache
def _package_version(name: str) -> str:
    return metadata.version(name)  # reads the package's metadata files: once per process


def pos_quat_to_pose(pos: object, quat_xyzw: Sequence[float]) -> np.ndarray:
    """(position, quaternion xyzw) -> 4x4.

    The arithmetic of scipy's ``Rotation.from_quat(q).as_matrix()`` (normalise, then
    the usual products), written out: the same bits (tests/sim/test_scene_speed.py
    checks it against scipy), without the ~1 ms of dispatch scipy spends on one
    quaternion, which the rigid regime pays once per recorded frame.
    """
    x, y, z, w = (float(v) for v in quat_xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n == 0.0:
        raise ValueError("zero-norm quaternion")
    x, y, z, w = x / n, y / n, z / n, w / n
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    T = np.eye(4)
    T[:3, :3] = [
        [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
        [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
        [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
    ]
    T[:3, 3] = np.asarray(pos, dtype=np.float64)
    return T


class Scene(abc.ABC):
    """A physics scene with a table, one object and kinematic tool parts."""

    name: str
    supports_deformables: bool = False

    def __init__(self, dt: float) -> None:
        self.dt = dt

    @property
    @abc.abstractmethod
    def version(self) -> str:
        """The simulator's version string, recorded in every episode."""

    @abc.abstractmethod
    def add_table(self, friction: float) -> None:
        """Add the static table slab with its top face at z = 0."""

    @abc.abstractmethod
    def add_rigid(
        self, asset: RigidAsset, T_world_obj: np.ndarray, mass: float, friction: float
    ) -> int:
        """Add a dynamic rigid object (collision = its convex hull); returns a handle."""

    def add_soft(self, asset: DeformAsset, T_world_obj: np.ndarray, params: SoftParams) -> int:
        """Add a NeoHookean deformable object; returns a handle."""
        raise MoreError(f"backend {self.name} has no deformable bodies; use --backend pybullet")

    @abc.abstractmethod
    def add_kinematic(self, part: ToolPart, T_world_part: np.ndarray, friction: float) -> int:
        """Add one kinematic tool part; returns a handle."""

    @abc.abstractmethod
    def drive_kinematic(
        self, handle: int, pos: list[float], quat_xyzw: list[float], teleport: bool = False
    ) -> None:
        """Move a kinematic part towards a target pose (world frame) over the next step.

        Takes position and quaternion lists rather than a 4x4 matrix: this runs every
        physics step, and the conversion would cost more than the physics of a rigid
        scene. Both engines derive the part's velocity from the target. ``teleport``
        places the part there at once, at rest, without sweeping through the space
        between.
        """

    @abc.abstractmethod
    def step(self) -> None:
        """Advance the physics by ``dt`` seconds."""

    @abc.abstractmethod
    def rigid_pose(self, handle: int) -> np.ndarray:
        """``T_world_obj`` of a rigid object (4x4, its body frame = its asset frame)."""

    def rigid_velocity(self, handle: int) -> np.ndarray:
        """Linear velocity (3,) of a rigid body, m/s."""
        raise NotImplementedError

    def soft_nodes(self, handle: int) -> np.ndarray:
        """World positions (V, 3) of a deformable's FEM nodes, in its ``.vtk`` order."""
        raise MoreError(f"backend {self.name} has no deformable bodies")

    def anchor_soft(self, handle: int, nodes: np.ndarray, part: int) -> list[int]:
        """Attach FEM nodes to a kinematic part, so they move with it from now on.

        Returns the anchors' ids, for :meth:`remove_anchors`."""
        raise MoreError(f"backend {self.name} has no deformable bodies")

    def remove_anchors(self, anchors: list[int]) -> None:
        """Let go of anchors made by :meth:`anchor_soft`."""
        raise MoreError(f"backend {self.name} has no deformable bodies")

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the simulator."""

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


BACKENDS: dict[str, Callable[[float], Scene]] = {}
"""Backend name -> constructor taking the physics time step in seconds."""


def register_backend(name: str) -> Callable[[type[Scene]], type[Scene]]:
    def deco(cls: type[Scene]) -> type[Scene]:
        cls.name = name
        BACKENDS[name] = cls
        return cls

    return deco


def make_scene(backend: str, dt: float) -> Scene:
    if backend not in BACKENDS:
        raise MoreError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    return BACKENDS[backend](dt)


# --------------------------------------------------------------------------- pybullet


@functools.cache
def _hull_vertices(hull_file: str) -> list[list[float]]:
    """A tool hull's vertices, parsed once per process (a client's shapes cannot be reused)."""
    hull = trimesh.load(hull_file, force="mesh")
    return np.asarray(getattr(hull, "vertices", np.zeros((0, 3)))).tolist()


@register_backend("pybullet")
class PybulletScene(Scene):
    supports_deformables = True
    _idle_client: Any = None

    def __init__(self, dt: float) -> None:
        super().__init__(dt)
        import pybullet as p
        import pybullet_utils.bullet_client as bc

        self._p = p
        # One physics server per process, reset between scenes: connecting costs more
        # than a whole rigid episode's physics. A reset world is deterministic.
        if PybulletScene._idle_client is None:
            with quiet_stdout():
                PybulletScene._idle_client = bc.BulletClient(connection_mode=p.DIRECT)
        self._c: Any = PybulletScene._idle_client
        PybulletScene._idle_client = None
        # A deformable world is needed for FEM bodies; it also simulates rigid bodies.
        self._c.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD)
        self._c.setGravity(0.0, 0.0, -9.81)
        self._c.setTimeStep(dt)
        self._c.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        self._constraints: dict[int, int] = {}
        # The calls made every substep or frame, bound once: BulletClient builds a
        # partial through inspect on every attribute access, a tenth of a rigid step.
        cid = {"physicsClientId": self._c._client}
        self._step = functools.partial(p.stepSimulation, **cid)
        self._change_constraint = functools.partial(p.changeConstraint, **cid)
        self._base_pose = functools.partial(p.getBasePositionAndOrientation, **cid)

    @property
    def version(self) -> str:
        return _package_version("pybullet")

    def add_table(self, friction: float) -> None:
        c = self._c
        half = [TABLE_HALF_EXTENT_M, TABLE_HALF_EXTENT_M, TABLE_HALF_THICKNESS_M]
        body = c.createMultiBody(
            0.0,
            c.createCollisionShape(self._p.GEOM_BOX, halfExtents=half),
            basePosition=[0.0, 0.0, -TABLE_HALF_THICKNESS_M],
        )
        c.changeDynamics(body, -1, lateralFriction=friction)

    def add_rigid(
        self, asset: RigidAsset, T_world_obj: np.ndarray, mass: float, friction: float
    ) -> int:
        c = self._c
        # Vertices without indices: pybullet builds the convex hull, like SAPIEN does.
        shape = c.createCollisionShape(self._p.GEOM_MESH, vertices=asset.hull_vertices.tolist())
        pos, quat = pose_to_pos_quat(T_world_obj)
        body = c.createMultiBody(mass, shape, basePosition=pos, baseOrientation=quat)
        c.changeDynamics(
            body, -1, lateralFriction=friction, spinningFriction=0.0, rollingFriction=0.0
        )
        return int(body)

    def add_soft(self, asset: DeformAsset, T_world_obj: np.ndarray, params: SoftParams) -> int:
        mu, lam = params.lame
        # pybullet keeps the rest shape unrotated when loadSoftBody gets a
        # baseOrientation, so a rotated body starts under stress and collapses
        # (measured: a yawed cylinder sank 2 cm into the table). Rotate the nodes
        # into a scratch .vtk instead and load it unrotated.
        from more.sim.assets import write_vtk_tets

        # The file lives only as long as the load: a process-wide folder removed at exit
        # was left behind by every Ray worker, which Ray ends without its exit handlers.
        nodes = asset.nodes @ T_world_obj[:3, :3].T
        with tempfile.TemporaryDirectory(prefix="more-sim-") as folder, quiet_stdout():
            scratch = Path(folder) / f"{asset.id.replace('/', '__')}.vtk"
            write_vtk_tets(scratch, nodes, asset.tets)
            body = self._c.loadSoftBody(
                str(scratch),
                basePosition=T_world_obj[:3, 3].tolist(),
                scale=1.0,
                mass=params.mass,
                useNeoHookean=1,
                NeoHookeanMu=mu,
                NeoHookeanLambda=lam,
                NeoHookeanDamping=params.damping,
                collisionMargin=0.002,
                useSelfCollision=0,
                frictionCoeff=params.friction,
                useFaceContact=1,
            )
        if body < 0:
            raise MoreError(f"pybullet could not load the soft body {asset.vtk_path}")
        return int(body)

    def add_kinematic(self, part: ToolPart, T_world_part: np.ndarray, friction: float) -> int:
        c, p = self._c, self._p
        if part.shape == "mesh":  # vertices without indices: pybullet collides with the hull
            shape = c.createCollisionShape(p.GEOM_MESH, vertices=_hull_vertices(part.hull_file))
        elif part.shape == "box":
            shape = c.createCollisionShape(p.GEOM_BOX, halfExtents=list(part.size))
        else:
            shape = c.createCollisionShape(
                p.GEOM_CYLINDER, radius=part.size[0], height=2.0 * part.size[1]
            )
        pos, quat = pose_to_pos_quat(T_world_part)
        # A dynamic body pinned to its target by a stiff constraint. A mass-0 body
        # teleported every step over-pushes: measured, a 10 cm push moved a box
        # 11.6 cm in pybullet against 9.1 cm in SAPIEN and by geometry.
        body = c.createMultiBody(KINEMATIC_MASS_KG, shape, basePosition=pos, baseOrientation=quat)
        c.changeDynamics(body, -1, lateralFriction=friction, linearDamping=0.0, angularDamping=0.0)
        cid = c.createConstraint(
            body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos, childFrameOrientation=quat
        )
        c.changeConstraint(cid, pos, quat, maxForce=KINEMATIC_MAX_FORCE_N)
        self._constraints[int(body)] = cid
        return int(body)

    def drive_kinematic(
        self, handle: int, pos: list[float], quat_xyzw: list[float], teleport: bool = False
    ) -> None:
        if teleport:
            self._c.resetBasePositionAndOrientation(handle, pos, quat_xyzw)
            self._c.resetBaseVelocity(handle, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        self._change_constraint(
            self._constraints[handle], pos, quat_xyzw, maxForce=KINEMATIC_MAX_FORCE_N
        )

    def step(self) -> None:
        self._step()

    def rigid_pose(self, handle: int) -> np.ndarray:
        pos, quat = self._base_pose(handle)
        return pos_quat_to_pose(pos, quat)

    def rigid_velocity(self, handle: int) -> np.ndarray:
        return np.asarray(self._c.getBaseVelocity(handle)[0])

    def soft_nodes(self, handle: int) -> np.ndarray:
        _, nodes = self._c.getMeshData(handle, -1, flags=self._p.MESH_DATA_SIMULATION_MESH)
        return np.asarray(nodes, dtype=np.float64)

    def anchor_soft(self, handle: int, nodes: np.ndarray, part: int) -> list[int]:
        return [int(self._c.createSoftBodyAnchor(handle, int(n), part, -1)) for n in nodes]

    def remove_anchors(self, anchors: list[int]) -> None:
        for a in anchors:
            self._c.removeConstraint(a)

    @property
    def client(self) -> Any:
        """The pybullet client (for state save/restore and rendering of this world)."""
        return self._c

    def close(self) -> None:
        if self._c is not None:
            # A parked client is reset by the next scene's __init__: resetting it here
            # too cost as much again (a twentieth of a rigid episode).
            if PybulletScene._idle_client is None:
                PybulletScene._idle_client = self._c
            else:
                self._c.disconnect()
            self._c = None


# --------------------------------------------------------------------------- SAPIEN


@register_backend("sapien")
class SapienScene(Scene):
    def __init__(self, dt: float) -> None:
        super().__init__(dt)
        import sapien

        self._sapien = sapien
        self._scene = sapien.Scene([sapien.physx.PhysxCpuSystem()])
        self._scene.set_timestep(dt)
        self._bodies: list[object] = []

    @property
    def version(self) -> str:
        return _package_version("sapien")

    def _material(self, friction: float) -> object:
        return self._sapien.physx.PhysxMaterial(friction, friction, 0.0)

    def add_table(self, friction: float) -> None:
        b = self._scene.create_actor_builder()
        b.add_box_collision(
            half_size=[TABLE_HALF_EXTENT_M, TABLE_HALF_EXTENT_M, TABLE_HALF_THICKNESS_M],
            material=self._material(friction),
        )
        table = b.build_static(name="table")
        table.set_pose(self._sapien.Pose([0.0, 0.0, -TABLE_HALF_THICKNESS_M]))

    def _pose(self, T: np.ndarray) -> object:
        return self._pos_quat(*pose_to_pos_quat(T))

    def _pos_quat(self, pos: list[float], quat_xyzw: list[float]) -> object:
        x, y, z, w = quat_xyzw
        return self._sapien.Pose(pos, [w, x, y, z])  # SAPIEN quaternions are wxyz

    def add_rigid(
        self, asset: RigidAsset, T_world_obj: np.ndarray, mass: float, friction: float
    ) -> int:
        b = self._scene.create_actor_builder()
        b.add_convex_collision_from_file(str(asset.hull_path), material=self._material(friction))
        actor = b.build(name=asset.id)
        actor.set_pose(self._pose(T_world_obj))
        body = actor.find_component_by_type(self._sapien.physx.PhysxRigidDynamicComponent)
        body.set_mass(mass)  # inertia follows the hull's shape, rescaled to this mass
        # The hull is centred on its centre of mass, so the body frame is the COM frame.
        self._bodies.append(body)
        return len(self._bodies) - 1

    def add_kinematic(self, part: ToolPart, T_world_part: np.ndarray, friction: float) -> int:
        b = self._scene.create_actor_builder()
        mat = self._material(friction)
        if part.shape == "mesh":
            b.add_convex_collision_from_file(part.hull_file, material=mat)
        elif part.shape == "box":
            b.add_box_collision(half_size=list(part.size), material=mat)
        else:
            # SAPIEN cylinders lie along local x; ours stand along local z.
            b.add_cylinder_collision(
                pose=self._sapien.Pose(q=[0.70710678, 0.0, 0.70710678, 0.0]),
                radius=part.size[0],
                half_length=part.size[1],
                material=mat,
            )
        actor = b.build_kinematic(name="tool")
        actor.set_pose(self._pose(T_world_part))
        body = actor.find_component_by_type(self._sapien.physx.PhysxRigidDynamicComponent)
        self._bodies.append(body)
        return len(self._bodies) - 1

    def drive_kinematic(
        self, handle: int, pos: list[float], quat_xyzw: list[float], teleport: bool = False
    ) -> None:
        body = self._bodies[handle]
        pose = self._pos_quat(pos, quat_xyzw)
        if teleport:
            body.entity.set_pose(pose)  # type: ignore[attr-defined]
        # PhysX derives the kinematic velocity from the target itself.
        body.set_kinematic_target(pose)  # type: ignore[attr-defined]

    def step(self) -> None:
        self._scene.step()

    def rigid_pose(self, handle: int) -> np.ndarray:
        pose = self._bodies[handle].entity_pose  # type: ignore[attr-defined]
        w, x, y, z = pose.q
        return pos_quat_to_pose(pose.p, [x, y, z, w])

    def rigid_velocity(self, handle: int) -> np.ndarray:
        return np.asarray(self._bodies[handle].linear_velocity)  # type: ignore[attr-defined]

    def close(self) -> None:
        self._bodies.clear()
        self._scene = None
