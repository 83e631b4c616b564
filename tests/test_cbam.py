import math

import pytest
import torch

import attbev_warp.ops.cbam as cbam_ops
from attbev_warp import ops
from attbev_warp.nn import CBAM, CBAMFuser, ConvFuser, cbam_reference

SHAPES = [(1, 1, 1, 1), (2, 3, 5, 7), (1, 17, 33, 20), (3, 300, 2, 3), (1, 9, 30, 31)]


@pytest.fixture(params=["default", "few-threads"])
def passes(request, monkeypatch):
    """Default: many lanes/groups per row (combine passes run); few-threads: 32 lanes and one channel group,
    so each thread walks many elements (the unrolled loops and their tails run)."""
    if request.param == "few-threads":
        monkeypatch.setattr(cbam_ops, "THREADS", 64)
    return request.param


def rand(shape, device, dtype=torch.float64, seed=0):
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=dtype).to(device)


def scales(x, seed=1):
    b, c, h, w = x.shape
    return rand((b, c), x.device, x.dtype, seed).sigmoid(), rand((b, 1, h, w), x.device, x.dtype, seed + 1).sigmoid()


@pytest.mark.parametrize("shape", SHAPES)
def test_ops_match_reference(device, shape, passes):
    x = rand(shape, device)
    cs, ss = scales(x)
    for got, want in zip(ops.channel_pool(x), ops.channel_pool_reference(x)):
        torch.testing.assert_close(got, want)
    torch.testing.assert_close(ops.spatial_pool(x, cs), ops.spatial_pool_reference(x, cs))
    torch.testing.assert_close(ops.spatial_pool(x), ops.spatial_pool_reference(x))
    torch.testing.assert_close(ops.cbam_apply(x, cs, ss), ops.cbam_apply_reference(x, cs, ss))


@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (2, 3, 4, 5), (1, 9, 12, 13)])
def test_gradcheck(device, shape, passes):
    x = rand(shape, device).requires_grad_(True)
    cs, ss = (t.requires_grad_(True) for t in scales(x.detach()))
    assert torch.autograd.gradcheck(lambda t: ops.channel_pool(t), (x,))
    assert torch.autograd.gradcheck(lambda t, s: ops.spatial_pool(t, s), (x, cs))
    assert torch.autograd.gradcheck(lambda t: ops.spatial_pool(t), (x,))
    assert torch.autograd.gradcheck(lambda t, s, q: ops.cbam_apply(t, s, q), (x, cs, ss))


def test_max_gradient_goes_to_lowest_index_on_ties(device, passes):
    x = torch.tensor([[[[1.0, 3.0], [3.0, 0.0]], [[2.0, 2.0], [2.0, 2.0]]]], device=device, requires_grad=True)
    ops.channel_pool(x).max.sum().backward()
    assert x.grad.flatten().tolist() == [0, 1, 0, 0, 1, 0, 0, 0]
    y = torch.tensor([[[[5.0]], [[5.0]], [[1.0]]]], device=device, requires_grad=True)
    ops.spatial_pool(y)[:, 1].sum().backward()
    assert y.grad.flatten().tolist() == [1.0, 0.0, 0.0]  # max over channels: the first of the tied 5s
    # Ties spread over lanes and channel groups: the lowest pixel / channel index still wins.
    z = torch.zeros((1, 40, 20, 20), device=device)
    z[0, :, [3, 7], [5, 1]] = 2.0  # pixels 65 and 141 of every channel
    z[0, [11, 30]] = 3.0
    z.requires_grad_(True)
    pooled = ops.channel_pool(z)
    assert pooled.max[0, 0] == 2.0 and pooled.max[0, 11] == 3.0
    (pooled.max.sum() + ops.spatial_pool(z)[:, 1].sum()).backward()
    assert z.grad[0, 0].flatten().nonzero().flatten().tolist() == [65]
    assert z.grad[0, 11].flatten().nonzero().flatten().tolist() == list(range(400))  # argmax pixel 0 + every pixel's max
    assert z.grad[0, 30].flatten().nonzero().numel() == 1


@pytest.mark.parametrize("shape, k, with_bias", [((1, 2, 1, 1), 3, True), ((2, 2, 9, 11), 7, True),
                                                 ((1, 2, 5, 40), 3, False), ((3, 2, 20, 2), 5, True)])
def test_spatial_attention_matches_reference(device, shape, k, with_bias):
    pooled = rand(shape, device)
    weight, bias = rand((1, 2, k, k), device, seed=2), rand((1,), device, seed=3) if with_bias else None
    want = ops.spatial_attention_reference(pooled, weight, bias)
    torch.testing.assert_close(ops.spatial_attention(pooled, weight, bias), want)
    for dtype in (torch.float16, torch.bfloat16, torch.float32):  # weights summed in float32
        got = ops.spatial_attention(pooled.to(dtype), weight.float(), None if bias is None else bias.float())
        assert got.dtype == dtype
        torch.testing.assert_close(got.double(), want, rtol=1e-2, atol=1e-2 if dtype != torch.float32 else 1e-5)


def test_spatial_attention_gradcheck_and_opcheck(device):
    pooled = rand((2, 2, 6, 5), device).requires_grad_(True)
    weight, bias = rand((1, 2, 3, 3), device, seed=2).requires_grad_(True), rand((1,), device, seed=3).requires_grad_(True)
    assert torch.autograd.gradcheck(ops.spatial_attention, (pooled, weight, bias))
    assert torch.autograd.gradcheck(ops.spatial_attention, (pooled, weight, None))
    torch.library.opcheck(torch.ops.attbev.spatial_attention, (pooled, weight, bias))
    torch.library.opcheck(torch.ops.attbev.spatial_attention, (pooled, weight, None))


def test_spatial_attention_bad_input(device):
    pooled, weight = rand((1, 2, 4, 4), device), rand((1, 2, 3, 3), device)
    with pytest.raises(ValueError, match=r"pooled must be \[B, 2, H, W\]"):
        ops.spatial_attention(pooled[:, :1], weight)
    with pytest.raises(ValueError, match="k odd"):
        ops.spatial_attention(pooled, rand((1, 2, 4, 4), device))
    with pytest.raises(ValueError, match="bias must have shape"):
        ops.spatial_attention(pooled, weight, torch.ones(2, device=device, dtype=pooled.dtype))
    with pytest.raises(ValueError, match="must be on"):
        ops.spatial_attention(pooled, weight.to("meta"))


def test_cbam_inference_folds_the_spatial_batchnorm(device):
    """Eval mode: the spatial BatchNorm is folded into ops.spatial_attention's weights, cached under no_grad and
    rebuilt when a statistic changes in place; the output follows the unfolded reference throughout."""
    torch.manual_seed(0)
    module = CBAM(16).to(device).double()
    bn = module.spatial_bn
    with torch.no_grad():
        bn.running_mean.fill_(0.3), bn.running_var.fill_(2.5), bn.weight.fill_(1.5), bn.bias.fill_(-0.2)
    module.eval()
    x = rand((2, 16, 7, 9), device)
    with torch.no_grad():
        torch.testing.assert_close(module(x), cbam_reference(module, x))
        cached = module._folded[1][0]
        module(x)
        assert module._folded[1][0] is cached  # the same fold again
        bn.running_var.mul_(3.0)
        torch.testing.assert_close(module(x), cbam_reference(module, x))
        assert module._folded[1][0] is not cached
    xg = x.clone().requires_grad_(True)  # autograd on: folded on the fly, gradients reach the BatchNorm's affine too
    xr = x.clone().requires_grad_(True)
    got, want = module(xg), cbam_reference(module, xr)
    torch.testing.assert_close(got, want)
    params = [module.spatial.weight, bn.weight, bn.bias, xg]
    g = torch.randn_like(got)
    for a, b in zip(torch.autograd.grad(got, params, g), torch.autograd.grad(want, params[:3] + [xr], g)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
def test_low_precision_within_tolerance(device, dtype):
    x = rand((2, 32, 9, 11), device, dtype)
    cs, ss = scales(x)
    ref = x.double()
    tol = dict(rtol=1e-2, atol=1e-2) if dtype != torch.float32 else dict(rtol=1e-5, atol=1e-5)
    for got, want in zip(ops.channel_pool(x), ops.channel_pool_reference(ref)):
        assert got.dtype == dtype
        torch.testing.assert_close(got.double(), want, **tol)
    torch.testing.assert_close(ops.spatial_pool(x, cs).double(), ops.spatial_pool_reference(ref, cs.double()), **tol)
    torch.testing.assert_close(ops.cbam_apply(x, cs, ss).double(), ops.cbam_apply_reference(ref, cs.double(), ss.double()), **tol)


def test_channels_last_and_non_contiguous(device):
    x = rand((2, 6, 5, 4), device)
    cs, ss = scales(x)
    for view in (x.to(memory_format=torch.channels_last), x.transpose(2, 3).contiguous().transpose(2, 3)):
        assert not view.is_contiguous()
        torch.testing.assert_close(ops.channel_pool(view).max, ops.channel_pool_reference(x).max)
        torch.testing.assert_close(ops.spatial_pool(view, cs), ops.spatial_pool_reference(x, cs))
        torch.testing.assert_close(ops.cbam_apply(view, cs, ss), ops.cbam_apply_reference(x, cs, ss))


def test_nan_propagates(device):
    x = rand((1, 4, 3, 3), device)
    x[0, 2, 1, 1] = math.nan
    pooled = ops.channel_pool(x)
    assert torch.isnan(pooled.avg[0, 2]) and torch.isnan(pooled.max[0, 2]) and not torch.isnan(pooled.max[0, 1])
    sp = ops.spatial_pool(x)
    assert torch.isnan(sp[0, :, 1, 1]).all() and not torch.isnan(sp[0, :, 0, 0]).any()


def test_deterministic_bitwise(device):
    x = rand((2, 64, 40, 40), device, torch.float32).requires_grad_(True)
    module = CBAM(64).to(device)
    runs = []
    for _ in range(2):
        x.grad = None
        out = module(x)
        out.square().sum().backward()
        runs.append((out.detach().clone(), x.grad.clone()))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])


@pytest.mark.parametrize("kwargs", [{}, dict(pool=("avg",), mlp_bias=False, spatial_bn=False), dict(reduction=4, spatial_kernel=3)])
def test_cbam_module_matches_reference(device, kwargs):
    torch.manual_seed(0)
    module = CBAM(48, **kwargs).to(device).double().train()
    x = rand((2, 48, 12, 10), device).requires_grad_(True)
    x_ref = x.detach().clone().requires_grad_(True)
    out, want = module(x), cbam_reference(module, x_ref)
    torch.testing.assert_close(out, want)
    g = torch.randn_like(out)
    params = [p for p in module.parameters()]
    got = torch.autograd.grad(out, [x, *params], g)
    ref = torch.autograd.grad(want, [x_ref, *params], g)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b)
    assert "channels=48" in repr(module)


def test_cbam_bad_input(device):
    x = rand((1, 4, 3, 3), device)
    with pytest.raises(ValueError, match="x must have 4 dimensions"):
        ops.channel_pool(x[0])
    for empty, op in ((x[:, :0], ops.spatial_pool), (x[:, :, :0], ops.channel_pool)):  # a mean or max over nothing
        with pytest.raises(ValueError, match="C, H, W >= 1"):
            op(empty)
    with pytest.raises(TypeError, match="x must have dtype"):
        ops.spatial_pool(x.long())
    with pytest.raises(ValueError, match="channel_scale must have shape"):
        ops.spatial_pool(x, torch.ones(1, 3, device=device, dtype=x.dtype))
    with pytest.raises(ValueError, match="spatial_scale must have shape"):
        ops.cbam_apply(x, torch.ones(1, 4, device=device, dtype=x.dtype), torch.ones(1, 2, 3, 3, device=device, dtype=x.dtype))
    with pytest.raises(ValueError, match="must be on"):
        ops.cbam_apply(x, torch.ones(1, 4, device="meta", dtype=x.dtype), torch.ones(1, 1, 3, 3, device=device, dtype=x.dtype))
    with pytest.raises(ValueError, match=r"x must be \[B, 8, H, W\]"):
        CBAM(8).to(device).double()(x)
    with pytest.raises(ValueError, match="pool must be"):
        CBAM(8, pool=("min",))


def test_fusers_load_bevfusion_keys():
    conv = ConvFuser()
    keys = {k: tuple(v.shape) for k, v in conv.state_dict().items()}
    assert keys == {"0.weight": (256, 336, 3, 3), "1.weight": (256,), "1.bias": (256,), "1.running_mean": (256,),
                    "1.running_var": (256,), "1.num_batches_tracked": ()}  # expected_keys.tsv: fusion_layer.*
    fuser = CBAMFuser()
    result = fuser.load_state_dict(conv.state_dict(), strict=False)
    assert not result.unexpected_keys and all(k.startswith("attention.") for k in result.missing_keys)
    assert torch.equal(fuser[0].weight, conv[0].weight)
    cam, lidar = torch.randn(1, 80, 6, 6), torch.randn(1, 256, 6, 6)
    fuser.eval(), conv.eval()
    with torch.no_grad():
        base = conv([cam, lidar])
        out = fuser([cam, lidar])
    assert out.shape == base.shape == (1, 256, 6, 6)
    torch.testing.assert_close(out, cbam_reference(fuser.attention, base))


def test_opcheck(device):
    x = rand((2, 3, 4, 5), device).requires_grad_(True)
    cs, ss = (t.requires_grad_(True) for t in scales(x.detach()))
    torch.library.opcheck(torch.ops.attbev.channel_pool, (x,))
    torch.library.opcheck(torch.ops.attbev.spatial_pool, (x, cs))
    torch.library.opcheck(torch.ops.attbev.spatial_pool, (x, None))
    torch.library.opcheck(torch.ops.attbev.cbam_apply, (x, cs, ss))


def test_compile_fullgraph_cbam_family():
    module = CBAM(16).eval()
    x = torch.randn(2, 16, 9, 9)
    compiled = torch.compile(module, fullgraph=True)
    torch.testing.assert_close(compiled(x), module(x))
