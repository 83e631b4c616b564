import sys

import pytest
import torch
from torch.nn import functional as F

from attbev_warp.nn.sparse import BEVFusionSparseEncoder, SparseConv3d, SparseTensor, SubMConv3d
from conftest import requires_cuda
from test_bev_modules import expected
from attbev_warp.ops import sparse as sparse_ops
from attbev_warp.ops.voxelize import unique_keys


def random_sparse(device, b=2, shape=(9, 7, 6), c=3, density=0.3, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    active = torch.rand((b, *shape), generator=gen) < density
    idx = active.nonzero().int()
    feats = torch.randn((idx.shape[0], c), generator=gen, dtype=dtype)
    return SparseTensor(feats.to(device), idx.to(device), shape, b)


def dense_weight(conv):
    return conv.weight.permute(0, 4, 1, 2, 3)  # [Cout, kx, ky, kz, Cin] -> conv3d's [Cout, Cin, kx, ky, kz]


def test_subm_matches_dense_conv3d(device):
    x = random_sparse(device)
    conv = SubMConv3d(3, 4, 3, padding=1, bias=True).to(device).double()
    out = conv(x)
    assert torch.equal(out.indices, x.indices)
    dense = F.conv3d(x.dense(), dense_weight(conv), conv.bias, padding=1)
    i = x.indices.long()
    torch.testing.assert_close(out.features, dense.permute(0, 2, 3, 4, 1)[i[:, 0], i[:, 1], i[:, 2], i[:, 3]])


@pytest.mark.parametrize("kernel, stride, padding", [(3, 2, 1), ((1, 1, 3), (1, 1, 2), 0), (3, 1, 0), (2, 2, 0)])
def test_sparse_conv_matches_dense_conv3d(device, kernel, stride, padding):
    x = random_sparse(device, seed=1)
    conv = SparseConv3d(3, 5, kernel, stride=stride, padding=padding).to(device).double()
    out = conv(x)
    want = F.conv3d(x.dense(), dense_weight(conv), stride=stride, padding=padding)
    assert list(want.shape[2:]) == out.spatial_shape
    reach = F.conv3d((x.dense().abs().sum(1, keepdim=True) > 0).double(), torch.ones((1, 1, *conv.kernel_size), dtype=torch.float64, device=device),
                     stride=stride, padding=padding)[:, 0] > 0
    assert torch.equal(out.indices.long(), reach.nonzero())  # every reachable site, sorted by (b, x, y, z)
    torch.testing.assert_close(out.dense(), want * reach[:, None])


def test_gradients_match_dense(device):
    x = random_sparse(device, seed=2)
    x.features.requires_grad_(True)
    conv = SparseConv3d(3, 2, 3, stride=2, padding=1).to(device).double()
    out = conv(x)
    g = torch.randn_like(out.features)
    got = torch.autograd.grad(out.features, [x.features, conv.weight], g)
    dense_in = x.dense()
    want_out = F.conv3d(dense_in, dense_weight(conv), stride=2, padding=1)
    i = out.indices.long()
    picked = want_out.permute(0, 2, 3, 4, 1)[i[:, 0], i[:, 1], i[:, 2], i[:, 3]]
    want = torch.autograd.grad(picked, [x.features, conv.weight], g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)


def test_indice_key_reuses_maps_and_pairs(monkeypatch):
    x = random_sparse("cpu")
    a, b = SubMConv3d(3, 3, 3, indice_key="subm1").double(), SubMConv3d(3, 3, 3, indice_key="subm1").double()
    built = []
    monkeypatch.setattr(sparse_ops, "kernel_pairs", lambda kmap, n=None, f=sparse_ops.kernel_pairs: built.append(1) or f(kmap, n))
    y = a(x)
    assert len(x.indice_dict) == 1
    z = b(y)
    assert len(y.indice_dict) == 1 and y.indice_dict is x.indice_dict
    assert len(built) == 1  # the CPU default algorithm (pairs) builds the pairs once for both layers
    torch.testing.assert_close(z.features, b(a(random_sparse("cpu"))).features)  # the same without a shared cache


def test_kernel_map_bad_input():
    coords = torch.zeros((3, 4), dtype=torch.int32)
    with pytest.raises(ValueError, match="coords must be int32"):
        sparse_ops.kernel_map(coords[:, :3], (4, 4, 4), coords, 3)
    with pytest.raises(ValueError, match="kernel_size must be"):
        sparse_ops.output_sites(coords, (4, 4, 4), (3, 3), 1, 0)
    with pytest.raises(ValueError, match="smaller than kernel_size"):
        sparse_ops.output_sites(coords, (2, 4, 4), 3, 1, 0)
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        sparse_ops.output_sites(coords, (4, 4, 4), 3, 2, 1, batch_size=0)
    with pytest.raises(ValueError, match="indices int32"):
        SparseTensor(torch.zeros(3, 2), coords.long(), (4, 4, 4), 1)


@pytest.mark.parametrize("batch_size", [None, 2])  # the hash and the dense grid
def test_output_sites_check_their_coords(device, batch_size):
    """A batch id outside [0, batch_size) or a site outside the grid raises on both paths (the dense grid wrote a
    negative batch id's flags before its start and dropped ids >= batch_size, the hash kept them)."""
    good = torch.tensor([[0, 1, 2, 3], [1, 0, 0, 0], [1, 0, 0, 0]], dtype=torch.int32, device=device)
    out, _ = sparse_ops.output_sites(good, (4, 4, 4), 3, 2, 1, batch_size)  # a repeated row counts once
    assert torch.equal(out, sparse_ops.output_sites_reference(good, (4, 4, 4), 3, 2, 1)[0])
    bad = [([0, 4, 0, 0], r"x must lie in \[0, 4\), got \[0, 4\]"), ([0, 0, 0, -1], r"z must lie in \[0, 4\)"),
           ([-1, 0, 0, 0], r"batch id must lie in \[0(, 2)?\), got \[-1, 1\]")]
    if batch_size:
        bad.append(([2, 0, 0, 0], r"batch id must lie in \[0, 2\), got \[0, 2\]"))
    for row, match in bad:
        coords = torch.cat([good, torch.tensor([row], dtype=torch.int32, device=device)])
        with pytest.raises(ValueError, match="coords: " + match):
            sparse_ops.output_sites(coords, (4, 4, 4), 3, 2, 1, batch_size)


def test_sites_are_checked_once_per_forward(device, monkeypatch):
    """The encoder checks its input sites when it wraps them (one host sync), not again at each of its 4 strided
    layers' output_sites: check=False gives the same sites, and the layers pass it for a SparseTensor's sites."""
    x = random_sparse(device)
    kwargs = dict(kernel_size=3, stride=2, padding=1, batch_size=2)
    torch.testing.assert_close(sparse_ops.output_sites(x.indices, x.spatial_shape, check=False, **kwargs),
                               sparse_ops.output_sites(x.indices, x.spatial_shape, **kwargs))
    enc = BEVFusionSparseEncoder(in_channels=4, sparse_shape=(16, 16, 41), base_channels=4, output_channels=6,
                                 encoder_channels=((4, 4, 8), (8, 8, 8), (8, 8, 8), (8, 8))).to(device).eval()
    checked = []
    shipped = sparse_ops.check_sites
    monkeypatch.setattr(sparse_ops, "check_sites", lambda name, *a, **k: checked.append(name) or shipped(name, *a, **k))
    gen = torch.Generator().manual_seed(0)
    xyz = torch.stack([torch.randint(0, n, (300,), generator=gen) for n in (16, 16, 41)], 1)
    sites = torch.unique(torch.cat([torch.randint(0, 2, (300, 1), generator=gen), xyz], 1), dim=0).int().to(device)
    with torch.no_grad():
        enc(torch.randn(sites.shape[0], 4, device=device), sites, 2)
    assert checked.count("indices") == 1 and "coords" not in checked  # (CPU kernel maps check "in_coords": no sync)


def test_kernel_map_checks_its_inputs_on_cpu():
    """A site outside the grid would alias another site's key, a repeated one two rows: ValueError on CPU."""
    coords = torch.tensor([[0, 1, 2, 3], [0, 0, 4, 0]], dtype=torch.int32)
    with pytest.raises(ValueError, match=r"in_coords: y must lie in \[0, 4\), got \[2, 4\]"):
        sparse_ops.kernel_map(coords, (4, 4, 4), coords, 3, 1, 1)
    coords = torch.tensor([[0, 1, 2, 3], [1, 0, 0, 0], [0, 1, 2, 3]], dtype=torch.int32)
    with pytest.raises(ValueError, match="in_coords: 1 sites appear more than once"):
        sparse_ops.kernel_map(coords, (4, 4, 4), coords, 3, 1, 1)


@requires_cuda
def test_kernel_map_maps_a_repeated_site_to_its_first_row():
    """Not checked on CUDA (a host sync per map), but deterministic: the lowest row of a repeated site."""
    coords = torch.tensor([[0, 1, 2, 3], [1, 0, 0, 0], [0, 1, 2, 3], [1, 0, 0, 0]], dtype=torch.int32, device="cuda")
    for _ in range(3):
        kmap = sparse_ops.kernel_map(coords, (4, 4, 4), coords[:2], 1)
        assert kmap.tolist() == [[0, 1]]


def test_sparse_tensor_and_conv_bad_input():
    idx = torch.tensor([[0, 1, 2, 3], [1, 0, 0, 0]], dtype=torch.int32)
    feats = torch.zeros(2, 3)
    SparseTensor(feats, idx, (4, 4, 4), 2)  # valid
    for bad, match in (([[0, 4, 2, 3], [1, 0, 0, 0]], "x must lie in \\[0, 4\\)"), ([[0, 1, 2, 3], [-1, 0, 0, 0]], "batch id"),
                       ([[0, 1, 2, 3], [2, 0, 0, 0]], "batch id must lie in \\[0, 2\\)"),
                       ([[0, 1, 2, 3], [0, 1, 2, 3]], "1 sites appear more than once")):
        with pytest.raises(ValueError, match=match):
            SparseTensor(feats, torch.tensor(bad, dtype=torch.int32), (4, 4, 4), 2)
    with pytest.raises(ValueError, match="SubMConv3d: features must have 5 channels, got 3"):
        SubMConv3d(5, 2, 3)(SparseTensor(feats, idx, (4, 4, 4), 2))
    for algorithm in sparse_ops.ALGORITHMS:  # an entry past M_in would read outside features (the fused kernel)
        for kmap in ([[0, 1, 1000000]], [[0, -2, 1]]):
            with pytest.raises(ValueError, match=r"kmap entries must lie in \[-1, M_in = 2\)"):
                sparse_ops.sparse_conv(torch.randn(2, 4), torch.randn(3, 1, 4), torch.tensor(kmap, dtype=torch.int32),
                                       algorithm)


@pytest.mark.parametrize("algorithm", sparse_ops.ALGORITHMS)
def test_empty_input_flows_through_the_encoder(device, algorithm):
    enc = BEVFusionSparseEncoder(in_channels=4, sparse_shape=(16, 16, 41), base_channels=4, output_channels=6,
                                 encoder_channels=((4, 4, 8), (8, 8, 8), (8, 8, 8), (8, 8)),
                                 algorithm=algorithm).to(device).eval()
    with torch.no_grad():
        bev = enc(torch.zeros(0, 4, device=device), torch.zeros(0, 4, dtype=torch.int32, device=device), 2)
    assert bev.shape == (2, 12, 2, 2) and not bev.any()


def test_opcheck(device):
    x = random_sparse(device)
    torch.library.opcheck(torch.ops.attbev.sparse_kernel_map, (x.indices, x.indices, x.spatial_shape, [3, 3, 3], [1, 1, 1], [1, 1, 1]))
    for dense_batches in (0, 2):
        torch.library.opcheck(torch.ops.attbev.sparse_output_sites,
                              (x.indices, [5, 4, 3], [3, 3, 3], [2, 2, 2], [1, 1, 1], dense_batches))


def test_sparse_encoder_keys_and_layout(device):
    enc = BEVFusionSparseEncoder()
    got = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert got == expected("pts_middle_encoder")
    small = BEVFusionSparseEncoder(in_channels=4, sparse_shape=(16, 16, 41), base_channels=4, output_channels=6,
                                   encoder_channels=((4, 4, 8), (8, 8, 8), (8, 8, 8), (8, 8))).to(device).double().eval()
    x = random_sparse(device, b=2, shape=(16, 16, 41), c=4, density=0.02, seed=3)
    with torch.no_grad():
        bev = small(x.features, x.indices, 2)
        dense = small.conv_out(small.encoder_layers(small.conv_input(x))).dense()  # z: 41 -> 21 -> 11 -> 5 -> 2
    assert dense.shape == (2, 6, 2, 2, 2) and bev.shape == (2, 12, 2, 2)
    for c in range(6):
        for z in range(2):
            assert torch.equal(bev[:, c * 2 + z], dense[:, c, :, :, z])  # channel c * 2 + z, rows x, columns y


def _small_encoder(device, seed=0):
    """A small encoder with non-trivial BatchNorm statistics and affine parameters (float64, eval mode)."""
    torch.manual_seed(seed)
    enc = BEVFusionSparseEncoder(in_channels=4, sparse_shape=(16, 16, 41), base_channels=4, output_channels=6,
                                 encoder_channels=((4, 4, 8), (8, 8, 8), (8, 8, 8), (8, 8)))
    for m in enc.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            for t in (m.weight, m.bias, m.running_mean):
                t.data.uniform_(-1, 1)
            m.running_var.data.uniform_(0.5, 2)
    return enc.to(device).double().eval()


@pytest.mark.parametrize("algorithm", sparse_ops.ALGORITHMS)
def test_inference_folds_batchnorm_into_the_convolutions(device, algorithm):
    """Eval + no_grad folds each BatchNorm into its convolution (cached weight and bias): the same encoder output
    as the unfolded eval forward (autograd on), and a parameter or buffer changed in place is picked up."""
    enc = _small_encoder(device)
    for m in enc.modules():
        if hasattr(m, "algorithm"):
            m.algorithm = algorithm
    x = random_sparse(device, b=2, shape=(16, 16, 41), c=4, density=0.05, seed=3)
    unfolded = enc(x.features, x.indices, 2).detach()
    with torch.no_grad():
        folded = enc(x.features, x.indices, 2)
        assert enc.conv_input[0]._inference is not None  # the folded path ran
        torch.testing.assert_close(folded, unfolded)
        assert torch.equal(enc(x.features, x.indices, 2), folded)  # cached weights: the same result
        enc.encoder_layers.encoder_layer2[0].bn2.running_mean.add_(0.5)
        enc.conv_out[0].weight.mul_(2)
        changed = enc(x.features, x.indices, 2)
    torch.testing.assert_close(changed, enc(x.features, x.indices, 2).detach())
    assert not torch.allclose(changed, folded)


@pytest.mark.parametrize("algorithm", ["auto", "fused"])
def test_inference_folding_under_autocast(algorithm):
    """bfloat16 autocast on CPU: the folded weights are cast once (to bfloat16 for the GEMMs, to float32 for the
    fused kernel, which multiplies in float32); close to the float32 forward."""
    enc = _small_encoder("cpu").float()
    for m in enc.modules():
        if hasattr(m, "algorithm"):
            m.algorithm = algorithm
    x = random_sparse("cpu", b=2, shape=(16, 16, 41), c=4, density=0.05, seed=3, dtype=torch.float32)
    with torch.no_grad():
        want = enc(x.features, x.indices, 2)
        with torch.autocast("cpu", torch.bfloat16):
            got = enc(x.features, x.indices, 2)
    assert got.dtype == torch.bfloat16
    weight, bias = enc.conv_input[0]._inference[1]
    cached = torch.float32 if algorithm == "fused" else torch.bfloat16
    assert weight.dtype == bias.dtype == cached
    torch.testing.assert_close(got.float(), want, rtol=0.05, atol=0.05 * want.abs().max().item())


@pytest.mark.parametrize("algorithm, block_bytes", [
    ("gather_gemm", sparse_ops.BLOCK_BYTES), ("gather_gemm", 1000), ("fused", 1000), ("pairs", 1000),  # 1 block; 2-row blocks
])
def test_sparse_conv_op_gradcheck_determinism_and_opcheck(device, algorithm, block_bytes, monkeypatch):
    """Cout = 3 also checks the fused kernel's padding to 4 output channels per thread."""
    monkeypatch.setattr(sparse_ops, "BLOCK_BYTES", block_bytes)
    x = random_sparse(device, shape=(5, 4, 3), c=2, density=0.4, seed=5)
    kmap = sparse_ops.kernel_map(x.indices, x.spatial_shape, x.indices, 3, 1, 1)
    assert len(list(sparse_ops._column_blocks(x.features, kmap))) == (1 if block_bytes > 10**6 else -(-kmap.shape[1] // 2))
    feats = x.features.clone().requires_grad_(True)
    weight = torch.randn((3, 27, 2), dtype=torch.float64, device=device, requires_grad=True)
    bias = torch.randn(3, dtype=torch.float64, device=device, requires_grad=True)
    conv = lambda f, w, b=None: sparse_ops.sparse_conv(f, w, kmap, algorithm, bias=b)  # noqa: E731
    assert torch.autograd.gradcheck(conv, (feats, weight))
    assert torch.autograd.gradcheck(conv, (feats, weight, bias))
    torch.testing.assert_close(conv(feats, weight, bias), conv(feats, weight) + bias)
    runs = [torch.autograd.grad(conv(feats, weight, bias).square().sum(), (feats, weight, bias)) for _ in range(2)]
    assert all(torch.equal(a, b) for a, b in zip(*runs))
    if algorithm == "pairs":
        pairs = sparse_ops.kernel_pairs(kmap, x.indices.shape[0])
        torch.library.opcheck(torch.ops.attbev.sparse_conv_pairs, (feats, weight, *pairs))
    else:
        for b in (None, bias):
            torch.library.opcheck(torch.ops.attbev.sparse_conv, (feats, weight, kmap, algorithm, b))
    with pytest.raises(ValueError, match="weight must be"):
        sparse_ops.sparse_conv(feats, weight[:, :26], kmap)
    with pytest.raises(ValueError, match="bias must be"):
        sparse_ops.sparse_conv(feats, weight, kmap, bias=bias[:2])


def test_transpose_kernel_map():
    kmap = torch.tensor([[0, -1, 2], [2, 0, -1]], dtype=torch.int32)  # [offset, output] -> input
    assert sparse_ops.transpose_kernel_map(kmap, 3).tolist() == [[0, -1, 2], [1, -1, 0]]  # [offset, input] -> output


@pytest.mark.parametrize("shape, kernel, stride, padding", [
    ((9, 7, 6), 3, 1, 1), ((9, 7, 6), (3, 2, 1), (2, 1, 2), (1, 0, 1)), ((11, 9, 7), (1, 1, 3), (1, 1, 2), 0),
])
def test_index_maps_match_their_references(device, shape, kernel, stride, padding, monkeypatch):
    x = random_sparse(device, shape=shape, seed=3)
    out, out_shape = sparse_ops.output_sites(x.indices, shape, kernel, stride, padding)  # hash dedup
    ref, ref_shape = sparse_ops.output_sites_reference(x.indices, shape, kernel, stride, padding)
    assert out_shape == ref_shape and torch.equal(out, ref)
    dense, _ = sparse_ops.output_sites(x.indices, shape, kernel, stride, padding, batch_size=2)  # flags on the grid
    assert torch.equal(dense, ref)
    with monkeypatch.context() as m:  # a grid too sparse for its candidates goes through the hash
        m.setattr(sparse_ops, "DENSE_SITES_PER_CANDIDATE", 0)
        calls = []
        m.setattr(sparse_ops, "unique_keys", lambda *a: calls.append(1) or unique_keys(*a))
        assert torch.equal(sparse_ops.output_sites(x.indices, shape, kernel, stride, padding, batch_size=2)[0], ref)
        assert calls == [1]
    for sites in (out, x.indices[: x.indices.shape[0] // 2]):
        kmap = sparse_ops.kernel_map(x.indices, shape, sites, kernel, stride, padding)
        assert torch.equal(kmap, sparse_ops.kernel_map_reference(x.indices, shape, sites, kernel, stride, padding))
    none = x.indices[:0]
    assert torch.equal(sparse_ops.kernel_map_reference(none, shape, out, kernel, stride, padding),
                       sparse_ops.kernel_map(none, shape, out, kernel, stride, padding))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_fused_and_gather_gemm_agree(device, dtype):
    """The Warp gather_conv kernel, the per-offset pairs and the gather + GEMM path give the same convolution and
    feature gradient (float32 accumulation for half inputs); 'auto' picks fused on CUDA for these channels (8 -> 16),
    pairs on CPU."""
    x = random_sparse(device, shape=(12, 10, 8), c=8, density=0.3, seed=7, dtype=dtype)
    kmap = sparse_ops.kernel_map(x.indices, x.spatial_shape, x.indices, 3, 1, 1)
    weight = torch.randn((16, 27, 8), device=device).to(dtype) * 0.2
    outs = {}
    for algorithm in ("fused", "pairs", "gather_gemm"):
        feats = x.features.clone().requires_grad_(True)
        out = sparse_ops.sparse_conv(feats, weight, kmap, algorithm)
        out.float().square().sum().backward()
        outs[algorithm] = (out.float(), feats.grad.float())
    # pairs rounds each offset's half GEMM result before its float32 sum: a few bf16 ulps at |values| ~ 5
    tol = {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 2e-2, "atol": 1e-1}
    for other in ("fused", "pairs"):
        for a, b in zip(outs[other], outs["gather_gemm"]):
            torch.testing.assert_close(a, b, **tol)
    auto = sparse_ops.sparse_conv(x.features, weight, kmap)
    assert torch.equal(auto.float(), outs["fused" if device.type == "cuda" else "pairs"][0])
    with pytest.raises(ValueError, match="algorithm must be one of"):
        sparse_ops.sparse_conv(x.features, weight, kmap, "winograd")
    other = sparse_ops.kernel_pairs(kmap[:26])  # the pairs of another map
    with pytest.raises(ValueError, match="pairs must be kernel_pairs"):
        sparse_ops.sparse_conv(x.features, weight, kmap, "pairs", other)
    with pytest.raises(ValueError, match="pairs were ordered for"):
        sparse_ops.sparse_conv(x.features, weight, kmap, "pairs", sparse_ops.kernel_pairs(kmap, x.features.shape[0] + 1))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.float64])
def test_pair_sums_kernel_matches_index_add(device, dtype):
    """The Warp CSR sum (CUDA's path) and CPU's index_add_ add each output's pair rows in the same order."""
    x = random_sparse(device, shape=(8, 7, 5), c=4, density=0.4, seed=11, dtype=dtype)
    kmap = sparse_ops.kernel_map(x.indices, x.spatial_shape, x.indices, 3, 1, 1)
    pairs = sparse_ops.kernel_pairs(kmap, x.indices.shape[0])
    assert pairs.output_starts[-1] == pairs.outputs.shape[0] and pairs.input_starts[-1] == pairs.inputs.shape[0]
    assert torch.equal(pairs.outputs[pairs.by_output.long()], pairs.outputs.sort().values)
    products = torch.randn((pairs.outputs.shape[0], 5), device=device).to(dtype)
    acc = torch.float64 if dtype == torch.float64 else torch.float32
    # CPU's index_add_ is serial in pair order (CUDA's races with atomics: not a reference)
    want = torch.zeros((kmap.shape[1], 5), dtype=acc).index_add_(0, pairs.outputs.cpu(), products.cpu().to(acc))
    assert torch.equal(sparse_ops._sum_pair_rows(products, pairs.by_output, pairs.output_starts).cpu(), want)


@pytest.mark.parametrize("dtype, channels", [(torch.float32, 8), (torch.float16, 24), (torch.float64, 2), (torch.float32, 3)])
def test_gather_rows(device, dtype, channels):
    """The Warp row gather (rows of whole 16-byte units; 3 float32 channels take index_select) = index_select."""
    x = torch.randn((50, channels), device=device).to(dtype)
    index = torch.randint(0, 50, (200,), device=device)
    assert torch.equal(sparse_ops._gather_rows(x, index), x.index_select(0, index))
    assert sparse_ops._gather_rows(x[:0], index[:0]).shape == (0, channels)


@pytest.mark.parametrize("dtype, channels", [(torch.float32, 8), (torch.float16, 16), (torch.float64, 2), (torch.float32, 5)])
def test_column_blocks(device, dtype, channels, monkeypatch):
    """gather_gemm's columns (Warp's gather_columns on CUDA for rows of whole 16-byte units, index_select of a
    zero-padded copy otherwise) = the K inputs of each output side by side, zeros for -1, in blocks of rows."""
    x = torch.randn((40, channels), device=device).to(dtype)
    index = torch.randint(-1, 40, (6, 33), device=device, dtype=torch.int32)
    want = torch.where(index.T[..., None] >= 0, x[index.T.long().clamp(min=0)], 0).reshape(33, -1)
    monkeypatch.setattr(sparse_ops, "BLOCK_BYTES", 6 * channels * x.element_size() * 10)  # 10 rows per block
    blocks = list(sparse_ops._column_blocks(x, index))
    assert [(i, j) for i, j, _ in blocks] == [(0, 10), (10, 20), (20, 30), (30, 33)]
    assert torch.equal(torch.cat([c for _, _, c in blocks]), want)


def test_row_gathers_of_misaligned_rows(device):
    """Rows at an odd storage offset are not moved as 16-byte units (they would fault on CUDA): torch gathers them."""
    x = torch.empty(40 * 8 + 1, device=device)[1:].view(40, 8).normal_()
    assert x.data_ptr() % 16 and sparse_ops._units(x) == 0 and sparse_ops._units(x.clone()) == 2
    index = torch.randint(-1, 40, (6, 33), device=device, dtype=torch.int32)
    want = torch.where(index.T[..., None] >= 0, x[index.T.long().clamp(min=0)], 0).reshape(33, -1)
    assert torch.equal(next(sparse_ops._column_blocks(x, index))[2], want)
    rows = index[0].long().clamp(min=0)
    assert torch.equal(sparse_ops._gather_rows(x, rows), x.index_select(0, rows))


def test_pairs_backward_without_input_order(device):
    """Pairs built without num_inputs (under no_grad, say) still give the same gradients: the backward orders them."""
    x = random_sparse(device, shape=(6, 5, 4), c=3, density=0.4, seed=12)
    kmap = sparse_ops.kernel_map(x.indices, x.spatial_shape, x.indices, 3, 1, 1)
    weight = torch.randn((2, 27, 3), dtype=torch.float64, device=device, requires_grad=True)
    grads = []
    for pairs in (sparse_ops.kernel_pairs(kmap), sparse_ops.kernel_pairs(kmap, x.indices.shape[0])):
        feats = x.features.clone().requires_grad_(True)
        sparse_ops.sparse_conv(feats, weight, kmap, "pairs", pairs).square().sum().backward()
        grads.append((feats.grad, weight.grad.clone()))
        weight.grad = None
    assert pairs.by_input is not None and all(torch.equal(a, b) for a, b in zip(*grads))


def test_unkeyed_submanifold_layers_share_one_map(monkeypatch):
    """Layers without indice_key on the same sites build one map (a SparseBasicBlock's two convs); other sites
    get their own."""
    x = random_sparse("cpu")
    built = []
    monkeypatch.setattr(sparse_ops, "kernel_map", lambda *a, f=sparse_ops.kernel_map: built.append(1) or f(*a))
    a, b = SubMConv3d(3, 3, 3).double(), SubMConv3d(3, 3, 3).double()
    z = b(a(x))
    assert len(built) == 1
    torch.testing.assert_close(z.features, b(a(random_sparse("cpu"))).features)  # a fresh cache: the same result
    assert len(built) == 2
    SubMConv3d(3, 3, 3).double()(SparseTensor(x.features, x.indices.clone(), x.spatial_shape, x.batch_size,
                                              x.indice_dict))
    assert len(built) == 3  # equal values in another tensor: not assumed to be the same sites


@pytest.fixture
def threads():
    """torch.set_num_threads for one test, restored after it."""
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


def _sorted_by_site(t) -> tuple[torch.Tensor, torch.Tensor]:
    """(indices, features) of a SparseTensor or spconv SparseConvTensor with rows ordered by (b, x, y, z)."""
    i = t.indices.long()
    order = torch.sort(((i[:, 0] * 1000 + i[:, 1]) * 1000 + i[:, 2]) * 1000 + i[:, 3]).indices
    return t.indices[order], t.features[order]


@pytest.mark.parametrize("subm, cin, cout, kernel, stride, padding", [
    (True, 3, 5, (3, 1, 3), 1, 0), (True, 8, 8, 3, 1, 1),
    (False, 4, 6, 3, (2, 1, 2), (1, 0, 1)), (False, 8, 8, (1, 1, 3), (1, 1, 2), 0),
])
def test_layers_match_spconv(subm, cin, cout, kernel, stride, padding, threads):
    """Against spconv 2.3.8 on CPU (skipped without it: pip install spconv==2.3.8) with the same weights, batch 2,
    asymmetric axes: the same output sites and features, and backend='spconv' gives spconv's result."""
    spconv = pytest.importorskip("spconv.pytorch")
    threads(1)  # for the direct spconv calls: its CPU convolution races with more (backend='spconv' does this itself)
    x = random_sparse("cpu", b=2, shape=(9, 7, 6), c=cin, density=0.3, seed=3, dtype=torch.float32)
    if subm:
        ours, theirs = SubMConv3d(cin, cout, kernel, padding=padding), spconv.SubMConv3d(cin, cout, kernel, bias=False)
        via = SubMConv3d(cin, cout, kernel, padding=padding, backend="spconv")
    else:
        ours = SparseConv3d(cin, cout, kernel, stride, padding)
        theirs = spconv.SparseConv3d(cin, cout, kernel, stride=stride, padding=padding, bias=False)
        via = SparseConv3d(cin, cout, kernel, stride, padding, backend="spconv")
    via.load_state_dict(ours.state_dict())
    with torch.no_grad():
        theirs.weight.copy_(ours.weight)  # spconv 2's [Cout, kx, ky, kz, Cin], as ours
        got = ours(x)
        # contiguous: spconv misreads the column-major indices torch.nonzero returns (and raises nothing)
        want = theirs(spconv.SparseConvTensor(x.features, x.indices.contiguous(), x.spatial_shape, x.batch_size))
        routed = via(x)
    assert got.spatial_shape == list(want.spatial_shape) == routed.spatial_shape
    (gi, gf), (wi, wf), (ri, rf) = _sorted_by_site(got), _sorted_by_site(want), _sorted_by_site(routed)
    assert gi.shape[0] > 20 and torch.equal(gi, wi) and torch.equal(ri, wi)
    torch.testing.assert_close(gf, wf, rtol=1e-5, atol=1e-5)
    assert torch.equal(rf, wf)


def test_encoder_on_the_spconv_backend(threads):
    """The same encoder and weights on spconv: the same BEV, call after call at 2+ threads (the backend's guard);
    bad backends are named. (spconv 2.3.8's CPU build has no backward: it asks for a CUDA stream.)"""
    pytest.importorskip("spconv.pytorch")
    kw = dict(in_channels=4, sparse_shape=(16, 16, 41), base_channels=4, output_channels=6,
              encoder_channels=((4, 4, 8), (8, 8, 8), (8, 8, 8), (8, 8)))
    ours, via = BEVFusionSparseEncoder(**kw).eval(), BEVFusionSparseEncoder(**kw, backend="spconv").eval()
    via.load_state_dict(ours.state_dict())
    x = random_sparse("cpu", b=2, shape=(16, 16, 41), c=4, density=0.02, seed=3, dtype=torch.float32)
    threads(max(2, torch.get_num_threads()))  # where spconv races unless the backend guards it
    with torch.no_grad():
        want = ours(x.features, x.indices, 2)
        for _ in range(5):  # ~100 spconv convolutions: unguarded, about one in 75 is wrong
            torch.testing.assert_close(via(x.features, x.indices, 2), want, rtol=1e-5, atol=1e-7)
    assert "backend='spconv'" in repr(via.conv_input[0])
    with pytest.raises(ValueError, match="backend must be one of"):
        SubMConv3d(4, 4, 3, backend="torchsparse")


def test_spconv_backend_shares_maps_per_key():
    spconv = pytest.importorskip("spconv.pytorch")
    x = random_sparse("cpu", b=2, shape=(9, 7, 6), c=4, density=0.3, seed=3, dtype=torch.float32)
    first = SubMConv3d(4, 4, 3, indice_key="k", backend="spconv")
    second = SubMConv3d(4, 4, 3, indice_key="k", backend="spconv")
    with torch.no_grad():
        y = first(x)
        assert isinstance(y.indice_dict.get("k"), spconv.core.IndiceData)
        maps = y.indice_dict["k"]
        assert second(y).indice_dict["k"] is maps  # reused, not rebuilt


def test_spconv_backend_without_spconv(monkeypatch):
    monkeypatch.setitem(sys.modules, "spconv.pytorch", None)  # import spconv.pytorch now raises ImportError
    with pytest.raises(ImportError, match="backend='spconv' needs spconv"):
        SparseConv3d(4, 4, 3, 2, 1, backend="spconv")
    assert SparseConv3d(4, 4, 3, 2, 1).backend == "attbev"
