"""MegaLoc (Berton & Masone 2025), in spirit: DINOv2 ViT/14 -> SALAD-style optimal-transport head.

The vector is clusters * cluster_dim + token_dim long (8448 by default). This is a definition
in the spirit of MegaLoc (DINOv2 hub keys under ``backbone.``, SALAD keys under
``aggregator.``), not a copy of the released model's head; with ``allow_network="owner/name@COMMIT"`` the
released model from torch.hub is used as-is instead, and only in its fixed architecture.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from meshloc.retrieval.base import RetrievalError
from meshloc.retrieval.nets.network import NetworkDescriptor, Rewrite

HUB = ("gmberton/MegaLoc", "get_trained_model")
# the released model's architecture (the only one allow_network can give)
DEFAULT_ARCH = {"backbone": "vitb14", "depth": None, "clusters": 64, "cluster_dim": 128, "token_dim": 256}
INPUT_SIZE, BATCH_SIZE = (448, 336), 4  # sides: multiples of the 14 px patch
KEY_REWRITES: list[Rewrite] = [(r"^backbone\.model\.", "backbone."), (r"^aggregation\.", "aggregator."),
                               (r"^model\.", "")]


def megaloc_net(backbone: str, depth: int | None, clusters: int, cluster_dim: int, token_dim: int):
    """The in-spirit MegaLoc network, randomly initialised (``depth`` may truncate the ViT)."""
    import torch.nn as nn

    from meshloc.retrieval.nets import backbones as bb

    class MegaLocNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            try:
                self.backbone = bb.DinoV2(backbone, depth)
            except ValueError as e:
                raise RetrievalError(str(e)) from None
            self.aggregator = bb.SALAD(self.backbone.embed_dim, clusters, cluster_dim, token_dim)

        def forward(self, x):
            return self.aggregator(*self.backbone(x))

    return MegaLocNet()


class MegaLoc(NetworkDescriptor):
    name = "megaloc"
    version = "1"
    hub = HUB
    multiple = 14
    paper_input = "(keys: DINOv2 hub names under backbone., SALAD names under aggregator.)"

    def __init__(self, checkpoint: str | Path | None = None, backbone: str = "vitb14", depth: int | None = None,
                 clusters: int = 64, cluster_dim: int = 128, token_dim: int = 256, allow_network: str | None = None,
                 input_size: Sequence[int] = INPUT_SIZE, batch_size: int = BATCH_SIZE, device: str = "cpu") -> None:
        super().__init__(checkpoint, allow_network, input_size, batch_size, device,
                         {"backbone": backbone, "depth": None if depth is None else int(depth),
                          "clusters": int(clusters), "cluster_dim": int(cluster_dim), "token_dim": int(token_dim)})

    @classmethod
    def network(cls, backbone: str = "vitb14", depth: int | None = None, clusters: int = 64, cluster_dim: int = 128,
                token_dim: int = 256):
        return megaloc_net(backbone, depth, clusters, cluster_dim, token_dim)

    def _rewrites(self) -> list[Rewrite]:
        return KEY_REWRITES

    def _from_hub(self, model):
        # the released model's head differs from our in-spirit definition: use it as-is
        if self.arch != DEFAULT_ARCH:
            raise RetrievalError(f"{self.name}: the torch.hub model has the fixed architecture {DEFAULT_ARCH}, "
                                 f"got {self.arch}")
        return self._hub_model()

    def _output_dim(self) -> int:
        if self.checkpoint is None and self.hub_repo is not None:
            return super()._output_dim()
        return self.arch["clusters"] * self.arch["cluster_dim"] + self.arch["token_dim"]
