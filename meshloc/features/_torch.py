"""Torch helpers shared by the learned backends: checkpoint loading, image tensors, MNN matching."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from meshloc.features import FeatureError, Features, Matcher, package_file


def resolve_device(device: str) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise FeatureError(f"invalid torch device {device!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FeatureError(f"device {device!r} requested but CUDA is not available")
    return dev


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint as a dict of tensors, read on CPU without executing pickled code."""
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise FeatureError(f"{path}: weights file not found") from None
    except Exception as e:  # noqa: BLE001 - torch raises many types for a corrupt file
        raise FeatureError(f"{path}: cannot read checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise FeatureError(f"{path}: expected a state dict, got {type(obj).__name__}")
    return obj


def load_into(module: torch.nn.Module, state_dict: dict[str, Any], path: Path, what: str) -> None:
    """Load ``state_dict``; every parameter must be present and no key left over, else one clear error.

    Buffers the checkpoint lacks (derived ones such as LightGlue's confidence thresholds) keep
    their constructed values.
    """
    try:
        res = module.load_state_dict(state_dict, strict=False)
    except RuntimeError as e:  # shape mismatch
        raise FeatureError(f"{path}: does not fit {what}: {str(e).splitlines()[0]}") from None
    params = dict(module.named_parameters())
    missing = [k for k in res.missing_keys if k in params or k.endswith(("running_mean", "running_var"))]
    if missing or res.unexpected_keys:
        raise FeatureError(
            f"{path}: does not fit {what}: {len(missing)} missing keys (e.g. {missing[:2]}), "
            f"{len(res.unexpected_keys)} unexpected (e.g. {res.unexpected_keys[:2]})"
        )
    module.eval()


def builtin_weights(matcher: Matcher, package: str, subdir: str, fname: str, single_file: bool = False) -> Path:
    """One of a matcher's weight files: from ``weights`` (a folder holding ``fname``, or the file
    itself for a ``single_file`` model) or else the copy inside the installed ``package``."""
    if matcher.weights is not None:
        if matcher.weights.is_dir():
            path = matcher.weights / fname
        elif single_file:
            path = matcher.weights
        else:
            raise FeatureError(
                f"{matcher.weights}: {matcher.name} takes weights=FOLDER holding {fname} and its other files"
            )
        if not path.is_file():
            raise FeatureError(f"{path}: weights file not found (needed by {matcher.name})")
        return path
    path = package_file(package, subdir, fname)
    if path is None:
        raise FeatureError(
            f"{matcher.name}: {fname} not found in the installed package {package!r}; "
            f"install it or pass weights=FOLDER holding {fname}"
        )
    return path


def image_tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 HxWx3 -> float (1, 3, H, W) in [0, 1]."""
    return torch.from_numpy(image).to(device).permute(2, 0, 1)[None].float().div_(255.0)


def net_keypoints(f: Features, device: torch.device) -> torch.Tensor:
    """Keypoints back in the frame of the image the network saw, pixel centres at integers."""
    k = f.keypoints / np.asarray(f.extra["scale"]) - 0.5
    return torch.from_numpy(k).float().to(device)


def mutual_nn(d0: torch.Tensor, d1: torch.Tensor, min_cossim: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of L2-normalised descriptors with cosine similarity > ``min_cossim``."""
    if len(d0) == 0 or len(d1) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    sim = d0.float() @ d1.float().T
    best01, nn01 = sim.max(dim=1)
    nn10 = sim.argmax(dim=0)
    i0 = torch.arange(len(d0), device=d0.device)
    keep = (nn10[nn01] == i0) & (best01 > min_cossim)
    return i0[keep].cpu().numpy(), nn01[keep].cpu().numpy(), best01[keep].cpu().numpy().astype(np.float32)
