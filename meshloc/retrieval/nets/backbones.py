"""Minimal backbone definitions whose state-dict keys match torchvision / DINOv2 hub models,
and the pooling layers the place-recognition models put on them (GeM, NetVLAD, SALAD).

torchvision is not a dependency, so the few backbones the place-recognition models need are
defined here with the same module names (``conv1``, ``bn1``, ``layer1.0.downsample.1`` ...;
VGG ``features.N``; DINOv2 ``blocks.N.attn.qkv`` ...), so that published checkpoints load
without conversion. Only inference paths are implemented. This module imports torch: the
model files (``cosplace.py`` ...) import it only when they build a network.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


# ---------------------------------------------------------------------- ResNet (torchvision v1.5)
class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + idt)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)  # stride on the 3x3 (v1.5)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + idt)


RESNETS: dict[str, tuple[type[nn.Module], tuple[int, int, int, int]]] = {
    "resnet18": (BasicBlock, (2, 2, 2, 2)),
    "resnet34": (BasicBlock, (3, 4, 6, 3)),
    "resnet50": (Bottleneck, (3, 4, 6, 3)),
    "resnet101": (Bottleneck, (3, 4, 23, 3)),
    "resnet152": (Bottleneck, (3, 8, 36, 3)),
}


class ResNetTrunk(nn.Module):
    """torchvision ResNet without ``avgpool``/``fc``: image -> layer4 map (stride 32)."""

    def __init__(self, name: str) -> None:
        super().__init__()
        if name not in RESNETS:
            raise ValueError(f"unknown ResNet {name!r}; expected one of {', '.join(RESNETS)}")
        block, layers = RESNETS[name]
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(block, 64, layers[0], 1)
        self.layer2 = self._make_layer(block, 128, layers[1], 2)
        self.layer3 = self._make_layer(block, 256, layers[2], 2)
        self.layer4 = self._make_layer(block, 512, layers[3], 2)
        self.out_channels = 512 * block.expansion

    def _make_layer(self, block, planes: int, blocks: int, stride: int) -> nn.Sequential:
        down = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            down = nn.Sequential(nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride, bias=False),
                                 nn.BatchNorm2d(planes * block.expansion))
        mods = [block(self.inplanes, planes, stride, down)]
        self.inplanes = planes * block.expansion
        mods += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


# Sequential-of-children index <-> torchvision name, as in `nn.Sequential(*list(resnet.children())[:-2])`
# (the layout CosPlace / EigenPlaces checkpoints use).
RESNET_CHILD_NAMES = ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4")


# ---------------------------------------------------------------------- VGG16 (torchvision features)
VGG16_CFG = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")


def vgg16_features(drop_last: int = 0) -> nn.Sequential:
    """torchvision ``vgg16().features`` (indices 0..30), minus its last ``drop_last`` modules.

    ``drop_last=2`` ends at conv5_3 before its ReLU, the cut NetVLAD and CosPlace use.
    """
    mods: list[nn.Module] = []
    c = 3
    for v in VGG16_CFG:
        if v == "M":
            mods.append(nn.MaxPool2d(2, 2))
        else:
            mods += [nn.Conv2d(c, int(v), 3, padding=1), nn.ReLU(inplace=True)]
            c = int(v)
    return nn.Sequential(*mods[:len(mods) - drop_last])


# ---------------------------------------------------------------------- DINOv2 ViT (hub key layout)
VITS: dict[str, tuple[int, int, int]] = {  # name -> (embed dim, depth, heads), patch 14
    "vits14": (384, 12, 6),
    "vitb14": (768, 12, 12),
    "vitl14": (1024, 24, 16),
}


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim, 4 * dim)
        self.ls2 = _LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, dim: int, patch: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2(nn.Module):
    """DINOv2 ViT/14 (no registers) with the hub's parameter names; ``forward`` returns the
    final-normed (cls token (B, C), patch map (B, C, H/14, W/14)).

    ``depth`` may truncate the model to its first blocks (a smaller variant for tests / speed).
    Position embeddings are trained on a 37 x 37 grid (518 px) and resized bicubically.
    """

    patch = 14

    def __init__(self, name: str = "vitb14", depth: int | None = None, grid: int = 37) -> None:
        super().__init__()
        if name not in VITS:
            raise ValueError(f"unknown DINOv2 model {name!r}; expected one of {', '.join(VITS)}")
        dim, full_depth, heads = VITS[name]
        self.embed_dim = dim
        self.grid = grid
        self.patch_embed = _PatchEmbed(dim, self.patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))  # unused at inference; kept for the key layout
        self.blocks = nn.ModuleList(_Block(dim, heads) for _ in range(depth or full_depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def _pos(self, h: int, w: int) -> torch.Tensor:
        cls, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        if (h, w) == (self.grid, self.grid):
            return self.pos_embed
        g = grid.reshape(1, self.grid, self.grid, -1).permute(0, 3, 1, 2)
        g = F.interpolate(g.float(), size=(h, w), mode="bicubic", align_corners=False)
        return torch.cat([cls, g.permute(0, 2, 3, 1).reshape(1, h * w, -1).to(cls.dtype)], dim=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, _, H, W = x.shape
        h, w = H // self.patch, W // self.patch
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(b, -1, -1), t], dim=1) + self._pos(h, w)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)
        return t[:, 0], t[:, 1:].transpose(1, 2).reshape(b, -1, h, w)


# ---------------------------------------------------------------------- pooling layers
class L2Norm(nn.Module):
    def __init__(self, dim: int = 1) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(x, p=2.0, dim=self.dim)


class GeM(nn.Module):
    """Generalised-mean pooling with a learned exponent (``p``, initialised to 3)."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * p)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(x.clamp(min=self.eps).pow(self.p), (x.size(-2), x.size(-1))).pow(1.0 / self.p)


class Flatten(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1)


class NetVLADLayer(nn.Module):
    """NetVLAD (Arandjelovic et al. 2016): soft-assignment by a 1x1 conv, residuals to learned
    centroids, intra- then L2-normalisation. Keys ``centroids``, ``conv.weight`` [``conv.bias``]."""

    def __init__(self, clusters: int = 64, dim: int = 512, bias: bool = False) -> None:
        super().__init__()
        self.conv = nn.Conv2d(dim, clusters, 1, bias=bias)
        self.centroids = nn.Parameter(torch.rand(clusters, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.normalize(x, p=2.0, dim=1)  # per-location descriptor normalisation
        a = F.softmax(self.conv(x).flatten(2), dim=1)  # (B, K, N)
        xf = x.flatten(2)  # (B, C, N)
        # sum_n a_kn (x_n - c_k) = a @ x^T - (sum_n a_kn) c_k
        v = torch.bmm(a, xf.transpose(1, 2)) - a.sum(-1, keepdim=True) * self.centroids[None]
        v = F.normalize(v, p=2.0, dim=2)
        return F.normalize(v.flatten(1), p=2.0, dim=1)


def log_sinkhorn(scores: torch.Tensor, dustbin: torch.Tensor, iters: int = 3, reg: float = 1.0) -> torch.Tensor:
    """Log optimal-transport plan (B, K+1, N) of ``scores`` (B, K, N) with a dustbin row, as in
    SALAD: N features spread over K clusters + dustbin, the dustbin absorbing mass N - K."""
    b, k, n = scores.shape
    s = torch.cat([scores, dustbin.expand(b, 1, n)], dim=1) / reg
    norm = -math.log(n + k)
    log_a = torch.full((k + 1,), norm, dtype=s.dtype, device=s.device)
    log_a[-1] = log_a[-1] + math.log(max(n - k, 1))
    log_b = torch.full((n,), norm, dtype=s.dtype, device=s.device)
    u = torch.zeros(b, k + 1, dtype=s.dtype, device=s.device)
    v = torch.zeros(b, n, dtype=s.dtype, device=s.device)
    for _ in range(iters):
        u = log_a[None] - torch.logsumexp(s + v[:, None, :], dim=2)
        v = log_b[None] - torch.logsumexp(s + u[:, :, None], dim=1)
    return s + u[:, :, None] + v[:, None, :] - norm


class SALAD(nn.Module):
    """SALAD aggregation (Izquierdo & Civera 2024): optimal-transport assignment of patch features
    to clusters with a dustbin, plus a global-token branch. Output dim = clusters * cluster_dim + token_dim."""

    def __init__(self, channels: int = 768, clusters: int = 64, cluster_dim: int = 128, token_dim: int = 256,
                 hidden: int = 512) -> None:
        super().__init__()
        self.clusters, self.cluster_dim = clusters, cluster_dim
        self.token_features = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, token_dim))
        self.cluster_features = nn.Sequential(nn.Conv2d(channels, hidden, 1), nn.Dropout(0.0), nn.ReLU(),
                                              nn.Conv2d(hidden, cluster_dim, 1))
        self.score = nn.Sequential(nn.Conv2d(channels, hidden, 1), nn.Dropout(0.0), nn.ReLU(),
                                   nn.Conv2d(hidden, clusters, 1))
        self.dust_bin = nn.Parameter(torch.tensor(1.0))

    def forward(self, token: torch.Tensor, fmap: torch.Tensor) -> torch.Tensor:
        f = self.cluster_features(fmap).flatten(2)  # (B, D, N)
        p = torch.exp(log_sinkhorn(self.score(fmap).flatten(2), self.dust_bin))[:, :-1]  # (B, K, N)
        t = self.token_features(token)
        agg = torch.einsum("bdn,bkn->bdk", f, p)  # assignment-weighted sums per cluster
        agg = F.normalize(agg, p=2.0, dim=1).flatten(1)
        return F.normalize(torch.cat([F.normalize(t, p=2.0, dim=-1), agg], dim=-1), p=2.0, dim=-1)
