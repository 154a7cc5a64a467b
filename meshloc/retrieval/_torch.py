"""Torch helpers for the network-based descriptors: strict checkpoint loading with key remapping,
weight fingerprints, image batches as tensors. Imported only when a network is built."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from meshloc.retrieval.base import RetrievalError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Wrappers that training scripts put around the weights: {"state_dict": {...}, "epoch": ...}
_NESTED_KEYS = ("state_dict", "model_state_dict", "model", "net", "params")
# Prefixes added by DataParallel / Lightning / wrappers; stripped before the model's own rewrites.
_WRAPPER_PREFIXES = ("module.", "_orig_mod.")


def resolve_device(device: str, who: str) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise RetrievalError(f"{who}: invalid torch device {device!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RetrievalError(f"{who}: device {device!r} requested but CUDA is not available")
    return dev


def read_state_dict(path: Path, who: str) -> dict[str, torch.Tensor]:
    """A checkpoint file as a flat dict of tensors, read on CPU without executing pickled code."""
    path = Path(path)
    if not path.is_file():
        raise RetrievalError(f"{path}: checkpoint file not found (needed by {who})")
    try:
        obj: Any = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a corrupt or unsafe file
        raise RetrievalError(f"{path}: cannot read checkpoint for {who} ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    for _ in range(3):  # unwrap {"state_dict": {...}} style containers
        if isinstance(obj, dict) and not any(isinstance(v, torch.Tensor) for v in obj.values()):
            inner = next((obj[k] for k in _NESTED_KEYS if isinstance(obj.get(k), dict)), None)
            if inner is None:
                break
            obj = inner
    if not isinstance(obj, dict) or not any(isinstance(v, torch.Tensor) for v in obj.values()):
        raise RetrievalError(f"{path}: not a state dict of tensors (needed by {who})")
    return {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}


def remap_keys(state: dict[str, torch.Tensor], rewrites: Sequence[tuple[str, str]]) -> dict[str, torch.Tensor]:
    """Strip wrapper prefixes, then apply the model's (regex, replacement) rewrites in order."""
    out = {}
    for key, value in state.items():
        k = key
        stripped = True
        while stripped:
            stripped = False
            for p in _WRAPPER_PREFIXES:
                if k.startswith(p):
                    k, stripped = k[len(p):], True
        for pattern, repl in rewrites:
            k = re.sub(pattern, repl, k)
        out[k] = value
    return out


def load_strict(model: torch.nn.Module, state: dict[str, torch.Tensor], source: str, what: str) -> None:
    """Load ``state`` into ``model``: every parameter and running statistic must be there with its
    shape, and nothing may be left over, else one clear error naming the source."""
    expected = {k: v for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    given = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    if missing or unexpected:
        raise RetrievalError(
            f"{source}: does not fit {what}: {len(missing)} missing keys (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})"
        )
    for k, v in expected.items():
        if tuple(given[k].shape) != tuple(v.shape):
            raise RetrievalError(
                f"{source}: does not fit {what}: {k} has shape {tuple(given[k].shape)}, the model needs {tuple(v.shape)}"
            )
    model.load_state_dict(given, strict=False)
    model.eval()


def module_fingerprint(model: torch.nn.Module) -> str:
    """sha256 over the model's state dict (names, dtypes, shapes, values)."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        if k.endswith("num_batches_tracked"):
            continue
        a = v.detach().to("cpu").contiguous().numpy()
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def batch_tensor(images: np.ndarray, device: torch.device, mean: Sequence[float] | None = None,
                 std: Sequence[float] | None = None) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [0, 1], optionally mean/std normalised."""
    x = torch.from_numpy(np.ascontiguousarray(images)).to(device).permute(0, 3, 1, 2).float().div_(255.0)
    if mean is not None:
        m = torch.tensor(mean, device=device).view(1, 3, 1, 1)
        s = torch.tensor(std, device=device).view(1, 3, 1, 1)
        x = (x - m) / s
    return x
