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


def write_bundle(out_dir: str, enc, dec, online, ema, idm, cfg, info: dict, name: str = "demo-cell", default_steps: int = 100) -> dict:
    """Export all modules to out_dir and write bundle.toml; returns the file hashes."""
    paths = {k: os.path.join(out_dir, v) for k, v in FILES.items()}
    save_script(enc, paths["encoder"])
    save_script(dec, paths["decoder"])
    save_script(ema, paths["ema"])
    save_script(online, paths["online"])
    save_script(idm, paths["idm"])
    hashes = {k: sha256_file(p) for k, p in paths.items()}

    c, h, w = cfg.latent_shape
    manifest = (
        f'name = "{name}"\n'
        'version = "1"\n\n'
        + _table(
            "tokenizer",
            {
                "kind": "cosmos",
                "encoder": FILES["encoder"],
                "decoder": FILES["decoder"],
                "input_height": world.IMAGE_SIZE,
                "input_width": world.IMAGE_SIZE,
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
                "action_min": [float(x) for x in world.ACTION_MIN],
                "action_max": [float(x) for x in world.ACTION_MAX],
                "action_layout": list(world.ACTION_LAYOUT),
                "control_rate_hz": float(world.CONTROL_RATE_HZ),
                "precision": "float32",
            },
        )
        + "\n"
        + _table(
            "training",
            {
                "producer": "python -m cvp_train.build_bundle (training/)",
                "torch_version": torch.__version__.split("+")[0],
                "data_seed": int(cfg.data_seed),
                "train_seed": int(cfg.train_seed),
                "world": {
                    "image_size": world.IMAGE_SIZE,
                    "start_poses": [float(x) for x in world.START_NOMINAL.reshape(-1)],
                    "goal_poses": [float(x) for x in world.GOAL_NOMINAL.reshape(-1)],
                    "pose_radius": world.POSE_RADIUS,
                    "ind_pairs": "start_i -> goal_i",
                },
                "config": {k: v for k, v in dataclasses.asdict(cfg).items()},
                "metrics": {k: float(v) for k, v in info.items()},
                "sha256": {k: hashes[k] for k in FILES},
            },
        )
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
