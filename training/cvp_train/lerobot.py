"""LeRobot v3.0 datasets: a reader for training bundles, and a writer for the demo world's demonstrations.

The format (lerobot >= 0.4, ``codebase_version = "v3.0"``; docs/training.md has the field list):

* ``meta/info.json``: ``fps``, ``features`` (per key ``dtype``, ``shape``, ``names``; cameras have
  ``dtype = "video"`` (MP4) or ``"image"`` (PNG bytes in the parquet)), the path templates
  ``data_path`` (``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet``) and ``video_path``
  (``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4``), ``chunks_size``,
  ``total_episodes``, ``total_frames``;
* ``meta/episodes/chunk-XXX/file-XXX.parquet``: one row per episode: ``episode_index``, ``tasks``,
  ``length``, ``data/chunk_index``, ``data/file_index``, ``dataset_from_index``,
  ``dataset_to_index`` and per camera ``videos/{key}/chunk_index``, ``videos/{key}/file_index``,
  ``videos/{key}/from_timestamp``, ``videos/{key}/to_timestamp`` (many episodes share one file;
  an episode's frames are the video's frames at ``from_timestamp + timestamp``);
* ``data/chunk-XXX/file-XXX.parquet``: one row per frame: ``timestamp``, ``frame_index``,
  ``episode_index``, ``index``, ``task_index`` and the non-video features;
* ``meta/tasks.parquet`` (task strings, the pandas index, and ``task_index``) and ``meta/stats.json``.

Reading: :class:`Reader` (pyarrow for the parquet, PyAV for the MP4), :class:`PoseMapping` (a TOML or
JSON file that maps feature columns to the bundle's 8-D action ``x, y, z, qx, qy, qz, qw, gripper``)
and :func:`load_training_data` (resampled to the bundle's control rate, resized to its input size,
episodes shorter than one clip dropped) -> :class:`cvp_train.data.Dataset`.

Writing: :func:`write_demo_dataset` writes cvp_train.data's demonstrations in the same layout as
lerobot's own ``LeRobotDataset`` (checked against lerobot 0.4.4 by ``training/tools/lerobot_fixture.py
check``). CLI::

    python -m cvp_train.lerobot write-demo --out /tmp/demo-lerobot --demos-per-pair 200 --seed 1234
    python -m cvp_train.lerobot inspect --dataset /tmp/demo-lerobot
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import math
import os
import sys

import numpy as np

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DEFAULT_EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
CODEBASE_VERSION = "v3.0"
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
BUNDLE_LAYOUT = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]


class DatasetError(ValueError):
    """A problem with a dataset or a mapping file; the message names the file and the field."""

    def __init__(self, path: str, field: str, message: str):
        super().__init__(f"{path}: {field}: {message}")
        self.path = path
        self.field = field


# ----------------------------------------------------------------------------------------------
# Reader
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Episode:
    index: int
    tasks: list
    timestamps: np.ndarray  # float64 [n] (the parquet's `timestamp`, seconds from the episode start)
    columns: dict  # feature key -> float64 [n, d]
    frames: np.ndarray | None  # uint8 [n, H, W, 3] of the chosen camera


def _column_to_numpy(col, n: int) -> np.ndarray:
    """A parquet column of scalars, fixed-size lists or lists -> float64 [n, d]."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    t = col.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        flat = np.asarray(pc.list_flatten(col).to_numpy(zero_copy_only=False), np.float64)
        if n == 0:
            return flat.reshape(0, 0)
        return flat.reshape(n, -1)
    return np.asarray(col.to_numpy(zero_copy_only=False), np.float64).reshape(n, 1)


class _VideoCursor:
    """Sequential access to the frames of one MP4 by presentation time (PyAV).

    A LeRobot video file holds many episodes (up to ~200 MB); only the frames of the window asked
    for are converted to RGB. Windows asked for in increasing time continue decoding where the
    last one stopped; a window behind (or far ahead of) the decoder seeks to the keyframe before it.
    """

    def __init__(self, path: str, camera: str):
        import av

        self.path, self.camera = path, camera
        self.c = av.open(path)
        if not self.c.streams.video:
            raise DatasetError(path, camera, "no video stream")
        self.s = self.c.streams.video[0]
        self.it = None
        self.pending = None  # the first decoded frame past the last window (not consumed)
        self.consumed = -math.inf  # presentation time of the last frame returned or skipped

    def close(self) -> None:
        self.c.close()

    def _seek(self, t: float) -> None:
        tb = float(self.s.time_base)
        self.c.seek(max(0, int(math.floor(t / tb))), stream=self.s, backward=True, any_frame=False)
        self.it = self.c.decode(self.s)
        self.pending = None
        self.consumed = -math.inf

    def window(self, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
        """Frames (uint8 [n, H, W, 3]) and times of the frames with presentation time in [lo, hi)."""
        if self.it is None or self.consumed >= lo or lo - self.consumed > 10.0:
            self._seek(lo)  # frames at >= lo may be behind the decoder, or the window is far ahead
        frames, times = [], []
        while True:
            if self.pending is not None:
                fr, self.pending = self.pending, None
            else:
                try:
                    fr = next(self.it)
                except StopIteration:
                    self.it = iter(())
                    break
                except Exception as e:  # noqa: BLE001 - a decoder error names the file
                    raise DatasetError(self.path, self.camera, f"cannot decode: {e}") from None
            if fr.time is None:
                raise DatasetError(self.path, self.camera, "a frame without a presentation timestamp")
            t = float(fr.time)
            if t >= hi:
                self.pending = fr
                break
            self.consumed = t
            if t < lo:
                continue
            frames.append(fr.to_ndarray(format="rgb24"))
            times.append(t)
        if not frames:
            return np.zeros((0, self.s.height, self.s.width, 3), np.uint8), np.zeros(0)
        return np.stack(frames), np.asarray(times, np.float64)


class Reader:
    """A local LeRobot v3.0 dataset directory."""

    def __init__(self, root: str, tolerance_s: float = 1e-4):
        self.root = os.path.abspath(root)
        self.tolerance_s = tolerance_s
        self.info = self._json(INFO_PATH)
        v = str(self.info.get("codebase_version", ""))
        if not v.startswith("v3."):
            raise DatasetError(
                self._p(INFO_PATH), "codebase_version",
                f"{v!r} is not a v3.x dataset (convert v2.x datasets with lerobot's "
                "`python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`)",
            )
        for k in ("fps", "features", "data_path"):
            if k not in self.info:
                raise DatasetError(self._p(INFO_PATH), k, "missing")
        self.fps = float(self.info["fps"])
        if not self.fps > 0:
            raise DatasetError(self._p(INFO_PATH), "fps", f"must be > 0, got {self.info['fps']!r}")
        self.features: dict = self.info["features"]
        self.data_path: str = self.info["data_path"]
        self.video_path: str | None = self.info.get("video_path")
        self.camera_keys = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        self.episodes = self._load_episodes()
        self._tables: dict = {}
        self._videos: dict = {}

    # -- helpers
    def _p(self, rel: str) -> str:
        return os.path.join(self.root, rel)

    def _json(self, rel: str):
        path = self._p(rel)
        if not os.path.exists(path):
            raise DatasetError(path, "(file)", "not found: not a LeRobot v3.0 dataset directory?")
        with open(path) as f:
            try:
                return json.load(f)
            except json.JSONDecodeError as e:
                raise DatasetError(path, "(file)", f"invalid JSON: {e}") from None

    def _load_episodes(self) -> list[dict]:
        import pyarrow.parquet as pq

        paths = sorted(glob.glob(os.path.join(self.root, EPISODES_DIR, "chunk-*", "file-*.parquet")))
        if not paths:
            raise DatasetError(self._p(EPISODES_DIR), "(files)", "no chunk-*/file-*.parquet episode metadata")
        need = ["episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index"]
        rows = []
        for p in paths:
            schema = pq.read_schema(p)
            for k in need:
                if k not in schema.names:
                    raise DatasetError(p, k, "column missing from the episode metadata")
            cols = [c for c in schema.names if not c.startswith("stats/")]
            t = pq.read_table(p, columns=cols)
            for r in t.to_pylist():
                r["_meta_file"] = p
                rows.append(r)
        rows.sort(key=lambda r: r["episode_index"])
        return rows

    # -- features
    def feature(self, key: str, what: str = "feature") -> dict:
        if key not in self.features:
            raise DatasetError(self._p(INFO_PATH), f"features.{key}", f"{what} not in the dataset (features: {', '.join(self.features)})")
        return self.features[key]

    def check_camera(self, key: str) -> dict:
        if key not in self.features:
            raise DatasetError(
                self._p(INFO_PATH), f"features.{key}",
                f"camera key not in the dataset (camera keys: {', '.join(self.camera_keys) or 'none'})",
            )
        f = self.features[key]
        if f.get("dtype") not in ("video", "image"):
            raise DatasetError(self._p(INFO_PATH), f"features.{key}.dtype", f"{f.get('dtype')!r} is not a camera (video or image); camera keys: {', '.join(self.camera_keys) or 'none'}")
        return f

    def column_index(self, key: str, name: str) -> int:
        f = self.feature(key)
        names = f.get("names")
        if isinstance(names, dict):  # older datasets: {"motors": [...]} / {"axes": [...]}
            names = next(iter(names.values()), None)
        if not names or name not in names:
            raise DatasetError(self._p(INFO_PATH), f"features.{key}.names", f"no column named {name!r} (names: {names})")
        return list(names).index(name)

    def feature_width(self, key: str) -> int:
        shape = self.feature(key).get("shape") or [1]
        return int(np.prod(shape))

    # -- data
    def _table(self, ep: dict, columns: list[str]):
        import pyarrow.parquet as pq

        rel = self.data_path.format(chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"]))
        path = self._p(rel)
        key = (path, tuple(columns))
        if key not in self._tables:
            if not os.path.exists(path):
                raise DatasetError(path, "(file)", f"data file of episode {ep['episode_index']} not found ({ep['_meta_file']}: data/chunk_index, data/file_index)")
            names = pq.read_schema(path).names
            for c in columns:
                if c not in names:
                    raise DatasetError(path, c, "column missing from the data file" + (" (declared in meta/info.json features)" if c in self.features else ""))
            self._tables.clear()  # one file at a time: episodes are read in file order
            t = pq.read_table(path, columns=columns)
            self._tables[key] = (path, t, np.asarray(t.column("episode_index").to_numpy(), np.int64))
        return self._tables[key]

    def read_episode(self, ep_index: int, columns: list[str], camera: str | None) -> Episode:
        ep = self.episode(ep_index)
        e = int(ep["episode_index"])
        cols = ["episode_index", "frame_index", "timestamp"] + [c for c in columns if c not in ("episode_index", "frame_index", "timestamp")]
        if camera is not None and self.check_camera(camera).get("dtype") == "image":
            cols.append(camera)
        path, table, epi = self._table(ep, cols)
        rows = np.nonzero(epi == e)[0]
        n = len(rows)
        if n != int(ep["length"]):
            raise DatasetError(path, "episode_index", f"episode {e} has {n} rows but {ep['_meta_file']} gives length {ep['length']}")
        if n == 0:
            raise DatasetError(path, "episode_index", f"episode {e} has no rows")
        sub = table.take(rows)
        fidx = np.asarray(sub.column("frame_index").to_numpy(), np.int64)
        ts = np.asarray(sub.column("timestamp").to_numpy(), np.float64)
        if not np.array_equal(fidx, np.arange(n)):
            bad = int(np.nonzero(fidx != np.arange(n))[0][0])
            raise DatasetError(path, "frame_index", f"episode {e}: rows out of order (row {bad} has frame_index {fidx[bad]}, expected {bad})")
        d = np.diff(ts)
        if np.any(~np.isfinite(ts)) or np.any(d <= 0):
            bad = int(np.nonzero(~(d > 0))[0][0]) + 1 if np.any(~(d > 0)) else int(np.nonzero(~np.isfinite(ts))[0][0])
            raise DatasetError(path, "timestamp", f"episode {e}: timestamps out of order at frame_index {bad} ({ts[bad]:.6f} s after {ts[bad - 1]:.6f} s); they must increase strictly")
        out = {}
        for c in columns:
            out[c] = _column_to_numpy(sub.column(c), n)
        frames = None
        if camera is not None:
            if self.features[camera].get("dtype") == "image":
                frames = self._images(path, camera, sub.column(camera), e)
            else:
                frames = self._video_frames(ep, camera, ts)
        return Episode(e, list(ep.get("tasks") or []), ts, out, frames)

    def episode(self, ep_index: int) -> dict:
        for r in self.episodes:
            if int(r["episode_index"]) == ep_index:
                return r
        raise DatasetError(self._p(EPISODES_DIR), "episode_index", f"no episode {ep_index}")

    def _images(self, path: str, camera: str, col, e: int) -> np.ndarray:
        import io

        from PIL import Image

        out = []
        for k, v in enumerate(col.to_pylist()):
            if not v or not v.get("bytes"):
                raise DatasetError(path, camera, f"episode {e} frame {k}: no embedded image bytes")
            out.append(np.asarray(Image.open(io.BytesIO(v["bytes"])).convert("RGB")))
        return np.stack(out)

    def _cursor(self, path: str, camera: str) -> "_VideoCursor":
        cur = self._videos.get(camera)
        if cur is None or cur.path != path:
            if cur is not None:
                cur.close()
            if not os.path.exists(path):
                raise DatasetError(path, camera, "video file not found")
            cur = self._videos[camera] = _VideoCursor(path, camera)
        return cur

    def _video_frames(self, ep: dict, camera: str, ts: np.ndarray) -> np.ndarray:
        e = int(ep["episode_index"])
        need = [f"videos/{camera}/{k}" for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        for k in need:
            if k not in ep:
                raise DatasetError(ep["_meta_file"], k, f"missing for camera {camera} (episode {e})")
        if not self.video_path:
            raise DatasetError(self._p(INFO_PATH), "video_path", f"null, but {camera} is a video feature")
        rel = self.video_path.format(video_key=camera, chunk_index=int(ep[need[0]]), file_index=int(ep[need[1]]))
        path = self._p(rel)
        t0, t1 = float(ep[need[2]]), float(ep[need[3]])
        half = 0.5 / self.fps
        frames, times = self._cursor(path, camera).window(t0 - half, t1 - half)
        inside = np.arange(len(times))
        if len(inside) != len(ts):
            raise DatasetError(
                path, camera,
                f"episode {e}: {len(inside)} video frames in [from_timestamp, to_timestamp) = [{t0:.4f}, {t1:.4f}) s "
                f"but {len(ts)} rows in the data file (meta length {ep['length']}): unequal episode lengths",
            )
        q = t0 + ts
        if len(times) == 1:
            j = np.zeros(len(q), np.int64)
        else:
            j = np.clip(np.searchsorted(times, q), 1, len(times) - 1)
            j = np.where(np.abs(times[j - 1] - q) <= np.abs(times[j] - q), j - 1, j)
        err = np.abs(times[j] - q)
        if np.any(err > max(self.tolerance_s, 1e-3 / self.fps)):
            k = int(np.argmax(err))
            raise DatasetError(path, camera, f"episode {e} frame {k}: no video frame within {self.tolerance_s} s of {q[k]:.6f} s (nearest {times[j[k]]:.6f} s)")
        return frames[j]


# ----------------------------------------------------------------------------------------------
# Pose mapping
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Component:
    feature: str | None  # None: constant
    index: int
    value: float
    scale: float = 1.0
    offset: float = 0.0

    def evaluate(self, cols: dict, n: int) -> np.ndarray:
        if self.feature is None:
            return np.full(n, self.value, np.float64)
        return cols[self.feature][:, self.index] * self.scale + self.offset


@dataclasses.dataclass
class PoseMapping:
    path: str
    source: str
    source_kind: str  # "command" | "state"
    components: dict  # name in BUNDLE_LAYOUT (or roll/pitch/yaw) -> Component
    euler: dict | None  # {"order": str, "degrees": bool} when the orientation is given as euler angles
    action_min: list | None
    action_max: list | None
    probe_features: list

    @property
    def features(self) -> list[str]:
        fs = {c.feature for c in self.components.values() if c.feature is not None}
        return sorted(fs | set(self.probe_features))


def load_mapping(path: str, reader: Reader) -> PoseMapping:
    """Parse and check a pose mapping file (TOML, or JSON when it ends in .json) against a dataset."""
    if not os.path.exists(path):
        raise DatasetError(path, "(file)", "pose mapping file not found")
    with open(path, "rb") as f:
        raw = f.read()
    try:
        if path.endswith(".json"):
            m = json.loads(raw)
        else:
            import tomllib

            m = tomllib.loads(raw.decode())
    except Exception as e:  # noqa: BLE001 - report the parser's message with the file
        raise DatasetError(path, "(file)", f"cannot parse: {e}") from None
    known = {"source", "source_kind", "components", "euler", "bounds", "probe"}
    for k in m:
        if k not in known:
            raise DatasetError(path, k, f"unknown key (known: {', '.join(sorted(known))})")
    source = m.get("source", "action")
    if not isinstance(source, str):
        raise DatasetError(path, "source", "must be a feature key string")
    if source not in reader.features:
        raise DatasetError(path, "source", f"{source!r} is not a feature of {reader._p(INFO_PATH)} (features: {', '.join(reader.features)})")
    kind = m.get("source_kind", "command" if source == "action" else "state")
    if kind not in ("command", "state"):
        raise DatasetError(path, "source_kind", f"{kind!r}: must be 'command' or 'state'")
    comps_raw = m.get("components")
    if not isinstance(comps_raw, dict):
        raise DatasetError(path, "components", "missing table (one entry per bundle component: x, y, z, qx, qy, qz, qw, gripper)")
    euler = m.get("euler")
    need = ["x", "y", "z", "gripper"] + (["roll", "pitch", "yaw"] if euler is not None else ["qx", "qy", "qz", "qw"])
    comps = {}
    for name in need:
        if name not in comps_raw:
            raise DatasetError(path, f"components.{name}", "missing pose field" + (" (euler angles given: roll, pitch, yaw)" if euler is not None and name in ("roll", "pitch", "yaw") else ""))
        comps[name] = _component(path, f"components.{name}", comps_raw[name], source, reader)
    for name in comps_raw:
        if name not in need:
            raise DatasetError(path, f"components.{name}", f"not a component of this mapping (expected: {', '.join(need)})")
    if euler is not None:
        if not isinstance(euler, dict):
            raise DatasetError(path, "euler", "must be a table with order and degrees")
        order = euler.get("order", "xyz")
        if not (isinstance(order, str) and len(order) == 3 and (set(order) <= set("xyz") or set(order) <= set("XYZ"))):
            raise DatasetError(path, "euler.order", f"{order!r}: three of x, y, z (lowercase: extrinsic, uppercase: intrinsic)")
        euler = {"order": order, "degrees": bool(euler.get("degrees", False))}
    bounds = m.get("bounds") or {}
    amin, amax = bounds.get("action_min"), bounds.get("action_max")
    for k, v in (("action_min", amin), ("action_max", amax)):
        if v is not None and (not isinstance(v, list) or len(v) != 8 or not all(isinstance(x, (int, float)) for x in v)):
            raise DatasetError(path, f"bounds.{k}", "must be a list of 8 numbers (x, y, z, qx, qy, qz, qw, gripper)")
    if (amin is None) != (amax is None):
        raise DatasetError(path, "bounds", "give both action_min and action_max, or neither")
    if amin is not None and not all(b > a for a, b in zip(amin, amax)):
        raise DatasetError(path, "bounds", "action_max must exceed action_min in every dimension")
    probe = (m.get("probe") or {}).get("features", [source])
    if not isinstance(probe, list) or not probe:
        raise DatasetError(path, "probe.features", "must be a non-empty list of feature keys")
    for p in probe:
        if p not in reader.features:
            raise DatasetError(path, "probe.features", f"{p!r} is not a feature of {reader._p(INFO_PATH)}")
        if reader.features[p].get("dtype") in ("video", "image", "string"):
            raise DatasetError(path, "probe.features", f"{p!r} is not numeric")
    return PoseMapping(path, source, kind, comps, euler, amin, amax, list(probe))


def _component(path: str, field: str, v, source: str, reader: Reader) -> Component:
    if isinstance(v, str):
        v = {"name": v}
    elif isinstance(v, bool) or not isinstance(v, dict):
        raise DatasetError(path, field, "must be a column name (string) or a table with name, index or value (and optional feature, scale, offset)")
    for k in v:
        if k not in ("name", "index", "value", "feature", "scale", "offset"):
            raise DatasetError(path, f"{field}.{k}", "unknown key")
    scale, offset = float(v.get("scale", 1.0)), float(v.get("offset", 0.0))
    given = [k for k in ("name", "index", "value") if k in v]
    if len(given) != 1:
        raise DatasetError(path, field, "give exactly one of name, index, value")
    if "value" in v:
        return Component(None, 0, float(v["value"]) * scale + offset)
    feat = v.get("feature", source)
    if feat not in reader.features:
        raise DatasetError(path, f"{field}.feature", f"{feat!r} is not a feature of {reader._p(INFO_PATH)} (features: {', '.join(reader.features)})")
    if "name" in v:
        try:
            idx = reader.column_index(feat, v["name"])
        except DatasetError as e:
            raise DatasetError(path, field, f"missing pose field: {e}") from None
    else:
        idx = int(v["index"])
        w = reader.feature_width(feat)
        if not 0 <= idx < w:
            raise DatasetError(path, f"{field}.index", f"{idx} out of range for {feat} (shape {reader.features[feat].get('shape')})")
    return Component(feat, idx, 0.0, scale, offset)


# ----------------------------------------------------------------------------------------------
# Rotations and resampling
# ----------------------------------------------------------------------------------------------


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of xyzw quaternions [..., 4]."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz],
        -1,
    )


def euler_to_quat(angles: np.ndarray, order: str = "xyz", degrees: bool = False) -> np.ndarray:
    """Euler angles [n, 3] (in the order of `order`) -> xyzw quaternions [n, 4].

    scipy's convention: lowercase = extrinsic (rotations about the fixed axes, applied left to
    right), uppercase = intrinsic (about the rotating axes). "xyz" with (roll, pitch, yaw) is the
    usual roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll).
    """
    a = np.asarray(angles, np.float64).reshape(-1, 3)
    if degrees:
        a = np.deg2rad(a)
    axes = {"x": 0, "y": 1, "z": 2}
    q = np.zeros((len(a), 4))
    q[:, 3] = 1.0
    for k, ch in enumerate(order):
        e = np.zeros((len(a), 4))
        e[:, axes[ch.lower()]] = np.sin(a[:, k] / 2)
        e[:, 3] = np.cos(a[:, k] / 2)
        q = _quat_mul(e, q) if order.islower() else _quat_mul(q, e)
    return q


def normalise_quats(q: np.ndarray, where: str) -> np.ndarray:
    """Unit quaternions with a continuous sign along the episode (q and -q are the same rotation)."""
    q = np.array(q, np.float64)
    n = np.linalg.norm(q, axis=1)
    if np.any(n < 1e-6):
        k = int(np.argmax(n < 1e-6))
        raise DatasetError(where, "qx, qy, qz, qw", f"row {k}: zero-length quaternion {q[k].tolist()}")
    q /= n[:, None]
    for k in range(1, len(q)):
        if np.dot(q[k], q[k - 1]) < 0:
            q[k] = -q[k]
    return q


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Row-wise slerp of unit quaternions [n, 4] at fractions u [n]."""
    d = np.sum(q0 * q1, axis=1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    d = np.abs(d)
    th = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(th)
    small = s < 1e-6
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * th) / np.where(small, 1.0, s))
    w1 = np.where(small, u, np.sin(u * th) / np.where(small, 1.0, s))
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def snap_times(t: np.ndarray, tq: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """Query times within tol of a sample time (lerobot's tolerance_s) become that sample time exactly,
    so that resampling at the dataset's own rate returns its rows unchanged (timestamps are float32)."""
    tq = np.clip(np.asarray(tq, np.float64), t[0], t[-1])
    if len(t) < 2:
        return np.full_like(tq, t[0])
    j = np.clip(np.searchsorted(t, tq), 1, len(t) - 1)
    j = np.where(np.abs(t[j - 1] - tq) <= np.abs(t[j] - tq), j - 1, j)
    return np.where(np.abs(t[j] - tq) < tol, t[j], tq)


def interp_pose(t: np.ndarray, pose: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """8-D poses [n, 8] at times t -> at times tq (clamped to the ends): linear xyz/gripper, slerp quaternion."""
    tq = snap_times(t, tq)
    j = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 1)
    j1 = np.minimum(j + 1, len(t) - 1)
    dt = t[j1] - t[j]
    u = np.where(dt > 0, (tq - t[j]) / np.where(dt > 0, dt, 1.0), 0.0)
    out = np.empty((len(tq), 8))
    lin = [0, 1, 2, 7]
    out[:, lin] = pose[j][:, lin] * (1 - u[:, None]) + pose[j1][:, lin] * u[:, None]
    out[:, 3:7] = slerp(pose[j, 3:7], pose[j1, 3:7], u)
    return out


def interp_linear(t: np.ndarray, x: np.ndarray, tq: np.ndarray) -> np.ndarray:
    tq = snap_times(t, tq)
    return np.stack([np.interp(tq, t, x[:, d]) for d in range(x.shape[1])], 1) if x.shape[1] else np.zeros((len(tq), 0))


def resample_times(t: np.ndarray, rate_hz: float) -> np.ndarray:
    """The bundle's frame times: t0, t0 + 1/rate, ... up to the last timestamp (plus a small tolerance)."""
    m = int(math.floor((t[-1] - t[0]) * rate_hz + 1e-6)) + 1
    return t[0] + np.arange(m) / rate_hz


def episode_pose(ep: Episode, mapping: PoseMapping, where: str) -> np.ndarray:
    """The mapped 8-D signal [n, 8] of one episode at its own timestamps."""
    n = len(ep.timestamps)
    c = {k: v.evaluate(ep.columns, n) for k, v in mapping.components.items()}
    out = np.zeros((n, 8))
    out[:, 0], out[:, 1], out[:, 2], out[:, 7] = c["x"], c["y"], c["z"], c["gripper"]
    if mapping.euler is not None:
        q = euler_to_quat(np.stack([c["roll"], c["pitch"], c["yaw"]], 1), mapping.euler["order"], mapping.euler["degrees"])
    else:
        q = np.stack([c["qx"], c["qy"], c["qz"], c["qw"]], 1)
    out[:, 3:7] = normalise_quats(q, where)
    return out


def resample_episode(ep: Episode, pose: np.ndarray, mapping: PoseMapping, fps: float, rate_hz: float, probe_keys: list[str]):
    """-> (frame indices [m] into ep.frames, actions [m, 8], probe [m, d]) at the bundle's rate.

    actions[k] is the target pose of resampled frame k+1 (the last repeats the last target and is
    never used: the IDM trains on transitions inside an episode):
    * source_kind "state": the mapped pose interpolated at frame k+1's time;
    * source_kind "command": the command issued one dataset frame (1/fps) before frame k+1's time,
      i.e. row k itself when rate == fps.
    """
    t = ep.timestamps
    tq = resample_times(t, rate_hz)
    j = np.clip(np.searchsorted(t, tq), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(tq), np.int64)
    if len(t) > 1:
        j = np.where(np.abs(t[j - 1] - tq) <= np.abs(t[j] - tq), j - 1, j)
    nxt = np.append(tq[1:], tq[-1])
    if mapping.source_kind == "state":
        act = interp_pose(t, pose, nxt)
    else:
        q = nxt - 1.0 / fps
        q[-1] = tq[-1]
        act = interp_pose(t, pose, q)
    if len(tq) > 1:
        act[-1] = act[-2]
    probe = np.concatenate([interp_linear(t, ep.columns[k], tq) for k in probe_keys], 1)
    return j, act, probe


def resize_frames(frames: np.ndarray, h: int, w: int) -> np.ndarray:
    if frames.shape[1] == h and frames.shape[2] == w:
        return frames
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(f).resize((w, h), Image.BILINEAR)) for f in frames])


@dataclasses.dataclass
class TrainingData:
    dataset: object  # cvp_train.data.Dataset (states = raw probe targets)
    probe_names: list
    background: np.ndarray  # uint8 [H, W, 3]: per-pixel median of the frames (static camera)
    action_min: list
    action_max: list
    summary: dict


def default_bounds(actions: np.ndarray) -> tuple[list, list]:
    """Per-dimension min/max of the mapped actions, widened by 5 % of the range (at least 1e-3);
    quaternion dimensions are [-1, 1] unless the data leave it."""
    lo, hi = actions.min(0).astype(np.float64), actions.max(0).astype(np.float64)
    pad = np.maximum(0.05 * (hi - lo), 1e-3)
    lo, hi = lo - pad, hi + pad
    lo[3:7] = np.minimum(lo[3:7], -1.0)
    hi[3:7] = np.maximum(hi[3:7], 1.0)
    return [float(x) for x in lo], [float(x) for x in hi]


def load_training_data(
    root: str,
    camera: str,
    mapping_path: str,
    image_size: int,
    rate_hz: float,
    clip_frames: int,
    max_episodes: int | None = None,
    log=print,
    progress: bool = False,
) -> TrainingData:
    """Read a LeRobot v3.0 dataset into the training Dataset of the bundle's shape and rate."""
    from . import data

    rd = Reader(root)
    rd.check_camera(camera)
    mapping = load_mapping(mapping_path, rd)
    eps = [int(r["episode_index"]) for r in rd.episodes]
    if max_episodes:
        eps = eps[:max_episodes]
    frames, actions, probes, episode, offsets, tasks = [], [], [], [], [0], []
    dropped = []
    it = eps
    if progress:
        from tqdm import tqdm

        it = tqdm(eps, desc="read episodes", unit="ep", dynamic_ncols=True)
    for e in it:
        ep = rd.read_episode(e, mapping.features, camera)
        pose = episode_pose(ep, mapping, f"{mapping.path} (episode {e})")
        j, act, probe = resample_episode(ep, pose, mapping, rd.fps, rate_hz, mapping.probe_features)
        if len(j) < clip_frames:
            dropped.append(e)
            continue
        fr = resize_frames(ep.frames[j], image_size, image_size)
        frames.append(fr)
        actions.append(act.astype(np.float32))
        probes.append(probe.astype(np.float32))
        episode.append(np.full(len(j), len(tasks), np.int32))
        offsets.append(offsets[-1] + len(j))
        tasks.append(ep.tasks[0] if ep.tasks else "")
    if not frames:
        raise DatasetError(rd._p(EPISODES_DIR), "length", f"no episode has the {clip_frames} frames of one clip at {rate_hz} Hz")
    if dropped:
        log(f"dropped {len(dropped)} episode(s) shorter than one clip ({clip_frames} frames at {rate_hz} Hz): {dropped[:10]}{' ...' if len(dropped) > 10 else ''}")
    all_frames = np.concatenate(frames)
    all_actions = np.concatenate(actions)
    ds = data.Dataset(all_frames, np.concatenate(probes), all_actions, np.concatenate(episode), np.asarray(offsets, np.int64), tasks)
    sub = all_frames[:: max(1, len(all_frames) // 2000)]
    background = np.median(sub, axis=0).astype(np.uint8)
    if mapping.action_min is not None:
        amin, amax = list(map(float, mapping.action_min)), list(map(float, mapping.action_max))
    else:
        amin, amax = default_bounds(all_actions)
    probe_names = []
    for k in mapping.probe_features:
        names = rd.features[k].get("names")
        if isinstance(names, dict):
            names = next(iter(names.values()), None)
        w = rd.feature_width(k)
        probe_names += [f"{k}.{names[i]}" if names and i < len(names) else f"{k}[{i}]" for i in range(w)]
    summary = {
        "dataset": os.path.abspath(root),
        "codebase_version": rd.info.get("codebase_version"),
        "robot_type": rd.info.get("robot_type") or "",
        "fps": rd.fps,
        "camera": camera,
        "camera_shape": list(rd.features[camera].get("shape", [])),
        "pose_mapping": os.path.abspath(mapping_path),
        "source": mapping.source,
        "source_kind": mapping.source_kind,
        "orientation": "euler " + mapping.euler["order"] if mapping.euler else "quaternion",
        "probe_features": list(mapping.probe_features),
        "episodes_read": len(eps),
        "episodes_used": len(tasks),
        "episodes_dropped": len(dropped),
        "frames": int(len(all_frames)),
        "control_rate_hz": float(rate_hz),
    }
    return TrainingData(ds, probe_names, background, amin, amax, summary)


# ----------------------------------------------------------------------------------------------
# Writer (the demo world's demonstrations, in the layout lerobot's LeRobotDataset writes)
# ----------------------------------------------------------------------------------------------


def _stats(x: np.ndarray) -> dict:
    """lerobot's per-feature stats: min, max, mean, std, count and the q01..q99 quantiles (axis 0)."""
    raw = np.asarray(x)  # min / max keep an integer column's dtype, as lerobot's do
    x = raw.astype(np.float64)
    out = {"min": raw.min(0), "max": raw.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in (0.01, 0.10, 0.50, 0.90, 0.99):
        out[f"q{int(q * 100):02d}"] = np.quantile(x, q, axis=0)
    return out


def _image_stats(frames: np.ndarray) -> dict:
    """Per-channel stats of frames [n, H, W, 3] uint8 in [0, 1], shaped [3, 1, 1] as lerobot stores them."""
    x = frames.reshape(-1, 3).astype(np.float64) / 255.0
    s = _stats(x)
    return {k: (v if k == "count" else v.reshape(3, 1, 1)) for k, v in s.items()} | {"count": np.array([len(frames)])}


def _merge_stats(parts: list[dict]) -> dict:
    """Aggregate per-episode stats (lerobot's aggregate_stats: weighted mean / pooled variance, min of
    mins, max of maxes, count-weighted quantiles)."""
    n = np.array([p["count"][0] for p in parts], np.float64)
    w = n / n.sum()
    mean = sum(wi * p["mean"] for wi, p in zip(w, parts))
    var = sum(wi * (p["std"] ** 2 + (p["mean"] - mean) ** 2) for wi, p in zip(w, parts))
    out = {"min": np.min([p["min"] for p in parts], 0), "max": np.max([p["max"] for p in parts], 0), "mean": mean, "std": np.sqrt(var), "count": np.array([int(n.sum())])}
    for q in ("q01", "q10", "q50", "q90", "q99"):
        out[q] = sum(wi * p[q] for wi, p in zip(w, parts))
    return out


def _tolist(d: dict) -> dict:
    return {k: (_tolist(v) if isinstance(v, dict) else np.asarray(v).tolist()) for k, v in d.items()}


def _encode_video(path: str, frames: np.ndarray, fps: int, vcodec: str, pix_fmt: str, crf: int | None, g: int | None, preset: int | None) -> None:
    """Encode frames [n, H, W, 3] uint8 with PyAV with lerobot's options (encode_video_frames)."""
    import av

    opts = {}
    if g is not None:
        opts["g"] = str(g)
    if crf is not None:
        opts["crf"] = str(crf)
    if vcodec == "libsvtav1":
        opts["preset"] = str(preset if preset is not None else 12)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with av.open(path, "w") as out:
        st = out.add_stream(vcodec, fps, options=opts)
        st.pix_fmt = pix_fmt
        st.height, st.width = int(frames.shape[1]), int(frames.shape[2])
        for f in frames:
            for pkt in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)


def _video_info(path: str) -> dict:
    """lerobot's get_video_info fields."""
    import av

    with av.open(path) as c:
        s = c.streams.video[0]
        info = {
            "video.height": s.height,
            "video.width": s.width,
            "video.codec": s.codec.canonical_name if hasattr(s, "codec") else s.codec_context.codec.canonical_name,
            "video.pix_fmt": s.pix_fmt if hasattr(s, "pix_fmt") else s.codec_context.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(s.base_rate),
            "video.channels": 3,
            "has_audio": bool(c.streams.audio),
        }
    return info


def _pandas_tasks_schema():
    """The schema pandas 3 writes for lerobot's tasks DataFrame (task strings as the index, task_index column)."""
    import pyarrow as pa

    meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "str", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "object", "numpy_type": "str", "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "3.1.2",
    }
    return pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.large_string())], metadata={b"pandas": json.dumps(meta).encode()})


def _hf_features_meta(features: dict) -> bytes:
    """The `huggingface` schema metadata of the `datasets` library for the non-video features."""
    hf = {}
    for k, f in features.items():
        if f["dtype"] in ("video", "image"):
            continue
        if list(f["shape"]) == [1]:
            hf[k] = {"dtype": f["dtype"], "_type": "Value"}
        else:
            hf[k] = {"feature": {"dtype": f["dtype"], "_type": "Value"}, "length": int(f["shape"][0]), "_type": "List"}
    return json.dumps({"info": {"features": hf}}).encode()


def write_dataset(
    out: str,
    episodes: list[dict],
    features: dict,
    fps: int,
    robot_type: str,
    camera: str,
    vcodec: str = "libsvtav1",
    pix_fmt: str = "yuv420p",
    crf: int | None = 30,
    g: int | None = 2,
    preset: int | None = None,
) -> dict:
    """Write episodes ({"frames", "task", and one array per non-video feature key}) as a LeRobot v3.0
    dataset with one data file, one video file per camera and one episode-metadata file (the layout
    lerobot writes while the files stay under its size limits: 100 MB data, 200 MB video)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if os.path.exists(out) and os.listdir(out):
        raise FileExistsError(f"{out} exists and is not empty")
    feats = {k: dict(v, shape=list(v["shape"])) for k, v in features.items()}
    feats.update({k: dict(v) for k, v in DEFAULT_FEATURES.items()})
    numeric = [k for k, f in features.items() if f["dtype"] not in ("video", "image")]
    tasks: list[str] = []
    for ep in episodes:
        if ep["task"] not in tasks:
            tasks.append(ep["task"])
    # data parquet
    rows = {k: [] for k in numeric}
    ts, fi, ei, ix, ti = [], [], [], [], []
    total = 0
    ep_rows = []
    all_frames = []
    for e, ep in enumerate(episodes):
        n = len(ep["frames"])
        for k in numeric:
            a = np.asarray(ep[k], np.dtype(features[k]["dtype"]))
            assert a.shape == (n, int(np.prod(features[k]["shape"]))), (k, a.shape)
            rows[k].append(a)
        ts.append((np.arange(n) / fps).astype(np.float32))
        fi.append(np.arange(n, dtype=np.int64))
        ei.append(np.full(n, e, np.int64))
        ix.append(np.arange(total, total + n, dtype=np.int64))
        ti.append(np.full(n, tasks.index(ep["task"]), np.int64))
        ep_rows.append((e, n, total))
        all_frames.append(ep["frames"])
        total += n
    cols, fields = [], []
    for k in numeric:
        a = np.concatenate(rows[k])
        t = pa.from_numpy_dtype(a.dtype)
        if list(features[k]["shape"]) == [1]:
            cols.append(pa.array(a.reshape(-1), t))
            fields.append(pa.field(k, t))
        else:
            w = a.shape[1]
            cols.append(pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), t), w))
            fields.append(pa.field(k, pa.list_(t, w)))
    for k, a in (("timestamp", ts), ("frame_index", fi), ("episode_index", ei), ("index", ix), ("task_index", ti)):
        arr = np.concatenate(a)
        cols.append(pa.array(arr))
        fields.append(pa.field(k, pa.from_numpy_dtype(arr.dtype)))
    schema = pa.schema(fields, metadata={b"huggingface": _hf_features_meta(feats)})
    data_rel = DEFAULT_DATA_PATH.format(chunk_index=0, file_index=0)
    os.makedirs(os.path.dirname(os.path.join(out, data_rel)), exist_ok=True)
    pq.write_table(pa.Table.from_arrays(cols, schema=schema), os.path.join(out, data_rel), compression="snappy", use_dictionary=True)
    # video: all episodes in one stream (what lerobot's concatenation of per-episode files gives)
    video_rel = DEFAULT_VIDEO_PATH.format(video_key=camera, chunk_index=0, file_index=0)
    frames = np.concatenate(all_frames)
    _encode_video(os.path.join(out, video_rel), frames, fps, vcodec, pix_fmt, crf, g, preset)
    feats[camera]["info"] = _video_info(os.path.join(out, video_rel))
    # per-episode stats and metadata
    ep_stats = []
    meta_cols: dict = {k: [] for k in ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"]}
    for k in (f"videos/{camera}/chunk_index", f"videos/{camera}/file_index", f"videos/{camera}/from_timestamp", f"videos/{camera}/to_timestamp"):
        meta_cols[k] = []
    stat_cols: dict = {}
    for (e, n, start), ep in zip(ep_rows, episodes):
        st = {}  # in the order of the features, as lerobot's compute_episode_stats
        for k in features:
            if k == camera:
                st[k] = _image_stats(ep["frames"])
            elif k in numeric:
                st[k] = _stats(np.asarray(ep[k], np.float64))
        sl = slice(start, start + n)
        for k, arr in (("timestamp", np.concatenate(ts)[sl]), ("frame_index", np.concatenate(fi)[sl]), ("episode_index", np.concatenate(ei)[sl]), ("index", np.concatenate(ix)[sl]), ("task_index", np.concatenate(ti)[sl])):
            st[k] = _stats(arr.reshape(-1, 1))
        ep_stats.append(st)
        meta_cols["episode_index"].append(e)
        meta_cols["tasks"].append([ep["task"]])
        meta_cols["length"].append(n)
        meta_cols["data/chunk_index"].append(0)
        meta_cols["data/file_index"].append(0)
        meta_cols["dataset_from_index"].append(start)
        meta_cols["dataset_to_index"].append(start + n)
        meta_cols[f"videos/{camera}/chunk_index"].append(0)
        meta_cols[f"videos/{camera}/file_index"].append(0)
        meta_cols[f"videos/{camera}/from_timestamp"].append(start / fps)
        meta_cols[f"videos/{camera}/to_timestamp"].append((start + n) / fps)
        for fk, s in st.items():
            for sk, v in s.items():
                stat_cols.setdefault(f"stats/{fk}/{sk}", []).append(np.asarray(v))
    ep_arrays, ep_fields = [], []
    for k, v in meta_cols.items():
        if k == "tasks":
            arr = pa.array(v, pa.list_(pa.string()))
        elif k.endswith("timestamp"):
            arr = pa.array(np.asarray(v, np.float64))
        else:
            arr = pa.array(np.asarray(v, np.int64))
        ep_arrays.append(arr)
        ep_fields.append(pa.field(k, arr.type))
    for k, v in stat_cols.items():
        a = np.stack(v)
        dt = np.int64 if np.issubdtype(a.dtype, np.integer) else np.float64
        a = a.astype(dt)
        arr = pa.array(a.reshape(len(a), -1).tolist(), pa.list_(pa.from_numpy_dtype(dt)))
        if a.ndim == 4:  # image stats [3, 1, 1]: list<list<list<double>>>
            arr = pa.array(a.tolist(), pa.list_(pa.list_(pa.list_(pa.float64()))))
        ep_arrays.append(arr)
        ep_fields.append(pa.field(k, arr.type))
    for k, v in (("meta/episodes/chunk_index", 0), ("meta/episodes/file_index", 0)):
        arr = pa.array(np.full(len(episodes), v, np.int64))
        ep_arrays.append(arr)
        ep_fields.append(pa.field(k, arr.type))
    ep_rel = DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0)
    os.makedirs(os.path.dirname(os.path.join(out, ep_rel)), exist_ok=True)
    pq.write_table(pa.Table.from_arrays(ep_arrays, schema=pa.schema(ep_fields)), os.path.join(out, ep_rel))
    # tasks
    tt = pa.Table.from_arrays([pa.array(np.arange(len(tasks), dtype=np.int64)), pa.array(tasks, pa.large_string())], schema=_pandas_tasks_schema())
    pq.write_table(tt, os.path.join(out, TASKS_PATH))
    # stats.json, info.json
    agg = {k: _merge_stats([s[k] for s in ep_stats]) for k in ep_stats[0]}
    with open(os.path.join(out, STATS_PATH), "w") as f:
        json.dump(_tolist(agg), f, indent=4)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": len(episodes),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": int(fps),
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DEFAULT_DATA_PATH,
        "video_path": DEFAULT_VIDEO_PATH,
        "features": feats,
    }
    with open(os.path.join(out, INFO_PATH), "w") as f:
        json.dump(info, f, indent=4, ensure_ascii=False)
    return {"out": out, "episodes": len(episodes), "frames": total, "tasks": len(tasks)}


def write_demo_dataset(out: str, demos_per_pair: int, seed: int, **video) -> dict:
    """The demo world's demonstrations (cvp_train.data.generate) as a LeRobot v3.0 dataset."""
    from . import lerobot_schema as ls

    eps = []
    for ep in ls.demo_episodes(demos_per_pair, seed):
        eps.append({"frames": ep["frames"], "task": ep["task"], "observation.state": ep["state"], "observation.environment_state": ep["env_state"], "action": ep["action"]})
    return write_dataset(out, eps, ls.demo_features(), int(ls.FPS), ls.ROBOT_TYPE, ls.CAMERA_KEY, **video)


def inspect(root: str) -> dict:
    rd = Reader(root)
    return {
        "root": rd.root,
        "codebase_version": rd.info.get("codebase_version"),
        "robot_type": rd.info.get("robot_type"),
        "fps": rd.fps,
        "episodes": len(rd.episodes),
        "frames": int(sum(int(r["length"]) for r in rd.episodes)),
        "camera_keys": rd.camera_keys,
        "features": {k: {"dtype": f.get("dtype"), "shape": f.get("shape"), "names": f.get("names")} for k, f in rd.features.items()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write-demo", help="write the demo world's demonstrations as a LeRobot v3.0 dataset")
    w.add_argument("--out", required=True)
    w.add_argument("--demos-per-pair", type=int, default=200, help="demonstrations per IND pair (the demo bundle: 200)")
    w.add_argument("--seed", type=int, default=1234, help="data seed (the demo bundle: 1234)")
    w.add_argument("--vcodec", default="libsvtav1", help="lerobot's codecs: libsvtav1 (its default), h264, hevc")
    w.add_argument("--pix-fmt", default="yuv420p", help="yuv420p (lerobot's default) or yuv444p (not with libsvtav1)")
    w.add_argument("--crf", type=int, default=30, help="quality (lerobot's default 30; lower is better)")
    w.add_argument("--g", type=int, default=2, help="GOP size (lerobot's default 2)")
    i = sub.add_parser("inspect", help="print a dataset's features, cameras and episode count")
    i.add_argument("--dataset", required=True)
    a = ap.parse_args(argv)
    try:
        if a.cmd == "write-demo":
            res = write_demo_dataset(a.out, a.demos_per_pair, a.seed, vcodec=a.vcodec, pix_fmt=a.pix_fmt, crf=a.crf, g=a.g)
        else:
            res = inspect(a.dataset)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
