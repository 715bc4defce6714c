import gzip
import logging
import time

import numpy as np
import pytest

from model.data import actions_without_files, get_dataset, load_sequences, load_split
from model.data.expmap_text import MalformedFileError, read_rows, rows_to_positions


def write_motion(path, frames: int, values: int, seed: int = 0, gz: bool = True) -> None:
    rows = np.random.default_rng(seed).normal(scale=0.3, size=(frames, values))
    text = "\n".join(",".join(f"{v:.7f}" for v in row) for row in rows) + "\n"
    if gz:
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path.write_text(text)


def test_a_subject_folder_with_a_missing_file_loads_the_rest_and_warns(tmp_path, caplog):
    subject = tmp_path / "h36m" / "S5"
    subject.mkdir(parents=True)
    write_motion(subject / "walking_1.txt.gz", 40, 99)
    write_motion(subject / "walking_2.txt", 30, 99, gz=False)
    write_motion(subject / "eating_1.txt.gz", 20, 99)
    with caplog.at_level(logging.WARNING):
        sequences = load_sequences(get_dataset("h36m"), ["S5"], tmp_path, actions=["walking", "eating"])
    assert [(s.action, s.subaction, s.frames.shape) for s in sequences] == [
        ("walking", 1, (20, 32, 3)), ("walking", 2, (15, 32, 3)), ("eating", 1, (10, 32, 3))]
    assert "eating_2" in caplog.text
    assert sequences[0].frames.dtype == np.float32
    np.testing.assert_array_equal(sequences[0].frames[:, 0], 0.0)  # global translation removed


def test_any_folder_path_can_be_evaluated(tmp_path):
    write_motion(tmp_path / "walking_1.txt.gz", 10, 99)
    sequences = load_sequences(get_dataset("h36m"), [str(tmp_path)], actions=["walking"])
    assert len(sequences) == 1 and sequences[0].folder == tmp_path.name


def test_two_phases_are_the_even_and_the_odd_frames_of_each_recording(tmp_path):
    write_motion(tmp_path / "walking_1.txt.gz", 41, 99)
    spec = get_dataset("h36m")
    even, odd = load_sequences(spec, [str(tmp_path)], actions=["walking"], phases=2)
    (alone,) = load_sequences(spec, [str(tmp_path)], actions=["walking"])
    rows = read_rows(tmp_path / "walking_1.txt.gz", 99)
    assert (even.phase, odd.phase, alone.phase) == (0, 1, 0) and even.subaction == odd.subaction == 1
    np.testing.assert_array_equal(even.frames, alone.frames)
    np.testing.assert_allclose(odd.frames, rows_to_positions(rows[1:], spec.skeleton), atol=1e-4)
    assert len(even.frames) == 21 and len(odd.frames) == 20
    with pytest.raises(ValueError, match="phases must be"):
        load_sequences(spec, [str(tmp_path)], actions=["walking"], phases=3)


def test_a_malformed_line_names_file_and_line(tmp_path):
    path = tmp_path / "walking_1.txt"
    write_motion(path, 5, 99, gz=False)
    lines = path.read_text().splitlines()
    lines[3] = lines[3].replace(",", ";", 1)
    path.write_text("\n".join(lines))
    with pytest.raises(MalformedFileError, match=r"walking_1\.txt.*(line|row) 4"):
        read_rows(path, 99)


def test_a_wrong_column_count_is_an_error(tmp_path):
    path = tmp_path / "walking_1.txt"
    write_motion(path, 5, 98, gz=False)
    with pytest.raises(MalformedFileError, match="expected 99 values"):
        read_rows(path, 99)


def test_a_missing_folder_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="S42"):
        load_sequences(get_dataset("h36m"), ["S42"], tmp_path)


def test_the_actions_without_a_file_are_those_no_folder_has_a_recording_of(tmp_path):
    spec = get_dataset("cmu")
    for folder, action, name in (("train", "walking", "walking_1.txt.gz"), ("train", "jumping", "jumping_a.txt"),
                                 ("extra", "soccer", "soccer_2.txt")):
        (tmp_path / "cmu_mocap" / folder / action).mkdir(parents=True)
        write_motion(tmp_path / "cmu_mocap" / folder / action / name, 8, 117)
    unseen = [a for a in spec.actions if a != "walking"]
    assert actions_without_files(spec, ["train"], tmp_path) == unseen  # "jumping_a" is not a recording's name
    assert actions_without_files(spec, ["train", "extra"], tmp_path) == [a for a in unseen if a != "soccer"]
    with pytest.raises(FileNotFoundError, match="S42"):
        actions_without_files(get_dataset("h36m"), ["S42"], tmp_path)


def test_cmu_validation_holds_out_the_last_training_file(tmp_path):
    folder = tmp_path / "cmu_mocap" / "train" / "walking"
    folder.mkdir(parents=True)
    for n in (1, 2, 3):
        write_motion(folder / f"walking_{n}.txt.gz", 8, 117, seed=n)
    spec = get_dataset("cmu")
    train = load_split(spec, "train", tmp_path, actions=["walking"])
    val = load_split(spec, "val", tmp_path, actions=["walking"])
    assert [s.subaction for s in train] == [1, 2] and [s.subaction for s in val] == [3]
    assert train[0].frames.shape == (4, 38, 3)


@pytest.mark.slow
def test_real_training_subjects_load_quickly(data_root):
    started = time.monotonic()
    sequences = load_split(get_dataset("h36m"), "train", data_root)
    assert time.monotonic() - started < 60
    assert {s.folder for s in sequences} == {"S1", "S6", "S7", "S8", "S9"}
    assert len(sequences) == 5 * 30 - 14  # the files the shared copy lacks


@pytest.mark.parametrize("dataset, split", [("h36m", "train"), ("cmu", "val")])
def test_angle_data_moves_only_in_the_angle_nodes(data_root, dataset, split):
    """Every exp-map value outside ANGLE_NODES is zero (within the 1e-4 rad the nodes were chosen by) once the
    global motion is removed: what an angle model's card holds fixed there (the export's fixed_row)."""
    from model.skeleton import get_angle_nodes

    spec = get_dataset(dataset)
    folders = spec.splits[split][:1]
    sequences = load_sequences(spec, folders, data_root, representation="expmap") if dataset == "h36m" else \
        load_split(spec, split, data_root, representation="expmap")
    rows = np.concatenate([s.frames.reshape(len(s.frames), -1) for s in sequences])
    dims = list(get_angle_nodes(spec.skeleton.name).dims)
    fixed = np.delete(rows, dims, axis=1)
    assert np.abs(fixed).max() < 1e-4
    assert (rows[:, dims].std(axis=0) > 1e-4).all()


def test_human36m_world_recordings_walk_on_a_level_floor(data_root):
    """The files store each frame's root step (Fragkiadaki et al.'s convention): accumulated and levelled, a
    walk moves at walking speed over a flat floor, with the model frame's body on it."""
    spec = get_dataset("h36m")
    world = load_sequences(spec, ["S11"], data_root, actions=["walking"], representation="world")[0].frames
    body = load_sequences(spec, ["S11"], data_root, actions=["walking"])[0].frames
    speed = np.linalg.norm(np.diff(world[:, 0, [0, 2]], axis=0), axis=1) * 25 / 1000
    assert 0.8 < np.median(speed) < 1.6  # m/s
    lowest_foot = world[:, [3, 4, 8, 9], 1].min(axis=1)
    assert np.percentile(lowest_foot, 95) - np.percentile(lowest_foot, 5) < 50  # mm: the floor is level
    assert np.ptp(world[:, 0, 1]) < 150  # the hips bob, they do not climb
    for joint, parent in ((2, 1), (13, 12), (19, 18)):  # the same bones as the model frame's
        np.testing.assert_allclose(np.linalg.norm(world[:, joint] - world[:, parent], axis=1),
                                   np.linalg.norm(body[:, joint] - body[:, parent], axis=1), atol=1e-2)


def test_upright_recordings_keep_the_tilt_and_remove_each_frames_root_and_heading(data_root):
    """What a world-frame request hands the model: root at the origin and hips across +x in every frame, the
    body's lean kept (the model frame's hips are level; upright ones tilt as the pelvis does)."""
    spec = get_dataset("h36m")
    upright = load_sequences(spec, ["S11"], data_root, actions=["sitting"], representation="upright")[0].frames
    np.testing.assert_allclose(upright[:, 0], 0.0, atol=1e-3)
    across = upright[:, 6] - upright[:, 1]
    np.testing.assert_allclose(across[:, 2], 0.0, atol=1e-2)  # no heading left
    assert (across[:, 0] > 0).all()
    assert np.percentile(np.abs(across[:, 1]), 90) > 5.0  # mm of roll: the pelvis tilts, unlike the model frame
