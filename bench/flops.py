"""FLOPs of SILICA's single step, counted with ``torch.utils.flop_counter.FlopCounterMode`` on
meta-device copies of the U-Net and VAE (no memory, no compute: about a second even for Stable
Diffusion 2 sizes). Used by ``bench/gpu.py`` (``import flops``: this folder is on ``sys.path`` when a
script in it runs)."""

from __future__ import annotations

import torch


def meta_modules(unet, vae):
    """Meta-device copies (same class and config, no storage) of a U-Net and a VAE."""
    with torch.device("meta"):
        return type(unet).from_config(unet.config), type(vae).from_config(vae.config)


def count_flops_modules(unet, vae, batch: int, height: int, width: int, *, embed_len: int = 77,
                        unet_in_channels: int | None = None) -> dict:
    """FLOPs of one step (``batch`` images of ``height x width``, both tasks) per stage.

    ``unet`` / ``vae`` should be meta-device modules (see :func:`meta_modules`); attention counts
    as the matrix products ``scaled_dot_product_attention`` decomposes into there (4 * L^2 * d per
    head). Returns ``{"vae_encode", "unet", "vae_decode", "total"}`` in FLOPs (multiply-add = 2).
    """
    from torch.utils.flop_counter import FlopCounterMode

    dev = next(unet.parameters()).device
    latent = int(vae.config.latent_channels)
    in_ch = int(unet_in_channels or unet.config.in_channels)
    cross = unet.config.cross_attention_dim
    cross = int(cross[0] if isinstance(cross, (list, tuple)) else cross)
    n2 = 2 * batch
    out = {}
    with torch.inference_mode():
        x = torch.empty(batch, 3, height, width, device=dev)
        with FlopCounterMode(display=False) as fc:
            z = vae.encode(x).latent_dist.mode()
        out["vae_encode"] = int(fc.get_total_flops())
        z = torch.empty(n2, in_ch, z.shape[2], z.shape[3], device=dev)
        cond = torch.empty(n2, embed_len, cross, device=dev)
        t = torch.full((n2,), 999, device=dev, dtype=torch.long)
        labels = None
        if unet.config.class_embed_type is not None:
            labels = torch.empty(n2, int(unet.config.projection_class_embeddings_input_dim or 4), device=dev)
        with FlopCounterMode(display=False) as fc:
            pred = unet(z, t, encoder_hidden_states=cond, class_labels=labels, return_dict=False)[0]
        out["unet"] = int(fc.get_total_flops())
        with FlopCounterMode(display=False) as fc:
            vae.decode(pred[:, :latent], return_dict=False)
        out["vae_decode"] = int(fc.get_total_flops())
    out["total"] = out["vae_encode"] + out["unet"] + out["vae_decode"]
    return out


def count_flops(pipe, batch: int, height: int, width: int) -> dict:
    """FLOPs of ``pipe``'s single step on ``batch`` padded images of ``height x width`` (meta device:
    no memory and no compute, whatever device the pipe is on)."""
    unet, vae = meta_modules(pipe.unet, pipe.vae)
    return count_flops_modules(unet, vae, batch, height, width, embed_len=int(pipe.seg_embedding.shape[1]),
                               unet_in_channels=pipe.unet_in_channels)
