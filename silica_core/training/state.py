"""Training states: ``OUT/checkpoints/step_N.pt`` (U-Net, AdamW, LR schedule, the batch generator,
the step, the loss history and the fp16 grad scaler), written atomically, and restored on resume
(bitwise: a resumed run matches an uninterrupted one)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import torch


def save_state(path: Path, unet, opt, sched, gen, step: int, history: list, scaler=None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"unet": unet.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                "gen": gen.get_state(), "step": step, "history": history,
                "scaler": scaler.state_dict() if scaler else None}, tmp)
    tmp.replace(path)


def latest_state(out: Path) -> Optional[Path]:
    states = sorted((out / "checkpoints").glob("step_*.pt"))
    return states[-1] if states else None


def load_state(path: Path, unet, opt, sched, gen, device, scaler=None) -> tuple[int, list]:
    """Restore a state saved by :func:`save_state` into the given objects; returns ``(step, history)``."""
    s = torch.load(path, map_location=device, weights_only=False)
    unet.load_state_dict(s["unet"])
    opt.load_state_dict(s["opt"])
    sched.load_state_dict(s["sched"])
    gen.set_state(s["gen"])
    if scaler is not None and s.get("scaler"):
        scaler.load_state_dict(s["scaler"])
    return int(s["step"]), list(s["history"])
