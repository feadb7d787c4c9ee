"""Writes the fuzz targets' seed inputs into fuzz/seeds/<target>/ (scripts/fuzz.sh starts from
them and from the committed corpus): valid and nearly valid PlanRequests for the demo bundle's
shape (the limits of cvp_server::fuzzing::demo_limits), the example images and extreme-aspect
ones, and the bundle manifests of the repository.

    .venv/bin/python fuzz/seeds.py
"""

from __future__ import annotations

import hashlib
import io
import os
import struct
import sys
import zlib

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "training"))

from cvp_train.benchmark import generate_stubs  # noqa: E402

sys.path.insert(0, generate_stubs())
from cvp.planner.v1 import planner_pb2 as pb  # noqa: E402

BUNDLE_HASH = "test-bundle"  # demo_limits' bundle hash


def latent(value: float, shape=(4, 4, 4)) -> pb.Observation:
    n = 1
    for s in shape:
        n *= s
    return pb.Observation(latent=pb.Tensor(shape=list(shape), data=[value] * n))


def plan_id(latent_plan: pb.Tensor, actions) -> str:
    """convert::plan_id: sha256 over the bundle hash, the latent shape and values, the actions."""
    h = hashlib.sha256(BUNDLE_HASH.encode())
    for s in latent_plan.shape:
        h.update(struct.pack("<q", s))
    for v in latent_plan.data:
        h.update(struct.pack("<f", v))
    for a in actions:
        h.update(struct.pack("<Q", len(a.values)))
        for v in a.values:
            h.update(struct.pack("<f", v))
    return h.digest()[:16].hex()


def png(width: int, height: int, rgb: bytes | None = None) -> bytes:
    """A minimal RGB8 PNG (zeros unless `rgb`), compressed as hard as zlib goes."""
    rgb = rgb if rgb is not None else bytes(width * height * 3)
    rows = b"".join(b"\x00" + rgb[y * width * 3 : (y + 1) * width * 3] for y in range(height))

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows, 9)) + chunk(b"IEND", b"")


def plan_requests():
    example = lambda name: open(os.path.join(ROOT, "examples", name), "rb").read()  # noqa: E731
    start, goal = example("start.png"), example("goal.png")
    yield "cold_images", pb.PlanRequest(
        start=pb.Observation(encoded_image=start), goal=pb.Observation(encoded_image=goal), request_id="seed-1"
    )
    yield "cold_latents_options", pb.PlanRequest(
        start=latent(0.0),
        goal=latent(1.0),
        options=pb.PlanOptions(
            factors=3, sampling_steps=50, guidance_weight=0.5, progress_every=5, seed=7, preview_every=10, safety_profile="cell"
        ),
        current_pose=[0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0, 1.0],
    )
    yield "raw_images", pb.PlanRequest(
        start=pb.Observation(raw_image=pb.RawImage(width=8, height=8, rgb8=bytes(192))),
        goal=pb.Observation(raw_image=pb.RawImage(width=64, height=64, rgb8=bytes(range(256)) * 48)),
    )
    latent_plan = pb.Tensor(shape=[15, 4, 4, 4], data=[0.25] * (15 * 64))
    actions = [pb.Action(index=k, values=[0.1] * 8) for k in range(14)]
    replan = pb.ReplanContext(
        previous=pb.PreviousPlan(plan_id=plan_id(latent_plan, actions), latent_plan=latent_plan, actions=actions),
        executed_actions=4,
        frozen_actions=3,
        warm_start_level=0.3,
    )
    yield "replan", pb.PlanRequest(
        start=latent(0.0),
        goal=latent(1.0),
        options=pb.PlanOptions(factors=2, sampling_steps=20),
        current_pose=[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0, 1.0],
        replan=replan,
    )
    yield "replan_clock", pb.PlanRequest(
        start=latent(0.0),
        goal=latent(1.0),
        options=pb.PlanOptions(factors=2, sampling_steps=20),
        replan=replan,
        clock=pb.ControllerClock(offset_ns=1_000_000_000, round_trip_ns=2_000_000, observation_time_ns=5_000_000_000),
    )


def images():
    for name in ("start.png", "goal.png"):
        yield name, open(os.path.join(ROOT, "examples", name), "rb").read()
    yield "wide.png", png(1 << 16, 1)
    yield "wide_16m.png", png(1 << 24, 1)  # 49 kB, at the default pixel limit (issue 15)
    yield "tall.png", png(1, 1 << 16)
    yield "square.png", png(64, 64, bytes(range(256)) * 48)
    try:
        from PIL import Image

        buf = io.BytesIO()
        Image.frombytes("RGB", (64, 64), bytes(range(256)) * 48).save(buf, "JPEG", quality=80)
        yield "square.jpg", buf.getvalue()
    except ImportError:
        pass
    # raw RGB8 (the image target's first byte 0): width, height as u16 LE, then the pixels
    yield "raw_8x8", b"\x00" + struct.pack("<HH", 8, 8) + bytes(192)


def manifests():
    for d in sorted(os.listdir(os.path.join(ROOT, "bundles"))):
        path = os.path.join(ROOT, "bundles", d, "bundle.toml")
        if os.path.exists(path):
            yield d + ".toml", open(path, "rb").read()
    yield "state_space.toml", b"""name = "state"

[tokenizer]
kind = "none"

[denoiser]
ema = "ema.jit"
clip_frames = 4
latent_shape = [6, 1, 1]
default_sampling_steps = 20

[denoiser.schedule]
kind = "cosine"
train_steps = 100

[inverse_dynamics]
model = "idm.jit"
action_min = [-1.0, -1.0]
action_max = [1.0, 1.0]
action_layout = ["x", "gripper"]
control_rate_hz = 20.0

[safety]
name = "tight"
policy = "reject"
max_translation_step_m = 0.02
gripper = [0.0, 1.0]
"""


def main() -> None:
    out = os.path.join(HERE, "seeds")
    for target, items in (
        ("plan_request", ((n, r.SerializeToString()) for n, r in plan_requests())),
        ("image", images()),
        ("manifest", manifests()),
    ):
        os.makedirs(os.path.join(out, target), exist_ok=True)
        for name, data in items:
            with open(os.path.join(out, target, name), "wb") as f:
                f.write(data)
        print(target, len(os.listdir(os.path.join(out, target))), "seeds")


if __name__ == "__main__":
    main()
