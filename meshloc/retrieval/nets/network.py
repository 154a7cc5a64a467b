"""What the learned place-recognition descriptors share: weights from a checkpoint or torch.hub.

A :class:`NetworkDescriptor` builds its own architecture (``network()``) and fills it with
weights from ``checkpoint=PATH`` (a state dict, optionally wrapped as ``{"state_dict": ...}``;
``module.`` prefixes and the authors' key layouts are remapped by the model's ``_rewrites``),
or, only with ``allow_network=True``, from the authors' torch.hub model. Nothing is
downloaded otherwise, and a missing checkpoint is a clear error saying what to pass. Both
sources go through one loader (:meth:`NetworkDescriptor._fill`), so a hub model is checked
against our definition exactly as a checkpoint is.

This module imports no torch at import time (the registry lists the classes); torch is
imported when a network is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, ClassVar, Sequence

import numpy as np

from meshloc.retrieval.base import GlobalDescriptor, RetrievalError

Rewrite = tuple[str, "str | Callable"]  # (regex, replacement) applied to every state-dict key


class NetworkDescriptor(GlobalDescriptor):
    """A torch network image -> vector, built from our architecture and loaded eagerly (so that a
    bad checkpoint fails at construction, before any rendering)."""

    hub: ClassVar[tuple[str, str] | None] = None  # (repo, entry point) for allow_network=True
    paper_input: ClassVar[str] = ""  # what a checkpoint looks like, for the "needs weights" error
    multiple: ClassVar[int] = 1  # input sides must be multiples of this

    def __init__(self, checkpoint: str | Path | None, allow_network: bool, input_size: Sequence[int],
                 batch_size: int, device: str, arch: dict[str, Any]) -> None:
        super().__init__(input_size, batch_size, device)
        if any(v % self.multiple for v in self.input_size):
            raise RetrievalError(f"{self.name}: input_size sides must be multiples of {self.multiple}, "
                                 f"got {self.input_size}")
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
        """The authors' key layout -> ours, applied to checkpoint and hub state dicts alike."""
        return []

    def _hub_kwargs(self) -> dict[str, Any]:
        return {}

    def _from_hub(self, model):
        """The authors' torch.hub model; its state dict is loaded into our architecture so that
        the two definitions are checked against each other."""
        repo, _ = self.hub  # type: ignore[misc]  (checked by _load)
        return self._fill(model, self._hub_model().state_dict(), f"torch.hub {repo}")

    def _output_dim(self) -> int:
        import torch

        w, h = self.input_size
        with torch.inference_mode():
            return int(self.net(torch.zeros(1, 3, h, w, device=self._device)).shape[1])

    # ------------------------------------------------------------------ shared
    def _what(self) -> str:
        return f"{self.name} " + ", ".join(f"{k}={v}" for k, v in self.arch.items())

    def options(self) -> dict[str, Any]:
        return {"checkpoint": self.checkpoint, "allow_network": self.allow_network,
                "input_size": list(self.input_size), "batch_size": self.batch_size, "device": self.device,
                **self.arch}

    def weights_fingerprint(self) -> str | None:
        return self._fingerprint

    def _load(self):
        model = self.network(**self.arch)
        if self.checkpoint is not None:
            from meshloc.util.torch_helpers import read_state_dict

            return self._fill(model, read_state_dict(Path(self.checkpoint), RetrievalError, self.name), self.checkpoint)
        if self.allow_network:
            if self.hub is None:
                raise RetrievalError(f"{self.name}: has no torch.hub source; pass checkpoint=PATH")
            return self._from_hub(model)
        raise RetrievalError(
            f"{self.name}: needs weights: pass checkpoint=PATH, a state dict for {self._what()} "
            f"{self.paper_input}; nothing is downloaded unless allow_network=True"
        )

    def _fill(self, model, state: dict[str, Any], source: str):
        """``model`` with ``state`` (a checkpoint's or a hub model's), keys remapped, strictly."""
        from meshloc.util.torch_helpers import load_strict, remap_keys

        load_strict(model, remap_keys(state, self._rewrites()), source, RetrievalError, self._what())
        return model

    def _hub_model(self):
        import torch

        repo, entry = self.hub  # type: ignore[misc]  (checked by _load)
        try:
            return torch.hub.load(repo, entry, trust_repo=True, **self._hub_kwargs())
        except Exception as e:  # noqa: BLE001 - network, missing deps (torchvision) or repo errors
            raise RetrievalError(f"{self.name}: torch.hub.load({repo!r}, {entry!r}) failed: {type(e).__name__}: "
                                 f"{str(e).splitlines()[0] if str(e) else ''}; pass checkpoint=PATH instead") from None

    def _describe_batch(self, images: np.ndarray) -> np.ndarray:
        import torch

        from meshloc.util.torch_helpers import IMAGENET_MEAN, IMAGENET_STD, batch_tensor

        with torch.inference_mode():
            x = batch_tensor(images, self._device, IMAGENET_MEAN, IMAGENET_STD)
            return self.net(x).float().cpu().numpy()
