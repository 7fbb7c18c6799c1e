"""The consensus law: weights, the paper's formula, the PX4 encoding, and each safety shaping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from swarmd.control.config import ControlConfig, GeofenceConfig, SafetyConfig
from swarmd.control.formation import Phase, ReferenceSample
from swarmd.control.law import ControlError, FormationController, observation_weights
from swarmd.runtime.datums import Setpoint

KP, KV, KF = 1.5, 2.0, 0.8
SAFETY = SafetyConfig(
    max_speed_mps=2.5,
    max_accel_mps2=5.0,
    min_separation_m=0.5,
    geofence=GeofenceConfig(min_ned=(-5.0, -5.0, -3.0), max_ned=(5.0, 5.0, 0.5)),
)


def controller(kf: float = KF, tau_s: float = 1.0 / KV) -> FormationController:
    """The law on the paper's double integrator (its velocity loop has tau = 1/Kv)."""
    return FormationController(ControlConfig(kp=KP, kv=KV, kf=kf, vehicle_tau_s=tau_s), SAFETY)


def square_ref(vel: float = 0.0) -> ReferenceSample:
    pos = np.array([[1.0, 0, -1.5], [0, 1.0, -1.5], [-1.0, 0, -1.5], [0, -1.0, -1.5]])
    tang = np.array([[0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0], [1.0, 0, 0]])
    return ReferenceSample(1.0, Phase.HOLD, pos, vel * tang, -(vel**2) * pos * [1, 1, 0])


def true_rel(pos: np.ndarray, i: int) -> np.ndarray:
    return np.asarray(pos - pos[i])


RING = (1, 2, 3, 0)


def test_gap_weights_use_both_directions_and_normalise_rows() -> None:
    w = observation_weights(4, RING, "gap")
    expected = np.array([[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]]) / 2
    np.testing.assert_allclose(w, expected)
    star = observation_weights(4, (1, 0, 0, 0), "gap")  # 2 and 3 both watch 0
    np.testing.assert_allclose(star[0], [0, 1 / 3, 1 / 3, 1 / 3])
    np.testing.assert_allclose(star[2], [1, 0, 0, 0])
    np.testing.assert_allclose(
        observation_weights(3, None, "all"), (np.ones((3, 3)) - np.eye(3)) / 2
    )


def test_bad_targets_are_refused() -> None:
    with pytest.raises(ControlError, match="not another drone"):
        observation_weights(3, (1, 1, 0), "gap")
    with pytest.raises(ControlError, match="not another drone"):
        observation_weights(3, (1, 5, 0), "gap")
    with pytest.raises(ControlError, match="3 targets"):
        observation_weights(3, None, "gap")
    with pytest.raises(ControlError, match="unknown neighbour mode"):
        observation_weights(3, None, "some")


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 9), st.integers(0, 10_000))
def test_laplacian_spectrum_stays_in_zero_two(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    targets = tuple(int((i + 1 + rng.integers(0, n - 1)) % n) for i in range(n))
    w = observation_weights(n, targets, "gap")
    lam = np.linalg.eigvals(np.diag(w.sum(axis=1)) - w)
    assert np.abs(lam.imag).max() < 1e-9
    assert lam.real.min() > -1e-9 and lam.real.max() < 2 + 1e-9


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-0.3, 0.3), min_size=12, max_size=12),
    st.lists(st.floats(-0.3, 0.3), min_size=12, max_size=12),
    st.integers(0, 3),
    st.floats(0.0, 1.5),
)
def test_unsaturated_output_is_the_papers_law(
    dp: list[float], dv: list[float], i: int, speed: float
) -> None:
    ref = square_ref(speed)
    pos = ref.pos_ned + np.reshape(dp, (4, 3))
    vel = ref.vel_ned + np.reshape(dv, (4, 3))
    w = observation_weights(4, RING, "gap")
    rel = true_rel(pos, i)
    out = controller().command(i, pos[i], vel[i], ref, rel, w)
    # Offsets up to 0.3 m can bring two drones of the 1.41 m square within the separation
    # shaping's reach; those outputs are shaped on purpose (tested below), not the bare law.
    assume(not (out.accel_limited or out.speed_limited or out.separation_active))
    assume(not out.geofence_active)
    consensus = sum(
        w[i, j] * (rel[j] - (ref.pos_ned[j] - ref.pos_ned[i])) for j in range(4) if j != i
    )
    u = (
        ref.acc_ned[i]
        + KP * (ref.pos_ned[i] - pos[i])
        + KV * (ref.vel_ned[i] - vel[i])
        + KF * consensus
    )
    np.testing.assert_allclose(out.u_ned, u, atol=1e-12)
    # The encoding: u = a_ff + Kv (v_sp - v_i), a_ff = a*, and v_sp does not depend on v_i.
    np.testing.assert_allclose(out.acc_ned + KV * (out.vel_ned - vel[i]), u, atol=1e-12)
    np.testing.assert_allclose(out.acc_ned, ref.acc_ned[i], atol=1e-12)
    expected_v = ref.vel_ned[i] + (KP * (ref.pos_ned[i] - pos[i]) + KF * consensus) / KV
    np.testing.assert_allclose(out.vel_ned, expected_v, atol=1e-12)


def test_on_reference_the_command_is_the_feed_forward() -> None:
    ref = square_ref(1.0)
    out = controller().command(
        0, ref.pos_ned[0], ref.vel_ned[0], ref, true_rel(ref.pos_ned, 0), np.zeros((4, 4))
    )
    np.testing.assert_allclose(out.vel_ned, ref.vel_ned[0], atol=1e-15)
    np.testing.assert_allclose(out.acc_ned, ref.acc_ned[0], atol=1e-15)
    sp = out.setpoint(3.0, "d0")
    assert isinstance(sp, Setpoint) and sp.t == 3.0 and sp.yaw_rad == 0.0


def test_formation_term_pulls_towards_the_estimated_neighbours() -> None:
    ref = square_ref()
    w = observation_weights(4, RING, "gap")
    rel = true_rel(ref.pos_ned, 0)
    rel[1] += [0.2, 0.0, 0.0]  # drone 1 appears 0.2 m further North than it should be
    out = controller().command(0, ref.pos_ned[0], ref.vel_ned[0], ref, rel, w)
    assert out.vel_ned == pytest.approx([KF * 0.5 * 0.2 / KV, 0.0, 0.0])


def test_unknown_and_stale_neighbours_are_skipped() -> None:
    ref = square_ref()
    w = observation_weights(4, RING, "gap")
    rel = true_rel(ref.pos_ned, 0)
    rel[1] += [0.2, 0.0, 0.0]
    rel[3] = np.nan
    out = controller().command(0, ref.pos_ned[0], ref.vel_ned[0], ref, rel, w)
    assert np.isfinite(out.vel_ned).all()
    assert out.vel_ned[0] == pytest.approx(KF * 0.5 * 0.2 / KV)
    assert out.neighbours_used == 1
    stale = controller().command(
        0, ref.pos_ned[0], ref.vel_ned[0], ref, rel, w, stale=[False, True, False, False]
    )
    assert stale.vel_ned == pytest.approx([0.0, 0.0, 0.0])
    assert stale.neighbours_used == 0


def test_ref_rel_sets_the_desired_offsets() -> None:
    ref = square_ref()
    w = observation_weights(4, RING, "gap")
    earlier = ReferenceSample(
        0.9,
        Phase.HOLD,
        ref.pos_ned + np.array([[0, 0, 0], [0.1, 0, 0], [0, 0, 0], [0, 0, 0]]),
        ref.vel_ned,
        ref.acc_ned,
    )
    rel = true_rel(ref.pos_ned, 0)
    rel[1] += [0.1, 0.0, 0.0]  # matches the earlier reference exactly
    out = controller().command(0, ref.pos_ned[0], ref.vel_ned[0], ref, rel, w, ref_rel=earlier)
    assert out.vel_ned == pytest.approx([0.0, 0.0, 0.0])


def test_ref_own_carries_a_late_vio_sample_along_the_plan() -> None:
    ref = square_ref(2.0)
    w = np.zeros((4, 4))
    # 50 ms ago drone 0 was exactly on its reference; the plan has moved on since.
    earlier = ReferenceSample(
        0.95,
        Phase.HOLD,
        ref.pos_ned - 0.05 * ref.vel_ned,
        ref.vel_ned - 0.05 * ref.acc_ned,
        ref.acc_ned,
    )
    p_then, v_then = earlier.pos_ned[0], earlier.vel_ned[0]
    rel = true_rel(ref.pos_ned, 0)
    late = controller().command(0, p_then, v_then, ref, rel, w, ref_own=earlier)
    np.testing.assert_allclose(late.vel_ned, ref.vel_ned[0], atol=1e-12)
    np.testing.assert_allclose(late.u_ned, ref.acc_ned[0], atol=1e-12)
    raw = controller().command(0, p_then, v_then, ref, rel, w)
    assert np.linalg.norm(raw.u_ned - ref.acc_ned[0]) > 0.3  # the stale sample looks like an error


def test_non_finite_own_state_or_bad_shapes_fail_loud() -> None:
    ref = square_ref()
    w = observation_weights(4, RING, "gap")
    rel = true_rel(ref.pos_ned, 0)
    with pytest.raises(ControlError, match="not finite"):
        controller().command(0, [math.nan, 0, 0], [0, 0, 0], ref, rel, w)
    with pytest.raises(ControlError, match="shapes"):
        controller().command(0, ref.pos_ned[0], [0, 0, 0], ref, rel[:3], w)
    with pytest.raises(ControlError, match="weights"):
        controller().command(0, ref.pos_ned[0], [0, 0, 0], ref, rel, w[:3])
    with pytest.raises(ControlError, match="outside"):
        controller().command(7, ref.pos_ned[0], [0, 0, 0], ref, rel, w)


def test_acceleration_is_clamped_and_speed_is_clamped() -> None:
    ref = square_ref()
    w = np.zeros((4, 4))
    far = ref.pos_ned[0] + [-3.0, 0.0, 0.0]  # 3 m behind: Kp * 3 = 4.5, plus Kv * 2 = 8.5 m/s^2
    out = controller().command(0, far, [-2.0, 0.0, 0.0], ref, true_rel(ref.pos_ned, 0), w)
    assert out.accel_limited
    assert np.linalg.norm(out.u_cmd_ned) == pytest.approx(SAFETY.max_accel_mps2)
    assert out.u_cmd_ned[0] > 0 and abs(out.u_cmd_ned[1]) < 1e-12
    fast = controller().command(0, far, [0.0, 0.0, 0.0], ref, true_rel(ref.pos_ned, 0), w)
    assert np.linalg.norm(fast.vel_ned) <= SAFETY.max_speed_mps + 1e-12


def test_acceleration_limit_holds_for_a_stiffer_velocity_loop() -> None:
    ref = square_ref(2.0)  # a* = 4 m/s^2 centripetal
    far = ref.pos_ned[0] + [-1.0, 0.5, 0.0]
    vel = np.array([0.3, -0.2, 0.0])
    px4 = controller(tau_s=0.15).command(
        0, far, vel, ref, true_rel(ref.pos_ned, 0), np.zeros((4, 4))
    )
    realised = px4.acc_ned + (px4.vel_ned - vel) / 0.15
    assert px4.accel_limited
    assert np.linalg.norm(realised) == pytest.approx(SAFETY.max_accel_mps2)
    np.testing.assert_allclose(px4.u_cmd_ned, realised, atol=1e-12)


def test_separation_takes_priority_over_formation_keeping() -> None:
    ref = square_ref()
    pos = ref.pos_ned.copy()
    pos[0] -= [0.0, 0.5, 0.0]  # drone 0 is 0.5 m West of its slot: Kp pulls it East ...
    pos[1] = pos[0] + [0.0, 0.3, 0.0]  # ... where drone 1 is, only 0.3 m away
    rel = true_rel(pos, 0)
    toward = np.array([0.0, 1.0, 0.0])
    gain = ControlConfig().separation_gain
    hover = controller().command(0, pos[0], [0.0, 0.0, 0.0], ref, rel, np.zeros((4, 4)))
    assert hover.separation_active
    # Without separation the setpoint would be +Kp 0.5 / Kv = 0.375 m/s East; it is cancelled
    # and replaced by the repulsion separation_gain * (0.5 - 0.3) West.
    assert hover.vel_ned @ toward == pytest.approx(-gain * (0.5 - 0.3))
    np.testing.assert_allclose(hover.acc_ned, ref.acc_ned[0])  # the feed-forward is kept
    # Already closing in at 0.4 m/s: the setpoint also brakes at a_b through the velocity loop.
    moving = controller().command(0, pos[0], 0.4 * toward, ref, rel, np.zeros((4, 4)))
    a_b = ControlConfig().brake_fraction * SAFETY.max_accel_mps2
    assert moving.vel_ned @ toward == pytest.approx(0.4 - a_b / KV - gain * (0.5 - 0.3))
    clear = controller().command(
        0, ref.pos_ned[0], [0.0, 0.0, 0.0], ref, true_rel(ref.pos_ned, 0), np.zeros((4, 4))
    )
    assert not clear.separation_active


def test_approach_speed_is_capped_by_the_braking_distance() -> None:
    ref = square_ref()
    pos = ref.pos_ned.copy()
    pos[0] -= [0.0, 2.0, 0.0]  # 2 m West of its slot, drone 1 parked 1.5 m East of it
    pos[1] = pos[0] + [0.0, 1.5, 0.0]
    out = controller().command(0, pos[0], [0.0, 0.0, 0.0], ref, true_rel(pos, 0), np.zeros((4, 4)))
    a_b, tau, gap = ControlConfig().brake_fraction * SAFETY.max_accel_mps2, 1 / KV, 0.5 * 1.0
    cap = a_b * (math.sqrt(tau**2 + 2 * gap / a_b) - tau)
    assert out.separation_active
    assert out.vel_ned[1] == pytest.approx(cap)  # Kp alone would ask 1.5 m/s
    assert cap * tau + cap**2 / (2 * a_b) == pytest.approx(gap)


def test_separation_uses_every_close_neighbour_even_unweighted() -> None:
    ref = square_ref()
    pos = ref.pos_ned.copy()
    pos[2] = pos[0] + [-0.2, 0.0, 0.0]  # drone 2 is not a GAP neighbour of drone 0
    out = controller().command(
        0, pos[0], [0.0, 0.0, 0.0], ref, true_rel(pos, 0), observation_weights(4, RING, "gap")
    )
    assert out.separation_active
    assert out.vel_ned[0] > 0.5  # pushed North, away from drone 2


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_geofence_caps_outward_motion_to_the_braking_speed(axis: int) -> None:
    ref = square_ref()
    hi = np.array(SAFETY.geofence.max_ned)
    pos = np.array([0.0, 0.0, -1.0])
    pos[axis] = hi[axis] - 0.6
    # Reference far outside, so the law pushes hard outward.
    target = ref.pos_ned.copy()
    target[0] = pos.copy()
    target[0][axis] += 10.0
    vel0 = np.zeros(3)
    vel0[axis] = 1.0
    sample = ReferenceSample(0.0, Phase.HOLD, target, ref.vel_ned, ref.acc_ned)
    out = controller().command(0, pos, vel0, sample, true_rel(target, 0), np.zeros((4, 4)))
    brake = ControlConfig().brake_fraction * SAFETY.max_accel_mps2
    cap = math.sqrt(2 * brake * (0.6 - SAFETY.geofence_margin_m))
    assert out.geofence_active
    assert out.vel_ned[axis] == pytest.approx(cap)
    at_margin = pos.copy()
    at_margin[axis] = hi[axis] - SAFETY.geofence_margin_m
    stopped = controller().command(
        0, at_margin, vel0, sample, true_rel(target, 0), np.zeros((4, 4))
    )
    assert stopped.vel_ned[axis] <= 1e-6
    assert stopped.acc_ned[axis] <= -brake + 1e-12  # braking feed-forward while still moving out


def test_outside_the_geofence_the_drone_is_sent_back() -> None:
    ref = square_ref()
    pos = np.array([-5.3, 0.0, -1.0])  # 0.3 m beyond the South wall
    sample = ReferenceSample(0.0, Phase.HOLD, ref.pos_ned * 0 + pos, ref.vel_ned, ref.acc_ned)
    out = controller().command(0, pos, [0.0, 0.0, 0.0], sample, np.zeros((4, 3)), np.zeros((4, 4)))
    assert out.geofence_active
    assert out.vel_ned[0] == pytest.approx(0.3 * ControlConfig().geofence_return_gain)


def test_flying_at_the_wall_at_max_speed_stops_inside() -> None:
    """Closed loop (double integrator): a drone whose reference is outside stops inside the box."""
    ctrl = controller()
    lo, hi = np.array(SAFETY.geofence.min_ned), np.array(SAFETY.geofence.max_ned)
    for direction in ([1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.7, 0.7, 0.0], [0.0, 0.0, 1.0]):
        d = np.array(direction) / np.linalg.norm(direction)
        pos = np.array([0.0, 0.0, -1.5])
        vel = d * SAFETY.max_speed_mps
        dt = 0.02
        for k in range(600):
            goal = pos + d * 5.0
            sample = ReferenceSample(
                k * dt,
                Phase.HOLD,
                np.array([goal]),
                np.array([vel * 0 + d * 2.5]),
                np.zeros((1, 3)),
            )
            out = ctrl.command(0, pos, vel, sample, np.zeros((1, 3)), np.zeros((1, 1)))
            acc = out.acc_ned + KV * (out.vel_ned - vel)
            pos = pos + vel * dt + 0.5 * acc * dt**2
            vel = vel + acc * dt
            assert (pos > lo).all() and (pos < hi).all(), (direction, k, pos)
        assert np.linalg.norm(vel) < 0.05


def test_head_on_references_do_not_bring_the_drones_together() -> None:
    """Two drones whose references swap places head-on: separation keeps them apart."""
    ctrl = controller()
    dt = 0.02
    pos = np.array([[-2.0, 0.0, -1.5], [2.0, 0.0, -1.5]])
    vel = np.zeros((2, 3))
    w = observation_weights(2, (1, 0), "gap")
    closest = np.inf
    for k in range(400):
        t = k * dt
        x = np.clip(-2.0 + t, -2.0, 2.0)  # 1 m/s towards each other, through the same point
        ref = ReferenceSample(
            t,
            Phase.HOLD,
            np.array([[x, 0.0, -1.5], [-x, 0.0, -1.5]]),
            np.array([[1.0, 0, 0], [-1.0, 0, 0]]) * (abs(x) < 2.0),
            np.zeros((2, 3)),
        )
        rel = pos[None, :, :] - pos[:, None, :]
        outs = [ctrl.command(i, pos[i], vel[i], ref, rel[i], w) for i in range(2)]
        acc = np.array([o.acc_ned + KV * (o.vel_ned - v) for o, v in zip(outs, vel, strict=True)])
        pos = pos + vel * dt + 0.5 * acc * dt**2
        vel = vel + acc * dt
        closest = min(closest, float(np.linalg.norm(pos[1] - pos[0])))
    assert closest >= 0.45
    assert pos[0, 0] < pos[1, 0]  # nobody pushed through


finite = st.floats(-6.0, 6.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)


@settings(max_examples=150, deadline=None)
@given(
    st.lists(vec3, min_size=4, max_size=4),
    st.lists(vec3, min_size=4, max_size=4),
    st.lists(st.tuples(finite, finite, finite), min_size=4, max_size=4),
    vec3,
    vec3,
    st.floats(0.0, 2.0),
    st.sampled_from([0.15, 0.5]),
)
def test_limits_hold_for_any_input(
    ref_offsets: list[tuple[float, float, float]],
    rel_noise: list[tuple[float, float, float]],
    ref_vel: list[tuple[float, float, float]],
    own_pos: tuple[float, float, float],
    own_vel: tuple[float, float, float],
    speed: float,
    tau_s: float,
) -> None:
    base = square_ref(speed)
    ref = ReferenceSample(
        0.0,
        Phase.HOLD,
        base.pos_ned + np.asarray(ref_offsets) * 0.3,
        np.asarray(ref_vel) * 0.3,
        base.acc_ned,
    )
    pos = np.asarray(own_pos)
    vel = np.clip(np.asarray(own_vel), -2.0, 2.0)
    rel = ref.pos_ned - pos + np.asarray(rel_noise) * 0.2
    out = controller(tau_s=tau_s).command(0, pos, vel, ref, rel, observation_weights(4, RING))
    assert np.isfinite(out.vel_ned).all() and np.isfinite(out.acc_ned).all()
    # Never faster than the limit, or than the drone already is (it is then slowed at the
    # acceleration limit).
    assert np.linalg.norm(out.vel_ned) <= max(SAFETY.max_speed_mps, np.linalg.norm(vel)) + 1e-9
    assert np.linalg.norm(out.acc_ned) <= SAFETY.max_accel_mps2 + 1e-9
    if not out.geofence_active:
        assert np.linalg.norm(out.u_cmd_ned) <= SAFETY.max_accel_mps2 + 1e-9
    lo, hi = np.array(SAFETY.geofence.min_ned), np.array(SAFETY.geofence.max_ned)
    outside_hi, outside_lo = pos > hi, pos < lo
    assert (out.vel_ned[outside_hi] < 0).all() and (out.vel_ned[outside_lo] > 0).all()
