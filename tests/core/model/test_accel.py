"""silica_core.model.accel on the CPU: the accelerated step computes what the pipeline computes, the CUDA-only
options say they are no-ops here, and bad options are refused. The bench-only parts that used to live
there (the FLOP counter, the output comparison and its tolerance) are in bench/flops.py and
bench/accuracy.py, tested in tests/bench/test_gpu_smoke.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from silica_core.model.accel import accelerate_pipeline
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
        # well inside the bench's TOLERANCE (tests/bench/test_gpu_smoke.py checks that one); NaN fails too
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

