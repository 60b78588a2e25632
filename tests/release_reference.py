"""The paper authors' release (public GitHub ``rtarun1/Silica``), restated step by step from its published
behaviour (the table in docs/models.md), not from its code: the independent reference the conformance tests
(``tests/core/test_conformance.py``) and the service's release test hold this project's answers to."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

# The steps:
#
# 1. ``rgb = uint8 / 127.5 - 1`` as ``[1, 3, H, W]``, repeated into a batch of 2;
# 2. long edge to the processing resolution (0 = native): ``f = min(R / W, R / H)``, each side ``int()``,
#    bilinear with antialiasing on the float tensor; no padding;
# 3. prompts ["predict glass segmentation", "predict depth map"], tokenised with padding to max_length (77),
#    the text encoder's output ``[0]``;
# 4. ``vae.encode(x).latent_dist.sample() * scaling_factor``: **the one allowed difference**, this project
#    takes ``mode()`` (deterministic);
# 5. ``class_labels = cat(sin(v), cos(v))`` with ``v = [[1, 0], [0, 1]]`` (segmentation, depth); the U-Net at
#    t = 999; its output decoded as the clean latent, whatever ``scheduler/`` holds;
# 6. ``vae.decode(pred / scaling_factor)``, ``(x / 2 + 0.5).clamp(0, 1)`` per channel, HWC;
# 7. back to the input size, nearest-exact;
# 8. mask: min-max normalise the whole H x W x 3 glass output when ``max - min > 0.1``, channel max, ``> 0.5``;
#    depth: the channel mean (disparity);
# 9. fit: lstsq of ``[pred, 1]`` against ``1 / D`` over sensor > 1e-3 m, prediction > 1e-3, outside the mask;
#    aligned disparity clipped at >= 1e-3, inverted; fused = sensor with every mask pixel replaced.

RELEASE_PROMPTS = ["predict glass segmentation", "predict depth map"]


def release_reference(path, image: np.ndarray, resolution: int, threshold: float = 0.5):
    """``(glass_gray, mask, depth)`` at the input size, float32, as the release computes them (mode latent)."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextModel, CLIPTokenizer

    unet = UNet2DConditionModel.from_pretrained(path / "unet", torch_dtype=torch.float32).eval()
    vae = AutoencoderKL.from_pretrained(path / "vae", torch_dtype=torch.float32).eval()
    tok = CLIPTokenizer.from_pretrained(path / "tokenizer")
    text = CLIPTextModel.from_pretrained(path / "text_encoder", torch_dtype=torch.float32).eval()
    with torch.no_grad():
        rgb = torch.tensor(image).permute(2, 0, 1)[None].float() / 127.5 - 1  # 1
        H, W = rgb.shape[-2:]
        x = rgb.repeat(2, 1, 1, 1)
        if resolution > 0:  # 2
            f = min(resolution / W, resolution / H)
            x = F.interpolate(x, (int(H * f), int(W * f)), mode="bilinear", antialias=True)
        ids = tok(RELEASE_PROMPTS, padding="max_length", max_length=tok.model_max_length, truncation=True,
                  return_tensors="pt").input_ids  # 3
        assert ids.shape == (2, 77)
        emb = text(ids)[0]
        sf = vae.config.scaling_factor
        latents = vae.encode(x).latent_dist.mode() * sf  # 4 (the release: .sample())
        v = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
        task_emb = torch.cat([torch.sin(v), torch.cos(v)], dim=-1)  # 5
        pred = unet(latents, torch.tensor(999), encoder_hidden_states=emb, class_labels=task_emb,
                    return_dict=False)[0]
        img = vae.decode(pred / sf, return_dict=False)[0]  # 6
        img = (img / 2 + 0.5).clamp(0, 1)
        img = F.interpolate(img, (H, W), mode="nearest-exact")  # 7
        seg, dep = img[0].permute(1, 2, 0).numpy(), img[1].permute(1, 2, 0).numpy()
    p_min, p_max = seg.min(), seg.max()  # 8
    if p_max - p_min > 0.1:
        seg = (seg - p_min) / (p_max - p_min)
    gray = np.max(seg, axis=-1)
    return gray, gray > threshold, dep.mean(axis=-1)


def release_fusion(depth: np.ndarray, mask: np.ndarray, sensor_m: np.ndarray):
    """Step 9: ``(fused, scale, aligned_disparity)`` as the release's ``infer.py`` computes them."""
    valid = (sensor_m > 1e-3) & (depth > 1e-3) & ~mask
    disparity = np.zeros_like(sensor_m)
    disparity[sensor_m > 0] = 1.0 / sensor_m[sensor_m > 0]
    A = np.concatenate([depth[valid].reshape(-1, 1), np.ones((int(valid.sum()), 1), depth.dtype)], axis=-1)
    (scale,), (shift,) = np.linalg.lstsq(A, disparity[valid].reshape(-1, 1), rcond=None)[0]
    aligned_disp = np.clip(depth * scale + shift, 1e-3, None)
    aligned = np.zeros_like(aligned_disp)
    aligned[aligned_disp > 0] = 1.0 / aligned_disp[aligned_disp > 0]
    fused = sensor_m.copy()
    fused[mask] = aligned[mask]
    return fused, float(scale), depth * scale + shift
