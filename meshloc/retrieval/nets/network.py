"""What the learned place-recognition descriptors share: weights from a checkpoint or torch.hub.

A :class:`NetworkDescriptor` builds its own architecture (``network()``) and fills it with
weights from ``checkpoint=PATH`` (a state dict, optionally wrapped as ``{"state_dict": ...}``;
``module.`` prefixes and the authors' key layouts are remapped by the model's ``_rewrites``),
or, only with ``allow_network="owner/name@COMMIT"``, from a torch.hub repository pinned to one
commit (40 hex digits; ``True``, a branch or a tag is refused: torch.hub runs the repository's
code). Nothing is downloaded otherwise, and a missing checkpoint is a clear error saying what
to pass. ``allow_network`` is a runtime argument only: :meth:`options` never records it, and a
saved descriptor that carries one is refused (:func:`meshloc.retrieval.base.load`), so nothing
stored in a map can turn the network on. Both sources go through one loader
(:meth:`NetworkDescriptor._fill`), so a hub model is checked against our definition exactly as
a checkpoint is.

This module imports no torch at import time (the registry lists the classes); torch is
imported when a network is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, ClassVar, Sequence

import re

import numpy as np

from meshloc.retrieval.base import GlobalDescriptor, RetrievalError

_PINNED = re.compile(r"([A-Za-z0-9_.-]+)/([A-Za-z0-9_.-]+)[@:]([0-9a-f]{40})")


def pinned_hub_repo(spec: Any, who: str = "allow_network") -> str | None:
    """``"owner/name@COMMIT"`` (or ``:COMMIT``) -> torch.hub's ``"owner/name:COMMIT"``; None for
    None / False. Anything else (True, a branch, a short hash) is refused."""
    if spec is None or spec is False:
        return None
    m = _PINNED.fullmatch(spec) if isinstance(spec, str) else None
    if m is None:
        raise RetrievalError(f"{who} must name a torch.hub repository pinned to a commit, owner/name@COMMIT "
                             f"(40 hex digits), got {spec!r}")
    return f"{m[1]}/{m[2]}:{m[3]}"

Rewrite = tuple[str, "str | Callable"]  # (regex, replacement) applied to every state-dict key


class NetworkDescriptor(GlobalDescriptor):
    """A torch network image -> vector, built from our architecture and loaded eagerly (so that a
    bad checkpoint fails at construction, before any rendering)."""

    hub: ClassVar[tuple[str, str] | None] = None  # (authors' repo, entry point) for allow_network
    paper_input: ClassVar[str] = ""  # what a checkpoint looks like, for the "needs weights" error
    multiple: ClassVar[int] = 1  # input sides must be multiples of this

    def __init__(self, checkpoint: str | Path | None, allow_network: str | None, input_size: Sequence[int],
                 batch_size: int, device: str, arch: dict[str, Any]) -> None:
        super().__init__(input_size, batch_size, device)
        if any(v % self.multiple for v in self.input_size):
            raise RetrievalError(f"{self.name}: input_size sides must be multiples of {self.multiple}, "
                                 f"got {self.input_size}")
        self.checkpoint = None if checkpoint is None else str(Path(checkpoint).expanduser().resolve())
        self.hub_repo = pinned_hub_repo(allow_network, f"{self.name}: allow_network")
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
        return self._fill(model, self._hub_model().state_dict(), f"torch.hub {self.hub_repo}")

    def _output_dim(self) -> int:
        import torch

        w, h = self.input_size
        with torch.inference_mode():
            return int(self.net(torch.zeros(1, 3, h, w, device=self._device)).shape[1])

    # ------------------------------------------------------------------ shared
    def _what(self) -> str:
        return f"{self.name} " + ", ".join(f"{k}={v}" for k, v in self.arch.items())

    def options(self) -> dict[str, Any]:
        # allow_network is not recorded: a stored value must never turn the network on
        return {"checkpoint": self.checkpoint, "allow_network": None,
                "input_size": list(self.input_size), "batch_size": self.batch_size, "device": self.device,
                **self.arch}

    def weights_fingerprint(self) -> str | None:
        return self._fingerprint

    def _load(self):
        model = self.network(**self.arch)
        if self.checkpoint is not None:
            from meshloc.util.torch_helpers import read_state_dict

            return self._fill(model, read_state_dict(Path(self.checkpoint), RetrievalError, self.name), self.checkpoint)
        if self.hub_repo is not None:
            if self.hub is None:
                raise RetrievalError(f"{self.name}: has no torch.hub source; pass checkpoint=PATH")
            return self._from_hub(model)
        raise RetrievalError(
            f"{self.name}: needs weights: pass checkpoint=PATH, a state dict for {self._what()} "
            f"{self.paper_input}; nothing is downloaded unless allow_network=owner/name@COMMIT "
            f"(--allow-network){'' if self.hub is None else f', e.g. {self.hub[0]}@<commit>'}"
        )

    def _fill(self, model, state: dict[str, Any], source: str):
        """``model`` with ``state`` (a checkpoint's or a hub model's), keys remapped, strictly."""
        from meshloc.util.torch_helpers import load_strict, remap_keys

        load_strict(model, remap_keys(state, self._rewrites()), source, RetrievalError, self._what())
        return model

    def _hub_model(self):
        import torch

        _, entry = self.hub  # type: ignore[misc]  (checked by _load)
        repo = self.hub_repo
        if repo is None:  # only _load calls this, after the pin was checked
            raise RetrievalError(f"{self.name}: torch.hub needs a pinned repository")
        try:
            # trust_repo: the user named this exact commit on the command line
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
