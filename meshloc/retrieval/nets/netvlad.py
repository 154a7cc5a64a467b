"""NetVLAD (Arandjelovic et al. 2016): VGG16 to conv5_3 -> NetVLAD(64) [-> whitening FC] -> L2.

Checkpoints in the key layout of Nanne/pytorch-NetVLAD (``encoder.N.``, ``pool.centroids``,
``pool.conv.weight``) load, as do a few common renamings (``features.``, ``net_vlad.``,
``WPCA.``). There is no torch.hub source: a checkpoint is required.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from meshloc.retrieval.base import RetrievalError
from meshloc.retrieval.nets.network import NetworkDescriptor, Rewrite

CLUSTERS, CHANNELS = 64, 512  # VLAD words; conv5_3 channels
INPUT_SIZE, BATCH_SIZE = (640, 480), 4
KEY_REWRITES: list[Rewrite] = [(r"^(backbone|encoder)\.features\.", "encoder."),
                               (r"^(features|backbone)\.", "encoder."),
                               (r"^(net_vlad|netvlad)\.", "pool."), (r"^(pca|WPCA)\.", "whiten.")]


def netvlad_net(clusters: int, whiten_dim: int | None, conv_bias: bool):
    """The NetVLAD network, randomly initialised."""
    import torch.nn as nn
    import torch.nn.functional as F

    from meshloc.retrieval.nets import backbones as bb

    class NetVLADNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = bb.vgg16_features(drop_last=2)
            self.pool = bb.NetVLADLayer(clusters, CHANNELS, bias=conv_bias)
            self.whiten = nn.Linear(clusters * CHANNELS, whiten_dim) if whiten_dim else None

        def forward(self, x):
            v = self.pool(self.encoder(x))
            return v if self.whiten is None else F.normalize(self.whiten(v), p=2.0, dim=1)

    if int(clusters) < 1:
        raise RetrievalError(f"clusters must be positive, got {clusters}")
    return NetVLADNet()


class NetVLAD(NetworkDescriptor):
    name = "netvlad"
    version = "1"
    hub = None
    paper_input = "(Nanne/pytorch-NetVLAD layout: encoder.N, pool.centroids, pool.conv.weight)"

    def __init__(self, checkpoint: str | Path | None = None, clusters: int = CLUSTERS, whiten_dim: int | None = None,
                 conv_bias: bool = False, allow_network: str | None = None, input_size: Sequence[int] = INPUT_SIZE,
                 batch_size: int = BATCH_SIZE, device: str = "cpu") -> None:
        super().__init__(checkpoint, allow_network, input_size, batch_size, device,
                         {"clusters": int(clusters), "whiten_dim": None if not whiten_dim else int(whiten_dim),
                          "conv_bias": bool(conv_bias)})

    @classmethod
    def network(cls, clusters: int = CLUSTERS, whiten_dim: int | None = None, conv_bias: bool = False):
        return netvlad_net(int(clusters), whiten_dim, bool(conv_bias))

    def _rewrites(self) -> list[Rewrite]:
        return KEY_REWRITES

    def _output_dim(self) -> int:
        return self.arch["whiten_dim"] or self.arch["clusters"] * CHANNELS
