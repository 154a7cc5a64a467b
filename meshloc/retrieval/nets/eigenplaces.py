"""EigenPlaces (Berton et al. 2023): CosPlace's network, trained with a different loss.

Same architecture, key layout and options as :class:`~meshloc.retrieval.nets.cosplace.CosPlace`;
a separate name (and so separate weights and stored descriptors) and its own torch.hub source.
"""

from __future__ import annotations

from meshloc.retrieval.nets.cosplace import CosPlace

HUB = ("gmberton/eigenplaces", "get_trained_model")


class EigenPlaces(CosPlace):
    name = "eigenplaces"
    version = "1"
    hub = HUB
