"""Local features of every map view, computed once at build time: the map's feature store.

For each view the build extracts the local features of one matcher *family* (``xfeat`` by
default: XFeat keypoints, shared by the ``xfeat`` and ``xfeat-lighterglue`` matchers) from
its render and lifts every keypoint through the render's depth buffer with the refinement's
own rules (:func:`meshloc.geometry.lifting.lift_keypoints`: inverse-depth bilinear, misses and
depth discontinuities rejected). A query then ranks candidate views (LFr) and solves its
first PnP round from these stored 2D-3D points: no render, no extraction.

On disk, ``MAP/features/<family>/``::

    store.json        family, matcher settings, counts, quantization, bytes per view
    offsets.npy       (N + 1,) int64: view i's keypoints are rows offsets[i]:offsets[i + 1]
    keypoints.npy     (M, 2) uint16: COLMAP pixel coordinates x 16 (1/16 px steps, sides < 4096 px)
    descriptors.npy   float descriptors: (M, ceil(D b / 8)) uint8, each row D codes of b bits packed
                      (``descriptor_bits`` b in store.json, 6 by default (DESCRIPTOR_BITS); older stores: (M, D) int8,
                      b = 8), with scales.npy (M,) float16: component j of row r = code * scales[r] / q,
                      codes in -q..q, q = 2^(b-1) - 1 (binary descriptors, e.g. ORB: (M, D) uint8 as
                      they are, no scales.npy)
    depth.npy         (M,) float16: z-depth of the keypoint in its view (NaN: not lifted)
    labels.npy        (M,) int16: the mesh label of the keypoint's pixel (-1 unknown); only when the
                      mesh has labels (a store without it, e.g. an older one, has every label unknown)

Everything is memory-mapped on load. Depth is stored along the view's own ray, so its
float16 rounding (1 part in 2048) moves a point only along the line of sight of that view:
seen from a query a few metres away it shifts by a few hundredths of a pixel. The files and
their SHA-256 are listed in the map's manifest (``local_features``); a store that does not
match them refuses to load.

Why this module is long: quantization, per-view extraction (with the XFeat pass shared with
the global descriptor), the chunked writer and the memory-mapped reader are one format and
change together.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.semantics import UNKNOWN, keypoint_labels
from meshloc.util.files import save_npy_atomic, sha256_file, write_json_atomic

FEATURES_DIR = "features"  # MAP/features/<family>/
STORE_JSON = "store.json"
FILES = ("offsets.npy", "keypoints.npy", "descriptors.npy", "scales.npy", "depth.npy", "labels.npy")
KEYPOINT_STEPS = 16  # keypoints are stored in 1/16 pixel
MAX_SIDE = 65535 // KEYPOINT_STEPS  # largest image side the uint16 keypoints can hold
STORE_VERSION = 1
DESCRIPTOR_BITS = 6  # write_store's default bits per float descriptor component (MapConfig.local_descriptor_bits)
DEFAULT_FAMILY = "xfeat"
DEFAULT_MAX_KEYPOINTS = 1024

# family -> the matcher whose extractor computes it (any matcher of the family can use the store)
FAMILY_MATCHER = {"xfeat": "xfeat", "sift": "sift", "orb": "orb", "disk": "disk-lightglue",
                  "aliked": "aliked-lightglue"}


# ---------------------------------------------------------------------------- quantization
def quantize_descriptors(d: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(codes, scales): float rows -> int8 codes with a float16 scale per row (max |x| of the row);
    uint8 (binary) descriptors are kept as they are (scales None)."""
    d = np.asarray(d)
    if d.dtype == np.uint8:
        return np.ascontiguousarray(d), None
    d = np.asarray(d, np.float32)
    scale = np.abs(d).max(axis=1) if len(d) else np.zeros(0, np.float32)
    scale16 = scale.astype(np.float16)
    s = np.maximum(scale16.astype(np.float32), 1e-12)[:, None]  # divide by the stored (rounded) scale
    codes = np.clip(np.rint(d / s * 127.0), -127, 127).astype(np.int8)
    return codes, scale16


def dequantize_descriptors(codes: np.ndarray, scales: np.ndarray | None) -> np.ndarray:
    if scales is None:
        return np.asarray(codes)
    return np.asarray(codes, np.float32) * (np.asarray(scales, np.float32)[:, None] / 127.0)


def quantize_keypoints(k: np.ndarray) -> np.ndarray:
    k = np.asarray(k, np.float64).reshape(-1, 2)
    return np.clip(np.rint(k * KEYPOINT_STEPS), 0, 65535).astype(np.uint16)


def dequantize_keypoints(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, np.float64) / KEYPOINT_STEPS


def code_levels(bits: int) -> int:
    """q: signed codes of ``bits`` bits run over -q..q (127 for the int8 rows)."""
    return (1 << (bits - 1)) - 1


def pack_codes(codes: np.ndarray, bits: int) -> np.ndarray:
    """int8 codes (M, D) in -127..127 -> (M, ceil(D bits / 8)) uint8: each code requantized to
    -q..q (q = 2^(bits-1) - 1), offset by q and packed most significant bit first."""
    codes = np.asarray(codes)
    m, d = codes.shape
    q = code_levels(bits)
    c = (np.rint(codes.astype(np.float32) * (q / 127.0)).astype(np.int16) + q).astype(np.uint8)
    planes = np.unpackbits(c[..., None], axis=-1)[..., 8 - bits:]  # (M, D, bits)
    return np.packbits(planes.reshape(m, d * bits), axis=1)


def unpack_codes(packed: np.ndarray, bits: int, dim: int) -> np.ndarray:
    """The signed codes (M, dim) int16 in -q..q of :func:`pack_codes`'s rows."""
    packed = np.asarray(packed, np.uint8)
    planes = np.unpackbits(packed, axis=1)[:, :dim * bits].reshape(len(packed), dim, bits)
    weights = (1 << np.arange(bits - 1, -1, -1)).astype(np.int16)
    return planes.astype(np.int16) @ weights - code_levels(bits)


def dequantize_packed(packed: np.ndarray, scales: np.ndarray, bits: int, dim: int) -> np.ndarray:
    codes = unpack_codes(packed, bits, dim).astype(np.float32)
    return codes * (np.asarray(scales, np.float32)[:, None] / code_levels(bits))


# ---------------------------------------------------------------------------- one chunk
@dataclass
class ChunkFeatures:
    """Quantized features of the views of one chunk (picklable: it travels back from Dask workers)."""

    counts: np.ndarray  # (n_views,) int64 keypoints per view
    keypoints: np.ndarray  # (M, 2) uint16
    descriptors: np.ndarray  # (M, D) int8 / uint8
    scales: np.ndarray | None  # (M,) float16
    depth: np.ndarray  # (M,) float16
    extract_s: float = 0.0
    lift_s: float = 0.0
    labels: np.ndarray | None = None  # (M,) int16 mesh label per keypoint (-1 unknown); None: no labels

    @classmethod
    def of(cls, per_view: Sequence[tuple], extract_s: float = 0.0, lift_s: float = 0.0) -> "ChunkFeatures":
        """From per-view (keypoints (n, 2), descriptors (n, D), z-depth (n,) with NaN[, labels (n,) or None])."""
        if not per_view:
            return cls(np.zeros(0, np.int64), np.zeros((0, 2), np.uint16), np.zeros((0, 0), np.int8),
                       np.zeros(0, np.float16), np.zeros(0, np.float16), extract_s, lift_s)
        kps = [quantize_keypoints(v[0]) for v in per_view]
        codes, scales = quantize_descriptors(np.concatenate([np.asarray(v[1]) for v in per_view]))
        depth = np.concatenate([np.asarray(v[2], np.float32) for v in per_view]).astype(np.float16)
        labs = [v[3] if len(v) > 3 else None for v in per_view]
        labels = None
        if any(x is not None for x in labs):
            labels = np.concatenate([np.full(len(k), UNKNOWN, np.int16) if x is None else np.asarray(x, np.int16)
                                     for k, x in zip(kps, labs)])
        return cls(np.array([len(k) for k in kps], np.int64), np.concatenate(kps), codes, scales, depth,
                   extract_s, lift_s, labels)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"counts": self.counts, "keypoints": self.keypoints, "descriptors": self.descriptors,
               "depth": self.depth}
        if self.scales is not None:
            out["scales"] = self.scales
        if self.labels is not None:
            out["labels"] = self.labels
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> "ChunkFeatures":
        return cls(a["counts"], a["keypoints"], a["descriptors"], a.get("scales"), a["depth"], labels=a.get("labels"))


def lifted_depth(keypoints: np.ndarray, depth: np.ndarray, camera, pose, max_rel_jump: float) -> np.ndarray:
    """z-depth of each keypoint by the refinement's lifting rules (NaN where it rejects one)."""
    from meshloc.geometry.lifting import lift_keypoints

    lifted = lift_keypoints(keypoints, depth, camera, pose, max_rel_jump=max_rel_jump)
    return np.where(lifted.valid, lifted.depth, np.nan)


class ViewExtractor:
    """Global descriptors and stored local features of rendered views, sharing XFeat's forward
    pass when the descriptor is an XFeat one, the family is ``xfeat`` and the images go into the
    network unchanged (sides multiples of 32 and the descriptor's own input size)."""

    def __init__(self, family: str | None, max_keypoints: int, max_size: int = 1000) -> None:
        self.family = family
        self.max_keypoints = int(max_keypoints)
        self.max_size = int(max_size)
        self._matcher = None

    @property
    def matcher(self):
        if self._matcher is None:
            from meshloc import features

            self._matcher = features.create(FAMILY_MATCHER[self.family], max_size=self.max_size,
                                            max_keypoints=self.max_keypoints)
        return self._matcher

    def shared_pass(self, descriptor, width: int, height: int) -> bool:
        from meshloc.retrieval.vlad import XFeatDescriptor

        return (self.family == "xfeat" and isinstance(descriptor, XFeatDescriptor)
                and tuple(descriptor.input_size) == (width, height) and self.matcher.shares_pass(width, height))

    def describe_and_extract(self, descriptor, images: list[np.ndarray]) -> tuple[np.ndarray, list, float, float]:
        """(global descriptors (n, D), local Features per image or [], describe seconds, extract seconds)."""
        import time

        h, w = images[0].shape[:2]
        if self.family is None:
            t0 = time.perf_counter()
            return np.asarray(descriptor.describe(images), np.float32), [], time.perf_counter() - t0, 0.0
        if self.shared_pass(descriptor, w, h):
            t0 = time.perf_counter()
            g, feats = [], []
            for s in range(0, len(images), descriptor.batch_size):
                f, dense, rel = self.matcher.extract_with_dense(images[s:s + descriptor.batch_size])
                g.append(descriptor.describe_dense(dense, rel))
                feats.extend(f)
            t = time.perf_counter() - t0
            return np.concatenate(g).astype(np.float32), feats, t, 0.0  # one pass: counted as describing
        t0 = time.perf_counter()
        g = np.asarray(descriptor.describe(images), np.float32)
        t1 = time.perf_counter()
        feats = [self.matcher.extract(im) for im in images]
        return g, feats, t1 - t0, time.perf_counter() - t1


def chunk_features(feats: list, renders: list, camera, poses: list, max_rel_jump: float,
                   extract_s: float) -> ChunkFeatures:
    """Lift the features of a chunk's views and quantize them."""
    import time

    t0 = time.perf_counter()
    per_view = []
    for f, r, pose in zip(feats, renders, poses):
        desc = f.descriptors_numpy()
        labels = None if r.label is None else keypoint_labels(f.keypoints, r.label)
        per_view.append((f.keypoints, desc, lifted_depth(f.keypoints, r.depth, camera, pose, max_rel_jump), labels))
    return ChunkFeatures.of(per_view, extract_s, time.perf_counter() - t0)


# ---------------------------------------------------------------------------- writer
def write_store(folder: Path, chunks: Sequence[ChunkFeatures | Path], info: dict[str, Any],
                bits: int = DESCRIPTOR_BITS) -> dict[str, Any]:
    """Concatenate the chunks (in view order; objects or the .npz files the build wrote) into the
    store files in ``folder``, streamed into memory-mapped .npy files each renamed into place
    when complete; returns the store's record (store.json, also the manifest entry).

    Float descriptors (int8 codes in the chunks) are packed into ``bits`` bits per component
    (2..8; 8 keeps the int8 rows); binary ones are kept as they are."""
    if not 2 <= int(bits) <= 8:
        raise ValueError(f"descriptor bits must be 2..8, got {bits}")
    from numpy.lib.format import open_memmap

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    get = lambda c: _load_chunk(c) if isinstance(c, Path) else c  # noqa: E731  (one chunk in memory at a time)
    counts = np.concatenate([_chunk_counts(c) for c in chunks]) if chunks else np.zeros(0, np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    m = int(offsets[-1])
    first = get(chunks[0]) if chunks else ChunkFeatures.of([])
    dim, ddtype, with_scales = first.descriptors.shape[1], first.descriptors.dtype, first.scales is not None
    bits = int(bits) if with_scales else 8
    packed = bits < 8
    width = -(-dim * bits // 8) if packed else dim
    with_labels = any(_chunk_has_labels(c) for c in chunks)
    save_npy_atomic(folder / "offsets.npy", offsets)
    shapes = {"keypoints.npy": (np.uint16, (m, 2)),
              "descriptors.npy": (np.uint8 if packed else ddtype, (m, width)),
              "depth.npy": (np.float16, (m,))}
    if with_scales:
        shapes["scales.npy"] = (np.float16, (m,))
    if with_labels:
        shapes["labels.npy"] = (np.int16, (m,))
    tmp = {name: folder / f".{name}.tmp" for name in shapes}
    arrays = {name: open_memmap(tmp[name], "w+", dt, shape) for name, (dt, shape) in shapes.items()}
    r = 0
    for c in chunks:
        c = get(c)
        n = len(c.keypoints)
        if n == 0:  # a chunk of views without keypoints (sky): nothing to write, whatever its arrays' widths
            continue
        arrays["keypoints.npy"][r:r + n] = c.keypoints
        arrays["descriptors.npy"][r:r + n] = pack_codes(c.descriptors, bits) if packed else c.descriptors
        arrays["depth.npy"][r:r + n] = c.depth
        if with_scales:
            arrays["scales.npy"][r:r + n] = c.scales
        if with_labels:  # a chunk rendered without labels (e.g. a streamed cell of unlabelled tiles): unknown
            arrays["labels.npy"][r:r + n] = UNKNOWN if c.labels is None else c.labels
        r += n
    for name in list(arrays):
        arrays[name].flush()
        del arrays[name]  # closes the memory map before the rename
        tmp[name].replace(folder / name)
    files = {name: {"bytes": (folder / name).stat().st_size, "sha256": sha256_file(folder / name)}
             for name in FILES if (folder / name).is_file()}
    n_views = len(counts)
    total = sum(f["bytes"] for f in files.values())
    entry = {**info, "version": STORE_VERSION, "n_views": n_views, "n_keypoints": m, "dim": int(dim),
             "descriptor_dtype": np.dtype(ddtype).name, "descriptor_bits": bits, "files": files, "bytes": total,
             "bytes_per_view": round(total / max(n_views, 1), 1),
             "keypoints_per_view": round(m / max(n_views, 1), 1)}
    write_json_atomic(folder / STORE_JSON, entry)
    return entry


def _chunk_counts(c: ChunkFeatures | Path) -> np.ndarray:
    if isinstance(c, Path):
        with np.load(c) as z:
            return z["f_counts"] if "f_counts" in z.files else z["counts"]
    return c.counts


def _chunk_has_labels(c: ChunkFeatures | Path) -> bool:
    if isinstance(c, Path):
        with np.load(c) as z:
            return "f_labels" in z.files or "labels" in z.files
    return c.labels is not None


def _load_chunk(path: Path) -> ChunkFeatures:
    """A chunk from its own .npz, or the ``f_`` arrays of a map build's chunk file."""
    with np.load(path) as z:
        prefixed = any(k.startswith("f_") for k in z.files)
        return ChunkFeatures.from_arrays({k[2:] if prefixed else k: z[k] for k in z.files
                                          if not prefixed or k.startswith("f_")})


def store_info(family: str, max_keypoints: int, max_size: int = 1000) -> dict[str, Any]:
    """What a store's features depend on: the family, its extractor's settings and weights."""
    from meshloc import features

    m = features.create(FAMILY_MATCHER[family], max_size=max_size, max_keypoints=max_keypoints)
    info: dict[str, Any] = {"family": family, "matcher": m.name, "max_keypoints": int(max_keypoints),
                            "max_size": int(max_size), "lift_max_rel_jump": 0.05}
    net = getattr(m, "extractor", None)
    if hasattr(net, "state_dict"):
        from meshloc.util.torch_helpers import module_fingerprint

        info["weights_fingerprint"] = module_fingerprint(net)
    return info


# ---------------------------------------------------------------------------- reader
@dataclass(frozen=True, eq=False)
class StoredView:
    """One view's stored features: keypoints (n, 2) COLMAP px, descriptors (n, D), z-depth (n,) NaN = not
    lifted, mesh labels (n,) int16 (-1 unknown; None: the store has no labels)."""

    view_id: int
    keypoints: np.ndarray
    descriptors: np.ndarray
    depth: np.ndarray
    labels: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.depth)

    def select(self, keep: np.ndarray | None) -> "StoredView":
        """The keypoints where ``keep`` (bool) is set; itself for None."""
        if keep is None:
            return self
        return StoredView(self.view_id, self.keypoints[keep], self.descriptors[keep], self.depth[keep],
                          None if self.labels is None else self.labels[keep])

    def points_world(self, camera, pose) -> np.ndarray:
        """(n, 3) world points of the keypoints (NaN rows where not lifted)."""
        rays = camera.unproject(self.keypoints)
        X_cam = rays * self.depth[:, None].astype(np.float64)
        return (X_cam - pose.t) @ pose.R


class FeatureStore:
    """A map's stored features of one family, memory-mapped."""

    def __init__(self, folder: str | Path, expected: dict[str, Any] | None = None) -> None:
        folder = Path(folder)
        meta_path = folder / STORE_JSON
        if not meta_path.is_file():
            raise InputError(meta_path, "no feature store here (build the map with --local-features, or run "
                                        "`meshloc map add-features`)")
        try:
            self.info = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise InputError(meta_path, f"unreadable feature store description ({e.msg})") from None
        if expected is not None:
            for k in ("family", "max_keypoints", "n_views", "n_keypoints", "files"):
                if self.info.get(k) != expected.get(k):
                    raise InputError(meta_path, f"feature store {k} {self.info.get(k)!r} does not match the map's "
                                                f"manifest ({expected.get(k)!r}): the store was changed or belongs "
                                                "to another map; rebuild it with `meshloc map add-features`")
        for name, rec in self.info.get("files", {}).items():
            p = folder / name
            if not p.is_file() or p.stat().st_size != rec["bytes"]:
                got = p.stat().st_size if p.is_file() else "missing"
                raise InputError(p, f"feature store file is damaged ({got} bytes, the store says {rec['bytes']})")
        self.folder = folder
        self.family = self.info["family"]
        load = lambda n: np.load(folder / n, mmap_mode="r")  # noqa: E731
        self.offsets = np.asarray(load("offsets.npy"))
        self.keypoints, self.descriptors, self.depth = load("keypoints.npy"), load("descriptors.npy"), load("depth.npy")
        self.scales = load("scales.npy") if (folder / "scales.npy").is_file() else None
        self.labels = load("labels.npy") if (folder / "labels.npy").is_file() else None  # optional: older stores
        self.bits = int(self.info.get("descriptor_bits", 8))  # older stores: int8 rows
        self.dim = int(self.info.get("dim", self.descriptors.shape[1]))
        if len(self.offsets) != self.info["n_views"] + 1:
            raise InputError(folder / "offsets.npy", f"{len(self.offsets) - 1} views, the store says {self.info['n_views']}")

    @property
    def n_views(self) -> int:
        return len(self.offsets) - 1

    def view(self, i: int) -> StoredView:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        sc = None if self.scales is None else self.scales[a:b]
        codes = self.descriptors[a:b]
        desc = dequantize_packed(codes, sc, self.bits, self.dim) if self.bits < 8 and sc is not None \
            else dequantize_descriptors(codes, sc)
        return StoredView(int(i), dequantize_keypoints(self.keypoints[a:b]), desc,
                          np.asarray(self.depth[a:b], np.float32),
                          None if self.labels is None else np.asarray(self.labels[a:b], np.int16))

    def verify(self) -> list[str]:
        """Names of the files whose SHA-256 differs from the store's record."""
        return [n for n, rec in self.info.get("files", {}).items() if sha256_file(self.folder / n) != rec["sha256"]]


# ---------------------------------------------------------------------------- adding a family later
def add_features(map_folder, family: str, max_keypoints: int = DEFAULT_MAX_KEYPOINTS, chunk_size: int = 64,
                 progress: bool = True, overwrite: bool = False, bits: int = DESCRIPTOR_BITS) -> dict[str, Any]:
    """Store another matcher family's features in an existing map (``meshloc map add-features``).

    RGB comes from the map's kept renders when it has them (no re-render), else from a render at
    each view; depth always from ray casting the map's mesh (nothing to sample). The manifest
    is rewritten (atomically, last) with the new store's record and files; the map's build lock
    is held meanwhile, so a build cannot write into the folder at the same time.
    """
    from meshloc.util.lock import folder_lock

    with folder_lock(map_folder.root, f"map add-features {family}"):
        return _add_features(map_folder, family, max_keypoints, chunk_size, progress, overwrite, bits)


def _add_features(map_folder, family: str, max_keypoints: int, chunk_size: int, progress: bool,
                  overwrite: bool, bits: int) -> dict[str, Any]:
    import time

    from tqdm import tqdm

    from meshloc.util.files import fsync_tree
    from meshloc.util.manifest import write_manifest

    if family not in FAMILY_MATCHER:
        raise InputError(None, f"unknown feature family {family!r}; expected one of {', '.join(FAMILY_MATCHER)}")
    root = Path(map_folder.root)
    if family in map_folder.feature_families and not overwrite:
        raise InputError(root / FEATURES_DIR / family, "this map already stores these features (pass --overwrite)")
    extractor = ViewExtractor(family, max_keypoints)
    camera = map_folder.camera
    scene = map_folder.load_scene()
    from renderers.raycast import RayCaster

    caster = RayCaster(scene)
    face_labels = scene.face_labels if scene.has_labels else None
    renderer = None
    rays = camera.rays()
    chunks, t0 = [], time.perf_counter()
    n = map_folder.n_views
    with tqdm(total=n, unit="view", desc=f"features {family}", disable=not progress, dynamic_ncols=True) as bar:
        for s in range(0, n, chunk_size):
            ids = range(s, min(n, s + chunk_size))
            poses = [map_folder.view_pose(i) for i in ids]
            images = []
            for i, p in zip(ids, poses):
                img = map_folder.cached_render(i)
                if img is None:
                    if renderer is None:
                        import renderers

                        renderer = renderers.create(map_folder.manifest.get("renderer", "embree"), scene)
                    img = renderer.render(camera, p).rgb
                images.append(img)
            t1 = time.perf_counter()
            feats = [extractor.matcher.extract(im) for im in images]
            t2 = time.perf_counter()
            per_view = []
            for f, p in zip(feats, poses):
                depth, label = view_depth_labels(caster, rays, p, camera.is_panorama, face_labels)
                desc = f.descriptors_numpy()
                labels = None if label is None else keypoint_labels(f.keypoints, label)
                per_view.append((f.keypoints, desc, lifted_depth(f.keypoints, depth, camera, p, 0.05), labels))
            chunks.append(ChunkFeatures.of(per_view, t2 - t1, time.perf_counter() - t2))
            bar.update(len(ids))
    if renderer is not None:
        renderer.close()
    store = root / FEATURES_DIR / family
    entry = write_store(store, chunks, store_info(family, max_keypoints), bits=bits)
    entry["store_s"] = round(time.perf_counter() - t0, 3)
    fsync_tree(store)
    manifest = map_folder.manifest
    fields = {k: v for k, v in manifest.items() if k not in ("format", "format_version", "status")}
    fields["local_features"] = {**(fields.get("local_features") or {}), family: entry}
    if isinstance(fields.get("files"), dict):  # the store's files replace the family's old ones
        prefix = f"{FEATURES_DIR}/{family}/"
        files = {k: v for k, v in fields["files"].items() if not k.startswith(prefix)}
        for p in sorted(q for q in store.iterdir() if q.is_file()):
            rec = entry["files"].get(p.name) or {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
            files[prefix + p.name] = {"bytes": rec["bytes"], "sha256": rec["sha256"]}
        fields["files"] = files
    write_manifest(root, manifest["format"], manifest["format_version"], fields)
    return entry  # MapFolder.load the folder again to use the new store


def view_depth(caster, rays_cam: np.ndarray, pose, panorama: bool) -> np.ndarray:
    """(H, W) float32 depth of a view by ray casting alone (z-depth; ray distance for panoramas), 0 = miss."""
    return view_depth_labels(caster, rays_cam, pose, panorama, None)[0]


def view_depth_labels(caster, rays_cam: np.ndarray, pose, panorama: bool,
                      face_labels: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """(depth as :func:`view_depth`, (H, W) int32 label per pixel (-1 = miss) or None without ``face_labels``)."""
    r = rays_cam / np.linalg.norm(rays_cam, axis=-1, keepdims=True) if panorama else rays_cam
    dirs = r.reshape(-1, 3) @ pose.R  # camera -> world directions
    hits = caster.intersect(pose.center[None], dirs)
    hit = hits.face_id >= 0
    d = np.where(hit, hits.t, 0.0)  # t along z = 1 rays is the z-depth
    shape = rays_cam.shape[:2]
    label = None
    if face_labels is not None:
        label = np.where(hit, face_labels[np.where(hit, hits.face_id, 0)], UNKNOWN).reshape(shape).astype(np.int32)
    return d.reshape(shape).astype(np.float32), label
