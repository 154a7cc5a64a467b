"""CosPlace (Berton et al. 2022): ResNet-18/34/50/101/152 or VGG16 trunk -> L2 -> GeM -> FC -> L2.

Checkpoints in the key layout of gmberton/CosPlace (``backbone.0..7.``, ``aggregation.1.p``,
``aggregation.3.weight``) load, and so do torchvision names (``backbone.conv1.`` ...). With
``allow_network="owner/name@COMMIT"`` the authors' torch.hub model is loaded into this architecture instead.
The network is also :class:`~meshloc.retrieval.nets.eigenplaces.EigenPlaces`'.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from meshloc.retrieval.base import RetrievalError
from meshloc.retrieval.nets.network import NetworkDescriptor, Rewrite

HUB = ("gmberton/cosplace", "get_trained_model")
# our backbone names -> the hub entry point's
HUB_BACKBONES = {"resnet18": "ResNet18", "resnet50": "ResNet50", "resnet101": "ResNet101",
                 "resnet152": "ResNet152", "vgg16": "VGG16"}
BACKBONE, FC_OUTPUT_DIM = "resnet50", 2048  # the authors' main release
INPUT_SIZE, BATCH_SIZE = (512, 384), 8


def geoloc_net(backbone: str, fc_output_dim: int):
    """The CosPlace / EigenPlaces network, randomly initialised."""
    import torch.nn as nn

    from meshloc.retrieval.nets import backbones as bb

    class GeoLocalizationNet(nn.Module):
        """Trunk -> L2 -> GeM -> flatten -> FC -> L2."""

        def __init__(self) -> None:
            super().__init__()
            if backbone == "vgg16":
                self.backbone, channels = bb.vgg16_features(drop_last=2), 512
            elif backbone in bb.RESNETS:
                self.backbone = bb.ResNetTrunk(backbone)
                channels = self.backbone.out_channels
            else:
                raise RetrievalError(f"unknown backbone {backbone!r}; expected vgg16 or one of {', '.join(bb.RESNETS)}")
            self.aggregation = nn.Sequential(bb.L2Norm(), bb.GeM(), bb.Flatten(), nn.Linear(channels, fc_output_dim),
                                             bb.L2Norm())

        def forward(self, x):
            return self.aggregation(self.backbone(x))

    if int(fc_output_dim) < 1:
        raise RetrievalError(f"fc_output_dim must be positive, got {fc_output_dim}")
    return GeoLocalizationNet()


class CosPlace(NetworkDescriptor):
    name = "cosplace"
    version = "1"
    hub = HUB
    paper_input = "(e.g. the authors' ResNet50 2048-d release)"

    def __init__(self, checkpoint: str | Path | None = None, backbone: str = BACKBONE,
                 fc_output_dim: int = FC_OUTPUT_DIM, allow_network: str | None = None,
                 input_size: Sequence[int] = INPUT_SIZE, batch_size: int = BATCH_SIZE, device: str = "cpu") -> None:
        super().__init__(checkpoint, allow_network, input_size, batch_size, device,
                         {"backbone": str(backbone).lower(), "fc_output_dim": int(fc_output_dim)})

    @classmethod
    def network(cls, backbone: str = BACKBONE, fc_output_dim: int = FC_OUTPUT_DIM):
        return geoloc_net(str(backbone).lower(), int(fc_output_dim))

    def _rewrites(self) -> list[Rewrite]:
        from meshloc.retrieval.nets.backbones import RESNET_CHILD_NAMES

        if self.arch["backbone"] == "vgg16":
            return [(r"^backbone\.features\.", "backbone.")]
        # the authors' nn.Sequential(*children[:-2]) indices -> torchvision names
        return [(r"^backbone\.([0-7])\.", lambda m: f"backbone.{RESNET_CHILD_NAMES[int(m.group(1))]}.")]

    def _hub_kwargs(self) -> dict[str, Any]:
        if self.arch["backbone"] not in HUB_BACKBONES:
            raise RetrievalError(f"{self.name}: torch.hub has no {self.arch['backbone']} model")
        return {"backbone": HUB_BACKBONES[self.arch["backbone"]], "fc_output_dim": self.arch["fc_output_dim"]}

    def _output_dim(self) -> int:
        return self.arch["fc_output_dim"]
