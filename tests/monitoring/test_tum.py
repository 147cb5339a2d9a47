"""TUM trajectory files and time association: the edge cases a recorded run has."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from verf.errors import DatasetError, InvalidInputError, InvalidPoseError
from verf.monitoring.association import associate
from verf.monitoring.tum import read_tum, rotation_to_quat, write_tum


def write(tmp_path, text, name="traj.txt"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_comments_blank_lines_unsorted(tmp_path):
    p = write(tmp_path, "# timestamp tx ty tz qx qy qz qw\n\n"
                        "2.0 1 2 3 0 0 0 1  # trailing comment\n"
                        "   \n"
                        "1.0 4 5 6 0 0 0 1\n"
                        "1.5,7,8,9,0,0,0,1\n")
    tr = read_tum(p)
    assert list(tr.timestamps) == [1.0, 1.5, 2.0]
    np.testing.assert_allclose(tr.world_from_cam[:, :3, 3], [[4, 5, 6], [7, 8, 9], [1, 2, 3]])


def test_quaternion_convention_and_sign(tmp_path):
    R = Rotation.from_euler("xyz", [10, -20, 35], degrees=True)
    qx, qy, qz, qw = R.as_quat()  # scipy is scalar-last, like TUM
    p = write(tmp_path, f"0 0 0 0 {qx} {qy} {qz} {qw}\n1 0 0 0 {-qx} {-qy} {-qz} {-qw}\n")
    tr = read_tum(p)
    np.testing.assert_allclose(tr.world_from_cam[0, :3, :3], R.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(tr.world_from_cam[1, :3, :3], R.as_matrix(), atol=1e-12)


def test_pose_is_world_from_cam(tmp_path):
    # a camera at (1, 2, 3) rotated 90 deg about z: its x axis points along world +y
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()
    tr = read_tum(write(tmp_path, "0 1 2 3 " + " ".join(map(str, q)) + "\n"))
    T = tr.world_from_cam[0]
    np.testing.assert_allclose(T @ [0, 0, 0, 1], [1, 2, 3, 1], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_non_unit_quaternion(tmp_path):
    tr = read_tum(write(tmp_path, "0 0 0 0 0 0 0 1.004\n"))  # within tolerance: normalised
    np.testing.assert_allclose(tr.world_from_cam[0, :3, :3], np.eye(3), atol=1e-12)
    with pytest.raises(InvalidPoseError, match="norm 1.1"):
        read_tum(write(tmp_path, "0 0 0 0 0 0 0 1.1\n"))
    with pytest.raises(InvalidPoseError, match="norm 0"):
        read_tum(write(tmp_path, "0 0 0 0 0 0 0 0\n"))


@pytest.mark.parametrize("text, match", [
    ("0 1 2 3 0 0 0\n", "expected 8 numbers"),
    ("0 1 2 3 0 0 0 1 9\n", "expected 8 numbers"),
    ("0 a 2 3 0 0 0 1\n", "not a number"),
    ("# only a comment\n\n", "no poses"),
    ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "share the time stamp"),
    ("nan 0 0 0 0 0 0 1\n", "non-finite"),
])
def test_bad_files(tmp_path, text, match):
    with pytest.raises(DatasetError, match=match):
        read_tum(write(tmp_path, text))


def test_line_numbers_in_errors(tmp_path):
    with pytest.raises(DatasetError, match=r"traj.txt:3:"):
        read_tum(write(tmp_path, "# c\n0 0 0 0 0 0 0 1\n1 0 0\n"))
    with pytest.raises(InvalidPoseError):
        read_tum(write(tmp_path, "0 inf 0 0 0 0 0 1\n"))
    with pytest.raises(DatasetError, match="not found"):
        read_tum(tmp_path / "missing.txt")


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.random(5, random_state=1).as_matrix()
    T[:, :3, 3] = rng.normal(size=(5, 3))
    write_tum(tmp_path / "t.txt", np.arange(5) * 0.1, T)
    tr = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(tr.world_from_cam, T, atol=1e-8)
    assert rotation_to_quat(T[0, :3, :3])[3] >= 0


def test_associate_nearest_within_tolerance():
    poses = np.array([0.0, 0.1, 0.2, 0.3, 0.5])
    images = np.array([0.005, 0.096, 0.15, 0.31, 0.4, 0.52, 2.0, -1.0])
    idx = associate(images, poses, tolerance=0.02)
    # 0.15 is 0.05 from both neighbours, 0.4 is 0.1 from both, 2.0 and -1.0 are far from all: no estimate
    assert list(idx) == [0, 1, -1, 3, -1, 4, -1, -1]
    assert list(associate(images, poses, tolerance=0.06)[[2, 4]]) == [1, -1]
    assert list(associate([0.1], [], 1.0)) == [-1]
    with pytest.raises(InvalidInputError):
        associate([0.0], [0.0], tolerance=-1)
    with pytest.raises(InvalidInputError, match="sorted"):
        associate([0.0], [0.2, 0.1], tolerance=1)
