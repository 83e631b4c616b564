"""Sparse 3D convolution (spconv-like API) on Warp kernel maps and torch GEMMs.

Convolution is ``attbev_warp.ops.sparse.sparse_conv`` (its ``algorithm="auto"``: on CUDA a fused
Warp kernel for narrow layers and one GEMM over the gathered K inputs of each output site for the
others, per-offset GEMMs over the active pairs on CPU); kernel maps and pairs are built once per
``indice_key``. Every algorithm sums in a fixed order with no racing additions, so outputs and
gradients are bit-identical run to run.

``backend="spconv"`` (the layers and the encoder) runs the same modules and weights on spconv 2.x
(``pip install spconv``, or a CUDA build such as ``spconv-cu120``) for comparison or for users who
already depend on it: each convolution hands its SparseTensor to the spconv layer of the same
configuration with this module's weight; spconv's maps travel in the tensor's ``indice_dict`` under
its string keys (layers sharing an ``indice_key`` reuse them, as in spconv). BatchNorm, ReLU and
``dense()`` stay ours. The default, ``"attbev"``, needs no spconv. On CPU spconv's layers run on one
torch thread: with more, spconv 2.3.8's CPU convolution sometimes returns wrong values (a race; cf.
traveller59/spconv#679). Its CPU build has no backward (it asks for a CUDA stream): training through
``backend="spconv"`` needs a CUDA build.
"""

from __future__ import annotations

import contextlib
from typing import Sequence

import torch
from torch import Tensor, nn

from attbev_warp.nn.layers import fold_batchnorm, versions
from attbev_warp.ops import sparse as sparse_ops

BACKENDS = ("attbev", "spconv")


@contextlib.contextmanager
def _one_cpu_thread(device: torch.device):
    """torch's intra-op threads set to 1 for the block on CPU: spconv 2.3.8's CPU convolution races with more
    (2 threads: 4 of 300 identical SubM calls returned other values, off by ~0.4; 1 thread: 0 of 300)."""
    threads = torch.get_num_threads()
    if device.type != "cpu" or threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _spconv():
    """spconv.pytorch, imported on first use (an optional dependency)."""
    try:
        import spconv.pytorch as spconv
    except ImportError as e:
        raise ImportError("backend='spconv' needs spconv 2.x: pip install spconv (CPU) or spconv-cu120 (CUDA 12)") from e
    return spconv


class SparseTensor:
    """Active sites of a [B, C, X, Y, Z] grid: ``features [M, C]``, ``indices int32 [M, 4]`` as (b, x, y, z),
    distinct rows. ``indice_dict`` caches kernel maps per ``indice_key`` across layers.

    ``check`` (on for tensors users build; layers skip it for the tensors they make) validates the indices:
    batch ids in [0, batch_size), coordinates inside spatial_shape, no site twice (a sort and one host sync).
    """

    def __init__(self, features: Tensor, indices: Tensor, spatial_shape: Sequence[int], batch_size: int, indice_dict=None,
                 check: bool = True):
        if features.dim() != 2 or indices.shape != (features.shape[0], 4) or indices.dtype != torch.int32:
            raise ValueError(
                f"features must be [M, C] and indices int32 [M, 4]; got {tuple(features.shape)} and "
                f"{tuple(indices.shape)} {indices.dtype}"
            )
        self.features, self.indices = features, indices
        self.spatial_shape, self.batch_size = [int(s) for s in spatial_shape], int(batch_size)
        self.indice_dict = {} if indice_dict is None else indice_dict
        if check:
            sparse_ops.check_sites("indices", indices, self.spatial_shape, self.batch_size)

    def replace_feature(self, features: Tensor) -> "SparseTensor":
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict, check=False)

    def dense(self) -> Tensor:
        """[B, C, X, Y, Z] with inactive sites exactly 0."""
        out = self.features.new_zeros((self.batch_size, *self.spatial_shape, self.features.shape[1]))
        i = self.indices.long()
        out[i[:, 0], i[:, 1], i[:, 2], i[:, 3]] = self.features
        return out.permute(0, 4, 1, 2, 3).contiguous()


class _SparseConv(nn.Module):
    subm = False

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, padding=0, bias: bool = False,
                 indice_key: str | None = None, algorithm: str = "auto", backend: str = "attbev"):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        sparse_ops.resolve_algorithm(algorithm, "cpu", in_channels, out_channels)  # validates the name
        self.algorithm = algorithm
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.backend = backend
        if backend == "spconv":
            _spconv()  # fail here, not at the first forward, when it is missing
        self._spconv_layer: list = []  # backend="spconv": its layer, outside the module tree (no keys of its own)
        self._inference: tuple | None = None  # (key, (weight, bias)) of _inference_weight
        self.kernel_size = sparse_ops._triple("kernel_size", kernel_size, 1)
        self.stride = [1, 1, 1] if self.subm else sparse_ops._triple("stride", stride, 1)
        # A submanifold kernel is centred on its site whatever padding says, as in spconv.
        self.padding = [k // 2 for k in self.kernel_size] if self.subm else sparse_ops._triple("padding", padding, 0)
        self.indice_key = indice_key
        # spconv 2 layout [Cout, kx, ky, kz, Cin]: spconv and mmdet3d BEVFusion weights load as they are.
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        fan_in = in_channels * self.kernel_size[0] * self.kernel_size[1] * self.kernel_size[2]
        nn.init.uniform_(self.weight, -fan_in**-0.5, fan_in**-0.5)

    def _sites(self, x: SparseTensor, algorithm: str) -> list:
        """[out_coords, out_shape, kmap, pairs or None], shared by the layers of one ``indice_key`` (the pairs are
        built once, by the first of them that convolves with the ``pairs`` algorithm). A submanifold map depends
        only on the sites, so without a key it is shared by the layers on the same ``indices`` tensor."""
        if self.indice_key is not None:
            key = (self.indice_key, self.subm, tuple(self.kernel_size), tuple(self.stride), tuple(self.padding))
        else:
            key = (None, id(x.indices), tuple(self.kernel_size)) if self.subm else None
        entry = x.indice_dict.get(key) if key is not None else None
        if entry is not None and key[0] is None and entry[0] is not x.indices:  # held by the entry: ids not reused
            entry = None
        if entry is None:
            if self.subm:
                out_coords, out_shape = x.indices, x.spatial_shape
            else:
                # x's sites were checked when x was built (or made by a layer): no second check, no host sync
                out_coords, out_shape = sparse_ops.output_sites(x.indices, x.spatial_shape, self.kernel_size, self.stride,
                                                                self.padding, x.batch_size, check=False)
            kmap = sparse_ops.kernel_map(x.indices, x.spatial_shape, out_coords, self.kernel_size, self.stride, self.padding)
            entry = [out_coords, out_shape, kmap, None]
            if key is not None:
                x.indice_dict[key] = entry
        if algorithm == "pairs" and entry[3] is None:  # by input too when a backward may come
            entry[3] = sparse_ops.kernel_pairs(entry[2], x.indices.shape[0] if torch.is_grad_enabled() else None)
        return entry

    def _spconv_forward(self, x: SparseTensor) -> SparseTensor:
        spconv = _spconv()
        if not self._spconv_layer:
            make = spconv.SubMConv3d if self.subm else spconv.SparseConv3d
            layer = make(self.in_channels, self.out_channels, self.kernel_size, stride=self.stride, padding=self.padding,
                         bias=self.bias is not None, indice_key=self.indice_key)
            self._spconv_layer.append(layer)
        layer = self._spconv_layer[0]
        layer.weight = self.weight  # spconv 2's [Cout, kx, ky, kz, Cin]: this module's parameter as it is
        layer.bias = self.bias
        # spconv reads the raw buffers: strided indices (torch.nonzero returns them column-major) give wrong
        # outputs without an error, so both go in contiguous.
        t = spconv.SparseConvTensor(x.features.contiguous(), x.indices.contiguous(), x.spatial_shape, x.batch_size,
                                    indice_dict=x.indice_dict)
        with _one_cpu_thread(x.features.device):
            out = layer(t)
        # spconv returns a copy of the dict with its map added: pass that on, so the next layer of the key reuses it
        return SparseTensor(out.features, out.indices, out.spatial_shape, x.batch_size, out.indice_dict, check=False)

    def _inference_weight(self, dtype: torch.dtype, bn: "SparseBatchNorm1d | None") -> tuple[Tensor, Tensor | None]:
        """(weight [Cout, K, Cin], bias) in ``dtype`` with an eval-mode ``bn`` that follows folded in (output
        channel o scaled by gamma / sqrt(var + eps), shifted by beta - mean * scale), for inference without
        autograd. The weight is a view of a contiguous [K, Cin, Cout] tensor, the layout sparse_conv reads in
        place. Cached until a parameter or buffer involved changes (its storage or in-place version)."""
        sources = (self.weight, self.bias) + ((bn.weight, bn.bias, bn.running_mean, bn.running_var) if bn else ())
        key = (dtype, bn is not None, versions(sources))
        if self._inference is not None and self._inference[0] == key:
            return self._inference[1]
        w = self.weight.detach().reshape(self.out_channels, -1, self.in_channels).double()
        b = None if self.bias is None else self.bias.detach().double()
        if bn is not None:
            with torch.no_grad():
                w, b = fold_batchnorm(w, b, bn, torch.float64)
        w = w.to(dtype).permute(1, 2, 0).contiguous().permute(2, 0, 1)
        self._inference = (key, (w, None if b is None else b.to(dtype)))
        return self._inference[1]

    def forward(self, x: SparseTensor, bn: "SparseBatchNorm1d | None" = None) -> SparseTensor:
        """The convolution; ``bn`` (inference without autograd, eval mode: see SparseConvBNReLU) is folded in."""
        if x.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__}: features must have {self.in_channels} channels, got {x.features.shape[1]}")
        if self.backend == "spconv":
            return self._spconv_forward(x)
        device = x.features.device.type
        algorithm = sparse_ops.resolve_algorithm(self.algorithm, device, self.in_channels, self.out_channels)
        out_coords, out_shape, kmap, pairs = self._sites(x, algorithm)
        if torch.is_grad_enabled():
            weight, bias = self.weight.reshape(self.out_channels, -1, self.in_channels), self.bias
        else:
            dtype = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else x.features.dtype
            weight, bias = self._inference_weight(sparse_ops.weight_dtype(algorithm, dtype), bn)
        out = sparse_ops.sparse_conv(x.features, weight, kmap, algorithm, pairs, bias)
        return SparseTensor(out, out_coords, out_shape, x.batch_size, x.indice_dict, check=False)

    def _folds(self, bn: nn.Module) -> bool:
        """Whether ``bn`` that follows this convolution is folded into it now: inference without autograd, bn in
        eval mode, this library's backend."""
        return self.backend == "attbev" and not bn.training and not torch.is_grad_enabled()

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, indice_key={self.indice_key!r}, algorithm={self.algorithm!r}"
                + (f", backend={self.backend!r}" if self.backend != "attbev" else ""))


class SubMConv3d(_SparseConv):
    """Submanifold convolution: output sites = input sites; out[p] = sum_k W_k x[p - k_size // 2 + k].

    ``padding`` is accepted for spconv's signature and ignored (the kernel is centred), as spconv does.
    """

    subm = True

    def __init__(self, in_channels: int, out_channels: int, kernel_size, padding=0, bias: bool = False,
                 indice_key: str | None = None, algorithm: str = "auto", backend: str = "attbev"):
        super().__init__(in_channels, out_channels, kernel_size, 1, padding, bias, indice_key, algorithm, backend)


class SparseConv3d(_SparseConv):
    """Sparse convolution: output sites = every in-range site an active input reaches; size (n + 2p - k) // s + 1."""


BN_EPS, BN_MOMENTUM = 1e-3, 0.01  # BEVFusion's sparse encoder BatchNorm1d


class SparseBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over the active sites' features."""

    def __init__(self, channels: int):
        super().__init__(channels, eps=BN_EPS, momentum=BN_MOMENTUM)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feature(super().forward(x.features))


class SparseReLU(nn.ReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feature(super().forward(x.features))


class SparseSequential(nn.Sequential):
    """nn.Sequential over SparseTensors (keys ``0``, ``1``, ... as spconv's)."""


class SparseConvBNReLU(SparseSequential):
    """conv -> SparseBatchNorm1d -> SparseReLU (keys 0, 1, 2, as mmdet3d's make_sparse_convmodule). At inference
    without autograd (eval mode) the BatchNorm is folded into the convolution's cached weight and bias (the GEMM
    adds the bias) and the ReLU runs in place: one gather, one GEMM and one ReLU per layer."""

    def __init__(self, conv: _SparseConv):
        super().__init__(conv, SparseBatchNorm1d(conv.out_channels), SparseReLU())

    def forward(self, x: SparseTensor) -> SparseTensor:
        conv, bn, _ = self
        if not conv._folds(bn):
            return super().forward(x)
        out = conv(x, bn)
        return out.replace_feature(out.features.relu_())  # the convolution's own output


class SparseBasicBlock(nn.Module):
    """conv1 (SubM 3x3x3) -> bn1 -> ReLU -> conv2 -> bn2 -> + identity -> ReLU (mmdet3d's SparseBasicBlock)."""

    def __init__(self, channels: int, indice_key: str | None = None, algorithm: str = "auto", backend: str = "attbev"):
        super().__init__()
        conv = dict(padding=1, indice_key=indice_key, algorithm=algorithm, backend=backend)
        self.conv1 = SubMConv3d(channels, channels, 3, **conv)
        self.bn1 = SparseBatchNorm1d(channels)
        self.conv2 = SubMConv3d(channels, channels, 3, **conv)
        self.bn2 = SparseBatchNorm1d(channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self.conv1._folds(self.bn1) and self.conv2._folds(self.bn2):  # see SparseConvBNReLU
            out = self.conv1(x, self.bn1)
            out = self.conv2(out.replace_feature(out.features.relu_()), self.bn2)
            return out.replace_feature(out.features.add_(x.features).relu_())
        out = self.bn1(self.conv1(x))
        out = self.bn2(self.conv2(out.replace_feature(out.features.relu())))
        return out.replace_feature((out.features + x.features).relu())


class BEVFusionSparseEncoder(nn.Module):
    """BEVFusion's LiDAR backbone (spec §5), state_dict keys as ``pts_middle_encoder.*``.

    ``forward(voxel_features [M, C], coords int32 [M, 4] (b, x, y, z), batch_size) -> [B, out*2, X/8, Y/8]``
    (nuScenes: [B, 256, 180, 180], rows x, columns y, channel c * 2 + z). ``algorithm`` is every convolution's
    ``sparse_conv`` algorithm (default "auto"), ``backend`` their backend ("attbev" or "spconv", see the module doc).
    """

    def __init__(
        self,
        in_channels: int = 5,
        sparse_shape: Sequence[int] = (1440, 1440, 41),
        base_channels: int = 16,
        output_channels: int = 128,
        encoder_channels=((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128)),
        encoder_paddings=((0, 0, 1), (0, 0, 1), (0, 0, (1, 1, 0)), (0, 0)),
        algorithm: str = "auto",
        backend: str = "attbev",
    ):
        super().__init__()
        self.sparse_shape = [int(s) for s in sparse_shape]
        conv = dict(algorithm=algorithm, backend=backend)
        self.conv_input = SparseConvBNReLU(SubMConv3d(in_channels, base_channels, 3, padding=1, indice_key="subm1", **conv))
        self.encoder_layers = SparseSequential()
        cin = base_channels
        for i, (channels, paddings) in enumerate(zip(encoder_channels, encoder_paddings)):
            stage = SparseSequential()
            for j, (cout, pad) in enumerate(zip(channels, paddings)):
                if i != len(encoder_channels) - 1 and j == len(channels) - 1:
                    stage.add_module(str(j), SparseConvBNReLU(SparseConv3d(cin, cout, 3, stride=2, padding=pad,
                                                                       indice_key=f"spconv{i + 1}", **conv)))
                else:
                    stage.add_module(str(j), SparseBasicBlock(cout, **conv))
                cin = cout
            self.encoder_layers.add_module(f"encoder_layer{i + 1}", stage)
        self.conv_out = SparseConvBNReLU(
            SparseConv3d(cin, output_channels, (1, 1, 3), stride=(1, 1, 2), padding=0, indice_key="spconv_down2", **conv)
        )

    def forward(self, voxel_features: Tensor, coords: Tensor, batch_size: int) -> Tensor:
        x = SparseTensor(voxel_features, coords, self.sparse_shape, batch_size)
        x = self.conv_out(self.encoder_layers(self.conv_input(x)))
        (gx, gy, gz), c = x.spatial_shape, x.features.shape[1]
        # x.dense() as [B, C, Z, X, Y] in one pass: the sites' rows written through a (b, x, y, z, c) view
        bev = x.features.new_zeros((batch_size, c, gz, gx, gy))
        i = x.indices.long()
        bev.permute(0, 3, 4, 2, 1)[i[:, 0], i[:, 1], i[:, 2], i[:, 3]] = x.features
        return bev.view(batch_size, c * gz, gx, gy)
