"""Checkpoint profiles: every convention a single-step checkpoint family computes with, resolved once
at load time and written down, never guessed.

Three families are served (measured against each family's own code; see the README's "Loading real
weights", docs/models.md and ``tests/core/model/test_conformance.py``):

- ``silica``: the paper's method (section III): CLIP prompts as Stable Diffusion encodes them (padded to 77
  tokens), the U-Net's output at t = T decoded as the clean latent, glass segmentation and disparity from one
  U-Net call of batch 2N. Two layouts: this project's (a folder with ``silica.json``) and the paper authors'
  release (``silica-release``: a diffusers pipeline folder whose ``model_index.json`` names ``SILICA``, public
  GitHub ``rtarun1/Silica``), which also feeds a sin/cos task switcher as ``class_labels``, resizes as Lotus-D,
  does not pad, and cuts the mask from the min-max normalised channel maximum of the glass output.
- ``lotus-d``: Lotus-D (its ``pipeline.py`` / ``infer.py``): depth only, the empty prompt unpadded
  (2 tokens), ``class_labels`` = cat(sin, cos) of the one-hot [1, 0] (the depth switch; [0, 1] is RGB
  reconstruction), x0 at t = 999, no padding, the whole decoded map resized back with nearest-exact.
- ``marigold``: diffusers' ``MarigoldDepthPipeline`` run with one step from zero latents: the empty
  prompt unpadded, a zero second latent, one DDIM step with the scheduler's ``prediction_type``,
  replicate padding to a multiple of 8, channel mean then clamp, bilinear back without antialias.

Lotus-G and multi-step Marigold start from noise and take many steps; they are refused with a message
that says so. Where the checkpoint's files contradict each other, or a setting contradicts the U-Net,
loading fails with a message naming the file.

Sources, lowest first: the family's defaults, the checkpoint's own files (``model_index.json``,
``scheduler/scheduler_config.json``, ``unet/config.json``, ``vae/config.json``), ``silica.json``, then
the caller's explicit arguments. :attr:`CheckpointProfile.sources` says where each field came from.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Optional

from silica_core.model.config import DEPTH_PROMPT, SEGMENTATION_PROMPT
from silica_protocol.errors import ModelLoadError

FAMILIES = ("silica", "lotus-d", "marigold")
#: whose folder layout (and so whose conventions) a checkpoint has: the family's own, or, for ``silica``,
#: this project's (``silica.json``) or the paper authors' release (``model_index.json`` ``_class_name: SILICA``)
LAYOUTS = ("silica", "silica-release", "lotus-d", "marigold")
TASKS = ("segmentation", "depth")
#: ``model_index.json`` ``_class_name`` of the paper authors' release (``rtarun1/Silica``, ``src/silica_core/model.py``)
RELEASE_CLASS = "SILICA"
#: the hub ids the release names: ``infer.sh`` / ``config/params.yaml``, and its ROS node's default
RELEASE_HUB_IDS = ("silica-mirage/silica-v1-0", "rtarun1/silica-v1-0")

#: The positional switcher's one-hot vectors, before the sin/cos encoding (paper eq. 3).
#: ``silica``: this project's own mapping. ``lotus-d``: [1, 0] is the depth (dense prediction) switch;
#: Lotus' [0, 1] is RGB reconstruction, which is why a Lotus-D checkpoint has no segmentation task.
#: ``silica-release``: the release's ``infer.py`` / ROS node: [1, 0] segmentation and [0, 1] depth, always beside
#: the two text prompts.
SWITCHERS: dict[str, dict[str, tuple[float, float]]] = {
    "silica": {"segmentation": (0.0, 1.0), "depth": (1.0, 0.0)},
    "silica-release": {"segmentation": (1.0, 0.0), "depth": (0.0, 1.0)},
    "lotus-d": {"depth": (1.0, 0.0)},
}

#: Allowed values of the enumerated fields.
CHOICES: dict[str, tuple[str, ...]] = {
    "family": FAMILIES,
    "layout": LAYOUTS,
    "depth_output": ("disparity", "depth"),
    "prediction_type": ("sample", "v_prediction", "epsilon"),
    "conditioning": ("prompt", "switcher", "prompt+switcher"),
    "prompt_padding": ("max_length", "none"),
    "second_latent": ("none", "zeros"),
    "vae_latent": ("mode",),
    "normalize": ("div127.5", "div255x2"),
    "size_rounding": ("round", "floor", "trunc"),
    "resize_input": ("pil-bilinear", "bilinear-antialias"),
    "pad_mode": ("edge", "none"),
    "decode_reduce": ("clamp-mean", "mean-clamp"),
    "glass_reduce": ("mean", "minmax-max"),
    "fit_select": ("valid", "release"),
    "resize_output": ("bilinear-aa-down", "bilinear", "nearest-exact"),
    "step": ("x0", "ddim"),
}


@dataclass(frozen=True)
class CheckpointProfile:
    """How one checkpoint is run, field by field (see the module docstring for the families).

    Attributes:
        family: ``silica``, ``lotus-d`` or ``marigold``.
        layout: whose folder layout and conventions: ``silica`` (this project's ``silica.json``),
            ``silica-release`` (the paper authors' release), ``lotus-d`` or ``marigold``.
        tasks: the heads the model has, in forward order: ``("segmentation", "depth")`` or ``("depth",)``.
        depth_output: what the depth head predicts in [0, 1]: ``disparity`` (larger = nearer) or ``depth``.
        prediction_type: what the U-Net outputs: ``sample`` (x0), ``v_prediction`` or ``epsilon``.
        step: ``x0`` (the converted clean latent is decoded) or ``ddim`` (one deterministic DDIM step
            from the zero latent, as diffusers' scheduler computes it; equals x0 when the final
            alpha is 1).
        timestep: the fixed U-Net timestep.
        conditioning: ``prompt`` (a text embedding per task), ``switcher`` (``class_labels``) or
            ``prompt+switcher`` (both: the release's text prompts and its sin/cos switcher).
        prompts: the prompt text per task.
        prompt_padding: ``max_length`` (77 tokens, as Stable Diffusion) or ``none`` (unpadded).
        switcher: task -> one-hot before sin/cos, when the conditioning has a switcher.
        second_latent: ``zeros`` when the U-Net takes the image latent plus a (zero) prediction latent.
        vae_latent: ``mode`` (the deterministic mean of the latent distribution).
        normalize: uint8 -> [-1, 1] as ``x / 127.5 - 1`` or ``(x / 255) * 2 - 1``.
        processing_resolution: long edge the input is resized to (0 = native size).
        size_rounding: the resized size: ``round``, ``floor`` (``h * res // max(h, w)``) or ``trunc``
            (``int(h * min(res / w, res / h))``).
        resize_input: ``pil-bilinear`` (Pillow on uint8) or ``bilinear-antialias`` (torch on float).
        pad_multiple: processed images are padded to a multiple of this (``pad_mode == "edge"``).
        pad_mode: ``edge`` (replicate) or ``none`` (the decoded map is resized whole).
        decode_reduce: ``clamp-mean`` (clamp each channel to [-1, 1], then average) or ``mean-clamp``.
        glass_reduce: how the glass map comes from the decoded channels: ``mean`` (as the depth map, the
            paper's III-D) or ``minmax-max`` (the release: each channel clamped to [0, 1], min-max normalised
            over the whole H x W x 3 output at input size when its range exceeds 0.1, then the channel maximum).
        fit_select: which pixels the metric fit may use (outside the mask): ``valid`` (every sensor reading
            > 0 with a finite prediction) or ``release`` (sensor > 1e-3 m and prediction > 1e-3, as the
            release's ``infer.py`` and ROS node select them).
        resize_output: ``bilinear-aa-down`` (bilinear, antialias when shrinking), ``bilinear`` (no
            antialias) or ``nearest-exact``.
        mask_threshold: glass where ``glass_prob > mask_threshold``.
        alpha_t, alpha_prev: the scheduler's cumulative alphas at ``timestep`` and after the one step
            (``step == "ddim"``); ``clip_sample``: the x0 clip range, or None.
        sources: field -> where its value came from.
    """

    family: str = "silica"
    layout: str = "silica"
    name: str = "silica"
    description: str = ""
    tasks: tuple[str, ...] = TASKS
    depth_output: str = "disparity"
    prediction_type: str = "sample"
    step: str = "x0"
    timestep: int = 999
    conditioning: str = "prompt"
    prompts: dict = field(default_factory=lambda: {"segmentation": SEGMENTATION_PROMPT, "depth": DEPTH_PROMPT})
    prompt_padding: str = "max_length"
    switcher: Optional[dict] = None
    second_latent: str = "none"
    vae_latent: str = "mode"
    normalize: str = "div127.5"
    processing_resolution: int = 768
    size_rounding: str = "round"
    resize_input: str = "pil-bilinear"
    pad_multiple: int = 64
    pad_mode: str = "edge"
    decode_reduce: str = "clamp-mean"
    glass_reduce: str = "mean"
    resize_output: str = "bilinear-aa-down"
    mask_threshold: float = 0.5
    fit_select: str = "valid"
    alpha_t: Optional[float] = None
    alpha_prev: Optional[float] = None
    clip_sample: Optional[float] = None
    sources: dict = field(default_factory=dict, compare=False)

    # --- derived

    @property
    def task_switcher(self) -> str:
        """``clip``, ``positional`` or ``clip+positional`` (the ``silica.json`` name of :attr:`conditioning`)."""
        return {"switcher": "positional", "prompt+switcher": "clip+positional"}.get(self.conditioning, "clip")

    @property
    def uses_switcher(self) -> bool:
        """The U-Net takes the task switcher as ``class_labels``."""
        return self.conditioning in ("switcher", "prompt+switcher")

    @property
    def uses_prompts(self) -> bool:
        """Each task has its own (non-empty) text prompt."""
        return self.conditioning in ("prompt", "prompt+switcher")

    @property
    def has_mask(self) -> bool:
        return "segmentation" in self.tasks

    def processed_size(self, height: int, width: int, resolution: Optional[int] = None) -> tuple[int, int]:
        """``(h, w)`` an ``height x width`` image is resized to before padding."""
        res = self.processing_resolution if resolution is None else int(resolution)
        if res <= 0:
            return height, width
        if self.size_rounding == "floor":
            h, w = height * res // max(height, width), width * res // max(height, width)
        elif self.size_rounding == "trunc":
            f = min(res / width, res / height)
            h, w = int(height * f), int(width * f)
        else:
            scale = res / max(height, width)
            h, w = round(height * scale), round(width * scale)
        return max(1, h), max(1, w)

    def padded_size(self, height: int, width: int, resolution: Optional[int] = None) -> tuple[int, int]:
        h, w = self.processed_size(height, width, resolution)
        if self.pad_mode == "none":
            return h, w
        m = self.pad_multiple
        return math.ceil(h / m) * m, math.ceil(w / m) * m

    def latent_coefficients(self) -> tuple[float, float, float, float]:
        """``(x0_from_out, eps_from_out, c_x0, c_eps)``: with a zero noisy latent, the U-Net output
        ``o`` gives ``x0 = x0_from_out * o`` and ``eps = eps_from_out * o``; the latent decoded is
        ``c_x0 * x0 + c_eps * eps`` (DDIM with eta = 0; ``x0`` itself for ``step == "x0"``)."""
        if self.prediction_type == "sample" and self.step == "x0":
            return 1.0, 0.0, 1.0, 0.0
        a = float(self.alpha_t if self.alpha_t is not None else 0.0)
        if not 0.0 < a < 1.0:
            raise ModelLoadError(f"prediction_type {self.prediction_type!r} needs the scheduler's alpha at "
                                 f"t={self.timestep}; add scheduler/scheduler_config.json")
        sa, sb = math.sqrt(a), math.sqrt(1.0 - a)
        if self.prediction_type == "sample":
            x0, eps = 1.0, -sa / sb
        elif self.prediction_type == "v_prediction":
            x0, eps = -sb, sa
        else:  # epsilon
            x0, eps = -sb / sa, 1.0
        if self.step == "x0":
            return x0, eps, 1.0, 0.0
        ap = float(self.alpha_prev if self.alpha_prev is not None else 1.0)
        return x0, eps, math.sqrt(ap), math.sqrt(1.0 - ap)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["tasks"] = list(self.tasks)
        return d

    def check(self) -> "CheckpointProfile":
        """Validate the fields; returns self. Raises :class:`ModelLoadError`."""
        for name, allowed in CHOICES.items():
            value = getattr(self, name)
            if value not in allowed:
                raise ModelLoadError(f"{_where(self, name)}: {name} must be one of {', '.join(allowed)}, "
                                     f"got {value!r}")
        if not self.tasks or any(t not in TASKS for t in self.tasks) or "depth" not in self.tasks:
            raise ModelLoadError(f"tasks must be ('depth',) or ('segmentation', 'depth'), got {self.tasks!r}")
        if not 0.0 < float(self.mask_threshold) < 1.0:
            raise ModelLoadError(f"{_where(self, 'mask_threshold')}: mask_threshold must lie in (0, 1)")
        if int(self.processing_resolution) < 0:
            raise ModelLoadError(f"{_where(self, 'processing_resolution')}: processing_resolution must be >= 0")
        if int(self.pad_multiple) < 1:
            raise ModelLoadError(f"{_where(self, 'pad_multiple')}: pad_multiple must be >= 1")
        if not 0 <= int(self.timestep) < 10000:
            raise ModelLoadError(f"{_where(self, 'timestep')}: timestep out of range")
        if self.uses_prompts:
            missing = [t for t in self.tasks if t not in (self.prompts or {})]
            if missing:
                raise ModelLoadError(f"{_where(self, 'prompts')}: prompts needs an entry for {', '.join(missing)}")
        if self.uses_switcher:
            missing = [t for t in self.tasks if t not in (self.switcher or {})]
            if missing:
                raise ModelLoadError(f"the {self.family} switcher has no vector for {', '.join(missing)}")
        if self.glass_reduce == "minmax-max" and (self.decode_reduce != "clamp-mean" or
                                                  self.resize_output != "nearest-exact" or not self.has_mask):
            raise ModelLoadError(f"{_where(self, 'glass_reduce')}: glass_reduce 'minmax-max' (the release's) needs a "
                                 "glass head, decode_reduce 'clamp-mean' (each channel clamped first) and "
                                 "resize_output 'nearest-exact' (which keeps each pixel's channel extremes)")
        return self


def _where(profile: CheckpointProfile, name: str) -> str:
    return _src(profile.sources, name)


def _src(sources: dict, name: str) -> str:
    return sources.get(name, "profile")


# ----------------------------------------------------------------------------------------------
# the families' defaults

_MARIGOLD = dict(
    layout="marigold", tasks=("depth",), depth_output="depth", prediction_type="v_prediction", step="ddim", conditioning="prompt",
    prompts={"depth": ""}, prompt_padding="none", second_latent="zeros", normalize="div255x2",
    processing_resolution=768, size_rounding="floor", resize_input="bilinear-antialias", pad_multiple=8,
    pad_mode="edge", decode_reduce="mean-clamp", resize_output="bilinear",
)
_LOTUS_D = dict(
    layout="lotus-d", tasks=("depth",), depth_output="depth", prediction_type="sample", step="x0", timestep=999,
    conditioning="switcher", prompts={"depth": ""}, prompt_padding="none", switcher=dict(SWITCHERS["lotus-d"]),
    second_latent="none", normalize="div127.5", processing_resolution=768, size_rounding="trunc",
    resize_input="bilinear-antialias", pad_multiple=1, pad_mode="none", decode_reduce="clamp-mean",
    resize_output="nearest-exact",
)
#: The paper authors' release (``rtarun1/Silica``: ``src/silica_core/model.py`` ``SILICA.__call__``,
#: ``src/silica_core/infer.py``, ``utils/image_utils.py``): docs/models.md has the table, step by step.
_SILICA_RELEASE = dict(
    layout="silica-release", tasks=TASKS, depth_output="disparity", prediction_type="sample", step="x0",
    timestep=999, conditioning="prompt+switcher", prompts={"segmentation": SEGMENTATION_PROMPT, "depth": DEPTH_PROMPT},
    prompt_padding="max_length", switcher=dict(SWITCHERS["silica-release"]), second_latent="none",
    normalize="div127.5", processing_resolution=768, size_rounding="trunc", resize_input="bilinear-antialias",
    pad_multiple=1, pad_mode="none", decode_reduce="clamp-mean", glass_reduce="minmax-max",
    resize_output="nearest-exact", mask_threshold=0.5, fit_select="release",
)
#: each layout's defaults (the ``silica`` layout's are the dataclass defaults)
LAYOUT_DEFAULTS: dict[str, dict[str, Any]] = {"silica": {}, "silica-release": _SILICA_RELEASE, "lotus-d": _LOTUS_D,
                                              "marigold": _MARIGOLD}
#: what a source label says for a layout's defaults
_DEFAULT_LABEL = {"silica": "silica default", "silica-release": "release default", "lotus-d": "lotus-d default",
                  "marigold": "marigold default"}
#: the release's run-time parameters (its ``infer.py`` / ROS node arguments): a ``silica.json`` beside the release's
#: files may set these; any other field it sets must agree with the release
RELEASE_PARAMETERS = ("name", "description", "processing_resolution", "mask_threshold", "timestep")

#: Keys of silica.json that are not profile fields but are understood.
_SILICA_JSON_ALIASES = {"task_switcher"}
_IGNORED_KEYS = {"sources", "alpha_t", "alpha_prev", "clip_sample", "layout"}

#: model_index.json pipeline classes that are refused, with why.
_REFUSED_CLASSES = {
    "LotusGPipeline": "Lotus-G is a generative checkpoint: it starts from noise and takes many steps; "
                      "this service runs single-step deterministic checkpoints only (Lotus-D is supported)",
    "MarigoldNormalsPipeline": "Marigold normals checkpoints predict surface normals, not depth",
    "MarigoldIntrinsicsPipeline": "Marigold intrinsics checkpoints predict albedo / shading, not depth",
}


def _read_json(path: Path) -> Optional[dict]:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelLoadError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ModelLoadError(f"{path}: expected a JSON object")
    return data


@dataclass
class CheckpointFiles:
    """The JSON files of a diffusers-layout checkpoint that the profile is read from (None = absent)."""

    root: Path
    silica: Optional[dict]
    model_index: Optional[dict]
    scheduler: Optional[dict]
    unet: Optional[dict]
    vae: Optional[dict]

    @classmethod
    def read(cls, root: Path) -> "CheckpointFiles":
        return cls(root, _read_json(root / "silica.json"), _read_json(root / "model_index.json"),
                   _read_json(root / "scheduler" / "scheduler_config.json"), _read_json(root / "unet" / "config.json"),
                   _read_json(root / "vae" / "config.json"))


def _is_release(files: CheckpointFiles, label: str) -> Optional[str]:
    """Where the checkpoint says it is the paper authors' release (None: it does not)."""
    if (files.model_index or {}).get("_class_name") == RELEASE_CLASS:
        return f"model_index.json _class_name={RELEASE_CLASS!r}"
    if label in RELEASE_HUB_IDS and files.model_index is None and files.silica is None:
        return f"hub id {label} (the paper's release)"
    return None


def _detect_layout(files: CheckpointFiles, explicit: Optional[str], label: str = "") -> tuple[str, str, str]:
    """``(family, layout, source)``: the explicit family, else the release's own files, else silica.json, else
    the checkpoint's own files."""
    release = _is_release(files, label)
    if explicit:
        if explicit not in FAMILIES:
            raise ModelLoadError(f"family must be one of {', '.join(FAMILIES)}, got {explicit!r}")
        layout = "silica-release" if explicit == "silica" and release else explicit
        return explicit, layout, "argument"
    if release:
        fam = (files.silica or {}).get("family", "silica")
        if fam != "silica":
            raise ModelLoadError(f"{files.root / 'silica.json'} says family {fam!r}, but {release}: the paper's "
                                 "release, family 'silica'; remove one of the two")
        return "silica", "silica-release", release
    fam, source = _detect_family(files)
    return fam, fam, source


def _detect_family(files: CheckpointFiles) -> tuple[str, str]:
    """``(family, source)``: silica.json, else the checkpoint's own files."""
    if files.silica is not None:
        fam = files.silica.get("family", "silica")
        if fam not in FAMILIES:
            raise ModelLoadError(f"{files.root / 'silica.json'}: family must be one of {', '.join(FAMILIES)}, "
                                 f"got {fam!r}")
        return fam, "silica.json" if "family" in files.silica else "silica.json (present; family silica)"
    cls_name = (files.model_index or {}).get("_class_name")
    if cls_name in _REFUSED_CLASSES:
        raise ModelLoadError(f"{files.root}: model_index.json says {cls_name}: {_REFUSED_CLASSES[cls_name]}")
    if cls_name == "MarigoldDepthPipeline":
        return "marigold", "model_index.json _class_name"
    if cls_name == "LotusDPipeline":
        return "lotus-d", "model_index.json _class_name"
    unet = files.unet or {}
    vae = files.vae or {}
    latent = int(vae.get("latent_channels", 4))
    if unet.get("class_embed_type") == "projection":
        if int(unet.get("in_channels", latent)) == 2 * latent:
            raise ModelLoadError(f"{files.root}: unet/config.json has a projection class embedding and "
                                 f"in_channels={2 * latent} (image + noise latent): that is Lotus-G's layout. "
                                 f"{_REFUSED_CLASSES['LotusGPipeline']}")
        return "lotus-d", "unet/config.json (class_embed_type=projection, no silica.json: Lotus-D's layout)"
    found = f"model_index.json _class_name={cls_name!r}" if cls_name else "no model_index.json"
    raise ModelLoadError(
        f"{files.root}: cannot tell which family this checkpoint is ({found}, no silica.json). "
        f"Add a silica.json with \"family\": one of {', '.join(FAMILIES)}, or pass the family explicitly "
        "(`--family` / SILICA_MODEL_FAMILY).")


def _scheduler_fields(files: CheckpointFiles, family: str, explicit_family: bool) -> dict[str, tuple[Any, str]]:
    """Profile fields from model_index.json and scheduler/scheduler_config.json (Marigold only reads
    the prediction type from them: ``silica`` and ``lotus-d`` predict x0 by their method, whatever
    scheduler folder the base model left behind)."""
    out: dict[str, tuple[Any, str]] = {}
    mi = files.model_index or {}
    if family != "marigold":
        return out
    steps = mi.get("default_denoising_steps")
    if steps not in (None, 1) and not explicit_family:
        raise ModelLoadError(
            f"{files.root}: model_index.json default_denoising_steps={steps}: this is a multi-step Marigold "
            "checkpoint (many steps from noise). This service runs one deterministic step from zero noise; "
            "to run it that way anyway, choose the family explicitly (`--family marigold` / "
            "SILICA_MODEL_FAMILY=marigold)")
    if mi.get("prediction_type") in ("depth", "disparity"):
        out["depth_output"] = (mi["prediction_type"], "model_index.json prediction_type")
    if mi.get("default_processing_resolution") is not None:
        out["processing_resolution"] = (int(mi["default_processing_resolution"]),
                                        "model_index.json default_processing_resolution")
    sch = files.scheduler
    if sch is None:
        raise ModelLoadError(f"{files.root / 'scheduler'}: missing scheduler/scheduler_config.json; a Marigold "
                             "checkpoint needs it (prediction_type, timestep spacing, betas)")
    cls_name = sch.get("_class_name", "DDIMScheduler")
    if cls_name != "DDIMScheduler":
        raise ModelLoadError(f"{files.root / 'scheduler'}: {cls_name} is not supported; single-step Marigold "
                             "needs a DDIMScheduler (LCM checkpoints take their own multi-step schedule)")
    if sch.get("thresholding"):
        raise ModelLoadError(f"{files.root / 'scheduler'}: dynamic thresholding is not supported")
    from diffusers import DDIMScheduler

    scheduler = DDIMScheduler.from_config(sch)
    scheduler.set_timesteps(1)
    t = int(scheduler.timesteps[0])
    prev = t - scheduler.config.num_train_timesteps // 1
    alpha_prev = float(scheduler.alphas_cumprod[prev]) if prev >= 0 else float(scheduler.final_alpha_cumprod)
    where = "scheduler/scheduler_config.json"
    out["prediction_type"] = (scheduler.config.prediction_type, f"{where} prediction_type")
    out["timestep"] = (t, f"{where} (one step, timestep_spacing={scheduler.config.timestep_spacing!r})")
    out["alpha_t"] = (float(scheduler.alphas_cumprod[t]), f"{where} betas")
    out["alpha_prev"] = (alpha_prev, f"{where} set_alpha_to_one={scheduler.config.set_alpha_to_one}")
    if scheduler.config.clip_sample:
        out["clip_sample"] = (float(scheduler.config.clip_sample_range), f"{where} clip_sample")
    return out


def _silica_json_fields(files: CheckpointFiles) -> dict[str, tuple[Any, str]]:
    raw = dict(files.silica or {})
    known = {f.name for f in fields(CheckpointProfile)} - _IGNORED_KEYS
    out: dict[str, tuple[Any, str]] = {}
    for key, value in raw.items():
        if key == "task_switcher":
            conditioning = {"clip": "prompt", "positional": "switcher", "clip+positional": "prompt+switcher"}
            if value not in conditioning:
                raise ModelLoadError(f"{files.root / 'silica.json'}: task_switcher must be 'clip', 'positional' or "
                                     f"'clip+positional', got {value!r}")
            out["conditioning"] = (conditioning[value], "silica.json task_switcher")
        elif key == "tasks":
            out["tasks"] = (tuple(value), "silica.json")
        elif key in known and key != "family":
            out[key] = (value, "silica.json")
    return out


def _check_release_agreement(files: CheckpointFiles, layer: dict[str, tuple[Any, str]]) -> None:
    """A ``silica.json`` beside the release's files may set the release's run-time parameters; any other field
    it names must be what the release computes, or loading fails naming both files."""
    for key, (value, _src) in layer.items():
        if key in RELEASE_PARAMETERS:
            continue
        want = _SILICA_RELEASE.get(key)
        same = value == want or (isinstance(want, tuple) and tuple(value) == want) or (
            isinstance(want, dict) and isinstance(value, dict)
            and {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()} == want)
        if not same:
            shown = {"conditioning": "task_switcher"}.get(key, key)
            raise ModelLoadError(
                f"{files.root / 'silica.json'} sets {shown}={_shown(key, value)}, but model_index.json names "
                f"the paper's release ({RELEASE_CLASS}), which computes {shown}={_shown(key, want)}: the two "
                f"files disagree. Remove silica.json (or keep only {', '.join(RELEASE_PARAMETERS)} in it), or "
                "remove model_index.json if this is not the release's checkpoint")


def _shown(key: str, value: Any) -> str:
    if key == "conditioning":
        return json.dumps({"switcher": "positional", "prompt+switcher": "clip+positional"}.get(value, "clip"))
    return json.dumps(list(value) if isinstance(value, tuple) else value)


def _check_against_modules(p: CheckpointProfile, files: CheckpointFiles) -> CheckpointProfile:
    """Cross-check the profile with the U-Net's and VAE's configs; fills ``second_latent``."""
    unet, vae = files.unet or {}, files.vae or {}
    latent = int(vae.get("latent_channels", 4))
    in_ch = int(unet.get("in_channels", latent))
    if in_ch not in (latent, 2 * latent):
        raise ModelLoadError(f"{files.root / 'unet' / 'config.json'}: in_channels={in_ch} fits neither the latent "
                             f"({latent}) nor latent + prediction latent ({2 * latent})")
    second = "zeros" if in_ch == 2 * latent else "none"
    sources = dict(p.sources)
    sources["second_latent"] = f"unet/config.json in_channels={in_ch}"
    p = replace(p, second_latent=second, sources=sources)
    embed = unet.get("class_embed_type")
    if p.uses_switcher:
        if embed != "projection":
            raise ModelLoadError(f"{_where(p, 'conditioning')} asks for the positional switcher, but "
                                 f"unet/config.json has class_embed_type={embed!r} (needs 'projection')")
        dim = int(unet.get("projection_class_embeddings_input_dim") or 0)
        if dim != 4:
            raise ModelLoadError(f"unet/config.json projection_class_embeddings_input_dim={dim}; the switcher "
                                 "vector is 4-d (one-hot of 2, sin/cos encoded)")
    elif embed is not None:
        raise ModelLoadError(f"unet/config.json has class_embed_type={embed!r}, which needs class labels, but "
                             f"{_where(p, 'conditioning')} says prompt conditioning (task_switcher 'clip'); "
                             "set task_switcher to 'positional' in silica.json or fix the U-Net")
    if p.layout == "silica-release" and second != "none":
        raise ModelLoadError(f"{files.root / 'unet' / 'config.json'}: in_channels={in_ch}; the release's U-Net takes "
                             f"the image latent alone ({latent} channels)")
    if p.family == "marigold" and second != "zeros":
        raise ModelLoadError(f"unet/config.json in_channels={in_ch}: a Marigold U-Net takes the image latent "
                             f"plus the prediction latent ({2 * latent} channels)")
    vae_scale = 2 ** (len(vae.get("block_out_channels", (1, 1, 1, 1))) - 1)
    if p.pad_mode == "edge" and p.pad_multiple % vae_scale:
        raise ModelLoadError(f"{_where(p, 'pad_multiple')}: pad_multiple={p.pad_multiple} is not a multiple of the "
                             f"VAE's downsampling factor {vae_scale}: the decoded map would not line up with "
                             "the input (use a multiple, or pad_mode 'none')")
    return p


def resolve_profile(root: str | Path, *, family: Optional[str] = None, label: str = "",
                    overrides: Optional[dict] = None) -> CheckpointProfile:
    """The profile of the checkpoint in directory ``root``.

    Args:
        family: force a family (the caller's explicit choice; also accepts multi-step Marigold as one step).
        label: the name the user gave (a hub id or path); ``lotus-d`` reads "disparity" in it as the
            v2 disparity checkpoints' naming when nothing else says what the depth head predicts.
        overrides: explicit field values (highest precedence), e.g. ``{"processing_resolution": 512}``.
    """
    files = CheckpointFiles.read(Path(root))
    fam, layout, fam_source = _detect_layout(files, family, label)
    values: dict[str, Any] = {"family": fam, "layout": layout}
    sources: dict[str, str] = {"family": fam_source, "layout": fam_source}
    default_label = _DEFAULT_LABEL[layout]
    for key, value in LAYOUT_DEFAULTS[layout].items():
        values[key], sources[key] = value, default_label
    if fam == "lotus-d":
        hint = f"{Path(label).name} {Path(root).name}".lower()  # the checkpoint's own name, not its parents
        if "disparity" in hint or "-disp" in hint:
            values["depth_output"], sources["depth_output"] = "disparity", "name (Lotus' v2 '-disparity' checkpoints)"
    layers = [_scheduler_fields(files, fam, family is not None), _silica_json_fields(files)]
    if layout == "silica-release":
        _check_release_agreement(files, layers[1])
        sources["vae_latent"] = "the release samples it (seeded); the mode here: deterministic (docs/models.md)"
    layers.append({k: (v, "argument") for k, v in (overrides or {}).items() if v is not None})
    for layer in layers:
        for key, (value, src) in layer.items():
            values[key], sources[key] = value, src
    if "name" not in values:
        values["name"], sources["name"] = (Path(label).name if label else Path(root).name) or fam, "checkpoint folder"
    if fam != "silica" and "segmentation" in values.get("tasks", ()):
        raise ModelLoadError(f"{_src(sources, 'tasks')} asks a {fam} checkpoint for glass segmentation, but {fam} "
                             "checkpoints are depth-only: they have no glass head")
    if fam != "silica" and values.get("conditioning") == "switcher" and "switcher" not in values:
        raise ModelLoadError(f"the {fam} family has no positional switcher")
    if layout == "silica" and values.get("conditioning") in ("switcher", "prompt+switcher"):  # eq. 3
        values["switcher"], sources["switcher"] = dict(SWITCHERS["silica"]), "silica default"
        if values["conditioning"] == "switcher":  # the switcher alone carries the task
            values["prompts"] = {t: "" for t in values.get("tasks", TASKS)}
            sources["prompts"] = "positional switcher: empty prompts"
    for f in fields(CheckpointProfile):
        if f.name != "sources":
            sources.setdefault(f.name, default_label)
    if isinstance(values.get("tasks"), list):
        values["tasks"] = tuple(values["tasks"])
    try:
        profile = CheckpointProfile(**values, sources=sources)
    except TypeError as exc:  # pragma: no cover - guarded by the key filters above
        raise ModelLoadError(f"bad profile field: {exc}") from exc
    if fam == "silica" and profile.prediction_type != "sample" and profile.alpha_t is None:
        raise ModelLoadError(f"{_where(profile, 'prediction_type')}: prediction_type "
                             f"{profile.prediction_type!r} needs the scheduler's alphas; the silica family "
                             "decodes x0 (prediction_type 'sample')")
    return _check_against_modules(profile.check(), files)


def describe(profile: CheckpointProfile) -> list[tuple[str, str, str]]:
    """``(field, value, source)`` rows for ``silica inspect``."""
    rows = []
    for f in fields(CheckpointProfile):
        if f.name == "sources":
            continue
        value = getattr(profile, f.name)
        if value is None or (f.name == "mask_threshold" and not profile.has_mask):
            continue
        rows.append((f.name, json.dumps(list(value) if isinstance(value, tuple) else value),
                     profile.sources.get(f.name, "default")))
    return rows
