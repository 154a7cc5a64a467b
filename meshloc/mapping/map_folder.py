"""The map folder on disk and :class:`MapFolder`, its reader.

```
MAP/
  manifest.json     written LAST, atomically ("status": "complete"): what the map is
  views.parquet     one row per view: id (== row of descriptors), x, y, z, yaw, pitch,
                    lat, lon, alt, heading (+ source, road_id)
  descriptors.npy   (N, D) float32, L2-normalised rows
  index.faiss       meshloc.retrieval.FeatureIndex over the descriptors (IVF-PQ maps re-rank
                    against descriptors.npy: manifest index.rerank; the file holds codes only)
  descriptor/       GlobalDescriptor.save() output (descriptor.json + fitted state)
  features/<family>/ stored local features (meshloc.mapping.feature_store)
  renders/          only with keep_renders: {id:07d}.jpg (RGB, JPEG quality 95)
  work/             an unfinished build (plan, fitted descriptor, chunks); removed when done
  .meshloc-build.lock  while a build writes here (meshloc.util.lock)
```

A folder without a complete manifest is not a map: :meth:`MapFolder.load` refuses it, so an
interrupted build can never be used by mistake (``meshloc map build --resume`` finishes it).
The convention is shared with the indoor database (:mod:`meshloc.util.manifest`).

The manifest's ``files`` records the size and SHA-256 of every file the map needs (:func:`map_files`:
views, descriptors, index, descriptor/ and features/ file by file, renders/ as one entry).
:func:`check_map_files` compares sizes on every load (a stat per file: a missing or truncated
file is reported, naming it, before anything is read) and, with ``verify`` (``meshloc map info
--verify``), the checksums too. While a build writes, ``.meshloc-build.lock`` holds the folder
(:mod:`meshloc.util.lock`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from meshloc.errors import InputError
from meshloc.mapping.feature_store import FEATURES_DIR, FeatureStore
from meshloc.util.files import sha256_file, tree_fingerprint
from meshloc.util.lock import LOCK_FILE
from meshloc.util.manifest import MANIFEST
from meshloc.util.manifest import read_manifest as read_folder_manifest

if TYPE_CHECKING:
    from meshloc.geometry.camera import Camera
    from meshloc.geometry.geo import GeoFrame
    from meshloc.geometry.pose import Pose
    from meshloc.geometry.scene import MeshScene

FORMAT = "meshloc-map"
FORMAT_VERSION = 1

VIEWS = "views.parquet"
DESCRIPTORS = "descriptors.npy"
INDEX = "index.faiss"
DESCRIPTOR_DIR = "descriptor"
RENDERS_DIR = "renders"
WORK_DIR = "work"
# everything a build may create; --overwrite removes exactly these (manifest first)
MAP_ENTRIES = (MANIFEST, VIEWS, DESCRIPTORS, INDEX, DESCRIPTOR_DIR, FEATURES_DIR, RENDERS_DIR, WORK_DIR)
MAP_LOCK = LOCK_FILE  # held by a running build (not a map entry: --overwrite leaves it to its holder)


def render_name(i: int) -> str:
    return f"{int(i):07d}.jpg"


# what a map needs to load; descriptor/ is checked file by file through the manifest's sizes
REQUIRED_ENTRIES = (VIEWS, DESCRIPTORS, INDEX, DESCRIPTOR_DIR)


def map_files(root: Path, known: dict[str, dict[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """{relative path: {"bytes", "sha256"}} of the files a complete map needs (the manifest's ``files``).

    renders/ (optional, one JPEG per view) is one entry ``"renders/"`` with its file count, total
    bytes and :func:`~meshloc.util.files.tree_fingerprint`: a per-file list would make the manifest
    of a large map megabytes long. ``known``: records already computed (the feature store hashes
    its files as it writes them), taken when the size still matches.
    """
    root = Path(root)
    known = known or {}
    names = [VIEWS, DESCRIPTORS, INDEX]
    for sub in (DESCRIPTOR_DIR, FEATURES_DIR):
        names += sorted(p.relative_to(root).as_posix() for p in (root / sub).rglob("*") if p.is_file())
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        size = (root / name).stat().st_size
        rec = known.get(name)
        out[name] = dict(rec) if rec and rec.get("bytes") == size else {"bytes": size, "sha256": sha256_file(root / name)}
    renders = root / RENDERS_DIR
    if renders.is_dir():
        files = [p for p in renders.rglob("*") if p.is_file()]
        out[f"{RENDERS_DIR}/"] = {"files": len(files), "bytes": sum(p.stat().st_size for p in files),
                                  "sha256": tree_fingerprint(renders)}
    return out


def _damaged(p: Path, problem: str) -> InputError:
    return InputError(p, f"{problem} (the map is damaged; rebuild it)")


def check_map_files(root: Path, m: dict[str, Any], verify: bool = False) -> int:
    """InputError naming the first file that is missing or not the size the manifest records (with
    ``verify``: or whose SHA-256 differs); returns how many files were checked.

    Maps written before sizes were recorded get the presence check only; those with sizes only
    (an integer per file) get no checksum check.
    """
    root = Path(root)
    for name in REQUIRED_ENTRIES:
        if not (root / name).exists():
            raise _damaged(root / name, "missing from the map folder")
    files = m.get("files")
    if not isinstance(files, dict):
        return 0
    for name, rec in files.items():
        want = rec.get("bytes") if isinstance(rec, dict) else rec
        if Path(name).is_absolute() or ".." in Path(name).parts or not isinstance(want, int):
            raise InputError(root / MANIFEST, f"'files' entry {name!r}: {rec!r} is not a file of the map and its size")
        p = root / name
        if name.endswith("/"):  # a folder recorded as one entry: checked by --verify only (one stat per file)
            if not p.is_dir():
                raise _damaged(p, "missing from the map folder")
            if verify and isinstance(rec, dict):
                got = [q for q in p.rglob("*") if q.is_file()]
                n, size = len(got), sum(q.stat().st_size for q in got)
                if (n, size) != (rec.get("files"), want):
                    raise _damaged(p, f"holds {n} files of {size} bytes, the manifest says {rec.get('files')} "
                                      f"files of {want} bytes")
                if tree_fingerprint(p) != rec.get("sha256"):
                    raise _damaged(p, "content differs from the manifest's SHA-256")
            continue
        if not p.is_file():
            raise _damaged(p, "missing from the map folder")
        got = p.stat().st_size
        if got != want:
            raise _damaged(p, f"is {got} bytes, the manifest says {want}")
        if verify and isinstance(rec, dict) and sha256_file(p) != rec.get("sha256"):
            raise _damaged(p, "content differs from the manifest's SHA-256")
    return len(files)


def read_manifest(root: Path) -> dict[str, Any]:
    """The manifest of a *complete* map, or InputError saying why the folder is not one."""
    root = Path(root)
    hint = ("its build did not finish (resume it with `meshloc map build --resume`)"
            if (root / WORK_DIR).exists() else "not a map folder")
    return read_folder_manifest(root, FORMAT, FORMAT_VERSION, "map", hint)


@dataclass(eq=False)
class MapFolder:
    """A complete map, loaded: manifest, views table and descriptor matrix (memory-mapped).

    The descriptor model, FAISS index, spatial index and scene are loaded on first use and
    kept.
    """

    root: Path
    manifest: dict[str, Any]
    views: Any  # pandas.DataFrame
    descriptors: np.ndarray
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    @classmethod
    def load(cls, root: str | Path) -> "MapFolder":
        import pandas as pd

        root = Path(root)
        m = read_manifest(root)
        n = int(m["counts"]["n_views"])
        check_map_files(root, m)
        try:
            views = pd.read_parquet(root / VIEWS)
        except Exception as e:  # pyarrow raises several types for damaged files
            raise InputError(root / VIEWS, f"unreadable views table ({type(e).__name__}: {e})") from None
        missing = [c for c in ("id", "x", "y", "z", "yaw", "pitch") if c not in views.columns]
        if missing:
            raise InputError(root / VIEWS, f"views table lacks column(s) {', '.join(missing)}")
        if len(views) != n or not np.array_equal(views["id"].to_numpy(), np.arange(n)):
            raise InputError(root / VIEWS, f"expected ids 0..{n - 1} in order ({n} views per the manifest), "
                                           f"found {len(views)} rows")
        try:
            desc = np.load(root / DESCRIPTORS, mmap_mode="r")
        except (OSError, ValueError) as e:
            raise InputError(root / DESCRIPTORS, f"unreadable descriptor matrix ({e})") from None
        dim = int(m["descriptor"]["dim"])
        if desc.shape != (n, dim) or desc.dtype != np.float32:
            raise InputError(root / DESCRIPTORS, f"expected ({n}, {dim}) float32 per the manifest, "
                                                 f"found {desc.shape} {desc.dtype}")
        return cls(root, m, views, desc)

    # ------------------------------------------------------------------ properties
    @property
    def n_views(self) -> int:
        return len(self.views)

    @property
    def camera(self) -> "Camera":
        from meshloc.geometry.camera import Camera

        return Camera.from_colmap(self.manifest["camera"])

    @property
    def frame(self) -> "GeoFrame":
        from meshloc.geometry.geo import GeoFrame

        return GeoFrame(self.manifest["crs"], np.asarray(self.manifest["origin"], np.float64))

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) float64 view centres in the local frame."""
        return self.views[["x", "y", "z"]].to_numpy(np.float64)

    def view_pose(self, i: int) -> "Pose":
        from meshloc.geometry.pose import Pose

        r = self.views.iloc[int(i)]
        return Pose.from_yaw_pitch(np.array([r["x"], r["y"], r["z"]], np.float64), float(r["yaw"]),
                                   float(r["pitch"]))

    # ------------------------------------------------------------------ cached heavy objects
    def descriptor(self, allow_network: str | None = None):
        """The map's global descriptor (the model and fitted state the map was described with).

        ``allow_network`` (``owner/name@COMMIT``): the caller's permission for a learned
        descriptor to fetch its weights from torch.hub; the map itself can never grant it.
        """
        if "descriptor" not in self._cache:
            from meshloc.retrieval import load_descriptor

            runtime = {"allow_network": allow_network} if allow_network else {}
            d = load_descriptor(self.root / DESCRIPTOR_DIR, **runtime)
            want = self.manifest["descriptor"]
            got = d.info()
            for k in ("name", "version", "dim"):
                if got.get(k) != want.get(k):
                    raise InputError(self.root / DESCRIPTOR_DIR,
                                     f"descriptor {k} {got.get(k)!r} differs from the manifest's {want.get(k)!r}")
            self._cache["descriptor"] = d
        return self._cache["descriptor"]

    def index(self):
        if "index" not in self._cache:
            from meshloc.retrieval import FeatureIndex

            # IVF-PQ maps with a rerank re-rank against descriptors.npy (memory-mapped: only the
            # candidates' rows are read); older maps have none in the manifest and search as built
            rerank = int(self.manifest.get("index", {}).get("rerank") or 0)
            idx = FeatureIndex.load(self.root / INDEX)
            if idx.ntotal != self.n_views:
                raise InputError(self.root / INDEX, f"index holds {idx.ntotal} vectors, the map {self.n_views} views")
            if rerank and idx.kind == "ivfpq":
                idx = FeatureIndex(idx.index, idx.kind, idx.params, vectors=self.descriptors, rerank=rerank)
            self._cache["index"] = idx
        return self._cache["index"]

    def spatial(self):
        if "spatial" not in self._cache:
            from meshloc.retrieval import SpatialIndex

            self._cache["spatial"] = SpatialIndex(self.xyz)
        return self._cache["spatial"]

    def load_scene(self, verify: bool = True, allow_outside_paths: bool = False) -> "MeshScene":
        """The mesh the map was rendered from, in the map's local frame.

        With ``verify`` every file's SHA-256 must match the manifest's: localizing against a
        changed mesh would give wrong poses without any error. The files a mesh names must
        stay inside its folder unless ``allow_outside_paths``.
        """
        if "scene" not in self._cache:
            from meshloc.mapping.config import sha256_file
            from meshloc.mapping.plan import load_map_scene

            paths = []
            for rec in self.manifest["mesh"]:
                p = Path(rec["path"])
                if not p.is_file():
                    raise InputError(p, f"mesh file of the map {self.root} not found")
                if verify and sha256_file(p) != rec["sha256"]:
                    raise InputError(p, f"mesh file changed since the map {self.root} was built (SHA-256 differs)")
                paths.append(p)
            self._cache["scene"] = load_map_scene(paths, self.frame, allow_outside_paths=allow_outside_paths)[0]
        return self._cache["scene"]

    def import_plugins(self) -> None:
        """Import the plugin modules the map was built with (custom descriptors register there), so
        that the map loads in a fresh process too (a Dask worker)."""
        from meshloc.mapping.workers import import_plugins

        import_plugins(tuple(self.manifest.get("plugins") or ()))

    @property
    def feature_families(self) -> list[str]:
        """Families of local features stored with the map (see :mod:`meshloc.mapping.feature_store`)."""
        return list((self.manifest.get("local_features") or {}).keys())

    def feature_store(self, family: str) -> FeatureStore | None:
        """The stored local features of ``family``, memory-mapped and checked against the manifest
        (None when the map has none of that family)."""
        rec = (self.manifest.get("local_features") or {}).get(family)
        if rec is None:
            return None
        key = f"features:{family}"
        if key not in self._cache:
            store = FeatureStore(self.root / FEATURES_DIR / family, expected=rec)
            if store.n_views != self.n_views:
                raise InputError(store.folder, f"feature store holds {store.n_views} views, the map {self.n_views}")
            self._cache[key] = store
        return self._cache[key]

    def cached_render(self, i: int) -> np.ndarray | None:
        """The stored RGB render of view ``i`` (built with keep_renders), else None."""
        p = self.root / RENDERS_DIR / render_name(i)
        if not p.is_file():
            return None
        from meshloc.util.images import read_rgb

        return read_rgb(p)

    def summary(self) -> str:
        return manifest_summary(self.manifest, self.root)


def manifest_summary(m: dict[str, Any], root: Path | None = None) -> str:
    """A few lines for ``meshloc map info``."""
    c, s, d, ix = m["counts"], m["sampler"], m["descriptor"], m["index"]
    t = m.get("build_time_s", {})
    lines = []
    if root is not None:
        lines.append(f"map        {root}")
    lines += [
        f"dataset    {m['dataset']}",
        "mesh       " + "; ".join(f"{Path(r['path']).name} ({r.get('faces')} faces, sha256 {r['sha256'][:12]})"
                                   for r in m["mesh"]),
        f"frame      crs {m['crs']}, origin {m['origin']}",
        f"sampler    {s['kind']}: spacing {s.get('spacing') or s.get('grid_spacing')} m, {s['yaws']} yaws, "
        f"height {s['height']} m, "
        f"pitch {s['pitch']} deg",
        f"views      {c['n_views']} from {c['n_points']} points"
        + (f" (subset of {c['n_views_planned']})" if c.get("n_views_planned", c["n_views"]) != c["n_views"] else ""),
        "dropped    " + ", ".join(f"{k} {v}" for k, v in c["dropped"].items()),
        f"camera     {m['camera']}",
        f"renderer   {m['renderer']}",
        f"descriptor {d['name']} v{d['version']}, dim {d['dim']}",
        f"index      {ix['kind']}, {ix.get('ntotal')} vectors",
        "features   " + ("; ".join(f"{fam}: {e['keypoints_per_view']:.0f} keypoints and "
                                   f"{e['bytes_per_view'] / 1024:.1f} KiB per view"
                                   for fam, e in (m.get("local_features") or {}).items()) or "none stored"),
        "build      " + ", ".join(f"{k} {v:.1f}s" for k, v in t.items() if isinstance(v, (int, float)))
        + (f"; {m['views_per_s']:.1f} views/s" if m.get("views_per_s") else ""),
    ]
    bb = m.get("bbox", {})
    if bb.get("local"):
        lo, hi = bb["local"]
        lines.append(f"bbox       local x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f}, "
                     f"z {lo[2]:.1f}..{hi[2]:.1f} m")
    if bb.get("wgs84"):
        (la0, lo0), (la1, lo1) = bb["wgs84"]
        lines.append(f"           lat {la0:.6f}..{la1:.6f}, lon {lo0:.6f}..{lo1:.6f}")
    lines.append(f"created    {m.get('created')} (meshloc {m.get('meshloc_version')})")
    return "\n".join(lines)
