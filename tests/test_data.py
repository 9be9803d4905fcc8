import pickle

import numpy as np
import pytest

from vlm2vla_lab.data.trajectories import (
    Trajectory,
    TrajectoryError,
    load_trajectories,
    read_bridge_folders,
    read_bridge_trajectory,
    save_trajectories,
    write_bridge_trajectory,
)


def frames(n, size=8):
    return np.zeros((n, size, size, 3), np.uint8)


def test_trajectory_accepts_t_or_t_plus_one_frames():
    acts = np.zeros((5, 4))
    acts[:, 3] = 1
    assert Trajectory(frames(6), acts, "pick up the carrot").num_steps == 5
    assert Trajectory(frames(5), acts, "pick up the carrot").frame(5).shape == (8, 8, 3)


def test_seven_dim_bridge_actions_are_reduced_to_xyz_and_gripper():
    a7 = np.arange(21, dtype=float).reshape(3, 7) / 1000
    a7[:, 6] = [1, 0, 1]
    t = Trajectory(frames(4), a7, "x")
    np.testing.assert_allclose(t.actions, a7[:, [0, 1, 2, 6]])


BAD = [
    (dict(images=frames(4), actions=np.zeros((3, 3)), instruction="x"), "4 columns"),
    (dict(images=frames(4), actions=np.zeros(3), instruction="x"), "(T, 4) array"),
    (dict(images=frames(1), actions=np.zeros((0, 4)), instruction="x"), "empty"),
    (dict(images=frames(4), actions=[[0, 0, np.nan, 1]] * 3, instruction="x"), "must be finite"),
    (dict(images=frames(4), actions=[[0, 0, np.inf, 1]] * 3, instruction="x"), "must be finite"),
    (dict(images=frames(4), actions=[[0, 0, 0, 2.0]] * 3, instruction="x"), "gripper of action 0 is 2.0"),
    (
        dict(images=frames(4), actions=[[0, 0, 0, 1], [0, 0, 0, -1], [0, 0, 0, 1]], instruction="x"),
        "gripper of action 1 is -1.0",
    ),
    (dict(images=frames(7), actions=[[0, 0, 0, 1]] * 3, instruction="x"), "7 images for 3 actions"),
    (dict(images=frames(2), actions=[[0, 0, 0, 1]] * 3, instruction="x"), "2 images for 3 actions"),
    (dict(images=np.zeros((4, 8, 8)), actions=[[0, 0, 0, 1]] * 3, instruction="x"), "(N, H, W, 3)"),
    (dict(images=np.zeros((4, 8, 8, 3)), actions=[[0, 0, 0, 1]] * 3, instruction="x"), "uint8"),
    (dict(images=frames(4), actions=[[0, 0, 0, 1]] * 3, instruction="  "), "instruction is empty"),
    (dict(images=frames(4), actions=[["a", 0, 0, 1]] * 3, instruction="x"), "not a numeric array"),
    (
        dict(
            images=[np.zeros((8, 8, 3), np.uint8), np.zeros((9, 8, 3), np.uint8)],
            actions=[[0, 0, 0, 1]],
            instruction="x",
        ),
        "differ in shape",
    ),
]


@pytest.mark.parametrize("kwargs, message", BAD)
def test_malformed_trajectories_raise_specific_errors(kwargs, message):
    with pytest.raises(TrajectoryError) as err:
        Trajectory(**kwargs)
    assert message in str(err.value)


def test_bridge_folder_round_trip(tmp_path, small_trajectories):
    traj = small_trajectories[0]
    write_bridge_trajectory(traj, tmp_path / "raw" / "traj0")
    back = read_bridge_trajectory(tmp_path / "raw" / "traj0")
    assert back.instruction == traj.instruction
    np.testing.assert_allclose(back.actions, traj.actions)
    assert back.images.shape == traj.images.shape
    assert np.abs(back.images.astype(int) - traj.images.astype(int)).mean() < 6  # JPEG
    # the policy_out.pkl holds 7-D actions, as Bridge V2 does
    steps = pickle.load(open(tmp_path / "raw" / "traj0" / "policy_out.pkl", "rb"))
    assert len(steps) == traj.num_steps and steps[0]["actions"].shape == (7,)
    found = list(read_bridge_folders(tmp_path / "raw"))
    assert [t.trajectory_id for t in found] == ["traj0"]


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda d: (d / "lang.txt").unlink(), "lang.txt is missing"),
        (lambda d: (d / "lang.txt").write_text("\nsecond line"), "first line is empty"),
        (lambda d: (d / "policy_out.pkl").write_bytes(b"not a pickle"), "cannot be unpickled"),
        (lambda d: pickle.dump([{"actions": [0.0] * 6}], open(d / "policy_out.pkl", "wb")), "expected 7"),
        (lambda d: pickle.dump([{"act": [0.0] * 7}], open(d / "policy_out.pkl", "wb")), "no 'actions' key"),
        (lambda d: (d / "images0" / "im_1.jpg").unlink(), "not contiguous"),
        (lambda d: (d / "images0" / "im_1.jpg").rename(d / "images0" / "frame1.jpg"), "unexpected image file"),
    ],
)
def test_malformed_bridge_folders_raise_specific_errors(tmp_path, small_trajectories, damage, message):
    folder = write_bridge_trajectory(small_trajectories[1], tmp_path / "t")
    damage(folder)
    with pytest.raises(TrajectoryError, match=message):
        read_bridge_trajectory(folder)


def test_dataset_round_trip_via_datasets_parquet(tmp_path, small_trajectories):
    import datasets

    path = save_trajectories(small_trajectories[:3], tmp_path / "trajs.parquet")
    back = load_trajectories(path)
    assert [t.trajectory_id for t in back] == [t.trajectory_id for t in small_trajectories[:3]]
    for a, b in zip(back, small_trajectories):
        np.testing.assert_array_equal(a.images, b.images)  # PNG in parquet: lossless
        np.testing.assert_allclose(a.actions, b.actions)
        assert a.metadata["segments"] == b.metadata["segments"]
    ds = datasets.load_dataset("parquet", data_files=str(path), split="train")
    assert ds.num_rows == 3 and isinstance(ds.features["images"].feature, datasets.Image)
    assert not list(tmp_path.glob("*.tmp"))


def test_shipped_samples_load():
    from pathlib import Path

    samples = load_trajectories(Path(__file__).parents[1] / "data_samples" / "trajectories.parquet")
    assert len(samples) == 8
    assert {t.metadata["source"] for t in samples} == {"mini_kitchen_expert"}
    assert all(t.images.shape[1:] == (128, 128, 3) and t.metadata["success"] for t in samples)
