"""The composed world: frames at 100 Hz with per-sensor instants, the actuator's dipole from the
arm pose and motor angle, and oracle insertions in the straight PVC tube."""

from __future__ import annotations

import dataclasses
import math

import magpylib as magpy
import numpy as np
import pytest

from algorithms.constants import MU0
from drivers.types import SensorFlag
from simulators.environments import load_scenario
from simulators.oracle import run_oracle
from simulators.world import Actuation, World


def _quiet(name: str) -> World:
    """A world whose sensors have no errors at all and whose capsule cannot move (friction
    far above any magnetic force), so fields can be compared exactly."""
    scenario = load_scenario(name)
    scenario = dataclasses.replace(
        scenario, physics=dataclasses.replace(scenario.physics, friction_coefficient=50.0)
    )
    sensors = dataclasses.replace(
        scenario.sensors,
        noise_uT=0.0,
        gain_error_pct=0.0,
        offset_uT=0.0,
        misalignment_deg=0.0,
        position_error_mm=0.0,
        background_uT=(0.0, 0.0, 0.0),
        background_spread_uT=0.0,
        sample_jitter_s=0.0,
    )
    return World(dataclasses.replace(scenario, sensors=sensors), Actuation.RRMA, seed=3)


def test_frames_arrive_at_the_sensor_rate_with_every_sensor_sampled_in_its_sweep() -> None:
    world = World(load_scenario("pvc-straight"), Actuation.RRMA, seed=0)
    frames = world.advance_to(1.0)
    assert len(frames) == pytest.approx(100, abs=1)
    times = np.array([f.t_s for f in frames])
    np.testing.assert_allclose(np.diff(times), 0.01, atol=1e-9)
    sweep = world.scenario.sensors.sweep_s
    for frame in frames:
        offsets = frame.sample_t_s - frame.t_s
        assert offsets.min() >= 0.0 and offsets.max() <= sweep + 1e-9
        assert offsets.max() - offsets.min() > 0.5 * sweep
        assert np.all(frame.flags & SensorFlag.VALID)


def test_a_quiet_array_reads_magpylibs_field_of_the_true_magnets() -> None:
    """Against an independent model: magpylib's exact ring and sphere at the true poses."""
    world = _quiet("pvc-straight")
    frame = world.advance_to(0.2)[-1]
    capsule = world.capsule.state()
    actuator = world.actuator_pose()
    physics = world.scenario.physics
    # Nothing moves, so every sensor's instant sees the same poses.
    assert world.capsule.speed_m_s == 0.0 and world.capsule.roll_rate_rad_s == 0.0
    ring_volume = physics.ring_volume_m3
    ring = magpy.magnet.CylinderSegment(
        dimension=(
            physics.ring_inner_diameter_mm * 5e-4,
            physics.ring_outer_diameter_mm * 5e-4,
            physics.ring_length_mm * 1e-3,
            0,
            360,
        ),
        polarization=(MU0 * physics.capsule_moment_Am2 / ring_volume, 0.0, 0.0),
    )
    # Ring frame: x along the moment, z along the axis.
    y_axis = np.cross(capsule.axis, capsule.moment_dir)
    rotation = np.column_stack([capsule.moment_dir, y_axis, capsule.axis])
    from scipy.spatial.transform import Rotation

    ring.orientation = Rotation.from_matrix(rotation)
    ring.position = capsule.position
    diameter = physics.actuator_diameter_mm * 1e-3
    sphere = magpy.magnet.Sphere(
        position=actuator.center_m,
        diameter=diameter,
        polarization=MU0 * actuator.moment_Am2 / (math.pi * diameter**3 / 6.0),
    )
    expected = magpy.getB([ring, sphere], world.sensors.true_positions_m, sumup=True)
    lsb = world.scenario.sensors.lsb_uT * 1e-6
    # Quantisation: half an LSB; the quadrature ring is within 1e-4 of the exact one here.
    assert np.abs(frame.B_T - expected).max() <= 0.5 * lsb + 1e-4 * np.abs(expected).max()


def test_a_removed_capsule_is_neither_seen_by_the_array_nor_pulled_by_the_actuator() -> None:
    """An actuator registration takes the capsule out: the array reads the actuator alone
    (magpylib's sphere), and the capsule, where the actuator would drag it, stays put."""
    world = World(load_scenario("pvc-straight"), Actuation.DMA, seed=0)
    quiet = _quiet("pvc-straight")
    quiet.capsule_removed = True
    frame = quiet.advance_to(0.2)[-1]
    actuator = quiet.actuator_pose()
    diameter = quiet.scenario.physics.actuator_diameter_mm * 1e-3
    sphere = magpy.magnet.Sphere(
        position=actuator.center_m,
        diameter=diameter,
        polarization=MU0 * actuator.moment_Am2 / (math.pi * diameter**3 / 6.0),
    )
    expected = magpy.getB(sphere, quiet.sensors.true_positions_m)
    lsb = quiet.scenario.sensors.lsb_uT * 1e-6
    assert np.abs(frame.B_T - expected).max() <= 0.5 * lsb
    # The actuator 15 cm above the capsule and leaning ahead: it pulls the capsule present ...
    start = world.capsule.state().position
    lead = start + np.array([0.06, 0.0, 0.12])
    position, rotation = world.kinematics.flange_for(lead, np.array([0.0, 1.0, 0.0]))
    world.arm.servo_l(position, rotation)
    twin = World(load_scenario("pvc-straight"), Actuation.DMA, seed=0)
    twin.capsule_removed = True
    twin.arm.servo_l(position, rotation)
    world.advance_to(3.0, frames=False)
    twin.advance_to(3.0, frames=False)
    assert world.capsule.state().s_m > 0.005
    # ... and not the one taken out (it only settles onto the wall under its weight).
    assert twin.capsule.state().s_m == 0.0


def test_the_actuator_dipole_follows_the_arm_pose_and_the_motor_angle() -> None:
    world = World(load_scenario("pvc-straight"), Actuation.RRMA, seed=0)
    before = world.actuator_pose()
    world.motor.command_position(math.pi / 2, math.radians(720.0))
    world.advance_to(1.0, frames=False)
    after = world.actuator_pose()
    # Turning the motor by 90° turns the moment by 90° about the spin axis.
    assert before.moment_Am2 @ after.moment_Am2 == pytest.approx(0.0, abs=1e-6 * 67.7**2)
    np.testing.assert_allclose(before.spin_axis, after.spin_axis, atol=1e-12)
    np.testing.assert_allclose(before.center_m, after.center_m, atol=1e-12)


@pytest.mark.parametrize("actuation", list(Actuation))
def test_every_method_gets_through_the_straight_pvc_tube(actuation: Actuation) -> None:
    world = World(load_scenario("pvc-straight"), actuation, seed=0)
    run = run_oracle(world, actuation)
    assert run.reached_end
    assert run.max_twist_rad == 0.0  # a rigid tube does not twist
    assert 0.0 < run.speed_mm_s <= 12.0  # the oracle leads at 10 mm/s at most


def test_the_same_seed_gives_the_same_run_and_another_seed_a_different_station() -> None:
    def frame_at(seed: int) -> np.ndarray:
        world = World(load_scenario("colon-exvivo"), Actuation.RRMA, seed=seed)
        return world.advance_to(0.05)[-1].B_T

    np.testing.assert_array_equal(frame_at(4), frame_at(4))
    assert not np.array_equal(frame_at(4), frame_at(5))


def test_the_referee_ends_a_run_at_the_far_end_or_after_a_stall() -> None:
    from simulators.oracle import STALL_WINDOW_S, InsertionReferee

    referee = InsertionReferee(0.18, 0.0, 0.0)
    assert not referee.over(0.05, 10.0)
    assert not referee.over(0.0505, 10.0 + STALL_WINDOW_S)  # within the progress step
    assert referee.over(0.0505, 10.1 + STALL_WINDOW_S) and referee.stalled
    finisher = InsertionReferee(0.18, 0.0, 0.0)
    assert finisher.over(0.179, 20.0) and finisher.reached and not finisher.stalled


def test_the_true_capsule_position_comes_from_the_history_of_steps() -> None:
    world = World(load_scenario("pvc-straight"), Actuation.DMA, seed=2)
    # Pull the capsule along: the actuator a little ahead of it and above.
    ahead = world.capsule.state().position + np.array([0.03, 0.0, 0.09])
    position, rotation = world.kinematics.flange_for(ahead, np.array([1.0, 0.0, 0.0]))
    world.arm.servo_l(position, rotation)
    times, positions = [], []
    for _ in range(200):
        times.append(world.t_s)
        positions.append(world.capsule.state().position)
        world.step()
    assert np.linalg.norm(positions[-1] - positions[0]) > 1e-4  # it moved
    for k in (5, 100, 198):
        assert np.allclose(world.true_capsule_position_at(times[k]), positions[k], atol=1e-15)
    between = world.true_capsule_position_at(0.5 * (times[150] + times[151]))
    assert np.allclose(between, 0.5 * (positions[150] + positions[151]), atol=1e-15)
