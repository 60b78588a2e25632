"""The SILICA single-step joint pipeline: one RGB image -> glass probability, mask and disparity.

The call is split into three stages so a server can run them on different threads:

1. :meth:`SilicaPipeline.prepare` (CPU, any thread): image -> :class:`PreparedImage`
   (resized, edge-padded tensor plus what is needed to undo both);
2. :meth:`SilicaPipeline.forward` (the device worker): a batch of same-shaped prepared images ->
   raw ``[N, Hp, Wp]`` glass and disparity maps, the paper's single deterministic step;
3. :meth:`SilicaPipeline.finish` (CPU, any thread): raw maps -> :class:`Prediction` at input size.

``__call__`` runs all three for a list of images of any sizes, grouping equal processed shapes.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageOps

from .codecs import pil_to_rgb_array
from .config import SilicaConfig
from .errors import InputError, ModelLoadError, SilicaError

log = logging.getLogger(__name__)

ImageLike = Union[np.ndarray, Image.Image]

#: The embedded default checkpoint shipped inside the package.
DEFAULT_MODEL_DIR = Path(__file__).parent / "weights" / "default"

#: The positional task switcher vectors (paper eq. 3, as GeoWizard / Lotus): one-hot, then sin/cos.
_SWITCH_SEG = (0.0, 1.0)
_SWITCH_DEPTH = (1.0, 0.0)


class ResourceExhaustedError(SilicaError):
    """The device ran out of memory even for a batch of one."""

    code = "resource_exhausted"


@dataclass
class PreparedImage:
    """A preprocessed image and what postprocessing needs to undo the preprocessing.

    Attributes:
        tensor: ``[3, Hp, Wp]`` float32 in [-1, 1] on the CPU, edge-padded.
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
    """Forward output for one image at padded processing size: ``[Hp, Wp]`` float32 in [0, 1]."""

    glass: np.ndarray
    disparity: np.ndarray


@dataclass
class Prediction:
    """SILICA's output for one image, at the input resolution.

    Attributes:
        glass_prob: ``[H, W]`` float32 in [0, 1], the averaged decoded segmentation map.
        mask: ``[H, W]`` bool, ``glass_prob > mask_threshold``.
        disparity: ``[H, W]`` float32 in [0, 1], affine-invariant disparity (larger = nearer).
    """

    glass_prob: np.ndarray
    mask: np.ndarray
    disparity: np.ndarray


@dataclass
class SilicaOutput:
    """Outputs for a batch of images; lists are in input order (sizes may differ per image).

    Attributes:
        glass_prob: list of ``[H_i, W_i]`` float32 in [0, 1].
        mask: list of ``[H_i, W_i]`` bool.
        disparity: list of ``[H_i, W_i]`` float32 in [0, 1], affine-invariant disparity.
        timings: seconds spent in ``prepare``, ``forward`` and ``finish`` for the whole batch.
    """

    glass_prob: list[np.ndarray]
    mask: list[np.ndarray]
    disparity: list[np.ndarray]
    timings: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.mask)

    def __getitem__(self, i: int) -> Prediction:
        return Prediction(self.glass_prob[i], self.mask[i], self.disparity[i])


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


def resolve_source(source: str | os.PathLike | None) -> Path:
    """A local checkpoint directory for ``source`` (None = embedded default, path, or hub id)."""
    if source is None or str(source) in ("", "default"):
        if not (DEFAULT_MODEL_DIR / "unet").is_dir():
            raise ModelLoadError(f"the embedded default model is missing from {DEFAULT_MODEL_DIR}; "
                                 "reinstall the package or build it with `silica build-default`")
        return DEFAULT_MODEL_DIR
    path = Path(source).expanduser()
    if path.exists():
        if not path.is_dir():
            raise ModelLoadError(f"model path {path} is not a directory")
        missing = [d for d in ("unet", "vae") if not (path / d).is_dir()]
        if missing:
            raise ModelLoadError(f"{path} is not a diffusers-layout checkpoint: missing {', '.join(missing)}/")
        return path
    text = str(source)
    if text.startswith((".", "/", "~")) or text.count("/") != 1:
        raise ModelLoadError(f"model path {text!r} does not exist (and is not a hub id 'owner/name')")
    try:
        from huggingface_hub import snapshot_download
    except ImportError as exc:  # pragma: no cover
        raise ModelLoadError("huggingface_hub is needed to load a hub id") from exc
    try:  # cached copy first: no network needed
        return Path(snapshot_download(text, local_files_only=True))
    except Exception:
        pass
    os.environ.setdefault("HF_HUB_ETAG_TIMEOUT", "5")
    os.environ.setdefault("HF_HUB_DOWNLOAD_TIMEOUT", "10")
    try:
        return Path(snapshot_download(text, allow_patterns=["*.json", "*.txt", "*.safetensors", "*.model"]))
    except Exception as exc:
        raise ModelLoadError(
            f"cannot fetch {text!r} from the Hugging Face hub ({type(exc).__name__}: {exc}). "
            "Download the checkpoint elsewhere and pass its local directory instead, e.g. "
            "`silica serve --model /models/silica` or SILICA_MODEL=/models/silica") from exc


def check_load_args(source: str | os.PathLike | None = None, device=None, dtype=None) -> None:
    """Fail fast, before any weights are read: the model source, the device and the dtype.

    Raises :class:`ModelLoadError` with a message that says what to fix.
    """
    resolve_source(source)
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


class SilicaPipeline:
    """Single-step joint glass segmentation + disparity, on diffusers' U-Net and VAE.

    Build with :meth:`from_pretrained`. Holds the VAE, the U-Net and the two constant task
    conditionings; the text encoder is used once at load time and then freed.
    """

    def __init__(self, unet, vae, seg_embedding: torch.Tensor, depth_embedding: torch.Tensor,
                 config: SilicaConfig, *, device: torch.device, dtype: torch.dtype, source: str = ""):
        self.unet = unet
        self.vae = vae
        self.config = config
        self.device = device
        self.dtype = dtype
        self.source = source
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
        # [1, L, C] each; equal L so both tasks run as one batched U-Net call
        self.seg_embedding = seg_embedding.to(device=device, dtype=dtype)
        self.depth_embedding = depth_embedding.to(device=device, dtype=dtype)
        switch = torch.tensor([_SWITCH_SEG, _SWITCH_DEPTH], dtype=torch.float32)
        self.switch_labels = torch.cat([torch.sin(switch), torch.cos(switch)], dim=-1).to(device=device, dtype=dtype)

    # ------------------------------------------------------------------------------------------
    # loading

    @classmethod
    def from_pretrained(cls, source: str | os.PathLike | None = None, device=None, dtype=None) -> "SilicaPipeline":
        """Load a checkpoint: ``None`` = embedded default, a local directory, or a hub id."""
        from diffusers import AutoencoderKL, UNet2DConditionModel

        path = resolve_source(source)
        dev = _resolve_device(device)
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ModelLoadError("device 'cuda' was asked for but CUDA is not available")
        dt = _resolve_dtype(dtype, dev)
        config = SilicaConfig.load(path / "silica.json")
        try:
            unet = UNet2DConditionModel.from_pretrained(path / "unet", torch_dtype=dt)
            vae = AutoencoderKL.from_pretrained(path / "vae", torch_dtype=dt)
        except Exception as exc:
            raise ModelLoadError(f"cannot load the U-Net / VAE from {path}: {exc}") from exc
        seg_emb, depth_emb = cls._task_embeddings(path, config)
        unet.eval().requires_grad_(False)
        vae.eval().requires_grad_(False)
        unet.to(device=dev)
        vae.to(device=dev)
        if dev.type == "cuda":
            unet.to(memory_format=torch.channels_last)
            vae.to(memory_format=torch.channels_last)
        label = "default" if path == DEFAULT_MODEL_DIR else str(source)
        return cls(unet, vae, seg_emb, depth_emb, config, device=dev, dtype=dt, source=label)

    @staticmethod
    def _task_embeddings(path: Path, config: SilicaConfig) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode both prompts once (``[1, L, C]`` each) and drop the text encoder."""
        from transformers import CLIPTextModel, CLIPTokenizer

        try:
            tokenizer = CLIPTokenizer.from_pretrained(path / "tokenizer")
            text_encoder = CLIPTextModel.from_pretrained(path / "text_encoder").eval()
        except Exception as exc:
            raise ModelLoadError(f"cannot load the text encoder / tokenizer from {path}: {exc}") from exc
        if config.task_switcher == "positional":  # eq. 3: the switcher carries the task; text is empty
            prompts = ["", ""]
        else:
            prompts = [config.prompts["segmentation"], config.prompts["depth"]]
        ids = tokenizer(prompts, padding="max_length", max_length=tokenizer.model_max_length,
                        truncation=True, return_tensors="pt").input_ids
        with torch.no_grad():
            emb = text_encoder(ids)[0].float()  # [2, L, C]
        del text_encoder
        return emb[0:1].clone(), emb[1:2].clone()

    # ------------------------------------------------------------------------------------------
    # 1. prepare

    def processed_size(self, height: int, width: int) -> tuple[int, int]:
        """``(h, w)`` the image is resized to: long edge = processing_resolution (0 = native)."""
        res = self.config.processing_resolution
        if res <= 0:
            return height, width
        scale = res / max(height, width)
        return max(1, round(height * scale)), max(1, round(width * scale))

    def padded_size(self, height: int, width: int) -> tuple[int, int]:
        h, w = self.processed_size(height, width)
        m = self.config.pad_multiple
        return math.ceil(h / m) * m, math.ceil(w / m) * m

    def prepare(self, image: ImageLike) -> PreparedImage:
        """Image -> resized, edge-padded ``[3, Hp, Wp]`` tensor in [-1, 1] (CPU, thread-safe)."""
        rgb = to_rgb_array(image)  # [H, W, 3] uint8
        H, W = rgb.shape[:2]
        h, w = self.processed_size(H, W)
        if (h, w) != (H, W):
            rgb = np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR, reducing_gap=None))
        Hp, Wp = self.padded_size(H, W)
        if (Hp, Wp) != (h, w):
            rgb = np.pad(rgb, ((0, Hp - h), (0, Wp - w), (0, 0)), mode="edge")
        t = torch.from_numpy(np.require(rgb, requirements=["C", "W"])).permute(2, 0, 1).float().div_(127.5).sub_(1.0)
        return PreparedImage(t, (H, W), (h, w))

    # ------------------------------------------------------------------------------------------
    # 2. forward

    @torch.inference_mode()
    def _forward_tensor(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, 3, Hp, Wp]`` in [-1, 1] -> ``[2N, Hp, Wp]`` float32 in [0, 1] (N glass, then N depth)."""
        n = x.shape[0]
        x = x.to(self.device, dtype=self.dtype, non_blocking=True)
        if self.device.type == "cuda":
            x = x.contiguous(memory_format=torch.channels_last)
        # encode once, deterministically
        z = self.vae.encode(x).latent_dist.mode() * self.scaling_factor  # [N, 4, h, w]
        z = torch.cat([z, z], dim=0)  # [2N, 4, h, w]: glass task, then depth task
        if self.unet_in_channels == 2 * self.latent_channels:  # Marigold-style input: no noise latent
            z = torch.cat([z, torch.zeros_like(z)], dim=1)  # [2N, 8, h, w]
        cond = torch.cat([self.seg_embedding.expand(n, -1, -1), self.depth_embedding.expand(n, -1, -1)])  # [2N, L, C]
        t = torch.full((2 * n,), self.config.timestep, device=self.device, dtype=torch.long)
        labels = None
        if self.uses_class_labels:
            labels = torch.cat([self.switch_labels[0:1].expand(n, -1), self.switch_labels[1:2].expand(n, -1)])  # [2N, 4]
        pred = self.unet(z, t, encoder_hidden_states=cond, class_labels=labels, return_dict=False)[0]  # [2N, 4, h, w]
        img = self.vae.decode(pred / self.scaling_factor, return_dict=False)[0]  # [2N, 3, Hp, Wp]
        maps = img.float().clamp_(-1.0, 1.0).mean(dim=1).add_(1.0).mul_(0.5)  # [2N, Hp, Wp] in [0, 1]
        return maps.cpu()

    def forward(self, batch: Sequence[PreparedImage], *, split_on_oom: bool = True) -> list[RawMaps]:
        """Run the single step on prepared images of one ``batch_key``; splits the batch on OOM."""
        if not batch:
            return []
        keys = {p.batch_key for p in batch}
        if len(keys) != 1:
            raise InputError(f"one forward batch needs one padded size, got {sorted(keys)}")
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
        return [RawMaps(arr[i], arr[n + i]) for i in range(n)]

    # ------------------------------------------------------------------------------------------
    # 3. finish

    def finish(self, prepared: PreparedImage, raw: RawMaps) -> Prediction:
        """Unpad and resize raw maps back to the input size (CPU, thread-safe)."""
        h, w = prepared.processed_size
        H, W = prepared.original_size
        both = torch.from_numpy(np.stack([raw.glass[:h, :w], raw.disparity[:h, :w]]))[None]  # [1, 2, h, w]
        if (h, w) != (H, W):
            both = F.interpolate(both, size=(H, W), mode="bilinear", align_corners=False,
                                 antialias=(H < h or W < w))
        both = both[0].clamp_(0.0, 1.0).numpy()
        glass = np.ascontiguousarray(both[0], dtype=np.float32)
        disp = np.ascontiguousarray(both[1], dtype=np.float32)
        return Prediction(glass, glass > self.config.mask_threshold, disp)

    # ------------------------------------------------------------------------------------------

    def __call__(self, images: ImageLike | Iterable[ImageLike], *, batch_size: int = 8) -> SilicaOutput:
        """Predict for one image or a list of images of any sizes (input order kept)."""
        if isinstance(images, (np.ndarray, Image.Image)):
            images = [images]
        images = list(images)
        if not images:
            raise InputError("no images given")
        if batch_size < 1:
            raise InputError("batch_size must be >= 1")
        t0 = time.perf_counter()
        prepared = [self.prepare(im) for im in images]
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
        return SilicaOutput([p.glass_prob for p in preds], [p.mask for p in preds], [p.disparity for p in preds],
                            {"prepare_s": t1 - t0, "forward_s": t2 - t1, "finish_s": t3 - t2})

    def info(self) -> dict:
        """Model facts for ``/v1/info`` and logs."""
        return {
            "name": self.config.name,
            "source": self.source,
            "device": str(self.device),
            "dtype": str(self.dtype).replace("torch.", ""),
            "processing_resolution": self.config.processing_resolution,
            "pad_multiple": self.config.pad_multiple,
            "mask_threshold": self.config.mask_threshold,
            "task_switcher": self.config.task_switcher,
            "timestep": self.config.timestep,
            "unet_parameters": sum(p.numel() for p in self.unet.parameters()),
            "vae_parameters": sum(p.numel() for p in self.vae.parameters()),
        }
