"""LeRobot v3.0 reader, pose mapping, resampling, writer, and the training CLI (cvp_train.lerobot*)."""

import json
import os
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from cvp_train import lerobot as L
from cvp_train import lerobot_schema as ls

HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURE = os.path.join(HERE, "fixtures", "lerobot-demo")  # recorded with lerobot 0.4.4 itself
MAPPING = os.path.join(HERE, "..", "mappings", "demo-cell.toml")
CAM = ls.CAMERA_KEY
COLS = ["observation.state", "observation.environment_state", "action"]
LOSSLESS = dict(vcodec="h264", pix_fmt="yuv444p", crf=0)


@pytest.fixture(scope="module")
def demos():
    return list(ls.demo_episodes(2, ls.FIXTURE_SEED))


def copy_fixture(tmp_path) -> str:
    dst = str(tmp_path / "ds")
    shutil.copytree(FIXTURE, dst)
    return dst


def rewrite_parquet(path, fn):
    t = pq.read_table(path)
    pq.write_table(fn(t), path)


# ----------------------------------------------------------------------------------------------
# Reader on the lerobot-made fixture
# ----------------------------------------------------------------------------------------------


def test_reader_reads_the_lerobot_fixture(demos):
    rd = L.Reader(FIXTURE)
    assert rd.fps == 10 and rd.camera_keys == [CAM] and len(rd.episodes) == len(demos) == 6
    for e, d in enumerate(demos):
        ep = rd.read_episode(e, COLS, CAM)
        n = len(d["frames"])
        assert ep.frames.shape == (n, 64, 64, 3) and ep.frames.dtype == np.uint8
        np.testing.assert_array_equal(ep.columns["observation.state"].astype(np.float32), d["state"])
        np.testing.assert_array_equal(ep.columns["observation.environment_state"].astype(np.float32), d["env_state"])
        np.testing.assert_array_equal(ep.columns["action"].astype(np.float32), d["action"])
        np.testing.assert_allclose(ep.timestamps, np.arange(n) / 10.0, atol=1e-6)
        assert ep.tasks == [d["task"]]
        # AV1 yuv420p crf 30 (lerobot's default encoding): lossy, but the same frames
        err = np.abs(ep.frames.astype(np.float32) - d["frames"].astype(np.float32)).mean(axis=(1, 2, 3))
        assert err.max() < 8.0, err.max()
        other = np.abs(ep.frames[1:].astype(np.float32) - d["frames"][:-1].astype(np.float32)).mean()
        assert err.mean() < other  # each decoded frame is nearer its own demo frame than the previous one


def test_load_training_data_on_the_fixture(demos):
    td = L.load_training_data(FIXTURE, CAM, MAPPING, 64, 10.0, 8, log=lambda m: None)
    ds = td.dataset
    assert ds.num_demos == 6 and len(ds.frames) == sum(len(d["frames"]) for d in demos)
    # source "action" (a command) at the dataset's own rate: the action column unchanged
    np.testing.assert_array_equal(ds.actions, np.concatenate([d["action"] for d in demos]))
    assert ds.states.shape[1] == 8 + 3 and len(td.probe_names) == 11
    assert td.action_min == [-0.5, -0.5, 0.0, -1.0, -1.0, -1.0, -1.0, 0.0]
    assert td.background.shape == (64, 64, 3)
    assert ds.pairs[0] == ls.task_text(0, 0)


# ----------------------------------------------------------------------------------------------
# Errors name the file and the field
# ----------------------------------------------------------------------------------------------


def test_missing_camera_key():
    rd = L.Reader(FIXTURE)
    with pytest.raises(L.DatasetError) as e:
        rd.check_camera("observation.images.wrist")
    assert e.value.path.endswith(os.path.join("meta", "info.json")) and e.value.field == "features.observation.images.wrist"
    assert CAM in str(e.value)  # lists the cameras there are
    with pytest.raises(L.DatasetError) as e:
        rd.check_camera("observation.state")
    assert e.value.field == "features.observation.state.dtype"


def write_mapping(tmp_path, text: str) -> str:
    p = tmp_path / "mapping.toml"
    p.write_text(text)
    return str(p)


FULL = 'source = "action"\n[components]\nx = "x"\ny = "y"\nz = "z"\nqx = "qx"\nqy = "qy"\nqz = "qz"\nqw = "qw"\ngripper = "gripper"\n'


def test_missing_pose_field(tmp_path):
    rd = L.Reader(FIXTURE)
    p = write_mapping(tmp_path, FULL.replace('gripper = "gripper"', 'gripper = "grip"'))
    with pytest.raises(L.DatasetError) as e:
        L.load_mapping(p, rd)
    assert e.value.path == p and e.value.field == "components.gripper"
    assert "missing pose field" in str(e.value) and "features.action.names" in str(e.value) and "info.json" in str(e.value)
    p = write_mapping(tmp_path, FULL.replace('qw = "qw"\n', ""))
    with pytest.raises(L.DatasetError) as e:
        L.load_mapping(p, rd)
    assert e.value.field == "components.qw" and "missing pose field" in str(e.value)
    p = write_mapping(tmp_path, FULL.replace('source = "action"', 'source = "observation.velocity"'))
    with pytest.raises(L.DatasetError) as e:
        L.load_mapping(p, rd)
    assert e.value.field == "source"
    p = write_mapping(tmp_path, FULL.replace('x = "x"', "x = { index = 9 }"))
    with pytest.raises(L.DatasetError) as e:
        L.load_mapping(p, rd)
    assert e.value.field == "components.x.index"


def test_pose_column_declared_but_absent_from_the_parquet(tmp_path):
    ds = copy_fixture(tmp_path)
    data = os.path.join(ds, "data", "chunk-000", "file-000.parquet")
    rewrite_parquet(data, lambda t: t.drop_columns(["action"]))
    with pytest.raises(L.DatasetError) as e:
        L.load_training_data(ds, CAM, MAPPING, 64, 10.0, 8)
    assert e.value.path == data and e.value.field == "action" and "missing" in str(e.value)


def _drop_last_row_of(t: pa.Table, ep: int) -> pa.Table:
    epi = t.column("episode_index").to_numpy()
    last = int(np.nonzero(epi == ep)[0][-1])
    keep = np.delete(np.arange(t.num_rows), last)
    return t.take(pa.array(keep))


def test_unequal_episode_lengths_video_vs_parquet(tmp_path):
    ds = copy_fixture(tmp_path)
    data = os.path.join(ds, "data", "chunk-000", "file-000.parquet")
    meta = os.path.join(ds, "meta", "episodes", "chunk-000", "file-000.parquet")
    rewrite_parquet(data, lambda t: _drop_last_row_of(t, 1))

    def shorter(t):
        length = t.column("length").to_numpy().copy()
        length[1] -= 1
        return t.set_column(t.schema.get_field_index("length"), "length", pa.array(length))

    rewrite_parquet(meta, shorter)
    rd = L.Reader(ds)
    rd.read_episode(0, COLS, CAM)  # the others are fine
    with pytest.raises(L.DatasetError) as e:
        rd.read_episode(1, COLS, CAM)
    assert e.value.path.endswith(os.path.join("videos", CAM, "chunk-000", "file-000.mp4")) and e.value.field == CAM
    assert "unequal episode lengths" in str(e.value) and "episode 1" in str(e.value)


def test_rows_disagree_with_the_episode_metadata(tmp_path):
    ds = copy_fixture(tmp_path)
    data = os.path.join(ds, "data", "chunk-000", "file-000.parquet")
    rewrite_parquet(data, lambda t: _drop_last_row_of(t, 2))
    with pytest.raises(L.DatasetError) as e:
        L.Reader(ds).read_episode(2, COLS, CAM)
    assert e.value.path == data and e.value.field == "episode_index" and "length" in str(e.value)


def test_timestamps_out_of_order(tmp_path):
    ds = copy_fixture(tmp_path)
    data = os.path.join(ds, "data", "chunk-000", "file-000.parquet")

    def swap(t):
        ts = t.column("timestamp").to_numpy().copy()
        ts[[3, 4]] = ts[[4, 3]]
        return t.set_column(t.schema.get_field_index("timestamp"), pa.field("timestamp", pa.float32()), pa.array(ts))

    rewrite_parquet(data, swap)
    with pytest.raises(L.DatasetError) as e:
        L.load_training_data(ds, CAM, MAPPING, 64, 10.0, 8)
    assert e.value.path == data and e.value.field == "timestamp"
    assert "out of order" in str(e.value) and "episode 0" in str(e.value) and "frame_index 4" in str(e.value)


def test_not_a_v3_dataset(tmp_path):
    ds = copy_fixture(tmp_path)
    p = os.path.join(ds, "meta", "info.json")
    info = json.load(open(p))
    info["codebase_version"] = "v2.1"
    json.dump(info, open(p, "w"))
    with pytest.raises(L.DatasetError) as e:
        L.Reader(ds)
    assert e.value.path == p and e.value.field == "codebase_version"


# ----------------------------------------------------------------------------------------------
# Mapping maths and resampling
# ----------------------------------------------------------------------------------------------


def _rot(axis, a):
    c, s = np.cos(a), np.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _quat_to_matrix(q):
    x, y, z, w = q
    return np.array(
        [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    )


@pytest.mark.parametrize("order", ["xyz", "zyx", "XYZ", "ZYX", "zxz"])
def test_euler_to_quat_matches_rotation_matrices(order):
    rng = np.random.default_rng(0)
    ang = rng.uniform(-np.pi, np.pi, (20, 3))
    q = L.euler_to_quat(ang, order)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    for a, qq in zip(ang, q):
        ms = [_rot(ch.lower(), v) for ch, v in zip(order, a)]
        # extrinsic: the first rotation is applied first (leftmost factor last); intrinsic: the reverse
        m = ms[2] @ ms[1] @ ms[0] if order.islower() else ms[0] @ ms[1] @ ms[2]
        np.testing.assert_allclose(_quat_to_matrix(qq), m, atol=1e-12)
    # yaw of 90 degrees about z
    np.testing.assert_allclose(L.euler_to_quat(np.array([[0, 0, 90.0]]), "xyz", degrees=True)[0], [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_quaternion_sign_continuity_and_slerp():
    q = np.array([[0, 0, 0, 1.0], [0, 0, 0, -1.0], [0, 0, 0.1, -0.99]])
    n = L.normalise_quats(q, "here")
    assert n[1, 3] > 0 and n[2, 3] > 0
    with pytest.raises(L.DatasetError) as e:
        L.normalise_quats(np.zeros((2, 4)), "m.toml")
    assert e.value.path == "m.toml"
    a = L.euler_to_quat(np.array([[0, 0, 0.0]]))
    b = L.euler_to_quat(np.array([[0, 0, 1.0]]))
    mid = L.slerp(a, b, np.array([0.5]))
    np.testing.assert_allclose(mid, L.euler_to_quat(np.array([[0, 0, 0.5]])), atol=1e-12)


def test_resample_times():
    t = np.arange(31) / 30.0  # 1 s at 30 Hz
    np.testing.assert_allclose(L.resample_times(t, 10.0), np.arange(11) / 10.0)
    np.testing.assert_allclose(L.resample_times(t, 30.0), t)
    assert len(L.resample_times(np.arange(7) / 10.0, 4.0)) == 3  # 0, 0.25, 0.5 (0.6 s long)


def synthetic_dataset(tmp_path, fps=30, n=61, size=32, euler=False, name="syn"):
    """One episode of a smooth trajectory; frame k is a flat grey image of brightness 3k (to find it again)."""
    t = np.arange(n) / fps
    x, y, z = 0.2 * np.sin(t), 0.1 * t, 0.05 + 0.0 * t
    yaw = 0.5 * t
    grip = (t > 1.0).astype(np.float64)
    frames = np.repeat((3 * np.arange(n)).astype(np.uint8)[:, None, None, None], size, 1).repeat(size, 2).repeat(3, 3)
    if euler:
        state = np.stack([x, y, z, 0 * t, 0 * t, np.rad2deg(yaw), grip], 1).astype(np.float32)
        names = ["x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg", "gripper"]
    else:
        q = L.euler_to_quat(np.stack([0 * t, 0 * t, yaw], 1))
        state = np.concatenate([np.stack([x, y, z], 1), q, grip[:, None]], 1).astype(np.float32)
        names = list(ls.POSE_NAMES)
    cmd = np.concatenate([state[1:], state[-1:]], 0)  # the command of row k = the state of row k+1
    feats = {
        "observation.images.cam": {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (state.shape[1],), "names": names},
        "action": {"dtype": "float32", "shape": (state.shape[1],), "names": names},
    }
    out = str(tmp_path / name)
    L.write_dataset(out, [{"frames": frames, "task": "t", "observation.state": state, "action": cmd}], feats, fps, "synthetic", "observation.images.cam", **LOSSLESS)
    return out, state, cmd, frames


def test_resampling_state_and_command_sources(tmp_path):
    ds, state, cmd, _ = synthetic_dataset(tmp_path)
    comps = "\n".join(f'{k} = "{k}"' for k in ls.POSE_NAMES)
    for kind, src in (("state", "observation.state"), ("command", "action")):
        p = write_mapping(tmp_path, f'source = "{src}"\nsource_kind = "{kind}"\n[components]\n{comps}\n[probe]\nfeatures = ["observation.state"]\n')
        td = L.load_training_data(ds, "observation.images.cam", p, 16, 10.0, 4, log=lambda m: None)
        d = td.dataset
        assert len(d.frames) == 21  # 2 s at 10 Hz, both ends included
        # every third 30 Hz frame (brightness 3k of frame k survives the lossless encoding and the resize)
        np.testing.assert_allclose(d.frames[:, 8, 8, 0], 9 * np.arange(21), atol=1)
        assert d.frames.shape[1:] == (16, 16, 3)
        # action k -> the pose of resampled frame k+1 = 30 Hz row 3(k+1), from either source
        want = state[3 * np.arange(1, 21)]
        np.testing.assert_allclose(d.actions[:20, :3], want[:, :3], atol=1e-6)
        np.testing.assert_allclose(np.abs(np.sum(d.actions[:20, 3:7] * want[:, 3:7], 1)), 1.0, atol=1e-6)
        np.testing.assert_allclose(d.actions[:20, 7], want[:, 7])
        np.testing.assert_allclose(d.actions[20], d.actions[19])  # the unused last action repeats
        np.testing.assert_allclose(d.states, state[::3], atol=1e-6)  # probe at the resampled times
        # default bounds: data range + 5 %, quaternion [-1, 1]
        assert td.action_min[3:7] == [-1.0] * 4 and td.action_min[0] < d.actions[:, 0].min()


def test_resampling_between_samples_interpolates(tmp_path):
    ds, state, cmd, _ = synthetic_dataset(tmp_path, fps=10, n=21, name="ten")
    comps = "\n".join(f'{k} = "{k}"' for k in ls.POSE_NAMES)
    p = write_mapping(tmp_path, f'source = "observation.state"\n[components]\n{comps}\n')
    td = L.load_training_data(ds, "observation.images.cam", p, 32, 4.0, 2, log=lambda m: None)
    d = td.dataset
    assert len(d.frames) == 9  # 0, 0.25, ..., 2.0 s
    tq = np.arange(9) / 4.0
    nxt = tq[1:]
    np.testing.assert_allclose(d.actions[:8, 1], 0.1 * nxt, atol=1e-6)  # y is linear in t: exact
    yaw = 2 * np.arctan2(d.actions[:8, 5], d.actions[:8, 6])
    np.testing.assert_allclose(yaw, 0.5 * nxt, atol=1e-6)  # slerp of a constant-rate yaw: exact
    # nearest frame (brightness 3 x row): 0.25 s -> row 2 or 3 (0.2 / 0.3 s); 0.5 s -> row 5; 2.0 s -> row 20
    assert int(d.frames[1, 0, 0, 0]) in (6, 7, 8, 9) and abs(int(d.frames[2, 0, 0, 0]) - 15) <= 1 and abs(int(d.frames[8, 0, 0, 0]) - 60) <= 1


def test_euler_mapping_in_degrees(tmp_path):
    ds, state, _, _ = synthetic_dataset(tmp_path, euler=True, name="eul")
    p = write_mapping(
        tmp_path,
        'source = "observation.state"\n[components]\nx = "x"\ny = "y"\nz = { value = 0.05 }\ngripper = { name = "gripper", scale = 2.0, offset = -1.0 }\n'
        'roll = "roll_deg"\npitch = "pitch_deg"\nyaw = "yaw_deg"\n[euler]\norder = "xyz"\ndegrees = true\n',
    )
    td = L.load_training_data(ds, "observation.images.cam", p, 32, 30.0, 4, log=lambda m: None)
    a = td.dataset.actions
    want_q = L.euler_to_quat(np.deg2rad(state[1:, 3:6].astype(np.float64)), "xyz")
    np.testing.assert_allclose(a[:-1, 3:7], want_q, atol=1e-5)
    np.testing.assert_allclose(a[:-1, 2], 0.05)
    np.testing.assert_allclose(a[:-1, 7], state[1:, 6] * 2.0 - 1.0)


# ----------------------------------------------------------------------------------------------
# Writer: field by field against the lerobot-made fixture, and back through the reader
# ----------------------------------------------------------------------------------------------


def test_writer_matches_lerobots_layout_and_round_trips(tmp_path, demos):
    out = str(tmp_path / "mine")
    L.write_demo_dataset(out, 2, ls.FIXTURE_SEED)  # lerobot's default encoding, like the fixture
    mine, ref = json.load(open(os.path.join(out, "meta", "info.json"))), json.load(open(os.path.join(FIXTURE, "meta", "info.json")))
    assert mine == ref  # every field, video info included
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet"):
        a, b = pq.read_schema(os.path.join(out, rel)), pq.read_schema(os.path.join(FIXTURE, rel))
        assert a.names == b.names, rel
        for name in b.names:
            assert a.field(name).type == b.field(name).type, (rel, name)
    ta = pq.read_table(os.path.join(out, "meta/episodes/chunk-000/file-000.parquet"))
    tb = pq.read_table(os.path.join(FIXTURE, "meta/episodes/chunk-000/file-000.parquet"))
    for name in tb.column_names:
        if not name.startswith("stats/") and not name.endswith("timestamp"):
            assert ta.column(name).to_pylist() == tb.column(name).to_pylist(), name
        elif name.endswith("timestamp"):
            np.testing.assert_allclose(ta.column(name).to_numpy(), tb.column(name).to_numpy(), atol=1e-9)
    assert pq.read_table(os.path.join(out, "meta/tasks.parquet")).to_pylist() == pq.read_table(os.path.join(FIXTURE, "meta/tasks.parquet")).to_pylist()
    sm, sr = json.load(open(os.path.join(out, "meta/stats.json"))), json.load(open(os.path.join(FIXTURE, "meta/stats.json")))
    assert set(sm) == set(sr)
    for k in COLS:
        assert set(sm[k]) == set(sr[k])
        for s in ("min", "max", "mean", "count"):
            np.testing.assert_allclose(sm[k][s], sr[k][s], rtol=1e-5, atol=1e-5)
    # and back: lossless encoding -> frames within 1 level on average, values exact
    out2 = str(tmp_path / "lossless")
    L.write_demo_dataset(out2, 2, ls.FIXTURE_SEED, **LOSSLESS)
    rd = L.Reader(out2)
    for e, d in enumerate(demos):
        ep = rd.read_episode(e, COLS, CAM)
        np.testing.assert_array_equal(ep.columns["action"].astype(np.float32), d["action"])
        assert np.abs(ep.frames.astype(np.float32) - d["frames"]).mean() < 1.0


def test_writer_refuses_a_nonempty_directory(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "f").write_text("")
    with pytest.raises(FileExistsError):
        L.write_demo_dataset(str(tmp_path / "x"), 1, 0)


# ----------------------------------------------------------------------------------------------
# The training CLI: resume is exact, an external tokenizer is copied, checks of the run
# ----------------------------------------------------------------------------------------------


def _train(tmp_path, name, *extra):
    from cvp_train import lerobot_train

    args = ["train", "--dataset", FIXTURE, "--camera", CAM, "--pose-mapping", MAPPING, "--out", str(tmp_path / name), "--progress", "off", "--quiet",
            "--tok-steps", "4", "--dit-steps", "4", "--idm-steps", "4", "--tok-width", "8", "--dit-width", "16", "--dit-depth", "1", "--idm-hidden", "16",
            "--checkpoint-every", "2", "--max-episodes", "3"] + list(extra)
    return lerobot_train.main(args)


def _finals(ckpt):
    return {s: torch.load(os.path.join(ckpt, f"{s}.final.pt"), weights_only=False) for s in ("tokenizer", "dit", "idm")}


def _assert_same(a, b):
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    else:
        assert a == b


def test_interrupted_and_resumed_training_equals_one_run(tmp_path):
    assert _train(tmp_path, "a", "--no-export") == 0
    assert _train(tmp_path, "b", "--max-steps", "5", "--no-export") == 3  # stops inside the DiT stage
    assert not os.path.exists(tmp_path / "b.ckpt" / "dit.final.pt")
    with pytest.raises(SystemExit, match="--resume"):
        _train(tmp_path, "b", "--no-export")  # checkpoints there: refuses to start over silently
    with pytest.raises(SystemExit, match="config"):
        _train(tmp_path, "b", "--resume", "--dit-steps", "6")
    assert _train(tmp_path, "b", "--resume") == 0
    _assert_same(_finals(tmp_path / "a.ckpt"), _finals(tmp_path / "b.ckpt"))
    from cvp_train import lerobot_train

    res = lerobot_train.export_bundle(str(tmp_path / "a"), str(tmp_path / "a.ckpt"))
    assert res["verify"]["ok"]
    import tomllib

    m = tomllib.load(open(tmp_path / "b" / "bundle.toml", "rb"))
    assert m["name"] == "b" and m["inverse_dynamics"]["action_layout"] == ls.POSE_NAMES
    assert m["training"]["lerobot"]["camera"] == CAM and m["training"]["lerobot"]["episodes_used"] == 3
    assert "demos_per_pair" not in m["training"]["config"]


def test_external_cosmos_interface_tokenizer(tmp_path):
    from cvp_train.export import save_script
    from cvp_train.models import Decoder, Encoder

    tok = tmp_path / "tok"
    torch.manual_seed(0)
    save_script(Encoder(4, 8), str(tok / "encoder.jit"))
    save_script(Decoder(4, 8), str(tok / "decoder.jit"))
    assert _train(tmp_path, "ext", "--tokenizer", str(tok)) == 0
    for f in ("encoder.jit", "decoder.jit"):
        assert (tmp_path / "ext" / "tokenizer" / f).read_bytes() == (tok / f).read_bytes()
    m = json.load(open(tmp_path / "ext.ckpt" / "run.json"))
    assert m["tokenizer"] == str(tok)


def test_cli_reports_dataset_errors(tmp_path, capsys):
    from cvp_train import lerobot_train

    rc = lerobot_train.main(["train", "--dataset", FIXTURE, "--camera", "observation.images.wrist", "--pose-mapping", MAPPING, "--out", str(tmp_path / "bad")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "info.json: features.observation.images.wrist: camera key not in the dataset" in err


@pytest.mark.parametrize("option", ["--grasp-offset-fraction", "--approach-fraction", "--recovery-fraction", "--demos-per-pair"])
def test_the_demo_worlds_data_options_are_not_training_options(tmp_path, option, capsys):
    """A LeRobot dataset brings its demonstrations: the demo world's generator settings are no options."""
    from cvp_train import lerobot_train

    with pytest.raises(SystemExit) as e:
        lerobot_train.main(["train", "--dataset", FIXTURE, "--camera", CAM, "--pose-mapping", MAPPING, "--out", str(tmp_path / "x"), option, "0.5"])
    assert e.value.code == 2 and f"unrecognized arguments: {option}" in capsys.readouterr().err


def test_video_windows_in_any_order_with_long_gops(tmp_path):
    """Episodes share one MP4; reading them out of order (seeks back to a keyframe) gives the same frames."""
    rng = np.random.default_rng(3)
    feats = {"observation.images.cam": {"dtype": "video", "shape": (16, 16, 3), "names": ["height", "width", "channels"]},
             "observation.state": {"dtype": "float32", "shape": (1,), "names": ["s"]}}
    eps = []
    for e, n in enumerate((37, 5, 52)):
        frames = np.repeat(((np.arange(n) * 4 + 60 * e) % 250).astype(np.uint8)[:, None, None, None], 16, 1).repeat(16, 2).repeat(3, 3)
        eps.append({"frames": frames, "task": "t", "observation.state": rng.normal(size=(n, 1)).astype(np.float32)})
    out = str(tmp_path / "gop")
    L.write_dataset(out, eps, feats, 10, "synthetic", "observation.images.cam", vcodec="h264", pix_fmt="yuv444p", crf=0, g=None)
    rd = L.Reader(out)
    for e in (2, 0, 1, 2, 1, 0):
        ep = rd.read_episode(e, ["observation.state"], "observation.images.cam")
        assert len(ep.frames) == len(eps[e]["frames"])
        assert np.abs(ep.frames.astype(int) - eps[e]["frames"]).max() <= 2, e
        np.testing.assert_array_equal(ep.columns["observation.state"].astype(np.float32), eps[e]["observation.state"])
