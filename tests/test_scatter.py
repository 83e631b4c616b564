import pytest
import torch

from attbev_warp import ops
from attbev_warp.testing import BEVFUSION_RANGE, BEVFUSION_VOXEL_SIZE, random_cloud, real_frame_points

REDUCES = ["sum", "mean", "max"]


def case(n, c, m, device, dtype=torch.float32, seed=0):
    gen = torch.Generator().manual_seed(seed)
    feats = torch.randn((n, c), generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)
    p2v = torch.randint(-1, m, (n,), generator=gen).to(device)  # -1: dropped points
    return feats, p2v


@pytest.mark.parametrize("reduce", REDUCES)
@pytest.mark.parametrize("n, c, m", [(1, 1, 1), (100, 3, 7), (5000, 16, 1200), (300, 5, 1000)])
def test_matches_reference(device, reduce, n, c, m):
    feats, p2v = case(n, c, m, device)
    got = ops.dynamic_scatter(feats, p2v, m, reduce)
    torch.testing.assert_close(got, ops.dynamic_scatter_reference(feats, p2v, m, reduce))


@pytest.mark.parametrize("reduce", REDUCES)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_dtypes(device, reduce, dtype):
    feats, p2v = case(400, 4, 50, device, dtype)
    got = ops.dynamic_scatter(feats, p2v, 50, reduce)
    assert got.dtype == dtype
    want = ops.dynamic_scatter_reference(feats.double(), p2v, 50, reduce).to(dtype)
    torch.testing.assert_close(got, want)


def test_real_frame_mean(device):
    pts = real_frame_points(device)
    v = ops.voxelize(pts, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE)
    m = v.coords.shape[0]
    got = ops.dynamic_scatter(pts, v.point2voxel, m, "mean")
    torch.testing.assert_close(got, ops.dynamic_scatter_reference(pts, v.point2voxel, m, "mean"))
    # Every voxel mean lies inside its voxel (x, y, z columns).
    lo = torch.tensor(BEVFUSION_RANGE[:3], device=device)
    size = torch.tensor(BEVFUSION_VOXEL_SIZE, device=device)
    cell = torch.floor((got[:, :3] - lo) / size).int()
    assert (cell - v.coords[:, 1:]).abs().max() <= 1  # the mean of float32 points may round onto a face


@pytest.mark.parametrize("reduce", REDUCES)
def test_gradcheck(device, reduce):
    feats, p2v = case(60, 3, 9, device, torch.float64, seed=2)
    feats.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: ops.dynamic_scatter(f, p2v, 9, reduce), (feats,))


def test_max_gradient_ties_go_to_lowest_index(device):
    feats = torch.tensor([[1.0], [3.0], [3.0], [2.0], [3.0]], device=device, requires_grad=True)
    p2v = torch.tensor([0, 0, 0, 1, 0], device=device)
    out = ops.dynamic_scatter(feats, p2v, 2, "max")
    out.backward(torch.tensor([[10.0], [20.0]], device=device))
    assert out.flatten().tolist() == [3.0, 2.0]
    assert feats.grad.flatten().tolist() == [0.0, 10.0, 0.0, 20.0, 0.0]


def test_max_propagates_nan(device):
    feats = torch.tensor([[1.0], [float("nan")], [5.0]], device=device)
    out = ops.dynamic_scatter(feats, torch.zeros(3, dtype=torch.int64, device=device), 1, "max")
    assert torch.isnan(out).all()


def test_empty_voxels_and_out_of_range_ids(device):
    feats = torch.ones((4, 2), device=device)
    p2v = torch.tensor([0, 2, 7, -5], device=device)  # 7 and -5 are outside [0, 3): ignored
    for reduce in REDUCES:
        out = ops.dynamic_scatter(feats, p2v, 3, reduce)
        assert out.tolist() == [[1.0, 1.0], [0.0, 0.0], [1.0, 1.0]], reduce
    assert ops.dynamic_scatter(feats[:0], p2v[:0], 3).shape == (3, 2)
    assert ops.dynamic_scatter(feats, p2v, 0).shape == (0, 2)


def test_non_contiguous_features(device):
    base, p2v = case(200, 8, 30, device)
    feats = base.t().contiguous().t()[:, 1:6]  # column-major storage, column slice
    assert not feats.is_contiguous()
    for reduce in REDUCES:
        torch.testing.assert_close(ops.dynamic_scatter(feats, p2v, 30, reduce),
                                   ops.dynamic_scatter_reference(feats, p2v, 30, reduce))


def test_deterministic_bitwise(device):
    feats, p2v = case(20000, 8, 500, device, seed=5)
    feats.requires_grad_(True)
    runs = []
    for _ in range(3):
        feats.grad = None
        out = ops.dynamic_scatter(feats, p2v, 500, "mean")
        out.pow(2).sum().backward()
        runs.append((out.detach().clone(), feats.grad.clone()))
    for out, grad in runs[1:]:
        assert torch.equal(out, runs[0][0]) and torch.equal(grad, runs[0][1])


def test_does_not_touch_inputs(device):
    feats, p2v = case(100, 3, 10, device)
    before = feats.clone(), p2v.clone()
    ops.dynamic_scatter(feats, p2v, 10, "max")
    assert torch.equal(feats, before[0]) and torch.equal(p2v, before[1])


@pytest.mark.parametrize(
    "args, exc, match",
    [
        ((torch.zeros(5), torch.zeros(5, dtype=torch.int64), 2), ValueError, "features must have 2"),
        ((torch.zeros(5, 2, dtype=torch.int64), torch.zeros(5, dtype=torch.int64), 2), TypeError, "features must have dtype"),
        ((torch.zeros(5, 2), torch.zeros(4, dtype=torch.int64), 2), ValueError, "point2voxel must be"),
        ((torch.zeros(5, 2), torch.zeros(5), 2), TypeError, "point2voxel must have dtype"),
        ((torch.zeros(5, 2), torch.zeros(5, dtype=torch.int64, device="meta"), 2), ValueError, "must be on cpu"),
        ((torch.zeros(5, 2), torch.zeros(5, dtype=torch.int64), -1), ValueError, "num_voxels"),
        ((torch.zeros(5, 2), torch.zeros(5, dtype=torch.int64), 2.0), TypeError, "num_voxels"),
    ],
)
def test_bad_input(args, exc, match):
    with pytest.raises(exc, match=match):
        ops.dynamic_scatter(*args)
    with pytest.raises(ValueError, match="reduce must be"):
        ops.dynamic_scatter(torch.zeros(5, 2), torch.zeros(5, dtype=torch.int64), 2, "min")


@pytest.mark.parametrize("reduce", REDUCES)
def test_opcheck(device, reduce):
    feats, p2v = case(200, 4, 20, device)
    feats.requires_grad_(True)
    torch.library.opcheck(torch.ops.attbev.dynamic_scatter, (feats, p2v, 20, reduce))
    out, bounds, argmax = torch.ops.attbev.dynamic_scatter(feats.detach(), p2v, 20, reduce)
    torch.library.opcheck(torch.ops.attbev.dynamic_scatter_backward, (torch.randn_like(out), p2v, bounds, argmax, reduce))


def test_compile_fullgraph_voxel_family():
    """One torch.compile(fullgraph=True) smoke test of the voxel family: voxelize -> mean, and its backward."""
    pts = random_cloud(2000, seed=4)

    def encode(p):
        v = ops.voxelize(p, BEVFUSION_VOXEL_SIZE, BEVFUSION_RANGE)
        return ops.dynamic_scatter(p, v.point2voxel, v.coords.shape[0], "mean"), v.coords

    compiled = torch.compile(encode, fullgraph=True, dynamic=True)
    leaf_eager, leaf_comp = pts.clone().requires_grad_(True), pts.clone().requires_grad_(True)
    want, want_coords = encode(leaf_eager)
    got, got_coords = compiled(leaf_comp)
    assert torch.equal(got_coords, want_coords)
    torch.testing.assert_close(got, want)
    want.square().sum().backward()
    got.square().sum().backward()
    torch.testing.assert_close(leaf_comp.grad, leaf_eager.grad)
    hard = torch.compile(lambda p: ops.hard_voxelize(p, [1, 1, 1], [-5, -5, -5, 5, 5, 5], 4, 100), fullgraph=True)
    for g, w in zip(hard(pts), ops.hard_voxelize(pts, [1, 1, 1], [-5, -5, -5, 5, 5, 5], 4, 100)):
        assert torch.equal(g, w)
