"""silica_core.model.accel on the CPU: the accelerated step computes what the pipeline computes, the CUDA-only
options say they are no-ops here, the FLOP counter agrees with a real run and with the issue's SD2
figures, and the output comparison catches what it should."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from silica_core.model import accel
from silica_core.model.accel import TOLERANCE, accelerate_pipeline, count_flops, output_error
from silica_core.model.pipeline import PreparedImage, SilicaPipeline


@pytest.fixture(scope="module")
def pipe():
    # an instance of our own: the tests install and remove accelerations on it
    return SilicaPipeline.from_pretrained(None, device="cpu")


@pytest.fixture()
def x():
    g = torch.Generator().manual_seed(0)
    return torch.rand(2, 3, 64, 128, generator=g) * 2 - 1  # [N, 3, Hp, Wp] in [-1, 1]


def _processors(pipe) -> set[str]:
    return {type(a).__name__ for m in (pipe.unet, pipe.vae) for a in m.attn_processors.values()}


def test_plain_acceleration_is_the_pipeline_step(pipe, x):
    ref = pipe._forward_tensor(x)
    acc = accelerate_pipeline(pipe)
    try:
        assert pipe._forward_tensor is acc
        out = pipe._forward_tensor(x)
        assert out.shape == (4, 64, 128) and out.dtype == torch.float32 and out.device.type == "cpu"
        assert torch.equal(out, ref)
        # the service's call goes through it too
        raws = pipe.forward([PreparedImage(x[i], (64, 128), (64, 128)) for i in range(2)])
        np.testing.assert_array_equal(raws[1].disparity, ref[3].numpy())
        assert acc.first_call_s.keys() == {"2x64x128"}
        assert acc.applied["pinned"].startswith("no-op")
        assert acc.applied["cuda_graphs"] == "off" and acc.applied["compile"] == "off"
    finally:
        acc.restore()
    assert "_forward_tensor" not in pipe.__dict__


def test_cuda_only_options_are_noops_on_cpu(pipe, x):
    ref = pipe._forward_tensor(x)
    acc = accelerate_pipeline(pipe, cuda_graphs=True, pinned=True)
    try:
        assert acc.applied["cuda_graphs"] == "no-op: CUDA graphs need CUDA"
        assert acc.applied["pinned"] == "no-op: pinned host memory needs CUDA"
        assert torch.equal(pipe._forward_tensor(x), ref)
        assert acc.report()["cuda_graphs_captured"] == 0
    finally:
        acc.restore()


def test_fused_qkv_math_attention_and_channels_last_stay_in_tolerance(pipe, x):
    ref = pipe._forward_tensor(x)
    assert _processors(pipe) == {"AttnProcessor2_0"}
    acc = accelerate_pipeline(pipe, fuse_qkv=True, attention="math", channels_last=True)
    try:
        assert _processors(pipe) == {"FusedAttnProcessor2_0"}
        assert acc.applied["channels_last"] == "on"
        conv = pipe.unet.conv_in.weight
        assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
        out = pipe._forward_tensor(x)
        err = output_error(ref, out)
        assert err["within_tolerance"], err
        assert float((out - ref).abs().max()) < 1e-4
    finally:
        acc.restore()
    assert _processors(pipe) == {"AttnProcessor2_0"}
    assert pipe.unet.conv_in.weight.is_contiguous()  # memory format put back


def test_batch_buckets_pad_and_cut_back(pipe):
    g = torch.Generator().manual_seed(1)
    x3 = torch.rand(3, 3, 64, 64, generator=g) * 2 - 1
    ref = pipe._forward_tensor(x3)
    acc = accelerate_pipeline(pipe, batch_buckets=(1, 2, 4))
    try:
        out = pipe._forward_tensor(x3)
        assert acc.first_call_s.keys() == {"4x64x64"}  # ran as a batch of 4
        assert out.shape == ref.shape == (6, 64, 64)
        assert float((out - ref).abs().max()) < 1e-5  # glass rows 0-2, depth rows 3-5 in place
        out1 = pipe._forward_tensor(x3[:1])
        assert "1x64x64" in acc.first_call_s and out1.shape == (2, 64, 64)
    finally:
        acc.restore()
    with pytest.raises(ValueError, match="batch_buckets"):
        accelerate_pipeline(pipe, batch_buckets=(0, 2))
    assert "_forward_tensor" not in pipe.__dict__


def test_bad_options_are_refused(pipe, x):
    with pytest.raises(ValueError, match="attention"):
        accelerate_pipeline(pipe, attention="fastest")
    assert "_forward_tensor" not in pipe.__dict__
    with pytest.raises(ValueError, match=r"\[N, 3, H, W\]"):
        acc = accelerate_pipeline(pipe)
        try:
            acc(x[0])
        finally:
            acc.restore()


@pytest.mark.slow
def test_compile_captures_the_step_once(pipe, x):
    """torch.compile with dynamo's eager backend (no C++ toolchain, seconds): one graph, no
    recompilation on the second call, outputs unchanged. Inductor itself takes ~2 minutes on this
    CPU for the tiny model, too slow for a test; the GPU bench measures it."""
    import torch._dynamo
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    ref = pipe._forward_tensor(x)
    acc = accelerate_pipeline(pipe, compile=True, compile_backend="eager")
    try:
        out = pipe._forward_tensor(x)
        frames = counters["frames"]["ok"]
        out2 = pipe._forward_tensor(x)
        assert counters["frames"]["ok"] == frames >= 1  # no recompile for the same bucket
        assert counters["stats"]["unique_graphs"] >= 1
        assert float((out - ref).abs().max()) < 1e-5 and torch.equal(out, out2)
        assert acc.applied["compile"].startswith("on (backend=eager")
    finally:
        acc.restore()
        torch._dynamo.reset()


def test_count_flops_matches_a_real_run_and_is_linear(pipe):
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    f1 = count_flops(pipe, 1, 64, 128)
    f2 = count_flops(pipe, 2, 64, 128)
    assert set(f1) == {"vae_encode", "unet", "vae_decode", "total"}
    assert all(v > 0 for v in f1.values())
    assert f1["total"] == f1["vae_encode"] + f1["unet"] + f1["vae_decode"]
    assert f2["total"] == 2 * f1["total"]
    assert f1["vae_decode"] > f1["vae_encode"]  # two maps decoded, one image encoded
    # the real CPU step, attention forced to the math path (so its matmuls are counted too)
    x = torch.zeros(2, 3, 64, 128)
    with sdpa_kernel([SDPBackend.MATH]), FlopCounterMode(display=False) as fc:
        pipe._forward_tensor(x)
    assert fc.get_total_flops() == f2["total"]


def test_sd2_flops_match_the_issue():
    """The issue's figures: ~9.2 TFLOP per 480x640 frame (encode 1.3, U-Net x2 1.9, decode x2 5.9)
    and ~25 TFLOP per 768x1024 frame, on the SD2 configs (meta device: no memory, ~1 s)."""
    from diffusers import AutoencoderKL, UNet2DConditionModel

    from silica_core.model.factory import sd2_configs

    cfg = sd2_configs()
    with torch.device("meta"):
        unet, vae = UNet2DConditionModel(**cfg["unet"]), AutoencoderKL(**cfg["vae"])
    assert 860e6 < sum(p.numel() for p in unet.parameters()) < 870e6
    f = accel.count_flops_modules(unet, vae, 1, 480, 640)
    assert f["vae_encode"] / 1e12 == pytest.approx(1.3, abs=0.05)
    assert f["unet"] / 1e12 == pytest.approx(1.9, abs=0.05)
    assert f["vae_decode"] / 1e12 == pytest.approx(5.9, abs=0.05)
    assert f["total"] / 1e12 == pytest.approx(9.2, abs=0.1)
    big = accel.count_flops_modules(unet, vae, 1, 768, 1024)
    assert big["total"] / 1e12 == pytest.approx(25.3, abs=0.3)


def test_output_error():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0, 1, (4, 16, 16)).astype(np.float32)  # 2 glass maps, 2 disparity maps
    same = output_error(ref, ref.copy())
    assert same["mask_iou"] == 1.0 and same["disparity_rel_l2"] == 0.0 and same["within_tolerance"]
    assert same["nonfinite"] == 0
    # a disparity off by 5% fails; 0.5% passes
    far = ref.copy()
    far[2:] *= 1.05
    assert output_error(ref, far)["disparity_rel_l2"] == pytest.approx(0.05, rel=1e-3)
    assert not output_error(ref, far)["within_tolerance"]
    near = ref.copy()
    near[2:] *= 1.005
    assert output_error(ref, near)["within_tolerance"]
    # flipping the glass mask of one image halves the mean IoU
    flip = ref.copy()
    flip[0] = 1.0 - flip[0]
    e = output_error(ref, flip)
    assert e["mask_iou"] == pytest.approx(0.5, abs=0.01) and not e["within_tolerance"]
    # fp16 overflow shows up as non-finite and never passes
    bad = ref.copy()
    bad[3, 0, 0] = np.nan
    e = output_error(ref, bad)
    assert e["nonfinite"] == 1 and not e["within_tolerance"]
    # two empty masks agree fully; torch tensors are accepted
    empty = np.zeros((2, 8, 8), np.float32)
    empty[1] = 0.3
    assert output_error(torch.from_numpy(empty), torch.from_numpy(empty))["mask_iou"] == 1.0
    with pytest.raises(ValueError):
        output_error(ref, ref[:2])
    assert TOLERANCE["mask_iou_min"] <= 1.0
