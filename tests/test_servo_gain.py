"""train.servo_gain: the posed gripper, the steering components of a planned step, and bad input."""
import jax.numpy as jnp
import numpy as np
import pytest

from train import servo_gain


def test_posed_pose_puts_the_right_arm_beside_and_above_the_target_with_the_grasp_yaw():
    home = jnp.asarray([[-0.25, -0.05, 0.25, 0.0, 0.0, 0.0], [0.25, -0.05, 0.25, 0.0, 0.0, 0.0]])
    yaw = 0.4
    priv = jnp.asarray([0.1, 0.2, 0.02, np.cos(yaw), np.sin(yaw), 0.0, 0.0, 0.0])
    pose = np.asarray(servo_gain.posed_pose(home, priv, jnp.asarray([0.03, -0.01]), 0.08))
    np.testing.assert_allclose(pose[1, :3], [0.13, 0.19, 0.10], atol=1e-6)
    assert abs(pose[1, 5] - yaw) < 1e-6 and np.allclose(pose[0], home[0]) and np.allclose(pose[1, 3:5], 0)


def test_steer_splits_a_step_towards_across_and_down():
    u = jnp.asarray([0.6, 0.8])  # the gripper sits along u from the target
    full = servo_gain.steer(jnp.asarray([-0.03 * 0.6, -0.03 * 0.8, -0.01]), u)  # 3 cm straight back, 1 cm down
    assert float(full["toward_m"]) == pytest.approx(0.03) and float(full["across_m"]) == pytest.approx(0, abs=1e-8)
    assert float(full["descent_m"]) == pytest.approx(0.01)
    side = servo_gain.steer(jnp.asarray([-0.8 * 0.02, 0.6 * 0.02, 0.0]), u)  # 2 cm across, none towards
    assert float(side["toward_m"]) == pytest.approx(0, abs=1e-8) and float(side["across_m"]) == pytest.approx(0.02)
    assert float(side["xy_m"]) == pytest.approx(0.02)
    row = {"offset_cm": 2, "gain_mean": 0.5, "gain_median": 0.4, "steer_share": 0.3, "sideways_mm": 1.0,
           "descent_mm": 2.0}
    assert servo_gain.describe(row).startswith("gain +0.50 (median +0.40")
    assert "state only -0.10" in servo_gain.describe({**row, "gain_state_only_mean": -0.1, "image_effect_mm": 3.0})


def test_bad_input_exits_naming_it():
    with pytest.raises(SystemExit, match="offsets"):
        servo_gain.main(["--model", "checkpoints/vanilla_sim_small", "--offsets", "-1"])
    with pytest.raises(SystemExit, match="two-arm"):
        servo_gain.servo_gain("checkpoints/vanilla_sim_small", "unzip_bag", episodes=2)

