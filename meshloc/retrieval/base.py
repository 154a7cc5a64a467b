"""The global-descriptor interface, its saved form and the compatibility check.

A descriptor turns a whole image into one L2-normalised vector so that a map's views can be
ranked by inner product. Every descriptor states what it computed in :meth:`GlobalDescriptor.info`
(name, dim, input size, version, construction options, weight fingerprint); the map manifest
stores that dict and a query is only described with a descriptor whose info agrees
(:func:`check_compatible`), because vectors from two different computations are not comparable.

Saved form (``GlobalDescriptor.save(folder)``)::

    folder/descriptor.json   info() (written last, atomically)
    folder/state.npz         fitted arrays (VLAD vocabulary, PCA), only when there are any
"""

from __future__ import annotations

import abc
import inspect
import json
from pathlib import Path
from typing import Any, ClassVar, Sequence

import numpy as np

from meshloc.errors import MeshlocError
from meshloc.util.images import check_image as check_gray_or_rgb
from meshloc.util.files import save_npz_atomic, write_json_atomic

INFO_FILE = "descriptor.json"
STATE_FILE = "state.npz"
INFO_FORMAT = 1

# Options that change how a descriptor runs, not what it computes: ignored by check_compatible
# and overridable in load_descriptor.
RUNTIME_OPTIONS = frozenset({"device", "batch_size", "checkpoint", "allow_network", "weights"})


class RetrievalError(MeshlocError):
    """A descriptor or index that cannot be built, loaded or used (one line for the user)."""


class GlobalDescriptor(abc.ABC):
    """Image -> one L2-normalised float32 vector.

    Subclasses set ``name``/``version``/``requires_fit``, implement :meth:`_describe_batch`
    (uint8 RGB images already resized to ``input_size``) and :meth:`options`, and, when fitted,
    :meth:`fit`, :meth:`_state` and :meth:`_set_state`. Images are resized to exactly
    ``input_size`` (w, h) before description (``info()["resize"] == "exact"``).
    """

    name: ClassVar[str]
    version: ClassVar[str]
    requires_fit: ClassVar[bool] = False

    def __init__(self, input_size: Sequence[int], batch_size: int = 16, device: str = "cpu") -> None:
        size = tuple(int(v) for v in input_size)
        if len(size) != 2 or min(size) < 16:
            raise RetrievalError(f"{self.name}: input_size must be (width, height) >= 16, got {tuple(input_size)}")
        if int(batch_size) < 1:
            raise RetrievalError(f"{self.name}: batch_size must be positive, got {batch_size}")
        self.input_size: tuple[int, int] = size  # type: ignore[assignment]
        self.batch_size = int(batch_size)
        self.device = str(device)
        self.dim: int = 0  # subclasses set it; fitted ones may lower it in fit()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dim={self.dim}, input_size={self.input_size})"

    # ------------------------------------------------------------------ public API
    @property
    def fitted(self) -> bool:
        """Whether :meth:`describe` can run (always True for descriptors that need no fit)."""
        return True

    def fit(self, images: Sequence[np.ndarray]) -> None:
        """Fit the descriptor's data-dependent state (vocabulary, PCA) on the map's own renders."""
        if self.requires_fit:  # pragma: no cover - subclasses that require a fit override this
            raise NotImplementedError

    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(N, dim) float32 rows of unit L2 norm for RGB uint8 HxWx3 (or HxW gray) images."""
        if not self.fitted:
            raise RetrievalError(f"{self.name}: not fitted; call fit(images) on the map's renders first")
        images = list(images)
        out = np.zeros((len(images), self.dim), np.float32)
        for s in range(0, len(images), self.batch_size):
            batch = np.stack([self.prepare(im) for im in images[s:s + self.batch_size]])
            out[s:s + len(batch)] = self._describe_batch(batch)
        return l2_normalize(out)

    def prepare(self, image: np.ndarray) -> np.ndarray:
        """An image as the network sees it: uint8 RGB resized to exactly ``input_size``."""
        return resize_exact(check_image(image, self.name), self.input_size)

    @abc.abstractmethod
    def options(self) -> dict[str, Any]:
        """JSON-able keyword arguments that rebuild this descriptor with ``create_descriptor``."""

    def weights_fingerprint(self) -> str | None:
        """sha256 of the network weights the vectors depend on (None when there are none)."""
        return None

    def info(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "dim": int(self.dim),
            "input_size": list(self.input_size),
            "version": self.version,
            "resize": "exact",
            "requires_fit": self.requires_fit,
            "fitted": self.fitted,
            "weights_sha256": self.weights_fingerprint(),
            "options": self.options(),
            "format": INFO_FORMAT,
        }

    def save(self, folder: str | Path) -> None:
        """Write ``descriptor.json`` (= info()) and, for fitted state, ``state.npz``; JSON last."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        state = self._state()
        if state:
            save_npz_atomic(folder / STATE_FILE, **state)
        elif (folder / STATE_FILE).exists():
            (folder / STATE_FILE).unlink()
        write_json_atomic(folder / INFO_FILE, self.info())

    # ------------------------------------------------------------------ for subclasses
    @abc.abstractmethod
    def _describe_batch(self, images: np.ndarray) -> np.ndarray:
        """(B, dim) vectors (normalised afterwards) for (B, h, w, 3) uint8 images at input_size."""

    def _state(self) -> dict[str, np.ndarray]:
        return {}

    def _set_state(self, arrays: dict[str, np.ndarray]) -> None:
        if arrays:
            raise RetrievalError(f"{self.name}: has no fitted state, but state arrays {sorted(arrays)} were given")


# ---------------------------------------------------------------------- registry helpers
def build(registry: dict[str, type], name: str, options: dict[str, Any]) -> GlobalDescriptor:
    if name not in registry:
        raise RetrievalError(f"unknown global descriptor {name!r}; expected one of {', '.join(registry)}")
    cls = registry[name]
    params = inspect.signature(cls.__init__).parameters
    accepts_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    unknown = [k for k in options if k not in params or k == "self"]
    if unknown and not accepts_any:
        allowed = [k for k in params if k != "self"]
        raise RetrievalError(f"{name}: unknown option(s) {unknown}; expected some of {allowed}")
    return cls(**options)


def load(registry: dict[str, type], folder: str | Path, overrides: dict[str, Any]) -> GlobalDescriptor:
    folder = Path(folder)
    path = folder / INFO_FILE
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise RetrievalError(f"{path}: descriptor file not found (is {folder} a saved descriptor folder?)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise RetrievalError(f"{path}: cannot read descriptor info: {e}") from None
    if not isinstance(info, dict) or not {"name", "version", "options", "dim"} <= set(info):
        raise RetrievalError(f"{path}: not a descriptor info file (needs name, version, dim, options)")
    name = info["name"]
    if name not in registry:
        raise RetrievalError(f"{path}: unknown global descriptor {name!r}; this meshloc knows {', '.join(registry)}")
    cls = registry[name]
    if str(info["version"]) != cls.version:
        raise RetrievalError(
            f"{path}: descriptor {name!r} was saved by version {info['version']}, this meshloc computes "
            f"version {cls.version}; the stored vectors are not comparable, rebuild the map"
        )
    bad = [k for k in overrides if k not in RUNTIME_OPTIONS]
    if bad:
        raise RetrievalError(f"{path}: only runtime options {sorted(RUNTIME_OPTIONS)} can be overridden, got {bad}")
    stored_net = info["options"].get("allow_network") if isinstance(info["options"], dict) else None
    if stored_net:  # a saved folder is data: only the caller (a command-line flag) may use the network
        raise RetrievalError(f"{path}: stored option allow_network={stored_net!r} is refused: nothing saved can "
                             "turn the network on; remove it and pass --allow-network OWNER/NAME@COMMIT instead")
    desc = build(registry, name, {**info["options"], **overrides})
    state_path = folder / STATE_FILE
    if state_path.exists():
        try:
            with np.load(state_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:  # noqa: BLE001 - numpy raises several types for a corrupt archive
            raise RetrievalError(f"{state_path}: cannot read descriptor state ({type(e).__name__}: {e})") from None
        desc._set_state(arrays)
    elif cls.requires_fit and info.get("fitted", True):
        raise RetrievalError(f"{state_path}: missing; descriptor {name!r} needs its fitted vocabulary/PCA")
    check_compatible(info, desc.info(), str(path))
    return desc


def check_compatible(expected: dict[str, Any], actual: dict[str, Any], where: str = "descriptor") -> None:
    """Raise unless two info() dicts describe the same computation (runtime options ignored)."""
    for key in ("name", "version", "dim"):
        if str(expected.get(key)) != str(actual.get(key)):
            raise RetrievalError(
                f"{where}: descriptor {key} differs: stored {expected.get(key)!r}, current {actual.get(key)!r}"
            )
    if list(expected.get("input_size", [])) != list(actual.get("input_size", [])):
        raise RetrievalError(
            f"{where}: descriptor input_size differs: stored {expected.get('input_size')}, current {actual.get('input_size')}"
        )
    e_opt = {k: v for k, v in expected.get("options", {}).items() if k not in RUNTIME_OPTIONS}
    a_opt = {k: v for k, v in actual.get("options", {}).items() if k not in RUNTIME_OPTIONS}
    if _jsonable(e_opt) != _jsonable(a_opt):
        diff = sorted(k for k in set(e_opt) | set(a_opt) if _jsonable(e_opt.get(k)) != _jsonable(a_opt.get(k)))
        raise RetrievalError(f"{where}: descriptor options differ in {diff}: stored {e_opt}, current {a_opt}")
    ew, aw = expected.get("weights_sha256"), actual.get("weights_sha256")
    if ew is not None and ew != aw:
        raise RetrievalError(
            f"{where}: descriptor weights differ (stored sha256 {str(ew)[:12]}..., current {str(aw)[:12]}...); "
            "pass the checkpoint the map was built with"
        )


# ---------------------------------------------------------------------- small shared helpers
def check_image(image: np.ndarray, who: str) -> np.ndarray:
    """An image a descriptor accepts (:func:`meshloc.util.images.check_image`), grey made RGB."""
    image = check_gray_or_rgb(np.asarray(image), f"{who} input", "image", gray=True, min_size=8)
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image


def resize_exact(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    if (w, h) == tuple(size):
        return np.ascontiguousarray(image)
    # INTER_AREA averages source pixels when shrinking (no aliasing); linear when enlarging
    interp = cv2.INTER_AREA if w >= size[0] and h >= size[1] else cv2.INTER_LINEAR
    return cv2.resize(image, tuple(size), interpolation=interp)


def l2_normalize(x: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return (x / np.maximum(n, eps)).astype(np.float32, copy=False)


def _jsonable(obj: Any) -> Any:
    """Normalise tuples to lists so that options compare equal after a JSON round trip."""
    return json.loads(json.dumps(obj, default=str))
