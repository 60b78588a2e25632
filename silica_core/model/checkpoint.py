"""Where a checkpoint's files are and which weight files to read: the embedded default, a local
diffusers-layout folder or a Hugging Face hub id; weight variants (``*.fp16.safetensors``) and
``.bin`` fallbacks. Every failure is a :class:`ModelLoadError` naming the folder and what is expected.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from silica_protocol.errors import ModelLoadError

#: The embedded default checkpoint shipped inside the package.
DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[1] / "weights" / "default"

#: module folder -> (weight file stem, what the folder must hold)
MODULES = {
    "unet": ("diffusion_pytorch_model", "config.json and diffusion_pytorch_model[.VARIANT].safetensors (or .bin)"),
    "vae": ("diffusion_pytorch_model", "config.json and diffusion_pytorch_model[.VARIANT].safetensors (or .bin)"),
    "text_encoder": ("model", "config.json and model[.VARIANT].safetensors (or pytorch_model.bin)"),
}
#: a CLIP tokenizer is either one tokenizer.json or the BPE pair vocab.json + merges.txt
TOKENIZER_FILES = ("vocab.json", "merges.txt")


def _weight_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("*") if p.suffix in (".safetensors", ".bin") and p.is_file()) \
        if folder.is_dir() else []


def weight_variant(folder: Path, requested: Optional[str] = None) -> Optional[str]:
    """The variant to load from ``folder``: ``requested`` if given, else None when a plain weight file
    exists, else the one variant present (``model.fp16.safetensors`` -> ``"fp16"``)."""
    files = _weight_files(folder)
    if requested:
        if not any(f".{requested}." in p.name for p in files):
            names = ", ".join(p.name for p in files) or "none"
            raise ModelLoadError(f"{folder}: no weight file of variant {requested!r} (found: {names})")
        return requested
    plain = [p for p in files if len(p.name.split(".")) == 2]
    if plain or not files:
        return None
    variants = sorted({p.name.split(".")[-2].split("-")[0] for p in files})  # fp16-00001-of-00002 -> fp16
    if len(variants) > 1:
        raise ModelLoadError(f"{folder}: several weight variants ({', '.join(variants)}) and no plain weights; "
                             "choose one with variant=... (`--variant`)")
    return variants[0]


def check_modules(root: Path, *, needs_text: bool = True) -> None:
    """One clear message per missing part of a diffusers-layout checkpoint."""
    problems = []
    for name, (_, expect) in MODULES.items():
        if name == "text_encoder" and not needs_text:
            continue
        folder = root / name
        if not folder.is_dir():
            problems.append(f"{folder}/ is missing (expected {expect})")
        elif not (folder / "config.json").is_file():
            problems.append(f"{folder}/config.json is missing")
        elif not _weight_files(folder):
            problems.append(f"{folder}/ has no weight file (expected {expect})")
    if needs_text:
        tok = root / "tokenizer"
        if not tok.is_dir():
            problems.append(f"{tok}/ is missing (expected a CLIP tokenizer: tokenizer.json, or "
                            f"{' + '.join(TOKENIZER_FILES)})")
        elif not (tok / "tokenizer.json").is_file():
            missing = [f for f in TOKENIZER_FILES if not (tok / f).is_file()]
            if missing:
                problems.append(f"{tok}/ has no tokenizer.json and lacks {', '.join(missing)}")
    if problems:
        raise ModelLoadError(f"{root} is not a complete checkpoint: " + "; ".join(problems))


def _hub_download(repo_id: str) -> Path:
    from huggingface_hub import snapshot_download

    try:  # cached copy first: no network needed
        return Path(snapshot_download(repo_id, local_files_only=True))
    except Exception:
        pass
    os.environ.setdefault("HF_HUB_ETAG_TIMEOUT", "5")
    os.environ.setdefault("HF_HUB_DOWNLOAD_TIMEOUT", "10")
    try:
        path = Path(snapshot_download(repo_id, allow_patterns=["*.json", "*.txt", "*.safetensors", "*.model"]))
        # repos published before safetensors have only .bin weights: fetch those for the folders that lack any
        bare = [m for m in MODULES if (path / m).is_dir() and not _weight_files(path / m)]
        if bare:
            path = Path(snapshot_download(repo_id, allow_patterns=[f"{m}/*.bin" for m in bare]))
        return path
    except Exception as exc:
        from silica_core.model.profile import RELEASE_HUB_IDS

        what = " (the paper authors' SILICA release)" if repo_id in RELEASE_HUB_IDS else ""
        local = f"/models/{repo_id.split('/')[-1]}"
        raise ModelLoadError(
            f"cannot fetch {repo_id!r}{what} from the Hugging Face hub ({type(exc).__name__}: {exc}), and it is not "
            f"in the local hub cache. Download the checkpoint on a machine with access (e.g. `hf download {repo_id} "
            f"--local-dir {local}`) and pass its local directory instead: `silica serve --model {local}` or "
            f"SILICA_MODEL={local}") from exc


def resolve_source(source: str | os.PathLike | None) -> Path:
    """A local checkpoint directory for ``source`` (None = embedded default, path, or hub id ``owner/name``)."""
    if source is None or str(source) in ("", "default"):
        if not (DEFAULT_MODEL_DIR / "unet").is_dir():
            raise ModelLoadError(f"the embedded default model is missing from {DEFAULT_MODEL_DIR}; "
                                 "reinstall the package (or train it again with scripts/train_default.sh)")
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
        import huggingface_hub  # noqa: F401
    except ImportError as exc:  # pragma: no cover
        raise ModelLoadError("huggingface_hub is needed to load a hub id") from exc
    return _hub_download(text)
