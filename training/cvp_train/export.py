"""Export trained modules to TorchScript files and write the bundle manifest (docs/bundle-format.md)."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import zipfile

import torch

from . import world

FILES = {
    "encoder": "tokenizer/encoder.jit",
    "decoder": "tokenizer/decoder.jit",
    "ema": "denoiser/ema.jit",
    "online": "denoiser/online.jit",
    "idm": "idm.jit",
}


def _deterministic_zip(src: bytes) -> bytes:
    """Rewrite a TorchScript zip with fixed member order and timestamps (and no random ids)."""
    zin = zipfile.ZipFile(io.BytesIO(src))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename.endswith("/.data/serialization_id"):
                data = b"0" * len(data)
            zi = zipfile.ZipInfo(info.filename, date_time=(1980, 1, 1, 0, 0, 0))
            zi.compress_type = zipfile.ZIP_STORED
            zi.external_attr = 0o644 << 16
            zout.writestr(zi, data)
    return out.getvalue()


def save_script(module: torch.nn.Module, path: str) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    sm = torch.jit.script(module.eval())
    buf = io.BytesIO()
    torch.jit.save(sm, buf)
    data = _deterministic_zip(buf.getvalue())
    with open(path, "wb") as f:
        f.write(data)
    torch.jit.load(path)  # must still load


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        h.update(f.read())
    return h.hexdigest()


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        r = repr(float(v))
        return r if ("." in r or "e" in r or "inf" in r or "nan" in r) else r + ".0"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v)} to TOML")


def _table(name: str, d: dict) -> str:
    lines = [f"[{name}]"]
    for k, v in d.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines) + "\n"
    for k, v in d.items():
        if isinstance(v, dict):
            out += "\n" + _table(f"{name}.{k}", v)
    return out


# TrainConfig fields added after the demo bundle was built: written to [training.config] only when
# they differ from their defaults, so that rebuilding the demo bundle gives the same manifest bytes.
_OMIT_IF_DEFAULT = {"image_size": 64, "tok_fg_threshold": 0.02, "approach_fraction": 0.0, "approach_radius": 0.10,
                    "recovery_fraction": 0.0, "grasp_offset_fraction": 0.0, "grasp_offset_sigma": 0.015}


def config_table(cfg) -> dict:
    return {k: v for k, v in dataclasses.asdict(cfg).items() if not (k in _OMIT_IF_DEFAULT and v == _OMIT_IF_DEFAULT[k])}


def copy_file(src: str, dst: str) -> None:
    os.makedirs(os.path.dirname(dst) or ".", exist_ok=True)
    with open(src, "rb") as f:
        data = f.read()
    with open(dst, "wb") as f:
        f.write(data)
    torch.jit.load(dst)  # must load


KEEP_OUT_MARGIN_M = 0.005  # the demo profile's keep-out clearance beyond the gripper's radius


def demo_safety_table() -> str:
    """The demo cell's safety profile, the `[safety]` table of its bundle (docs/operations.md,
    "Action safety gate"); its numbers are the world's."""
    edge = world.BORDER - world.EE_RADIUS
    sides = lambda x0, y0: ("left" if x0 < 0 else "right") + (" wall, y > 0" if y0 > 0 else " wall, y < 0")
    walls = "".join(f'  {{ name = "{sides(x0, y0)}", min = [{x0:.3f}, {y0:.3f}, 0.0], max = [{x1:.3f}, {y1:.3f}, 0.3] }},\n'
                    for x0, y0, x1, y1 in world.WALLS)
    return f"""
# The demo cell's safety profile (docs/operations.md, "Action safety gate"): the default profile
# of a server on this bundle. Rotation limits are the defaults (half the Panda's).
[safety]
name = "demo-cell"
policy = "clip"
# the gripper's centre collides with the table rim beyond |x|, |y| = {world.BORDER} - {world.EE_RADIUS} m (world.py)
workspace = {{ min = [-{edge:.2f}, -{edge:.2f}, 0.0], max = [{edge:.2f}, {edge:.2f}, 0.3] }}
# the simulated controller moves at most {world.MAX_STEP * 100:.0f} cm per 0.1 s frame (world.MAX_STEP)
max_translation_step_m = {world.MAX_STEP:.2f}
max_linear_velocity_m_s = {world.MAX_STEP * world.CONTROL_RATE_HZ:.1f}
# from rest to the full {world.MAX_STEP * 100:.0f} cm step in one frame; a reversal at speed breaks it
max_linear_acceleration_m_s2 = {world.MAX_STEP * world.CONTROL_RATE_HZ ** 2:.1f}
gripper = [0.0, 1.0]
max_start_distance_m = 0.05
# the walls (world.WALLS, from the table to the workspace's top): the gripper's {world.EE_RADIUS * 100:.0f} cm collision
# radius and {KEEP_OUT_MARGIN_M * 1000:.0f} mm for tracking error
keep_out_clearance_m = {world.EE_RADIUS + KEEP_OUT_MARGIN_M:.3f}
keep_out = [
{walls}]
"""


def write_bundle(
    out_dir: str,
    enc,
    dec,
    online,
    ema,
    idm,
    cfg,
    info: dict,
    name: str = "demo-cell",
    default_steps: int = 100,
    *,
    tokenizer_files: tuple[str, str] | None = None,
    action_min=None,
    action_max=None,
    control_rate_hz: float | None = None,
    producer: str = "python -m cvp_train.build_bundle (training/)",
    provenance: dict | None = None,
    config: dict | None = None,
    safety: str | None = None,
) -> dict:
    """Export all modules to out_dir and write bundle.toml; returns the file hashes.

    Defaults describe the demo bundle. For other data: tokenizer_files = (encoder.jit, decoder.jit)
    copies an external Cosmos-interface tokenizer instead of scripting enc/dec; action_min/max and
    control_rate_hz come from the dataset; provenance replaces the demo's data_seed/world entries
    of [training] (e.g. the LeRobot dataset and pose mapping); config replaces [training.config];
    safety (TOML text of a `[safety]` table, e.g. demo_safety_table()) is the cell's profile.
    """
    paths = {k: os.path.join(out_dir, v) for k, v in FILES.items()}
    if tokenizer_files is not None:
        copy_file(tokenizer_files[0], paths["encoder"])
        copy_file(tokenizer_files[1], paths["decoder"])
    else:
        save_script(enc, paths["encoder"])
        save_script(dec, paths["decoder"])
    save_script(ema, paths["ema"])
    save_script(online, paths["online"])
    save_script(idm, paths["idm"])
    hashes = {k: sha256_file(p) for k, p in paths.items()}

    c, h, w = cfg.latent_shape
    training = {"producer": producer, "torch_version": torch.__version__.split("+")[0]}
    if provenance is None:
        training.update(
            {
                "data_seed": int(cfg.data_seed),
                "train_seed": int(cfg.train_seed),
                "world": {
                    "image_size": world.IMAGE_SIZE,
                    "start_poses": [float(x) for x in world.START_NOMINAL.reshape(-1)],
                    "goal_poses": [float(x) for x in world.GOAL_NOMINAL.reshape(-1)],
                    "pose_radius": world.POSE_RADIUS,
                    "ind_pairs": "start_i -> goal_i",
                },
            }
        )
    else:
        training["train_seed"] = int(cfg.train_seed)
        training.update(provenance)
    training.update({"config": config_table(cfg) if config is None else config, "metrics": {k: float(v) for k, v in info.items()}, "sha256": {k: hashes[k] for k in FILES}})
    amin = world.ACTION_MIN if action_min is None else action_min
    amax = world.ACTION_MAX if action_max is None else action_max
    manifest = (
        f'name = "{name}"\n'
        'version = "1"\n\n'
        + _table(
            "tokenizer",
            {
                "kind": "cosmos",
                "encoder": FILES["encoder"],
                "decoder": FILES["decoder"],
                "input_height": int(cfg.image_size),
                "input_width": int(cfg.image_size),
                "latent_scale": float(cfg.latent_scale),
                "precision": "float32",
            },
        )
        + "\n"
        + _table(
            "denoiser",
            {
                "ema": FILES["ema"],
                "online": FILES["online"],
                "clip_frames": int(cfg.clip_frames),
                "latent_shape": [c, h, w],
                "default_sampling_steps": int(default_steps),
                "precision": "float32",
                "schedule": {"kind": "cosine", "train_steps": int(cfg.train_steps)},
            },
        )
        + "\n"
        + _table(
            "inverse_dynamics",
            {
                "model": FILES["idm"],
                "action_min": [float(x) for x in amin],
                "action_max": [float(x) for x in amax],
                "action_layout": list(world.ACTION_LAYOUT),
                "control_rate_hz": float(world.CONTROL_RATE_HZ if control_rate_hz is None else control_rate_hz),
                "precision": "float32",
            },
        )
        + "\n"
        + _table("training", training)
        + (safety or "")
    )
    with open(os.path.join(out_dir, "bundle.toml"), "w") as f:
        f.write(manifest)
    return hashes


def bundle_hash(bundle_dir: str) -> str:
    """bundle_hash as defined in docs/bundle-format.md."""
    import tomllib

    mpath = os.path.join(bundle_dir, "bundle.toml")
    with open(mpath, "rb") as f:
        mbytes = f.read()
    m = tomllib.loads(mbytes.decode())
    h = hashlib.sha256(mbytes)
    refs = []
    if m.get("tokenizer", {}).get("kind", "none") != "none":
        refs += [m["tokenizer"]["encoder"], m["tokenizer"]["decoder"]]
    refs.append(m["denoiser"]["ema"])
    if "online" in m["denoiser"]:
        refs.append(m["denoiser"]["online"])
    refs.append(m["inverse_dynamics"]["model"])
    for r in refs:
        h.update(r.encode())
        h.update(b"\0")
        with open(os.path.join(bundle_dir, r), "rb") as f:
            h.update(f.read())
    return h.hexdigest()
