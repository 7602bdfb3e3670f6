"""From the arm's flange pose and the motor angle to the actuator magnet's dipole in the world.

Geometry: the motor shaft is the flange (tool) z axis; the sphere's centre sits
``magnet_offset_mm`` along tool z from the flange; its moment is perpendicular to the shaft,
``m = |m_a| · R_flange @ [cos ψ, sin ψ, 0]`` with ψ the motor angle. Flange poses are in the
robot base frame; the base frame is turned by ``base_yaw_deg`` about the world z axis and
placed at ``base_position_m`` (:class:`ArmParams`).

True versus reported
--------------------
:meth:`ActuatorKinematics.reported_pose` is what the system believes: the nominal geometry and
the nominal moment. :meth:`ActuatorKinematics.true_pose` is what the simulated world uses: it
carries errors drawn once per seed, the model mismatch the localization and the controllers
will face:

- the base/tool registration residual, lumped so that each error appears once with its
  configured spread: a translation of the base (``arm_position_error_mm``, σ per world axis),
  which moves the magnet centre by exactly that, and a rotation of the magnet about its own
  centre in the tool frame (``arm_rotation_error_deg``, σ of the angle about a uniformly random
  axis), which tilts the shaft and turns the moment without moving the centre. A rotation of
  the base would instead swing the magnet through the 0.5 m lever of the arm, and so give a
  position error the parameter does not describe;
- the moment magnitude: ``|m_true| = |m_nominal| × (1 + e)``, e ~ N(0, actuator_moment_error_pct).

The inverses (:meth:`~ActuatorKinematics.flange_for`, :meth:`~ActuatorKinematics.motor_angle_for`)
use the nominal geometry, as the daemon would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from algorithms.calibration import ActuatorRegistration

# The arm's input parsers: same validation, plain floats for speed.
from simulators.arm import _as_position, _as_rotation, rotvec_to_rotation
from simulators.parameters import ArmParams, PhysicsParams, SensorParams

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class MagnetPose:
    """The actuator magnet in the world frame.

    Attributes
    ----------
    center_m : ndarray, shape (3,)
        Centre of the sphere, m.
    moment_Am2 : ndarray, shape (3,)
        Dipole moment, A·m².
    spin_axis : ndarray, shape (3,)
        Unit vector of the motor shaft (flange z axis).
    """

    center_m: FloatArray
    moment_Am2: FloatArray
    spin_axis: FloatArray


class ActuatorKinematics:
    """The flange-to-magnet geometry, true and nominal.

    Parameters
    ----------
    physics : PhysicsParams
        ``magnet_offset_mm`` and the actuator magnet (its nominal moment).
    arm : ArmParams
        ``base_position_m`` and ``base_yaw_deg``: the nominal base->world transform.
    sensors : SensorParams
        ``arm_position_error_mm``, ``arm_rotation_error_deg``, ``actuator_moment_error_pct``:
        the spreads of the errors of the true geometry.
    rng : numpy.random.Generator
        Draws the errors, once, here.

    Attributes
    ----------
    base_rotation : ndarray, shape (3, 3)
        TRUE base->world rotation (x_world = base_rotation @ x_base + base_translation).
    base_translation : ndarray, shape (3,)
        TRUE base->world translation, m.
    nominal_base_rotation, nominal_base_translation : ndarray
        The nominal transform from :class:`ArmParams`.
    position_error_m : ndarray, shape (3,)
        True minus nominal base translation (world frame), m.
    rotation_error : ndarray, shape (3, 3)
        The magnet's true orientation relative to the flange (tool frame).
    moment_error : float
        Relative error e of the moment magnitude.
    """

    def __init__(
        self,
        physics: PhysicsParams,
        arm: ArmParams,
        sensors: SensorParams,
        rng: np.random.Generator,
    ) -> None:
        for name in (
            "arm_position_error_mm",
            "arm_rotation_error_deg",
            "actuator_moment_error_pct",
        ):
            value = getattr(sensors, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"sensors.{name}: expected a spread >= 0, got {value!r}")
        self.offset_m = physics.magnet_offset_mm * 1e-3
        self.nominal_moment_Am2 = physics.actuator_moment_Am2
        yaw = math.radians(arm.base_yaw_deg)
        self.base_yaw_rad = yaw
        c, s = math.cos(yaw), math.sin(yaw)
        self._cos_yaw, self._sin_yaw = c, s
        self.nominal_base_rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.nominal_base_translation = np.array(arm.base_position_m, dtype=float)
        if self.nominal_base_translation.shape != (3,):
            raise ValueError(
                f"arm.base_position_m: expected 3 coordinates, got {arm.base_position_m!r}"
            )

        # The per-seed errors, drawn in a fixed order so a seed always gives the same world.
        self.position_error_m = rng.normal(0.0, sensors.arm_position_error_mm * 1e-3, size=3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.normal(0.0, math.radians(sensors.arm_rotation_error_deg))
        self.rotation_error = rotvec_to_rotation(axis * angle)
        self.moment_error = float(rng.normal(0.0, sensors.actuator_moment_error_pct * 1e-2))

        self.base_rotation = self.nominal_base_rotation.copy()
        self.base_translation = self.nominal_base_translation + self.position_error_m

        # Plain-float copies for the hot path.
        tx, ty, tz = self.nominal_base_translation.tolist()
        self._nominal_t = (tx, ty, tz)
        self._nominal = self._geometry(
            self.nominal_base_rotation, self.nominal_base_translation, np.eye(3), 1.0
        )
        self._true = self._geometry(
            self.base_rotation, self.base_translation, self.rotation_error, 1.0 + self.moment_error
        )

    def _geometry(
        self,
        base_rotation: FloatArray,
        base_translation: FloatArray,
        tool_rotation: FloatArray,
        moment_scale: float,
    ) -> tuple[list[list[float]], list[float], list[list[float]], float]:
        return (
            base_rotation.tolist(),
            base_translation.tolist(),
            # Columns x, y, z of the magnet frame in the flange frame, as rows.
            tool_rotation.T.tolist(),
            self.nominal_moment_Am2 * moment_scale,
        )

    # --- forward --------------------------------------------------------------------------------

    def true_pose(
        self,
        flange_position_base: ArrayLike,
        flange_rotation_base: ArrayLike,
        motor_angle_rad: float,
    ) -> MagnetPose:
        """The magnet as it really is, with the per-seed errors.

        Parameters
        ----------
        flange_position_base : array_like, shape (3,)
            Flange position in the base frame, m.
        flange_rotation_base : array_like, shape (3, 3)
            Flange orientation in the base frame.
        motor_angle_rad : float
            Motor shaft angle ψ, rad.
        """
        return self._pose(self._true, flange_position_base, flange_rotation_base, motor_angle_rad)

    def reported_pose(
        self,
        flange_position_base: ArrayLike,
        flange_rotation_base: ArrayLike,
        motor_angle_rad: float,
    ) -> MagnetPose:
        """The magnet as the system believes it is: nominal geometry and moment (same
        arguments as :meth:`true_pose`)."""
        return self._pose(
            self._nominal, flange_position_base, flange_rotation_base, motor_angle_rad
        )

    def _pose(
        self,
        geometry: tuple[list[list[float]], list[float], list[list[float]], float],
        flange_position_base: ArrayLike,
        flange_rotation_base: ArrayLike,
        motor_angle_rad: float,
    ) -> MagnetPose:
        (b0, b1, b2), (t0, t1, t2), (tx, ty, tz), m_abs = geometry
        try:
            px, py, pz = np.asarray(flange_position_base, dtype=float).tolist()
            (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = np.asarray(
                flange_rotation_base, dtype=float
            ).tolist()
        except (TypeError, ValueError) as exc:
            raise ValueError(
                "flange pose: expected a position of shape (3,) and a rotation of shape (3, 3)"
            ) from exc
        # World-from-flange rotation W = B @ F (plain floats: this runs at the physics rate).
        w00 = b0[0] * f00 + b0[1] * f10 + b0[2] * f20
        w01 = b0[0] * f01 + b0[1] * f11 + b0[2] * f21
        w02 = b0[0] * f02 + b0[1] * f12 + b0[2] * f22
        w10 = b1[0] * f00 + b1[1] * f10 + b1[2] * f20
        w11 = b1[0] * f01 + b1[1] * f11 + b1[2] * f21
        w12 = b1[0] * f02 + b1[1] * f12 + b1[2] * f22
        w20 = b2[0] * f00 + b2[1] * f10 + b2[2] * f20
        w21 = b2[0] * f01 + b2[1] * f11 + b2[2] * f21
        w22 = b2[0] * f02 + b2[1] * f12 + b2[2] * f22
        off = self.offset_m
        # The centre lies on the flange z axis (the tool rotation error turns the magnet
        # about its own centre, so it does not move it).
        cx = b0[0] * px + b0[1] * py + b0[2] * pz + t0 + off * w02
        cy = b1[0] * px + b1[1] * py + b1[2] * pz + t1 + off * w12
        cz = b2[0] * px + b2[1] * py + b2[2] * pz + t2 + off * w22
        # Moment direction in the flange frame: cos ψ · x_m + sin ψ · y_m.
        c = math.cos(motor_angle_rad) * m_abs
        s = math.sin(motor_angle_rad) * m_abs
        dx = c * tx[0] + s * ty[0]
        dy = c * tx[1] + s * ty[1]
        dz = c * tx[2] + s * ty[2]
        return MagnetPose(
            center_m=np.array((cx, cy, cz)),
            moment_Am2=np.array(
                (
                    w00 * dx + w01 * dy + w02 * dz,
                    w10 * dx + w11 * dy + w12 * dz,
                    w20 * dx + w21 * dy + w22 * dz,
                )
            ),
            spin_axis=np.array(
                (
                    w00 * tz[0] + w01 * tz[1] + w02 * tz[2],
                    w10 * tz[0] + w11 * tz[1] + w12 * tz[2],
                    w20 * tz[0] + w21 * tz[1] + w22 * tz[2],
                )
            ),
        )

    def nominal_registration(self) -> ActuatorRegistration:
        """The nominal geometry in the terms of the registration model
        (:class:`algorithms.calibration.ActuatorRegistration`): the yawed base, the magnet on
        the flange z axis, no tilt, the encoder's zero on flange x, the nominal |m|."""
        return ActuatorRegistration.nominal(
            self.base_yaw_rad,
            self.nominal_base_translation,
            self.offset_m,
            self.nominal_moment_Am2,
        )

    # --- inverse (nominal geometry) -----------------------------------------------------------

    def shaft_world(self, rotation_base: ArrayLike) -> FloatArray:
        """The shaft (flange z axis) of a flange rotation, as a world direction (unit)."""
        r = np.asarray(rotation_base, dtype=float)
        zx, zy, zz = float(r[0, 2]), float(r[1, 2]), float(r[2, 2])
        cb, sb = self._cos_yaw, self._sin_yaw
        return np.array([cb * zx - sb * zy, sb * zx + cb * zy, zz])

    def flange_for(
        self,
        magnet_center_world: ArrayLike,
        spin_axis_world: ArrayLike,
        reference_rotation_base: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """The flange pose that puts the magnet centre on a point with the shaft along an axis.

        Parameters
        ----------
        magnet_center_world : array_like, shape (3,)
            Desired magnet centre, world frame, m.
        spin_axis_world : array_like, shape (3,)
            Desired shaft direction, world frame (any non-zero length).
        reference_rotation_base : array_like, shape (3, 3), optional
            The twist about the shaft is chosen to make the flange rotation closest (Frobenius
            norm) to this one, so the wrist does not swing; identity when omitted.

        Returns
        -------
        position_base : ndarray, shape (3,)
            Flange position in the base frame, m.
        rotation_base : ndarray, shape (3, 3)
            Flange rotation in the base frame, its z column along the spin axis.
        """
        cx, cy, cz = _as_position(magnet_center_world, "magnet_center_world")
        ax, ay, az = _as_position(spin_axis_world, "spin_axis_world")
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if not n > 1e-12:
            raise ValueError("spin_axis_world: must not be zero")
        cb, sb = self._cos_yaw, self._sin_yaw
        # The shaft direction in the base frame (Rz(yaw)ᵀ), unit length.
        zx, zy, zz = (cb * ax + sb * ay) / n, (-sb * ax + cb * ay) / n, az / n
        # Any frame (x0, y0, z) about it; then R = R0 Rz(φ) with φ maximising tr(Refᵀ R),
        # i.e. the closest rotation to the reference (Frobenius norm).
        hx, hy = (1.0, 0.0) if abs(zx) < 0.9 else (0.0, 1.0)
        d = hx * zx + hy * zy
        x0, x1, x2 = hx - d * zx, hy - d * zy, -d * zz
        k = 1.0 / math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        x0, x1, x2 = x0 * k, x1 * k, x2 * k
        y0, y1, y2 = zy * x2 - zz * x1, zz * x0 - zx * x2, zx * x1 - zy * x0
        if reference_rotation_base is None:
            m00, m01, m10, m11 = x0, y0, x1, y1  # reference = identity
        else:
            r = _as_rotation(reference_rotation_base, "reference_rotation_base")
            # M = Refᵀ R0: rows of M are the reference's columns.
            m00 = r[0] * x0 + r[3] * x1 + r[6] * x2
            m01 = r[0] * y0 + r[3] * y1 + r[6] * y2
            m10 = r[1] * x0 + r[4] * x1 + r[7] * x2
            m11 = r[1] * y0 + r[4] * y1 + r[7] * y2
        phi = math.atan2(m01 - m10, m00 + m11)
        c, s = math.cos(phi), math.sin(phi)
        rotation = np.array(
            (
                (c * x0 + s * y0, c * y0 - s * x0, zx),
                (c * x1 + s * y1, c * y1 - s * x1, zy),
                (c * x2 + s * y2, c * y2 - s * x2, zz),
            )
        )
        tx, ty, tz = self._nominal_t
        dx, dy, dz = cx - tx, cy - ty, cz - tz
        off = self.offset_m
        position = np.array(
            (cb * dx + sb * dy - off * zx, -sb * dx + cb * dy - off * zy, dz - off * zz)
        )
        return position, rotation

    def motor_angle_for(
        self,
        flange_rotation_base: ArrayLike,
        moment_dir_world: ArrayLike,
        near_rad: float | None = None,
    ) -> float:
        """The motor angle ψ that points the moment along a direction (nominal geometry).

        Parameters
        ----------
        flange_rotation_base : array_like, shape (3, 3)
            Flange rotation in the base frame.
        moment_dir_world : array_like, shape (3,)
            Wanted moment direction, world frame; its part along the shaft is ignored.
        near_rad : float, optional
            Return the equivalent angle (mod 2π) nearest to this one, for multi-turn commands;
            otherwise the angle in (−π, π].

        Returns
        -------
        float
            ψ, rad.
        """
        f = _as_rotation(flange_rotation_base, "flange_rotation_base")
        wx, wy, wz = _as_position(moment_dir_world, "moment_dir_world")
        cb, sb = self._cos_yaw, self._sin_yaw
        bx, by, bz = cb * wx + sb * wy, -sb * wx + cb * wy, wz  # in the base frame
        lx = f[0] * bx + f[3] * by + f[6] * bz  # along the flange x axis
        ly = f[1] * bx + f[4] * by + f[7] * bz  # along the flange y axis
        norm = math.sqrt(wx * wx + wy * wy + wz * wz)
        if not math.hypot(lx, ly) > 1e-9 * norm or norm == 0.0:
            raise ValueError(
                "moment_dir_world: has no component perpendicular to the shaft (it is zero "
                "or along the spin axis)"
            )
        psi = math.atan2(ly, lx)
        if near_rad is not None:
            if not math.isfinite(near_rad):
                raise ValueError(f"near_rad: expected a finite angle, got {near_rad!r}")
            psi += 2.0 * math.pi * round((near_rad - psi) / (2.0 * math.pi))
        return psi
