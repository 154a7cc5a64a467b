"""Learned place-recognition descriptors: CosPlace, EigenPlaces, NetVLAD, MegaLoc.

The architectures are defined here (backbones in :mod:`meshloc.retrieval.nets.backbones`); the
weights come from ``checkpoint=PATH`` (a state dict, optionally wrapped as
``{"state_dict": ...}``; ``module.`` prefixes and the authors' key layouts are remapped), or,
only with ``allow_network=True``, from the authors' torch.hub entry points. Nothing is
downloaded otherwise, and a missing checkpoint is a clear error saying what to pass.

- ``cosplace`` / ``eigenplaces`` (Berton et al. 2022 / 2023): ResNet-18/34/50/101/152 or
  VGG16 trunk -> L2 -> GeM -> FC -> L2, key layout of gmberton/CosPlace and /EigenPlaces
  (``backbone.0..7.``, ``aggregation.1.p``, ``aggregation.3.weight``); torchvision names
  (``backbone.conv1.`` ...) load too.
- ``netvlad`` (Arandjelovic et al. 2016): VGG16 to conv5_3 -> NetVLAD(64) [-> whitening FC]
  -> L2, key layout of Nanne/pytorch-NetVLAD (``encoder.N.``, ``pool.centroids``,
  ``pool.conv.weight``). No hub source: a checkpoint is required.
- ``megaloc`` (Berton & Masone 2025): DINOv2 ViT/14 -> SALAD-style optimal-transport
  aggregation (clusters * cluster_dim + token_dim = 8448 by default). This is a definition in
  the spirit of MegaLoc (DINOv2 hub keys under ``backbone.``, SALAD keys under ``aggregator.``),
  not a copy of the released model's head; with ``allow_network=True`` the released model from
  torch.hub is used as-is instead.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, ClassVar, Sequence

import numpy as np

from meshloc.retrieval.base import GlobalDescriptor, RetrievalError

Rewrite = tuple[str, "str | Callable"]


class NetworkDescriptor(GlobalDescriptor):
    """A torch network image -> vector, built from our architecture and loaded eagerly (so that a
    bad checkpoint fails at construction, before any rendering)."""

    hub: ClassVar[tuple[str, str] | None] = None  # (repo, entry point) for allow_network=True
    paper_input: ClassVar[str] = ""
    multiple: ClassVar[int] = 1  # input sides must be multiples of this

    def __init__(self, checkpoint: str | Path | None, allow_network: bool, input_size: Sequence[int],
                 batch_size: int, device: str, arch: dict[str, Any]) -> None:
        super().__init__(input_size, batch_size, device)
        if any(v % self.multiple for v in self.input_size):
            raise RetrievalError(f"{self.name}: input_size sides must be multiples of {self.multiple}, got {self.input_size}")
        self.checkpoint = None if checkpoint is None else str(Path(checkpoint).expanduser().resolve())
        self.allow_network = bool(allow_network)
        self.arch = arch
        from meshloc.util.torch_helpers import module_fingerprint, resolve_device

        self._device = resolve_device(self.device, RetrievalError, self.name)
        self.net = self._load().eval().to(self._device)
        self._fingerprint = module_fingerprint(self.net)
        self.dim = self._output_dim()

    # ------------------------------------------------------------------ per model
    @classmethod
    def network(cls, **arch: Any):
        """A randomly initialised network of this architecture (what checkpoints must fit)."""
        raise NotImplementedError

    def _rewrites(self) -> list[Rewrite]:
        return []

    def _hub_kwargs(self) -> dict[str, Any]:
        return {}

    def _what(self) -> str:
        return f"{self.name} " + ", ".join(f"{k}={v}" for k, v in self.arch.items())

    def _output_dim(self) -> int:
        import torch

        w, h = self.input_size
        with torch.inference_mode():
            return int(self.net(torch.zeros(1, 3, h, w, device=self._device)).shape[1])

    # ------------------------------------------------------------------ shared
    def options(self) -> dict[str, Any]:
        return {"checkpoint": self.checkpoint, "allow_network": self.allow_network,
                "input_size": list(self.input_size), "batch_size": self.batch_size, "device": self.device,
                **self.arch}

    def weights_fingerprint(self) -> str | None:
        return self._fingerprint

    def _load(self):
        from meshloc.util.torch_helpers import load_strict, read_state_dict, remap_keys

        model = self.network(**self.arch)
        if self.checkpoint is not None:
            state = remap_keys(read_state_dict(Path(self.checkpoint), RetrievalError, self.name), self._rewrites())
            load_strict(model, state, self.checkpoint, RetrievalError, self._what())
            return model
        if self.allow_network:
            return self._from_hub(model)
        raise RetrievalError(
            f"{self.name}: needs weights: pass checkpoint=PATH, a state dict for {self._what()} "
            f"{self.paper_input}; nothing is downloaded unless allow_network=True"
        )

    def _from_hub(self, model):
        """The authors' torch.hub model; its state dict is loaded into our architecture so that
        the two definitions are checked against each other."""
        import torch

        from meshloc.util.torch_helpers import load_strict, remap_keys

        if self.hub is None:
            raise RetrievalError(f"{self.name}: has no torch.hub source; pass checkpoint=PATH")
        repo, entry = self.hub
        try:
            hub_model = torch.hub.load(repo, entry, trust_repo=True, **self._hub_kwargs())
        except Exception as e:  # noqa: BLE001 - network, missing deps (torchvision) or repo errors
            raise RetrievalError(f"{self.name}: torch.hub.load({repo!r}, {entry!r}) failed: {type(e).__name__}: "
                                 f"{str(e).splitlines()[0] if str(e) else ''}; pass checkpoint=PATH instead") from None
        state = remap_keys(hub_model.state_dict(), self._rewrites())
        load_strict(model, state, f"torch.hub {repo}", RetrievalError, self._what())
        return model

    def _describe_batch(self, images: np.ndarray) -> np.ndarray:
        import torch

        from meshloc.util.torch_helpers import IMAGENET_MEAN, IMAGENET_STD, batch_tensor

        with torch.inference_mode():
            x = batch_tensor(images, self._device, IMAGENET_MEAN, IMAGENET_STD)
            return self.net(x).float().cpu().numpy()


# ---------------------------------------------------------------------- CosPlace / EigenPlaces
HUB_BACKBONES = {"resnet18": "ResNet18", "resnet50": "ResNet50", "resnet101": "ResNet101",
                 "resnet152": "ResNet152", "vgg16": "VGG16"}


def _geoloc_net(backbone: str, fc_output_dim: int):
    import torch.nn as nn

    from meshloc.retrieval.nets import backbones as bb

    class GeoLocalizationNet(nn.Module):
        """Trunk -> L2 -> GeM -> flatten -> FC -> L2 (CosPlace / EigenPlaces)."""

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
    hub = ("gmberton/cosplace", "get_trained_model")
    paper_input = "(e.g. the authors' ResNet50 2048-d release)"

    def __init__(self, checkpoint: str | Path | None = None, backbone: str = "resnet50", fc_output_dim: int = 2048,
                 allow_network: bool = False, input_size: Sequence[int] = (512, 384), batch_size: int = 8,
                 device: str = "cpu") -> None:
        super().__init__(checkpoint, allow_network, input_size, batch_size, device,
                         {"backbone": str(backbone).lower(), "fc_output_dim": int(fc_output_dim)})

    @classmethod
    def network(cls, backbone: str = "resnet50", fc_output_dim: int = 2048):
        return _geoloc_net(str(backbone).lower(), int(fc_output_dim))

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


class EigenPlaces(CosPlace):
    """Same network as CosPlace (trained with a different loss); separate name and weights."""

    name = "eigenplaces"
    version = "1"
    hub = ("gmberton/eigenplaces", "get_trained_model")


# ---------------------------------------------------------------------- NetVLAD
def _netvlad_net(clusters: int, whiten_dim: int | None, conv_bias: bool):
    import torch.nn as nn
    import torch.nn.functional as F

    from meshloc.retrieval.nets import backbones as bb

    class NetVLADNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = bb.vgg16_features(drop_last=2)
            self.pool = bb.NetVLADLayer(clusters, 512, bias=conv_bias)
            self.whiten = nn.Linear(clusters * 512, whiten_dim) if whiten_dim else None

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

    def __init__(self, checkpoint: str | Path | None = None, clusters: int = 64, whiten_dim: int | None = None,
                 conv_bias: bool = False, allow_network: bool = False, input_size: Sequence[int] = (640, 480),
                 batch_size: int = 4, device: str = "cpu") -> None:
        super().__init__(checkpoint, allow_network, input_size, batch_size, device,
                         {"clusters": int(clusters), "whiten_dim": None if not whiten_dim else int(whiten_dim),
                          "conv_bias": bool(conv_bias)})

    @classmethod
    def network(cls, clusters: int = 64, whiten_dim: int | None = None, conv_bias: bool = False):
        return _netvlad_net(int(clusters), whiten_dim, bool(conv_bias))

    def _rewrites(self) -> list[Rewrite]:
        return [(r"^(backbone|encoder)\.features\.", "encoder."), (r"^(features|backbone)\.", "encoder."),
                (r"^(net_vlad|netvlad)\.", "pool."), (r"^(pca|WPCA)\.", "whiten.")]

    def _output_dim(self) -> int:
        return self.arch["whiten_dim"] or self.arch["clusters"] * 512


# ---------------------------------------------------------------------- MegaLoc (in spirit)
def _megaloc_net(backbone: str, depth: int | None, clusters: int, cluster_dim: int, token_dim: int):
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
    hub = ("gmberton/MegaLoc", "get_trained_model")
    multiple = 14
    paper_input = "(keys: DINOv2 hub names under backbone., SALAD names under aggregator.)"

    def __init__(self, checkpoint: str | Path | None = None, backbone: str = "vitb14", depth: int | None = None,
                 clusters: int = 64, cluster_dim: int = 128, token_dim: int = 256, allow_network: bool = False,
                 input_size: Sequence[int] = (448, 336), batch_size: int = 4, device: str = "cpu") -> None:
        super().__init__(checkpoint, allow_network, input_size, batch_size, device,
                         {"backbone": backbone, "depth": None if depth is None else int(depth),
                          "clusters": int(clusters), "cluster_dim": int(cluster_dim), "token_dim": int(token_dim)})

    @classmethod
    def network(cls, backbone: str = "vitb14", depth: int | None = None, clusters: int = 64, cluster_dim: int = 128,
                token_dim: int = 256):
        return _megaloc_net(backbone, depth, clusters, cluster_dim, token_dim)

    def _rewrites(self) -> list[Rewrite]:
        return [(r"^backbone\.model\.", "backbone."), (r"^aggregation\.", "aggregator."), (r"^model\.", "")]

    def _from_hub(self, model):
        # the released model's head differs from our in-spirit definition: use it as-is
        import torch

        defaults = {"backbone": "vitb14", "depth": None, "clusters": 64, "cluster_dim": 128, "token_dim": 256}
        if self.arch != defaults:
            raise RetrievalError(f"{self.name}: the torch.hub model has the fixed architecture {defaults}, got {self.arch}")
        try:
            return torch.hub.load(self.hub[0], self.hub[1], trust_repo=True)
        except Exception as e:  # noqa: BLE001
            raise RetrievalError(f"{self.name}: torch.hub.load({self.hub[0]!r}) failed: {type(e).__name__}; "
                                 "pass checkpoint=PATH instead") from None

    def _output_dim(self) -> int:
        if self.checkpoint is None and self.allow_network:
            return super()._output_dim()
        return self.arch["clusters"] * self.arch["cluster_dim"] + self.arch["token_dim"]
