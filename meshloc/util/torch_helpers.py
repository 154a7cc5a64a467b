"""Torch helpers shared by the learned matchers (meshloc.features) and global descriptors
(meshloc.retrieval): device selection, checkpoint reading without executing pickled code,
strict state-dict loading with one clear error, weight fingerprints, image tensors, mutual NN,
and the one way to run with a given number of torch threads (:func:`torch_threads`).

Errors are raised as the caller's ``error_cls`` (FeatureError, RetrievalError), each one line
naming the file; ``who`` (the model's name) is added where the caller passes it.
Imported only when a network is built.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Wrappers that training scripts put around the weights: {"state_dict": {...}, "epoch": ...}
_NESTED_KEYS = ("state_dict", "model_state_dict", "model", "net", "params")
# Prefixes added by DataParallel / Lightning / torch.compile; stripped before a model's own rewrites.
_WRAPPER_PREFIXES = ("module.", "_orig_mod.")
_RUNNING_STATS = ("running_mean", "running_var")


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run with ``n`` torch intra-op threads, then restore the previous setting (None: leave it).

    On a machine whose cores are shared, a single thread is many times faster than OpenMP
    threads spinning against each other (measured: LighterGlue 0.3 s vs 5 s per pair).
    """
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _needed_by(who: str | None) -> str:
    return f" (needed by {who})" if who else ""


def resolve_device(device: str, error_cls: type[Exception], who: str | None = None) -> torch.device:
    prefix = f"{who}: " if who else ""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise error_cls(f"{prefix}invalid torch device {device!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise error_cls(f"{prefix}device {device!r} requested but CUDA is not available")
    return dev


def _torch_load(path: Path, error_cls: type[Exception], who: str | None) -> Any:
    if not path.is_file():
        raise error_cls(f"{path}: checkpoint file not found{_needed_by(who)}")
    try:
        return torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a corrupt or unsafe file
        first = str(e).splitlines()[0] if str(e) else ""
        raise error_cls(f"{path}: cannot read checkpoint{f' for {who}' if who else ''} "
                        f"({type(e).__name__}: {first})") from None


def read_checkpoint(path: str | Path, error_cls: type[Exception], who: str | None = None) -> dict[str, Any]:
    """A checkpoint file as the dict it holds, as is (nested dicts kept), read on CPU."""
    path = Path(path)
    obj = _torch_load(path, error_cls, who)
    if not isinstance(obj, dict):
        raise error_cls(f"{path}: expected a state dict, got {type(obj).__name__}{_needed_by(who)}")
    return obj


def strip_wrapper_prefixes(key: str) -> str:
    stripped = True
    while stripped:
        stripped = False
        for p in _WRAPPER_PREFIXES:
            if key.startswith(p):
                key, stripped = key[len(p):], True
    return key


def read_state_dict(path: str | Path, error_cls: type[Exception], who: str | None = None) -> dict[str, torch.Tensor]:
    """A checkpoint file as a flat dict of tensors: ``{"state_dict": {...}}``-style containers
    unwrapped, non-tensor entries dropped, "module." / "_orig_mod." prefixes stripped."""
    path = Path(path)
    obj = _torch_load(path, error_cls, who)
    for _ in range(3):  # unwrap {"state_dict": {...}} style containers
        if isinstance(obj, dict) and not any(isinstance(v, torch.Tensor) for v in obj.values()):
            inner = next((obj[k] for k in _NESTED_KEYS if isinstance(obj.get(k), dict)), None)
            if inner is None:
                break
            obj = inner
    if not isinstance(obj, dict) or not any(isinstance(v, torch.Tensor) for v in obj.values()):
        raise error_cls(f"{path}: not a state dict of tensors{_needed_by(who)}")
    return {strip_wrapper_prefixes(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}


def remap_keys(state: dict[str, torch.Tensor], rewrites: Sequence[tuple[str, str]]) -> dict[str, torch.Tensor]:
    """Strip wrapper prefixes, then apply the model's (regex, replacement) rewrites in order."""
    out = {}
    for key, value in state.items():
        k = strip_wrapper_prefixes(key)
        for pattern, repl in rewrites:
            k = re.sub(pattern, repl, k)
        out[k] = value
    return out


def load_strict(model: torch.nn.Module, state: dict[str, Any], source: str | Path, error_cls: type[Exception],
                what: str, allow_missing_buffers: bool = False) -> None:
    """Load ``state`` into ``model`` and put it in eval mode, else one clear error naming ``source``.

    Every entry of the model's state dict must be given (``num_batches_tracked`` aside) and
    nothing may be left over; then every tensor must have the model's shape. With
    ``allow_missing_buffers`` only parameters and BatchNorm running statistics must be given:
    other buffers the checkpoint lacks (derived ones, such as LightGlue's confidence
    thresholds) keep their constructed values. The key lists are the module's own
    ``load_state_dict`` result, so modules that rename keys while loading (kornia's LoFTR
    strips "matcher.") are judged after their renaming.
    """
    model_state = model.state_dict()
    given = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    # Mismatched shapes are held back so that torch reports the keys first; torch's own
    # size-mismatch error is several lines long.
    wrong_shape = [k for k, v in model_state.items()
                   if k in given and hasattr(given[k], "shape") and tuple(given[k].shape) != tuple(v.shape)]
    try:
        res = model.load_state_dict({k: v for k, v in given.items() if k not in wrong_shape}, strict=False)
    except RuntimeError as e:  # a mismatch after the module's own key renaming
        raise error_cls(f"{source}: does not fit {what}: {str(e).splitlines()[0]}") from None
    held = set(wrong_shape)
    missing = [k for k in res.missing_keys if k not in held and not k.endswith("num_batches_tracked")]
    if allow_missing_buffers:
        params = dict(model.named_parameters())
        missing = [k for k in missing if k in params or k.endswith(_RUNNING_STATS)]
    unexpected = list(res.unexpected_keys)
    if missing or unexpected:
        raise error_cls(
            f"{source}: does not fit {what}: {len(missing)} missing keys (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})"
        )
    if wrong_shape:
        k = wrong_shape[0]
        raise error_cls(f"{source}: does not fit {what}: {k} has shape {tuple(given[k].shape)}, "
                        f"the model needs {tuple(model_state[k].shape)}")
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


def image_tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 HxWx3 -> float (1, 3, H, W) in [0, 1]."""
    return torch.from_numpy(image).to(device).permute(2, 0, 1)[None].float().div_(255.0)


def batch_tensor(images: np.ndarray, device: torch.device, mean: Sequence[float] | None = None,
                 std: Sequence[float] | None = None) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [0, 1], optionally mean/std normalised."""
    x = torch.from_numpy(np.ascontiguousarray(images)).to(device).permute(0, 3, 1, 2).float().div_(255.0)
    if mean is not None:
        m = torch.tensor(mean, device=device).view(1, 3, 1, 1)
        s = torch.tensor(std, device=device).view(1, 3, 1, 1)
        x = (x - m) / s
    return x


def mutual_nn(d0: torch.Tensor, d1: torch.Tensor, min_cossim: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours of L2-normalised descriptors with cosine similarity > ``min_cossim``."""
    if len(d0) == 0 or len(d1) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    a, b = d0.float(), d1.float()
    # On a CPU, torch's row max and column argmax of a 2048 x 1024 matrix take 10 and 30 ms, numpy's
    # row argmax 1 ms: the column direction is a second matmul (9 ms) read row-wise.
    s01 = (a @ b.T).cpu().numpy()
    nn01 = s01.argmax(axis=1)
    i0 = np.arange(len(s01))
    best01 = s01[i0, nn01]
    nn10 = (b @ a.T).cpu().numpy().argmax(axis=1)
    keep = (nn10[nn01] == i0) & (best01 > min_cossim)
    return i0[keep], nn01[keep].astype(np.int64), best01[keep].astype(np.float32)
