"""Produce (and cross-check) LeRobot v3.0 datasets of the demo cell with the `lerobot` library itself.

Runs in a venv of its own (lerobot pins torch < 2.11, the project venv has torch 2.13):

    python3 -m venv .venv-lerobot && .venv-lerobot/bin/pip install lerobot==0.4.4
    .venv-lerobot/bin/python training/tools/lerobot_fixture.py make --out training/tests/fixtures/lerobot-demo
    .venv-lerobot/bin/python training/tools/lerobot_fixture.py check --dataset DIR_WRITTEN_BY_CVP_TRAIN

`make` records the demo world's demonstrations (cvp_train.data, numpy only) through
`LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize`, with lerobot's default video
encoding (libsvtav1, yuv420p, g=2, crf=30). `check` loads a dataset written by
`cvp_train.lerobot.write_demo_dataset` with lerobot's own `LeRobotDataset` and compares every row and
every decoded frame with the demonstrations it was made from, and its metadata with what lerobot
itself writes for the same demonstrations.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from cvp_train import lerobot_schema  # noqa: E402  (numpy only: the demo's features and rows)


def make(out: str, demos_per_pair: int, seed: int, vcodec: str = "libsvtav1") -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if os.path.exists(out):
        shutil.rmtree(out)
    ds = LeRobotDataset.create(
        repo_id="cvp/demo-cell",
        fps=int(lerobot_schema.FPS),
        features=lerobot_schema.demo_features(),
        root=out,
        robot_type=lerobot_schema.ROBOT_TYPE,
        use_videos=True,
        vcodec=vcodec,
    )
    for ep in lerobot_schema.demo_episodes(demos_per_pair, seed):
        for k in range(len(ep["frames"])):
            ds.add_frame(
                {
                    lerobot_schema.CAMERA_KEY: ep["frames"][k],
                    "observation.state": ep["state"][k],
                    "observation.environment_state": ep["env_state"][k],
                    "action": ep["action"][k],
                    "task": ep["task"],
                }
            )
        ds.save_episode()
    ds.finalize()
    # lerobot writes no images/ for video features, but make sure no temp image dirs remain
    shutil.rmtree(os.path.join(out, "images"), ignore_errors=True)
    print(json.dumps({"out": out, "episodes": ds.meta.total_episodes, "frames": ds.meta.total_frames}))


def _compare(ds, episodes, frame_tol: float) -> dict:
    import torch

    worst = 0.0
    n = 0
    for e, ep in enumerate(episodes):
        a, b = int(ds.meta.episodes[e]["dataset_from_index"]), int(ds.meta.episodes[e]["dataset_to_index"])
        assert b - a == len(ep["frames"]), (e, b - a, len(ep["frames"]))
        for k in range(b - a):
            item = ds[a + k]
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == k
            assert abs(float(item["timestamp"]) - k / lerobot_schema.FPS) < 1e-6
            for key in ("observation.state", "observation.environment_state", "action"):
                want = {"observation.state": ep["state"], "observation.environment_state": ep["env_state"], "action": ep["action"]}[key][k]
                np.testing.assert_array_equal(item[key].numpy(), want)
            img = item[lerobot_schema.CAMERA_KEY]  # [3,H,W] float in [0,1]
            got = (img.permute(1, 2, 0).numpy() * 255.0)
            err = float(np.abs(got - ep["frames"][k].astype(np.float32)).mean())
            worst = max(worst, err)
            n += 1
            assert item["task"] == ep["task"], (item["task"], ep["task"])
    assert worst <= frame_tol, f"decoded frames differ from the demonstrations by {worst:.2f} levels (mean abs)"
    return {"frames_checked": n, "worst_mean_abs_frame_error_levels": round(worst, 3)}


def check(dataset: str, demos_per_pair: int, seed: int, frame_tol: float) -> None:
    """Load a dataset written by cvp_train.lerobot with lerobot's LeRobotDataset and compare."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    episodes = list(lerobot_schema.demo_episodes(demos_per_pair, seed))
    ds = LeRobotDataset("cvp/demo-cell", root=dataset, video_backend="pyav")  # torchcodec needs system FFmpeg libraries
    assert ds.meta.total_episodes == len(episodes), (ds.meta.total_episodes, len(episodes))
    assert ds.meta.camera_keys == [lerobot_schema.CAMERA_KEY], ds.meta.camera_keys
    report = {"dataset": dataset, "episodes": ds.meta.total_episodes, "frames": ds.meta.total_frames}
    report.update(_compare(ds, episodes, frame_tol))
    # metadata against what lerobot itself writes for the same demonstrations
    tmp = tempfile.mkdtemp(prefix="lerobot-ref-")
    try:
        ref_dir = os.path.join(tmp, "ref")
        make(ref_dir, demos_per_pair, seed)
        ref = LeRobotDataset("cvp/demo-cell", root=ref_dir, video_backend="pyav")
        mine_info, ref_info = json.load(open(os.path.join(dataset, "meta/info.json"))), json.load(open(os.path.join(ref_dir, "meta/info.json")))
        assert set(mine_info) == set(ref_info), ("info.json keys", set(mine_info) ^ set(ref_info))
        for k in ref_info:
            if k != "features":
                assert mine_info[k] == ref_info[k], (k, mine_info[k], ref_info[k])
        assert mine_info["features"] == ref_info["features"], ("features", mine_info["features"], ref_info["features"])
        cols_mine = set(ds.meta.episodes.column_names)
        cols_ref = set(ref.meta.episodes.column_names)
        assert cols_mine == cols_ref, ("meta/episodes columns", cols_mine ^ cols_ref)
        for e in range(len(episodes)):
            for c in sorted(cols_ref):
                if c.startswith("stats/") or c.endswith("timestamp"):
                    continue
                assert ds.meta.episodes[e][c] == ref.meta.episodes[e][c], (e, c, ds.meta.episodes[e][c], ref.meta.episodes[e][c])
            for c in ("from_timestamp", "to_timestamp"):
                key = f"videos/{lerobot_schema.CAMERA_KEY}/{c}"
                assert abs(ds.meta.episodes[e][key] - ref.meta.episodes[e][key]) < 1e-6, (e, key)
        assert list(ds.meta.tasks.index) == list(ref.meta.tasks.index)
        assert set(ds.meta.stats) == set(ref.meta.stats)
        for f in ("observation.state", "observation.environment_state", "action"):
            for s in ("min", "max", "mean", "std", "count"):
                np.testing.assert_allclose(ds.meta.stats[f][s], ref.meta.stats[f][s], rtol=1e-5, atol=1e-4, err_msg=f"{f}/{s}")  # lerobot reduces in float32
        import pyarrow.parquet as pq

        for rel in ("data/chunk-000/file-000.parquet",):
            sm, sr = pq.read_schema(os.path.join(dataset, rel)), pq.read_schema(os.path.join(ref_dir, rel))
            assert sm.names == sr.names, (rel, sm.names, sr.names)
            for name in sr.names:
                assert sm.field(name).type == sr.field(name).type, (rel, name, sm.field(name).type, sr.field(name).type)
        report["metadata_matches_lerobot"] = True
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(report))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make", help="record the demo world's demonstrations with lerobot itself")
    m.add_argument("--out", required=True)
    m.add_argument("--demos-per-pair", type=int, default=1)
    m.add_argument("--seed", type=int, default=lerobot_schema.FIXTURE_SEED)
    m.add_argument("--vcodec", default="libsvtav1")
    c = sub.add_parser("check", help="load a dataset written by cvp_train.lerobot with lerobot and compare")
    c.add_argument("--dataset", required=True)
    c.add_argument("--demos-per-pair", type=int, default=1)
    c.add_argument("--seed", type=int, default=lerobot_schema.FIXTURE_SEED)
    c.add_argument("--frame-tol", type=float, default=6.0, help="max mean abs error of a decoded frame (0..255 levels)")
    a = ap.parse_args()
    if a.cmd == "make":
        make(a.out, a.demos_per_pair, a.seed, a.vcodec)
    else:
        check(a.dataset, a.demos_per_pair, a.seed, a.frame_tol)
    return 0


if __name__ == "__main__":
    sys.exit(main())
