"""``silica.json``: the few settings a SILICA checkpoint carries beside its diffusers modules."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from silica_protocol.errors import ModelLoadError

SEGMENTATION_PROMPT = "predict glass segmentation"
DEPTH_PROMPT = "predict depth map"


@dataclass
class SilicaConfig:
    """Inference settings of a checkpoint.

    Attributes:
        prompts: task prompts for the CLIP task switcher (``segmentation``, ``depth``).
        timestep: the fixed U-Net timestep ``t = T``.
        mask_threshold: glass probability above which a pixel is glass.
        processing_resolution: long edge in pixels the image is resized to (0 = keep native size).
        pad_multiple: processed images are padded (edge-replicate) to a multiple of this.
        task_switcher: ``"clip"`` (the paper's text conditioning) or ``"positional"`` (eq. 3,
            a U-Net with ``class_embed_type="projection"`` gets the switcher vector as ``class_labels``).
        depth_output: what the depth head predicts: ``"disparity"`` (affine-invariant, the paper's) or ``"depth"``.
        family: the checkpoint family (``silica``, ``lotus-d``, ``marigold``); see :mod:`silica_core.model.profile`.
    """

    family: str = "silica"
    name: str = "silica"
    description: str = ""
    prompts: dict = field(default_factory=lambda: {"segmentation": SEGMENTATION_PROMPT, "depth": DEPTH_PROMPT})
    timestep: int = 999
    mask_threshold: float = 0.5
    processing_resolution: int = 768
    pad_multiple: int = 64
    task_switcher: str = "clip"
    depth_output: str = "disparity"

    def __post_init__(self):
        if self.task_switcher not in ("clip", "positional"):
            raise ModelLoadError(f"silica.json: task_switcher must be 'clip' or 'positional', got {self.task_switcher!r}")
        if self.depth_output not in ("disparity", "depth"):
            raise ModelLoadError(f"silica.json: depth_output must be 'disparity' or 'depth', got {self.depth_output!r}")
        if not 0.0 < float(self.mask_threshold) < 1.0:
            raise ModelLoadError("silica.json: mask_threshold must lie in (0, 1)")
        if self.processing_resolution < 0 or self.pad_multiple < 1:
            raise ModelLoadError("silica.json: processing_resolution >= 0 and pad_multiple >= 1 required")
        for key in ("segmentation", "depth"):
            if key not in self.prompts:
                raise ModelLoadError(f"silica.json: prompts needs a {key!r} entry")

    @classmethod
    def load(cls, path: str | Path) -> "SilicaConfig":
        p = Path(path)
        if not p.exists():
            return cls()
        try:
            raw = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise ModelLoadError(f"{p}: not valid JSON: {exc}") from exc
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in known})

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=2) + "\n")

    def to_dict(self) -> dict:
        return asdict(self)
