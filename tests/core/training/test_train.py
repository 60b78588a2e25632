"""Training: loss goes down, resume is exact, exported checkpoints reproduce validation."""

import numpy as np
import pytest
import torch

from silica_core.datasets import folder_records
from silica_core.training.synth import write_split
from silica_core.training.train import TrainConfig, normalize_disparity, train
from silica_protocol.errors import InputError


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    seg = write_split(root / "seg", "train", 6, height=64, width=64)
    dep = write_split(root / "dep", "depth", 6, height=64, width=64, glass=False)
    return str(seg), str(dep)


def cfg(out, data, **kw):
    base = dict(out_dir=str(out), seg_data=[data[0]], depth_data=[data[1]], height=64, width=64,
                vae_steps=3, vae_batch=2, vae_crop=32, vae_samples=6, steps=6, batch_size=2, lr=1e-3,
                warmup=2, ckpt_every=2, val_every=0, log_every=1, threads=1)
    base.update(kw)
    return TrainConfig(**base)


def test_normalize_disparity_quantiles():
    d = np.linspace(1.0, 5.0, 1000, dtype=np.float32).reshape(20, 50)
    d[0, 0] = np.nan
    n = normalize_disparity(d)
    assert n.min() == -1.0 and n.max() == 1.0 and n[0, 0] == -1.0
    disp = 1.0 / d[np.isfinite(d)]
    lo, hi = np.quantile(disp, [0.02, 0.98])
    np.testing.assert_allclose(n[5, 5], np.clip((1 / d[5, 5] - lo) / (hi - lo) * 2 - 1, -1, 1), rtol=1e-5)
    assert n[19, 49] == -1.0 and n[0, 1] == 1.0  # far = -1, near = +1


def test_the_stage_modules_names_are_importable_from_train():
    """train.py is the loop; what it defined before the split into stage modules is re-exported."""
    from silica_core.training import config, data, export, start, state, step, vae, validate
    from silica_core.training import train as loop

    homes = {config: ["TrainConfig"], data: ["normalize_disparity", "_resize", "load_pairs", "to_unit"],
             start: ["init_checkpoint"], step: ["_autocast", "_lr_factor", "LatentSet", "Conditioning", "joint_step"],
             vae: ["vae_batch_from", "train_vae", "encode", "encode_targets", "_latent_key", "latent_scaling"],
             state: ["save_state", "latest_state"], export: ["build_pipeline", "export", "export_state", "ship"],
             validate: ["validate"]}
    for mod, names in homes.items():
        for name in names:
            assert getattr(loop, name) is getattr(mod, name), name
    assert sorted([n for ns in homes.values() for n in ns] + ["train"]) == sorted(loop.__all__)


def test_short_run_lowers_the_loss(tmp_path, data):
    s = train(cfg(tmp_path, data, steps=40, ckpt_every=0, lr=2e-3), progress=False)
    first = np.mean([h["loss"] for h in s["history_tail"]])
    assert s["loss_last"] < 0.7 * s["loss_first"], (s["loss_first"], s["loss_last"], first)
    assert s["vae"]["scaling_factor"] > 0
    assert (tmp_path / "model" / "unet" / "config.json").exists()


def test_resume_is_bitwise_exact(tmp_path, data):
    full = train(cfg(tmp_path / "a", data), progress=False)
    part = train(cfg(tmp_path / "b", data), progress=False, stop_after=4)
    assert part["stopped_at"] == 4
    assert part["latents_from_cache"] == []
    resumed = train(cfg(tmp_path / "b", data), progress=False)  # resumes from step_0000004.pt
    assert resumed["latents_from_cache"] == ["segmentation", "depth"]  # a resume does not re-encode
    a = torch.load(tmp_path / "a" / "checkpoints" / "step_0000006.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "checkpoints" / "step_0000006.pt", weights_only=False)
    for k in a["unet"]:
        assert torch.equal(a["unet"][k], b["unet"][k]), k
    for sa, sb in zip(a["opt"]["state"].values(), b["opt"]["state"].values()):
        for k in sa:
            assert torch.equal(sa[k], sb[k]), k
    assert a["history"] == b["history"] and torch.equal(a["gen"], b["gen"])
    assert full["loss_last"] == pytest.approx(np.mean([h["loss"] for h in b["history"][-20:]]))


def test_resume_with_a_new_lr_or_length_uses_them(tmp_path, data):
    from silica_core.training.step import _lr_factor

    train(cfg(tmp_path, data), progress=False, stop_after=4)
    s = train(cfg(tmp_path, data, steps=10, lr=3e-4), progress=False)  # longer, lower lr
    assert s["resumed"] == {"step": 4, "lr": {"from": 1e-3, "to": 3e-4}}
    st = torch.load(tmp_path / "checkpoints" / "step_0000010.pt", weights_only=False)
    assert st["sched"]["base_lrs"] == [3e-4]
    assert st["opt"]["param_groups"][0]["lr"] == pytest.approx(3e-4 * _lr_factor(10, 10, 2))
    # resuming with what was saved changes nothing (the bitwise-exact path)
    s = train(cfg(tmp_path, data, steps=12, lr=3e-4), progress=False)
    assert s["resumed"] == {"step": 10}


def _scores_by_hand(pipe, records) -> dict:
    """The validation's headline figures computed here with plain numpy from the pipeline's predictions:
    per-image glass IoU; AbsRel after least squares of the disparity to 1 / depth (clipped to 1 mm - 30 m);
    glass-region AbsRel after fitting to the sensor outside the predicted mask and fusing."""
    from silica_core.datasets import load_item

    ious, rels, glass_rels = [], [], []
    for r in records:
        it = load_item(r)
        p = pipe(it.rgb)[0]
        m, g = p.mask, it.mask
        union = (m | g).sum()
        ious.append(1.0 if union == 0 else (m & g).sum() / union)
        gt = it.depth.astype(np.float64)
        d = p.depth_map.astype(np.float64)
        valid = np.isfinite(gt) & (gt > 1e-3) & (gt < 30.0)
        (a, b), *_ = np.linalg.lstsq(np.stack([d[valid], np.ones(valid.sum())], 1), 1 / gt[valid], rcond=None)
        aligned = np.clip(1 / np.maximum(a * d + b, 1 / 30.0), 1e-3, 30.0)
        rels.append(np.mean(np.abs(aligned[valid] - gt[valid]) / gt[valid]))
        if g.any():
            sensor = it.sensor_depth.astype(np.float64)
            has = np.isfinite(sensor) & (sensor > 0)
            use = has & ~m
            if use.sum() >= 100:
                (a, b), *_ = np.linalg.lstsq(np.stack([d[use], np.ones(use.sum())], 1), 1 / sensor[use], rcond=None)
            else:
                a = b = np.nan
            fitted = a * d + b if a > 0 else np.full_like(d, np.nan)
            with np.errstate(divide="ignore", invalid="ignore"):
                model = np.where(fitted > 0, 1 / fitted, np.nan)
            fused = np.where(m, model, np.where(has, sensor, np.nan))
            region = g & valid & np.isfinite(fused)
            if region.any():
                glass_rels.append(np.mean(np.abs(fused[region] - gt[region]) / gt[region]))
    return {"glass_iou": float(np.mean(ious)), "abs_rel": float(np.mean(rels)),
            "glass_abs_rel_filter": float(np.mean(glass_rels)) if glass_rels else None}


def test_positional_switcher_export_reproduces_validation(tmp_path, data):
    from silica_core.model.pipeline import SilicaPipeline

    s = train(cfg(tmp_path, data, task_switcher="positional", val_data=data[0], val_samples=3, steps=4),
              progress=False)
    pipe = SilicaPipeline.from_pretrained(s["model_dir"])
    assert pipe.uses_class_labels and pipe.config.task_switcher == "positional"
    # the validation during training scored what the exported checkpoint predicts: the same figures,
    # computed here by hand from the exported pipeline's outputs
    want = _scores_by_hand(pipe, folder_records(data[0])[:3])
    val = s["val"][-1]
    assert want["abs_rel"] > 0 and want["glass_abs_rel_filter"] is not None  # every figure computed
    for k in ("glass_iou", "abs_rel", "glass_abs_rel_filter"):
        if want[k] is None:
            assert val[k] is None, k
        else:
            assert val[k] == pytest.approx(want[k], rel=1e-4, abs=1e-5), k


def test_single_task_and_bad_configs(tmp_path, data):
    s = train(cfg(tmp_path, data, tasks="segmentation", steps=2, ckpt_every=0), progress=False)
    assert set(s["history_tail"][-1]) == {"step", "loss", "seg"}
    with pytest.raises(InputError):
        TrainConfig(height=100)
    with pytest.raises(InputError):
        train(cfg(tmp_path / "x", data, depth_data=[]), progress=False)


def test_export_state_matches_the_final_export(tmp_path, data):
    from silica_core.model.pipeline import SilicaPipeline
    from silica_core.training.export import export_state

    train(cfg(tmp_path, data, steps=2, ckpt_every=2), progress=False)
    d = export_state(tmp_path)
    assert d.name == "model_step_2"
    a = SilicaPipeline.from_pretrained(tmp_path / "model")
    b = SilicaPipeline.from_pretrained(d)
    for (ka, va), (kb, vb) in zip(a.unet.state_dict().items(), b.unet.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)
    assert torch.equal(a.seg_embedding, b.seg_embedding)


def test_latent_cache_is_keyed_by_what_was_encoded(tmp_path, data):
    train(cfg(tmp_path, data, steps=2), progress=False)
    again = train(cfg(tmp_path, data, steps=2), progress=False)
    assert again["latents_from_cache"] == ["segmentation", "depth"]
    flipped = train(cfg(tmp_path, data, steps=2, hflip=True), progress=False)  # other inputs: re-encoded
    assert flipped["latents_from_cache"] == []
    fewer = train(cfg(tmp_path, data, steps=2, hflip=True, max_seg_samples=3), progress=False)
    assert fewer["latents_from_cache"] == ["depth"]
