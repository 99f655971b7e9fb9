"""The controller-side robot model: pinocchio, built from the URDF alone.

The simulator (``slave_emulators.physics``) has its own model, which carries the rotor
armature (it feeds ``rnea`` too). A controller must not share it: this module builds a
separate pinocchio model from the URDF only -- no armature, no friction -- and orders
its joints by drive id: URDF joint ``arm{a}_joint{j}`` is the drive with id ``10*a + j``.

:func:`read_joint_limits` (from :mod:`marmctl.motion_limits`, re-exported) reads the
position/velocity/effort limits straight from the URDF's XML (no pinocchio);
:class:`RobotModel` gives the gravity torques at measured joint positions
(``computeGeneralizedGravity``) and the same limits as pinocchio parsed them; pinocchio
comes with the ``[sim]`` extra and is imported only when a model is built.
``mass_scale`` scales every link's mass and inertia, to test a controller against a
wrong model (5 % too light makes the arm fall under gravity compensation).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from marmctl.errors import ConfigError
from marmctl.extras import require
from marmctl.motion_limits import JointLimits, joint_id_of, read_joint_limits

__all__ = [
    "JointLimits",
    "RobotModel",
    "joint_id_of",
    "read_joint_limits",
]

FloatArray = npt.NDArray[np.float64]

class RobotModel:
    """A pinocchio model of the robot for a controller, joints ordered by drive id.

    Build it with :meth:`from_urdf`. Joint-space vectors (arguments and results) are in
    :attr:`joint_ids` order.

    :ivar joint_ids: the drive ids, in the order of every joint-space vector.
    :ivar urdf_path: the URDF the model was built from.
    :ivar mass_scale: the factor applied to every link's mass and inertia (1.0 = exact).
    """

    def __init__(self, model: Any, joint_ids: Sequence[int], urdf_path: Path,
                 mass_scale: float = 1.0) -> None:
        """Wrap a pinocchio model; prefer :meth:`from_urdf`.

        :raises ConfigError: the model's ``arm{a}_joint{j}`` joints are not exactly
            ``joint_ids``, or a joint is not 1-DOF.
        """
        self._model = model
        self._data = model.createData()
        self._gravity = require("pinocchio", "the robot model").computeGeneralizedGravity
        self.urdf_path = urdf_path
        self.mass_scale = float(mass_scale)
        by_id: dict[int, int] = {}
        for jindex in range(1, int(model.njoints)):
            name = str(model.names[jindex])
            joint_id = joint_id_of(name)
            if joint_id is None:
                raise ConfigError(f"{urdf_path}: moving joint {name!r} is not named "
                                  "arm<a>_joint<j>")
            if model.joints[jindex].nq != 1 or model.joints[jindex].nv != 1:
                raise ConfigError(f"{urdf_path}: joint {name!r} is not a 1-DOF revolute "
                                  "joint")
            by_id[joint_id] = int(model.joints[jindex].idx_v)
        ids = tuple(int(j) for j in joint_ids)
        if len(set(ids)) != len(ids):
            raise ConfigError(f"{urdf_path}: joint ids {list(ids)} contain duplicates")
        if set(ids) != set(by_id):
            raise ConfigError(f"{urdf_path}: joint ids {sorted(ids)} do not match the "
                              f"URDF's joints {sorted(by_id)}")
        self.joint_ids: tuple[int, ...] = ids
        self._column = {jid: i for i, jid in enumerate(ids)}
        # model vector index of each position in joint_ids order
        self._perm = np.array([by_id[j] for j in ids], dtype=np.intp)
        self._q = np.zeros(int(model.nq))
        self._lower = np.array(model.lowerPositionLimit, dtype=float)[self._perm]
        self._upper = np.array(model.upperPositionLimit, dtype=float)[self._perm]
        self._velocity = np.array(model.velocityLimit, dtype=float)[self._perm]
        self._effort = np.array(model.effortLimit, dtype=float)[self._perm]
        self._names = {jid: str(model.names[jindex])
                       for jindex in range(1, int(model.njoints))
                       for jid in (joint_id_of(str(model.names[jindex])),)
                       if jid is not None}

    @classmethod
    def from_urdf(cls, urdf_path: Path | str, joint_ids: Sequence[int] | None = None,
                  *, mass_scale: float = 1.0) -> RobotModel:
        """Build the controller model from a URDF (no armature, no friction).

        :param urdf_path: the robot's URDF; moving joints named ``arm{a}_joint{j}``.
        :param joint_ids: the drive ids in the order wanted for joint-space vectors;
            they must name every moving joint of the URDF exactly once. ``None`` = all
            of them in increasing id order.
        :param mass_scale: multiply every link's mass and rotational inertia (the
            centre of mass stays): a deliberately wrong model for tests.
        :raises ConfigError: the URDF cannot be read or parsed, a moving joint is not
            a 1-DOF ``arm{a}_joint{j}`` joint, or ``joint_ids`` do not match the URDF.
        :raises ValueError: ``mass_scale`` is not a finite number > 0.
        """
        if not (math.isfinite(mass_scale) and mass_scale > 0):
            raise ValueError(f"mass_scale must be a finite number > 0, got {mass_scale!r}")
        path = Path(urdf_path)
        if not path.is_file():
            raise ConfigError(f"{path}: URDF file not found")
        pin = require("pinocchio", "the robot model (gravity compensation, GMV)")
        try:
            model = pin.buildModelFromUrdf(str(path))
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(f"{path}: cannot build a pinocchio model: {exc}") from exc
        if mass_scale != 1.0:
            for i in range(1, int(model.njoints)):
                inertia = model.inertias[i]
                model.inertias[i] = pin.Inertia(
                    float(inertia.mass) * mass_scale,
                    np.array(inertia.lever),
                    np.array(inertia.inertia) * mass_scale,
                )
        if joint_ids is None:
            joint_ids = sorted(
                jid for jid in (joint_id_of(str(n)) for n in list(model.names)[1:])
                if jid is not None
            )
        return cls(model, joint_ids, path, mass_scale)

    # ------------------------------------------------------------------ queries
    @property
    def pinocchio_model(self) -> Any:
        """The underlying ``pinocchio.Model`` (model vector order, not ``joint_ids``)."""
        return self._model

    @property
    def nv(self) -> int:
        """Number of joints."""
        return len(self.joint_ids)

    def index(self, joint_id: int) -> int:
        """The position of a drive id in joint-space vectors.

        :raises KeyError: the id is not a joint of the model.
        """
        try:
            return self._column[joint_id]
        except KeyError:
            raise KeyError(f"joint {joint_id} is not in the model "
                           f"({self.urdf_path})") from None

    def joint_limits(self, joint_id: int) -> JointLimits:
        """The URDF limits of one joint, as pinocchio parsed them.

        :raises KeyError: the id is not a joint of the model.
        """
        i = self.index(joint_id)
        return JointLimits(joint_id, self._names[joint_id], float(self._lower[i]),
                           float(self._upper[i]), float(self._velocity[i]),
                           float(self._effort[i]))

    def vector(self, values: Mapping[int, float] | npt.ArrayLike) -> FloatArray:
        """A joint-space vector in :attr:`joint_ids` order.

        :param values: a mapping by drive id (every joint of the model must be there;
            extra ids are ignored) or a sequence/array already in ``joint_ids`` order.
        :raises KeyError: a mapping lacks a joint of the model.
        :raises ValueError: an array has the wrong length or a value is not finite.
        """
        if isinstance(values, Mapping):
            missing = [j for j in self.joint_ids if j not in values]
            if missing:
                raise KeyError(f"no position for joint(s) {missing}")
            out = np.array([float(values[j]) for j in self.joint_ids], dtype=float)
        else:
            out = np.asarray(values, dtype=float).reshape(-1)
            if out.shape != (self.nv,):
                raise ValueError(f"expected {self.nv} joint values in joint_ids order, "
                                 f"got shape {np.shape(values)}")
        if not np.all(np.isfinite(out)):
            raise ValueError("joint values must be finite")
        return out

    # ------------------------------------------------------------------ dynamics
    def gravity_torques(self, positions: Mapping[int, float] | npt.ArrayLike) -> FloatArray:
        """The joint torques that hold the robot still against gravity at ``positions``.

        ``pinocchio.computeGeneralizedGravity`` on the controller's own model.

        :param positions: measured link positions (rad), by drive id or as a vector
            in :attr:`joint_ids` order.
        :returns: torques (Nm) in :attr:`joint_ids` order.
        :raises KeyError: a mapping lacks a joint of the model.
        :raises ValueError: an array has the wrong length or a value is not finite.
        """
        q = self._q
        q[self._perm] = self.vector(positions)
        g = self._gravity(self._model, self._data, q)
        return np.asarray(g, dtype=float)[self._perm]

    def gravity_torques_by_id(
        self, positions: Mapping[int, float] | npt.ArrayLike
    ) -> dict[int, float]:
        """:meth:`gravity_torques` as a mapping by drive id.

        :raises KeyError: a mapping lacks a joint of the model.
        :raises ValueError: an array has the wrong length or a value is not finite.
        """
        g = self.gravity_torques(positions)
        return {jid: float(g[i]) for i, jid in enumerate(self.joint_ids)}
