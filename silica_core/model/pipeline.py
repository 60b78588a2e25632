"""The SILICA single-step pipeline: one RGB image -> glass probability, mask and depth map.

The call is split into three stages so a server can run them on different threads:

1. :meth:`SilicaPipeline.prepare` (CPU, any thread): image -> :class:`PreparedImage`
   (resized, padded tensor plus what is needed to undo both);
2. :meth:`SilicaPipeline.forward` (the device worker): a batch of same-shaped prepared images ->
   raw maps, the single deterministic step;
3. :meth:`SilicaPipeline.finish` (CPU, any thread): raw maps -> :class:`Prediction` at input size.

``__call__`` runs all three for a list of images of any sizes, grouping equal processed shapes.
How each stage computes (resizing, padding, conditioning, prediction type, decoding) is the
checkpoint's :class:`~silica_core.model.profile.CheckpointProfile`, resolved once at load time.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from PIL import ExifTags, Image, ImageOps

from silica_core.model.checkpoint import DEFAULT_MODEL_DIR, check_modules, resolve_source, weight_variant
from silica_core.model.config import SilicaConfig
from silica_core.model.profile import CheckpointProfile, resolve_profile
from silica_protocol import jit
from silica_protocol.errors import InputError, ModelLoadError, SilicaError
from silica_protocol.maths.resize import enlarge
from silica_protocol.wire.codecs import pil_to_rgb_array

__all__ = ["SilicaPipeline", "SilicaOutput", "Prediction", "PreparedImage", "RawMaps", "DEFAULT_MODEL_DIR",
           "resolve_source", "check_load_args", "profile_from_config", "encode_prompts"]

log = logging.getLogger(__name__)

ImageLike = Union[np.ndarray, Image.Image]

#: How much larger than the model's processing size a JPEG is decoded, at least, when it may be decoded at a
#: reduced scale (:meth:`SilicaPipeline.draft_size`). At 1.25 the decoded picture changes the model's input
#: by at most 0.86 grey levels (mean absolute) on the shared frames, as the old margin of 2 already did, and the
#: masks by an IoU of 0.988 at worst: inside ``bench/accuracy.TOLERANCE``; at 1.0 two frames fall outside it
#: (``bench/jpeg_draft.py``, ``bench/results/jpeg_draft.json``).
DRAFT_MARGIN = 1.25


class ResourceExhaustedError(SilicaError):
    """The device ran out of memory even for a batch of one."""

    code = "resource_exhausted"


@dataclass
class PreparedImage:
    """A preprocessed image and what postprocessing needs to undo the preprocessing.

    Attributes:
        tensor: ``[3, Hp, Wp]`` float32 in [-1, 1] on the CPU, padded as the profile says.
        original_size: ``(H, W)`` of the input image.
        processed_size: ``(h, w)`` after resizing, before padding.
    """

    tensor: torch.Tensor
    original_size: tuple[int, int]
    processed_size: tuple[int, int]

    @property
    def padded_size(self) -> tuple[int, int]:
        return int(self.tensor.shape[1]), int(self.tensor.shape[2])

    @property
    def batch_key(self) -> tuple[int, int]:
        """Images with equal keys can share one forward batch."""
        return self.padded_size


@dataclass
class RawMaps:
    """Forward output for one image at decoded size, float32 in [0, 1]: ``glass`` (None for a
    depth-only model) and ``depth`` (the depth head's map: disparity or depth, as the profile says).

    ``glass_lo``: with the profile's ``glass_reduce == "minmax-max"`` (the release), ``glass`` is the decoded
    glass channels' maximum and ``glass_lo`` their minimum, per pixel: :meth:`SilicaPipeline.finish` min-max
    normalises over the pixels the output keeps."""

    glass: Optional[np.ndarray]
    depth: np.ndarray
    glass_lo: Optional[np.ndarray] = None

    @property
    def disparity(self) -> np.ndarray:  # the name before depth-only checkpoints were served
        return self.depth


@dataclass
class Prediction:
    """The model's output for one image, at the input resolution.

    Attributes:
        glass_prob: ``[H, W]`` float32 in [0, 1], the averaged decoded segmentation map (None when the
            checkpoint has no glass head).
        mask: ``[H, W]`` bool, ``glass_prob > mask_threshold`` (None without a glass head).
        depth_map: ``[H, W]`` float32 in [0, 1], the depth head's map exactly as the model predicts it.
        depth_kind: ``"disparity"`` (affine-invariant, larger = nearer) or ``"depth"`` (larger = farther).
    """

    glass_prob: Optional[np.ndarray]
    mask: Optional[np.ndarray]
    depth_map: np.ndarray
    depth_kind: str = "disparity"

    @property
    def disparity(self) -> Optional[np.ndarray]:
        """The depth map when the model predicts disparity, else None."""
        return self.depth_map if self.depth_kind == "disparity" else None


@dataclass
class SilicaOutput:
    """Outputs for a batch of images; lists are in input order (sizes may differ per image).

    Attributes:
        glass_prob: list of ``[H_i, W_i]`` float32 in [0, 1] (entries None without a glass head).
        mask: list of ``[H_i, W_i]`` bool (entries None without a glass head).
        depth_map: list of ``[H_i, W_i]`` float32 in [0, 1], as the model predicts it.
        depth_kind: ``"disparity"`` or ``"depth"``: what ``depth_map`` holds.
        disparity: ``depth_map`` for disparity models, else a list of None.
        timings: seconds spent in ``prepare``, ``forward`` and ``finish`` for the whole batch.
    """

    glass_prob: list
    mask: list
    depth_map: list[np.ndarray]
    depth_kind: str = "disparity"
    timings: dict = field(default_factory=dict)

    @property
    def disparity(self) -> list:
        return list(self.depth_map) if self.depth_kind == "disparity" else [None] * len(self.depth_map)

    def __len__(self) -> int:
        return len(self.depth_map)

    def __getitem__(self, i: int) -> Prediction:
        return Prediction(self.glass_prob[i], self.mask[i], self.depth_map[i], self.depth_kind)


def _is_oom(exc: BaseException) -> bool:
    if isinstance(exc, torch.cuda.OutOfMemoryError):
        return True
    return isinstance(exc, RuntimeError) and "out of memory" in str(exc).lower()


def to_rgb_array(image: ImageLike) -> np.ndarray:
    """uint8 ``[H, W, 3]`` from a PIL image (EXIF orientation applied, any mode) or an array
    (``[H, W]`` grey, ``[H, W, 1|3|4]``; uint8, or float in [0, 1])."""
    if isinstance(image, Image.Image):
        return pil_to_rgb_array(ImageOps.exif_transpose(image))
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3, 4):
        raise InputError(f"image array must be [H, W], [H, W, 1], [H, W, 3] or [H, W, 4], got {arr.shape}",
                         code="bad_image")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise InputError("image has zero size", code="bad_image")
    if arr.dtype != np.uint8:
        if arr.dtype.kind == "f":
            if not np.isfinite(arr).all():
                raise InputError("float image has NaN or infinite values", code="bad_image")
            arr = np.clip(arr * 255.0 + 0.5, 0, 255).astype(np.uint8)
        elif arr.dtype == np.uint16:
            arr = (arr >> 8).astype(np.uint8)
        elif arr.dtype.kind in "iub":
            arr = np.clip(arr, 0, 255).astype(np.uint8)
        else:
            raise InputError(f"unsupported image dtype {arr.dtype}", code="bad_image")
    if arr.shape[2] == 1:
        arr = np.repeat(arr, 3, axis=2)
    elif arr.shape[2] == 4:
        arr = arr[..., :3]
    return np.ascontiguousarray(arr)


def normalise_glass(glass_max: np.ndarray, glass_min: np.ndarray) -> np.ndarray:
    """The release's glass map from the per-pixel channel maximum and minimum of its decoded glass output
    (each channel in [0, 1]), at the size the output is kept at: the whole ``H x W x 3`` output min-max
    normalised when its range exceeds 0.1, then the channel maximum (min-max normalising is the same increasing
    map for every channel, so the maximum of the normalised channels is the normalised maximum, bit for bit).
    Nearest-exact enlargement keeps every pixel, so at the model's size (``at="model"``) the range is the same."""
    lo, hi = np.float32(glass_min.min()), np.float32(glass_max.max())
    if not hi - lo > np.float32(0.1):
        return glass_max
    out = np.subtract(glass_max, lo, dtype=np.float32)
    out /= hi - lo
    return out


def _resolve_device(device) -> torch.device:
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _resolve_dtype(dtype, device: torch.device) -> torch.dtype:
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype in (None, "auto"):
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.float32
    table = {"fp32": torch.float32, "float32": torch.float32, "fp16": torch.float16, "float16": torch.float16,
             "bf16": torch.bfloat16, "bfloat16": torch.bfloat16}
    if dtype not in table:
        raise InputError(f"dtype must be one of {sorted(table)} or 'auto', got {dtype!r}")
    return table[dtype]


def check_load_args(source: str | os.PathLike | None = None, device=None, dtype=None, family=None) -> None:
    """Fail fast, before any weights are read: the model source, its profile, the device and the dtype.

    Raises :class:`ModelLoadError` with a message that says what to fix.
    """
    path = resolve_source(source)
    resolve_profile(path, family=family, label=str(source or ""))
    dev = str(device or "auto").lower()
    if dev.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ModelLoadError(f"device {device!r} was asked for but CUDA is not available")
    elif dev not in ("auto", "cpu") and not dev.startswith(("mps", "xpu")):
        raise ModelLoadError(f"unknown device {device!r}; use cpu, cuda or cuda:N")
    try:
        _resolve_dtype(dtype, torch.device("cuda" if dev.startswith("cuda") else "cpu"))
    except InputError as exc:
        raise ModelLoadError(str(exc)) from exc


def profile_from_config(config: SilicaConfig) -> CheckpointProfile:
    """The ``silica``-family profile of a :class:`SilicaConfig` (what training writes as silica.json)."""
    from silica_core.model.profile import SWITCHERS

    positional = config.task_switcher == "positional"
    return CheckpointProfile(
        family="silica", name=config.name, description=config.description, depth_output=config.depth_output,
        timestep=config.timestep, conditioning="switcher" if positional else "prompt",
        prompts={"segmentation": "", "depth": ""} if positional else dict(config.prompts),
        switcher=dict(SWITCHERS["silica"]) if positional else None,
        processing_resolution=config.processing_resolution, pad_multiple=config.pad_multiple,
        mask_threshold=config.mask_threshold, sources={"family": "silica.json"}).check()


def encode_prompts(path: Path, profile: CheckpointProfile, dtype: torch.dtype = torch.float32
                   ) -> dict[str, torch.Tensor]:
    """Each task's text embedding ``[1, L, C]`` (equal L), computed once; the text encoder is freed.

    ``prompt_padding="max_length"`` pads to the tokenizer's 77 tokens as Stable Diffusion does;
    ``"none"`` keeps the unpadded tokens (2 for the empty prompt), as Marigold and Lotus do.
    """
    from transformers import CLIPTextModel, CLIPTokenizer

    check_modules(path)
    try:
        tokenizer = CLIPTokenizer.from_pretrained(path / "tokenizer")
        variant = weight_variant(path / "text_encoder")
        text_encoder = CLIPTextModel.from_pretrained(path / "text_encoder", torch_dtype=dtype, variant=variant).eval()
    except ModelLoadError:
        raise
    except Exception as exc:
        raise ModelLoadError(f"cannot load the text encoder / tokenizer from {path}: {exc}") from exc
    texts = [profile.prompts[t] for t in profile.tasks]
    if profile.prompt_padding == "max_length":
        ids = tokenizer(texts, padding="max_length", max_length=tokenizer.model_max_length, truncation=True,
                        return_tensors="pt").input_ids
    else:
        rows = [tokenizer(t, padding="do_not_pad", max_length=tokenizer.model_max_length, truncation=True,
                          return_tensors="pt").input_ids for t in texts]
        if len({r.shape[1] for r in rows}) != 1:
            raise ModelLoadError("unpadded prompts of different token lengths cannot share one U-Net batch")
        ids = torch.cat(rows)
    with torch.no_grad():
        emb = text_encoder(ids)[0]  # [T, L, C]
    del text_encoder
    return {t: emb[i:i + 1].clone() for i, t in enumerate(profile.tasks)}


class SilicaPipeline:
    """Single-step glass segmentation + depth on diffusers' U-Net and VAE, as the checkpoint's
    profile says.

    Build with :meth:`from_pretrained`. Holds the VAE, the U-Net and each task's constant
    conditioning; the text encoder is used once at load time and then freed.
    """

    def __init__(self, unet, vae, conditions: dict[str, torch.Tensor], profile: CheckpointProfile | SilicaConfig, *,
                 device: torch.device, dtype: torch.dtype, source: str = ""):
        if isinstance(profile, SilicaConfig):  # training's in-memory pipelines
            profile = profile_from_config(profile)
        self.unet = unet
        self.vae = vae
        self.device = device
        self.dtype = dtype
        self.source = source
        #: torch's threads for the model: :meth:`forward` sets its thread to this count (see :meth:`init_cpu_thread`),
        #: so a caller who wants another count sets this attribute (``torch.set_num_threads`` alone lasts until
        #: the next forward)
        self.torch_threads = torch.get_num_threads()
        self.vae_scale = 2 ** (len(vae.config.block_out_channels) - 1)
        self.scaling_factor = float(getattr(vae.config, "scaling_factor", 1.0) or 1.0)
        self.latent_channels = int(vae.config.latent_channels)
        self.unet_in_channels = int(unet.config.in_channels)
        if self.unet_in_channels not in (self.latent_channels, 2 * self.latent_channels):
            raise ModelLoadError(f"unet in_channels={self.unet_in_channels} fits neither the latent "
                                 f"({self.latent_channels}) nor latent+condition ({2 * self.latent_channels})")
        self.uses_class_labels = unet.config.class_embed_type is not None
        if self.uses_class_labels and unet.config.class_embed_type != "projection":
            raise ModelLoadError(f"unsupported class_embed_type {unet.config.class_embed_type!r} (projection only)")
        if self.uses_class_labels != profile.uses_switcher:
            raise ModelLoadError(f"the U-Net's class_embed_type={unet.config.class_embed_type!r} contradicts the "
                                 f"profile's conditioning {profile.conditioning!r}")
        self.profile = profile
        # [1, L, C] each; equal L so all tasks run as one batched U-Net call
        self.conditions = {t: conditions[t].to(device=device, dtype=dtype) for t in profile.tasks}
        self.switch_labels = None
        if profile.uses_switcher:
            sw = torch.tensor([profile.switcher[t] for t in profile.tasks], dtype=torch.float32)
            self.switch_labels = torch.cat([torch.sin(sw), torch.cos(sw)], dim=-1).to(device=device, dtype=dtype)

    # --- the profile under its older name, and the per-task conditionings

    @property
    def config(self) -> CheckpointProfile:
        return self.profile

    @config.setter
    def config(self, value: CheckpointProfile) -> None:
        self.profile = value.check()

    @property
    def tasks(self) -> tuple[str, ...]:
        return self.profile.tasks

    @property
    def has_mask(self) -> bool:
        return self.profile.has_mask

    @property
    def depth_kind(self) -> str:
        return self.profile.depth_output

    @property
    def seg_embedding(self) -> Optional[torch.Tensor]:
        return self.conditions.get("segmentation")

    @property
    def depth_embedding(self) -> torch.Tensor:
        return self.conditions["depth"]

    # ------------------------------------------------------------------------------------------
    # loading

    @classmethod
    def from_pretrained(cls, source: str | os.PathLike | None = None, device=None, dtype=None, *,
                        family: Optional[str] = None, variant: Optional[str] = None,
                        processing_resolution: Optional[int] = None) -> "SilicaPipeline":
        """Load a checkpoint: ``None`` = embedded default, a local directory, or a hub id.

        Args:
            family: force the checkpoint family (``silica``, ``lotus-d``, ``marigold``) instead of
                reading it from ``silica.json`` / the checkpoint's files.
            variant: weight variant (``"fp16"``); found by itself when only variant files exist.
            processing_resolution: override the checkpoint's default long edge (0 = native).
        """
        from diffusers import AutoencoderKL, UNet2DConditionModel

        path = resolve_source(source)
        dev = _resolve_device(device)
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ModelLoadError("device 'cuda' was asked for but CUDA is not available")
        dt = _resolve_dtype(dtype, dev)
        profile = resolve_profile(path, family=family, label=str(source or ""),
                                  overrides={"processing_resolution": processing_resolution})
        check_modules(path)
        try:
            unet = UNet2DConditionModel.from_pretrained(path / "unet", torch_dtype=dt,
                                                        variant=weight_variant(path / "unet", variant))
            vae = AutoencoderKL.from_pretrained(path / "vae", torch_dtype=dt,
                                                variant=weight_variant(path / "vae", variant))
        except ModelLoadError:
            raise
        except Exception as exc:
            raise ModelLoadError(f"cannot load the U-Net / VAE from {path}: {exc}") from exc
        conditions = encode_prompts(path, profile, dt)
        unet.eval().requires_grad_(False)
        vae.eval().requires_grad_(False)
        unet.to(device=dev)
        vae.to(device=dev)
        if dev.type == "cuda":
            unet.to(memory_format=torch.channels_last)
            vae.to(memory_format=torch.channels_last)
        label = "default" if path == DEFAULT_MODEL_DIR else str(source)
        return cls(unet, vae, conditions, profile, device=dev, dtype=dt, source=label)

    # ------------------------------------------------------------------------------------------
    # 1. prepare

    def processed_size(self, height: int, width: int, resolution: Optional[int] = None) -> tuple[int, int]:
        """``(h, w)`` the image is resized to: long edge = processing_resolution (0 = native)."""
        return self.profile.processed_size(height, width, resolution)

    def padded_size(self, height: int, width: int, resolution: Optional[int] = None) -> tuple[int, int]:
        return self.profile.padded_size(height, width, resolution)

    def prepare(self, image: ImageLike, *, processing_resolution: Optional[int] = None,
                original_size: Optional[tuple[int, int]] = None) -> PreparedImage:
        """Image -> resized, padded ``[3, Hp, Wp]`` tensor in [-1, 1] (CPU, thread-safe).

        ``processing_resolution`` overrides the checkpoint's long edge for this image (0 = native);
        images of different resolutions get different batch keys. ``original_size``: the ``(H, W)`` of the
        image the outputs are for, when ``image`` is a smaller decode of it (a JPEG decoded at a reduced
        scale, :meth:`draft_size`); sizes are computed from it and the maps come back at it.
        """
        if processing_resolution is not None and int(processing_resolution) < 0:
            raise InputError("processing_resolution must be >= 0", code="bad_request")
        p = self.profile
        # a decoded RGB picture (EXIF orientation applied, as the service's decoder leaves it) is resized as it
        # is: no array in between
        pil = p.resize_input == "pil-bilinear" and isinstance(image, Image.Image) and image.mode == "RGB" and \
            image.getexif().get(ExifTags.Base.Orientation, 1) == 1
        rgb = image if pil else to_rgb_array(image)  # [H, W, 3] uint8
        size = (image.height, image.width) if pil else rgb.shape[:2]
        H, W = size if original_size is None else (int(original_size[0]), int(original_size[1]))
        h, w = self.processed_size(H, W, processing_resolution)
        Hp, Wp = self.padded_size(H, W, processing_resolution)
        if p.resize_input == "pil-bilinear":
            if (h, w) != size:
                rgb = np.asarray((image if pil else Image.fromarray(rgb)).resize((w, h), Image.BILINEAR,
                                                                                 reducing_gap=None))
            elif pil:
                rgb = np.asarray(image)
            if (Hp, Wp) != (h, w):
                rgb = np.pad(rgb, ((0, Hp - h), (0, Wp - w), (0, 0)), mode="edge")
            # numpy, not torch: the same correctly rounded float32 ops, and no OpenMP region on a service thread
            # (a torch op this size starts one, whose idle worker then spins for milliseconds on a core the
            # model needs)
            t = np.empty((3, Hp, Wp), np.float32)
            np.divide(np.moveaxis(rgb, 2, 0), np.float32(127.5), out=t)
            np.subtract(t, np.float32(1.0), out=t)
            return PreparedImage(torch.from_numpy(t), (H, W), (h, w))
        # float resizing, as diffusers' Marigold image processor and Lotus do it
        t = torch.from_numpy(np.require(rgb, requirements=["C", "W"])).permute(2, 0, 1)[None].float()  # [1, 3, H, W]
        t = t / 127.5 - 1.0 if p.normalize == "div127.5" else (t / 255.0) * 2.0 - 1.0
        if (p.processing_resolution if processing_resolution is None else processing_resolution) or \
                (h, w) != rgb.shape[:2]:
            t = F.interpolate(t, (h, w), mode="bilinear", antialias=True)
        if (Hp, Wp) != (h, w):
            t = F.pad(t, (0, Wp - w, 0, Hp - h), mode="replicate")
        return PreparedImage(t[0].contiguous(), (H, W), (h, w))

    def draft_size(self, height: int, width: int, margin: float = DRAFT_MARGIN) -> tuple[int, int]:
        """The smallest ``(h, w)`` a ``height x width`` image may be decoded at for this model: ``margin``
        times the processing size (the final resize then still averages ``margin``-fold), never more than
        the image itself. A JPEG decoder's reduced-scale decoding (1/2, 1/4, 1/8) stays at or above it."""
        if not margin >= 1.0:
            raise InputError(f"the draft margin must be at least 1, got {margin}", code="bad_parameter")
        h, w = self.processed_size(height, width)
        return min(height, math.ceil(h * margin)), min(width, math.ceil(w * margin))

    # ------------------------------------------------------------------------------------------
    # 2. forward

    def _to_latent(self, out: torch.Tensor) -> torch.Tensor:
        """The U-Net's output (the noisy latent being zero) -> the latent to decode (see the profile)."""
        kx, ke, cx, ce = self.profile.latent_coefficients()
        if (kx, ke, cx, ce) == (1.0, 0.0, 1.0, 0.0):
            return out
        x0 = out * kx
        if self.profile.clip_sample is not None:
            r = self.profile.clip_sample
            x0 = x0.clamp(-r, r)
            a = float(self.profile.alpha_t)
            eps = x0 * (-(a ** 0.5) / (1.0 - a) ** 0.5)
        else:
            eps = out * ke
        return x0 if ce == 0.0 and cx == 1.0 else cx * x0 + ce * eps

    @property
    def planes(self) -> int:
        """Maps per image that :meth:`_forward_tensor` returns: one per task, plus the glass channels' minimum
        for ``glass_reduce == "minmax-max"``."""
        return len(self.profile.tasks) + (self.profile.glass_reduce == "minmax-max")

    def reduce_decoded(self, img: torch.Tensor) -> torch.Tensor:
        """The VAE's decoded images ``[T*N, 3, Hd, Wd]`` (task-major) -> the maps ``[P*N, Hd, Wd]`` float32 in
        [0, 1], plane-major (:attr:`planes`): each task's channel mean (``decode_reduce``), or for the release's
        glass head the channels' maximum, then after the depth map their minimum (``glass_reduce``)."""
        p = self.profile
        if p.decode_reduce == "mean-clamp":  # Marigold: channel mean, then clamp
            return (img.mean(dim=1).clamp(-1.0, 1.0).float() + 1.0) / 2.0
        if p.glass_reduce == "mean":
            return img.float().clamp_(-1.0, 1.0).mean(dim=1).add_(1.0).mul_(0.5)
        v = img.float().clamp_(-1.0, 1.0).add_(1.0).mul_(0.5)  # [2N, 3, Hd, Wd]: (x / 2 + 0.5).clamp(0, 1) per channel
        n = v.shape[0] // 2
        glass, depth = v[:n], v[n:]
        return torch.cat([glass.amax(dim=1), depth.mean(dim=1), glass.amin(dim=1)])  # [3N, Hd, Wd]

    @torch.inference_mode()
    def _forward_tensor(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, 3, Hp, Wp]`` in [-1, 1] -> ``[P*N, Hd, Wd]`` float32 in [0, 1], plane-major (for the
        two-task model: N glass, then N depth; :meth:`reduce_decoded`)."""
        n = x.shape[0]
        k = len(self.profile.tasks)
        x = x.to(self.device, dtype=self.dtype, non_blocking=True)
        if self.device.type == "cuda":
            x = x.contiguous(memory_format=torch.channels_last)
        # encode once, deterministically
        z = self.vae.encode(x).latent_dist.mode() * self.scaling_factor  # [N, 4, h, w]
        z = torch.cat([z] * k, dim=0)  # [kN, 4, h, w]: one copy per task
        if self.unet_in_channels == 2 * self.latent_channels:  # Marigold-style input: zero prediction latent
            z = torch.cat([z, torch.zeros_like(z)], dim=1)  # [kN, 8, h, w]
        cond = torch.cat([self.conditions[t].expand(n, -1, -1) for t in self.profile.tasks])  # [kN, L, C]
        t = torch.full((k * n,), self.profile.timestep, device=self.device, dtype=torch.long)
        labels = None
        if self.switch_labels is not None:
            labels = torch.cat([self.switch_labels[i:i + 1].expand(n, -1) for i in range(k)])  # [kN, 4]
        pred = self.unet(z, t, encoder_hidden_states=cond, class_labels=labels, return_dict=False)[0]
        img = self.vae.decode(self._to_latent(pred) / self.scaling_factor, return_dict=False)[0]  # [kN, 3, Hd, Wd]
        return self.reduce_decoded(img).cpu()

    def forward(self, batch: Sequence[PreparedImage], *, split_on_oom: bool = True) -> list[RawMaps]:
        """Run the single step on prepared images of one ``batch_key``; splits the batch on OOM."""
        if not batch:
            return []
        keys = {p.batch_key for p in batch}
        if len(keys) != 1:
            raise InputError(f"one forward batch needs one padded size, got {sorted(keys)}")
        if torch.get_num_threads() != self.torch_threads:  # a thread started after a CPU thread set its own to 1
            torch.set_num_threads(self.torch_threads)
        try:
            maps = self._forward_tensor(torch.stack([p.tensor for p in batch]))
        except Exception as exc:
            if not (split_on_oom and _is_oom(exc)):
                raise
            if self.device.type == "cuda":
                torch.cuda.empty_cache()
            if len(batch) == 1:
                raise ResourceExhaustedError("out of device memory on a batch of one") from exc
            half = len(batch) // 2
            log.warning("out of memory on a batch of %d; retrying as %d + %d", len(batch), half, len(batch) - half)
            return self.forward(batch[:half]) + self.forward(batch[half:])
        n = len(batch)
        arr = maps.numpy()
        if self.planes == 3:  # the release's glass head: channel maximum, depth, channel minimum
            return [RawMaps(arr[i], arr[n + i], arr[2 * n + i]) for i in range(n)]
        if self.profile.has_mask:
            return [RawMaps(arr[i], arr[n + i]) for i in range(n)]
        return [RawMaps(None, arr[i]) for i in range(n)]

    # ------------------------------------------------------------------------------------------
    # 3. finish

    def init_cpu_thread(self) -> None:
        """Set up a thread that runs :meth:`prepare` and :meth:`finish` beside the model (the service's CPU
        pool calls it in each of its threads): torch kernels there run on that thread alone.

        A torch kernel on a frame-sized tensor opens an OpenMP region, and its idle workers then spin for
        milliseconds on the cores the model's own threads need (the Marigold and Lotus-D layouts' float resize:
        16 ms of process CPU with two threads for 8.6 ms of work); the per-frame work is parallel across frames
        already. torch keeps the setting per thread (its OpenMP and MKL counts); it also becomes the default
        of threads started later, so :meth:`forward` sets its own thread back to :attr:`torch_threads`."""
        torch.set_num_threads(1)

    def _unpad(self, maps: torch.Tensor, prepared: PreparedImage) -> torch.Tensor:
        if self.profile.pad_mode == "none":  # nothing to unpad: the whole decoded map is resized (Lotus)
            return maps
        h, w = prepared.processed_size
        return maps[:, :, :h, :w]

    @property
    def map_resize(self) -> str:
        """How :meth:`finish` enlarges a map to the input size (``silica_protocol.maths.resize.enlarge``'s mode)."""
        return "nearest-exact" if self.profile.resize_output == "nearest-exact" else "bilinear"

    def _resize_back(self, maps: torch.Tensor, prepared: PreparedImage) -> torch.Tensor:
        """``[1, C, h, w]`` unpadded maps (:meth:`_unpad`) -> ``[1, C, H, W]`` at the input size, as the profile
        says."""
        p = self.profile
        H, W = prepared.original_size
        if p.resize_output == "nearest-exact":
            return F.interpolate(maps, size=(H, W), mode="nearest-exact")
        if p.resize_output == "bilinear":  # Marigold: always, without antialias
            return F.interpolate(maps, size=(H, W), mode="bilinear", antialias=False)
        h, w = maps.shape[-2:]
        if (h, w) == (H, W):
            return maps
        return F.interpolate(maps, size=(H, W), mode="bilinear", align_corners=False, antialias=(H < h or W < w))

    def finish(self, prepared: PreparedImage, raw: RawMaps, *, at: str = "input",
               mask_threshold: Optional[float] = None) -> Prediction:
        """Unpad and resize raw maps back to the input size (CPU, thread-safe).

        ``at="model"``: the maps at the model's resolution (unpadded, not resized) when that is no larger
        than the input; ``silica_protocol.maths.resize.enlarge(maps, input size, self.map_resize)``, then the
        clamp and the mask threshold, gives what ``at="input"`` gives (within 1e-5).
        ``mask_threshold``: glass where ``glass_prob > mask_threshold``, in (0, 1); None = the checkpoint's
        (:attr:`CheckpointProfile.mask_threshold`)."""
        threshold = self.resolve_mask_threshold(mask_threshold)
        planes = [raw.depth] if raw.glass is None else [raw.glass, raw.depth]
        if raw.glass_lo is not None:
            planes.append(raw.glass_lo)
        maps = torch.from_numpy(np.stack(planes))[None]
        small = self._unpad(maps, prepared)
        H, W = prepared.original_size
        enlarging = small.shape[-2] <= H and small.shape[-1] <= W
        if at == "model" and enlarging:
            both = np.clip(small[0].numpy(), 0.0, 1.0)
        elif enlarging and small.dtype == torch.float32 and (jit.AVAILABLE or self.map_resize == "nearest-exact"):
            # torch's values without a torch kernel on a service thread (silica_protocol.maths.resize): bilinear by
            # the compiled pass, at a quarter of torch's CPU; nearest-exact by numpy's indexing
            both = enlarge(small[0].numpy(), (H, W), self.map_resize)
            np.clip(both, 0.0, 1.0, out=both)
        else:
            both = self._resize_back(small, prepared)[0].clamp_(0.0, 1.0).numpy()
        if raw.glass is None:
            return Prediction(None, None, np.ascontiguousarray(both[0], dtype=np.float32), self.depth_kind)
        depth = np.ascontiguousarray(both[1], dtype=np.float32)
        glass = np.ascontiguousarray(both[0], dtype=np.float32)
        if raw.glass_lo is not None:
            glass = normalise_glass(glass, both[2])
        return Prediction(glass, glass > threshold, depth, self.depth_kind)

    def resolve_mask_threshold(self, requested: Optional[float] = None) -> float:
        """The threshold a mask is cut at: ``requested`` (checked to lie in (0, 1)), else the checkpoint's."""
        if requested is None:
            return float(self.profile.mask_threshold)
        t = float(requested)
        if not 0.0 < t < 1.0:
            raise InputError(f"mask_threshold must lie in (0, 1), got {requested!r}", code="bad_parameter")
        return t

    # ------------------------------------------------------------------------------------------

    def __call__(self, images: ImageLike | Iterable[ImageLike], *, batch_size: int = 8,
                 processing_resolution: Optional[int] = None) -> SilicaOutput:
        """Predict for one image or a list of images of any sizes (input order kept).

        ``processing_resolution`` overrides the checkpoint's long edge for this call (0 = native).
        """
        if isinstance(images, (np.ndarray, Image.Image)):
            images = [images]
        images = list(images)
        if not images:
            raise InputError("no images given")
        if batch_size < 1:
            raise InputError("batch_size must be >= 1")
        t0 = time.perf_counter()
        prepared = [self.prepare(im, processing_resolution=processing_resolution) for im in images]
        t1 = time.perf_counter()
        groups: dict[tuple[int, int], list[int]] = {}
        for i, p in enumerate(prepared):
            groups.setdefault(p.batch_key, []).append(i)
        raw: list[RawMaps | None] = [None] * len(prepared)
        for idx in groups.values():
            for s in range(0, len(idx), batch_size):
                chunk = idx[s:s + batch_size]
                for i, r in zip(chunk, self.forward([prepared[i] for i in chunk])):
                    raw[i] = r
        t2 = time.perf_counter()
        preds = [self.finish(p, r) for p, r in zip(prepared, raw)]  # type: ignore[arg-type]
        t3 = time.perf_counter()
        return SilicaOutput([p.glass_prob for p in preds], [p.mask for p in preds], [p.depth_map for p in preds],
                            self.depth_kind, {"prepare_s": t1 - t0, "forward_s": t2 - t1, "finish_s": t3 - t2})

    def info(self) -> dict:
        """Model facts for ``/v1/info`` and logs."""
        return {
            "name": self.profile.name,
            "family": self.profile.family,
            "layout": self.profile.layout,
            "tasks": list(self.profile.tasks),
            "depth_kind": self.profile.depth_output,
            "source": self.source,
            "device": str(self.device),
            "dtype": str(self.dtype).replace("torch.", ""),
            "processing_resolution": self.profile.processing_resolution,
            "pad_multiple": self.profile.pad_multiple if self.profile.pad_mode != "none" else 1,
            "mask_threshold": self.profile.mask_threshold if self.profile.has_mask else None,
            "map_resize": self.map_resize,  # how maps at the model's size are enlarged (resolution=model)
            "task_switcher": self.profile.task_switcher,
            "prediction_type": self.profile.prediction_type,
            "timestep": self.profile.timestep,
            "unet_parameters": sum(p.numel() for p in self.unet.parameters()),
            "vae_parameters": sum(p.numel() for p in self.vae.parameters()),
        }
