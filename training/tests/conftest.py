import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory):
    """A random-weight bundle with the demo bundle's exact interfaces (no training)."""
    from cvp_train import export, train
    from cvp_train.models import ClipDiT, Decoder, Encoder, InverseDynamics

    torch.manual_seed(0)
    cfg = train.smoke_config()
    cfg.clip_frames = 4
    enc, dec = Encoder(cfg.latent_channels, 8), Decoder(cfg.latent_channels, 8)
    online = ClipDiT(cfg.latent_shape, cfg.clip_frames, 16, 1, 2, cfg.train_steps)
    ema = ClipDiT(cfg.latent_shape, cfg.clip_frames, 16, 1, 2, cfg.train_steps)
    # non-zero output layers so that the denoiser depends on its input
    for m in (online, ema):
        for p in m.parameters():
            with torch.no_grad():
                p.add_(0.05 * torch.randn_like(p))
    idm = InverseDynamics(16 * 4, 8, 16)
    out = str(tmp_path_factory.mktemp("bundle"))
    export.write_bundle(out, enc, dec, online, ema, idm, cfg, {"note": 0.0}, name="tiny", default_steps=10)
    return out
