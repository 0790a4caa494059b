"""train.failure_modes.classify on hand-built tracks with a known answer."""
import numpy as np

from train.failure_modes import classify, classify_place, classify_press, miss_towards_other


def test_classify_known_tracks():
    t = 5
    cands = np.zeros((4, t, 2, 3))
    cands[:, :, 1, 0] = 0.10  # candidate 1 sits 10 cm along x; candidate 0 at the origin
    pads = np.full((4, t, 3), 0.5)
    pads[0, 2] = [0.0, 0.0, 0.01]    # episode 0: 1 cm above the target (0) and grasped
    pads[1, 3] = [0.10, 0.0, 0.005]  # episode 1: went to candidate 1, the target is 0
    pads[2, 1] = [0.0, 0.015, 0.0]   # episode 2: reached the target 1.5 cm off in y, not held
    pads[3, 4] = [0.04, 0.0, 0.03]   # episode 3: 5 cm from the target (3 cm above), 6.7 cm from candidate 1
    pads[3, 0] = np.nan              # one step diverged
    out = classify(np.array([True, False, False, False]), pads, cands, np.zeros(4, int), reach_m=0.02)
    assert [out[c]["count"] for c in ("success", "wrong_object", "reached_not_held", "reached_none")] == [1, 1, 1, 1]
    assert out["non_finite"] == 1
    np.testing.assert_allclose(out["success"]["dz_mm_median"], 10.0)
    np.testing.assert_allclose(out["reached_not_held"]["xy_mm_median"], 15.0)
    np.testing.assert_allclose(out["reached_none"]["closest_to_target_mm_median"], 50.0)
    np.testing.assert_allclose([out["reached_none"]["xy_mm_median"], out["reached_none"]["dz_mm_median"]], [40.0, 30.0])
    np.testing.assert_allclose([out["reached_not_held"]["dx_mm_median"], out["reached_not_held"]["dy_mm_median"]],
                               [0.0, 15.0])  # the signed parts: +y of the target
    assert out["reached_none"]["t_closest_median"] == 1.0 and out["success"]["t_closest_median"] == 0.5
    # episode 3 missed 4 cm along x, straight towards candidate 1 (10 cm away): 0.4 of the way there
    np.testing.assert_allclose([out["reached_none"][k] for k in ("towards_other_share", "towards_other_cos_median",
                                                                 "between_s_median", "other_distance_mm_median")],
                               [1.0, 1.0, 0.4, 100.0])
    touch = np.zeros((4, t))
    touch[2, 1] = 5.0  # episode 2's pad pressed on the target without holding it
    out_t = classify(np.array([True, False, False, False]), pads, cands, np.zeros(4, int), reach_m=0.02, touch=touch)
    assert out_t["reached_not_held"]["touched_share"] == 1.0 and out_t["reached_none"]["touched_share"] == 0.0
    assert "touched_share" not in out["success"]
    # with the target named as candidate 1, episode 1 reached it and episode 0 went to the other one
    out1 = classify(np.array([False, False, False, False]), pads, cands, np.ones(4, int), reach_m=0.02)
    assert out1["reached_not_held"]["count"] == 1 and out1["wrong_object"]["count"] == 2


def test_classify_place_known_ends():
    t, rest = 4, (0.02, 0.015)
    cands = np.zeros((5, t, 2, 3))
    cands[:, :, :, 2] = 0.02
    plate = np.zeros((5, 2))
    cands[1, -1, 0] = [0.01, 0.0, 0.02]    # episode 1: down inside the plate (half 0.05), not released
    cands[2, -1, 0] = [0.08, 0.0, 0.02]    # episode 2: down 3 cm beyond the plate's edge
    cands[3, -1, 0] = [0.0, 0.0, 0.10]     # episode 3: still 8 cm up
    cands[4, -1, 0] = np.nan               # episode 4: diverged at the last step; its step before is on the plate
    grasped = np.array([True, True, True, True, False])
    placed = np.array([True, False, False, False, False])
    out = classify_place(grasped, placed, cands, np.zeros(5, int), plate, plate_half=0.05, rest_z=rest)
    assert {c: v["count"] for c, v in out.items()} == {"placed": 1, "still_up": 1, "down_off_plate": 1,
                                                       "down_on_plate": 1}
    np.testing.assert_allclose(out["down_off_plate"]["edge_mm_median"], 30.0)
    np.testing.assert_allclose(out["down_off_plate"]["centre_mm_median"], 80.0)
    assert out["down_on_plate"]["edge_mm_median"] == 0.0
    grasped[4] = True  # the diverged one is read at its last finite step: on the plate
    assert classify_place(grasped, placed, cands, np.zeros(5, int), plate, 0.05, rest)["down_on_plate"]["count"] == 2


def test_classify_press_known_presses():
    t, n = 12, 9
    squares = np.zeros((n, t, 3))
    off = np.full((n, t), 0.01)  # centred unless set
    target = np.zeros(n, int)
    squares[0, 2:10, 0] = 7.0            # episode 0: stamped (8 steps in the band)
    squares[1, :, 0] = 0.0               # episode 1: never touched a pad
    squares[2, 3:9, 2] = 7.0             # episode 2: pressed the distractor pad 2 only
    squares[3, 2:10, 0] = 7.0
    squares[3, 10, 0] = 12.0             # episode 3: in the band, then a spike above F_MAX
    squares[4, 2:10, 0] = 7.0
    off[4] = 0.05                        # episode 4: the same press 5 cm off the target's centre
    off[4, 0] = 0.0                      # (centred only before it touched)
    squares[5, 2:10, 0] = 4.0            # episode 5: centred, 4 N: under the band
    squares[6, 2:7, 0] = 7.0             # episode 6: 5 steps in the band
    squares[6, 7, 0] = 9.0
    squares[6, 8:10, 0] = 7.0            # and 2 more after an excursion to 9 N: longest run 5
    squares[7, 2:10, 1] = 7.0
    target[7] = 1                        # episode 7: pad 1 named and pressed: stamped
    squares[8, 2:10, 0] = 7.0            # episode 8: not grasped: not classified
    grasped = np.array([True] * 8 + [False])
    stamped = np.array([True, False, False, False, False, False, False, True, False])
    out = classify_press(grasped, stamped, squares, target, off)
    assert {c: v["count"] for c, v in out.items()} == {
        "stamped": 2, "touched_none": 1, "touched_other_only": 1, "overshoot": 1, "off_centre": 1,
        "under_band": 1, "short_dwell": 1, "other": 0}
    assert out["short_dwell"]["band_run_median"] == 5.0 and out["stamped"]["band_run_median"] == 8.0
    assert out["under_band"]["centred_force_max_median"] == 4.0 and out["overshoot"]["centred_force_max_median"] == 12.0
    np.testing.assert_allclose(out["off_centre"]["off_centre_mm_median"], 50.0)
    assert out["touched_none"]["off_centre_mm_median"] is None  # never pressed: no offset while pressing
    assert out["other"]["centred_force_max_median"] is None


def test_miss_towards_other_counts_only_misses_within_45_degrees():
    cands = np.zeros((3, 3, 3))
    cands[:, 1] = [0.0, 0.05, 0.0]   # the nearest other candidate: 5 cm along +y
    cands[:, 2] = [-0.3, 0.0, 0.0]   # a farther one
    at = np.array([[0.0, 0.02, 0.0],   # towards it, 0.4 of the way
                   [0.03, 0.0, 0.0],   # perpendicular
                   [0.0, -0.01, 0.0]])  # away
    out = miss_towards_other(at, cands, np.zeros(3, int), np.ones(3, bool))
    np.testing.assert_allclose([out["towards_other_share"], out["towards_other_cos_median"], out["between_s_median"],
                                out["other_distance_mm_median"]], [1 / 3, 0.0, 0.0, 50.0], atol=1e-9)
    assert miss_towards_other(at, cands, np.zeros(3, int), np.zeros(3, bool))["between_s_median"] is None
