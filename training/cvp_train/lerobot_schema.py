"""The demo cell's demonstrations as LeRobot rows: features, per-frame values (numpy only).

Shared by the project's own LeRobot v3.0 writer (``cvp_train.lerobot.write_demo_dataset``) and by
``training/tools/lerobot_fixture.py``, which records the same rows through the ``lerobot`` library
in a venv of its own, so both describe the demonstrations identically.

Per frame k of a demonstration:

* ``observation.images.top``: the 64x64 RGB top-down view (video feature);
* ``observation.state`` [8]: the end-effector pose at frame k, ``x, y, z, qx, qy, qz, qw, gripper``;
* ``observation.environment_state`` [3]: ``cube_x, cube_y, cube_held`` (LeRobot's key for
  environment / object state);
* ``action`` [8]: the command sent after frame k: absolute target pose for frame k+1 and the
  gripper opening (cvp_train.world); the last frame repeats the last command (LeRobot stores one
  action per frame).
"""

from __future__ import annotations

import numpy as np

from . import data, world

FPS = world.CONTROL_RATE_HZ  # 10 Hz
ROBOT_TYPE = "cvp-demo-cell"
CAMERA_KEY = "observation.images.top"
POSE_NAMES = list(world.ACTION_LAYOUT)
ENV_NAMES = ["cube_x", "cube_y", "cube_held"]
FIXTURE_SEED = 4321  # data seed of the committed fixture (training/tests/fixtures/lerobot-demo)


def demo_features(image_size: int = world.IMAGE_SIZE) -> dict:
    """The LeRobot ``features`` of the demo dataset (without lerobot's DEFAULT_FEATURES)."""
    return {
        CAMERA_KEY: {"dtype": "video", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (8,), "names": list(POSE_NAMES)},
        "observation.environment_state": {"dtype": "float32", "shape": (3,), "names": list(ENV_NAMES)},
        "action": {"dtype": "float32", "shape": (8,), "names": list(POSE_NAMES)},
    }


def task_text(i: int, j: int) -> str:
    return f"carry the cube from start pad {i} to goal pad {j}"


def demo_episodes(demos_per_pair: int, seed: int):
    """Yield one dict per demonstration (the order and content of cvp_train.data.generate)."""
    ds = data.generate(demos_per_pair, seed)
    for e in range(ds.num_demos):
        a, b = int(ds.offsets[e]), int(ds.offsets[e + 1])
        st = ds.states[a:b]  # [n, 6]: ee_x, ee_y, grip, cube_x, cube_y, held
        n = b - a
        pose = np.zeros((n, 8), np.float32)
        pose[:, 0:2] = st[:, 0:2]
        pose[:, 2] = world.EE_Z
        pose[:, 6] = 1.0
        pose[:, 7] = st[:, 2]
        env = np.ascontiguousarray(st[:, [3, 4, 5]], dtype=np.float32)
        i, j = ds.pairs[e]
        yield {
            "frames": ds.frames[a:b],
            "state": pose,
            "env_state": env,
            "action": np.ascontiguousarray(ds.actions[a:b], dtype=np.float32),
            "task": task_text(i, j),
            "pair": (i, j),
        }
