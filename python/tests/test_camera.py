"""The camera stage from Python: the simulated D435i's frames, the ROI and the OCT fields."""

import numpy as np
import pytest

import rats


def test_the_roi_of_a_simulated_frame_is_the_lesion_and_its_fields_cover_it():
    f = rats.simulate_camera(tilt_deg=15.0, lesion_mm=(12.0, 9.0), seed=2)
    assert f["depth_mm"].shape == (720, 1280) and f["color"].shape == (720, 1280, 3)
    assert f["intrinsics"]["depth_scale"] == 0.001
    r = rats.roi(f["depth_mm"], f["color"], f["intrinsics"], base_from_camera=f["base_from_camera"])
    # The outline lies on the true ellipse (tissue frame: the plane through the origin,
    # tilted 15 degrees about x), within half a millimetre on average.
    t = np.radians(15.0)
    u, v = np.array([1.0, 0.0, 0.0]), np.array([0.0, np.cos(t), np.sin(t)])
    o = r["outline_mm"]
    s, q = o @ u, o @ v
    ang = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    truth = np.stack([6.0 * np.cos(ang), 4.5 * np.sin(ang)], axis=1)
    d = np.min(np.hypot(s[:, None] - truth[None, :, 0], q[:, None] - truth[None, :, 1]), axis=1)
    assert d.mean() < 0.5, d.mean()
    assert len(r["fields"]) == 4
    normal = np.array(r["plane"]["normal"])
    assert np.degrees(np.arccos(normal @ np.array([0.0, -np.sin(t), np.cos(t)]))) < 0.5


def test_bad_frames_are_value_errors_that_say_what_is_wrong():
    f = rats.simulate_camera(seed=3)
    with pytest.raises(ValueError, match="height, width"):
        rats.roi(f["depth_mm"][:10], f["color"], f["intrinsics"])
    depth = f["depth_mm"].copy()
    depth[5, 7] = np.nan
    with pytest.raises(ValueError, match=r"depth_mm\[5, 7\]"):
        rats.roi(depth, f["color"], f["intrinsics"])
    bad = dict(f["intrinsics"])
    del bad["fx"]
    with pytest.raises(ValueError, match="fx"):
        rats.roi(f["depth_mm"], f["color"], bad)
    with pytest.raises(ValueError, match="base_from_camera"):
        rats.roi(f["depth_mm"], f["color"], f["intrinsics"], base_from_camera=np.eye(4) * 2)
