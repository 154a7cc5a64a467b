"""Read, validate and write localization dataset folders (the layout of DATASET.md).

>>> ds = Dataset.load("data/odm-toufeng")        # InputError "file:line: problem" if malformed
>>> problems = ds.validate()                     # [] when meshes, roads and images check out
>>> q = ds.queries[0]; ds.gt[q.name]; ds.priors.get(q.name)

Parsing is strict: a file that does not say exactly what DATASET.md allows is refused with
the file and line of the first problem, never silently repaired. :meth:`Dataset.validate`
adds the checks that need more than the text files (mesh files present, every image decoded
in full and of the size queries.txt says).

Every path the folder names (dataset.json ``mesh`` and ``roads``, the query images) must
resolve inside it, symlinks followed (:func:`meshloc.util.paths.resolve_inside`), unless
``allow_outside_paths`` (``--allow-outside-paths``) is given.

priors.csv has its own module, :mod:`meshloc.datasets.priors`; pose files and the parsing
helpers every reader shares are in :mod:`meshloc.datasets.poses`.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.geometry.camera import MODELS, Camera, CameraError
from meshloc.errors import InputError
from meshloc.geometry.geo import GeoError, GeoFrame
from meshloc.util.files import atomic_path, write_json_atomic, write_text_atomic
from meshloc.util.paths import resolve_inside
from meshloc.geometry.pose import Pose
from meshloc.datasets.poses import check_name, data_lines, parse_int, parse_number, read_poses, write_poses
from meshloc.datasets.priors import Prior, priors_csv, read_priors_csv

DATASET_JSON = "dataset.json"
QUERIES_TXT = "queries.txt"
GT_POSES_TXT = "gt_poses.txt"
PRIORS_CSV = "priors.csv"
QUERIES_DIR = "queries"

KINDS = ("outdoor", "indoor")
REQUIRED_KEYS = ("name", "kind", "crs", "origin", "mesh")
TEXT_KEYS = ("source", "license", "notes")


# ---------------------------------------------------------------------------- records
@dataclass(frozen=True)
class DatasetInfo:
    """The content of dataset.json. ``origin`` is float64: ``crs_xyz = local_xyz + origin``."""

    name: str
    kind: str
    crs: str | None
    origin: tuple[float, float, float]
    mesh: tuple[str, ...]
    roads: str | None = None
    source: str = ""
    license: str = ""
    notes: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict, compare=False)  # unknown keys, kept on write

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))
        object.__setattr__(self, "mesh", tuple(str(m) for m in self.mesh))

    @property
    def georeferenced(self) -> bool:
        return self.crs is not None

    @property
    def origin_array(self) -> np.ndarray:
        return np.array(self.origin, dtype=np.float64)

    def to_json(self) -> dict[str, Any]:
        obj: dict[str, Any] = {
            "name": self.name, "kind": self.kind, "crs": self.crs, "origin": list(self.origin),
            "mesh": list(self.mesh), "roads": self.roads,
            "source": self.source, "license": self.license, "notes": self.notes,
        }
        obj.update({k: v for k, v in self.extra.items() if k not in obj})
        return obj

    @classmethod
    def from_json(cls, obj: Any, path: str | Path = DATASET_JSON, text: str | None = None) -> "DatasetInfo":
        """Validate a parsed dataset.json; errors name the key's line when ``text`` is given."""
        path = Path(path)

        def fail(problem: str, key: str | None = None) -> InputError:
            return InputError(path, problem, _json_key_line(text, key) if key else None)

        if not isinstance(obj, dict):
            raise fail(f"expected a JSON object, got {type(obj).__name__}")
        missing = [k for k in REQUIRED_KEYS if k not in obj]
        if missing:
            raise fail(f"missing required key{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
        name = obj["name"]
        if not isinstance(name, str) or not name.strip():
            raise fail("'name' must be a non-empty string", "name")
        if obj["kind"] not in KINDS:
            raise fail(f"'kind' must be one of {', '.join(KINDS)}, got {obj['kind']!r}", "kind")
        crs = obj["crs"]
        if crs is not None:
            if not isinstance(crs, str):
                raise fail(f"'crs' must be a string or null, got {crs!r}", "crs")
            problem = _crs_problem(crs)
            if problem:
                raise fail(problem, "crs")
        origin = obj["origin"]
        if (not isinstance(origin, list) or len(origin) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                           for v in origin)):
            raise fail(f"'origin' must be 3 finite numbers, got {origin!r}", "origin")
        mesh = obj["mesh"]
        if (not isinstance(mesh, list) or not mesh
                or not all(isinstance(m, str) and m.strip() for m in mesh)):
            raise fail(f"'mesh' must be a non-empty list of file paths, got {mesh!r}", "mesh")
        roads = obj.get("roads")
        if roads is not None and (not isinstance(roads, str) or not roads.strip()):
            raise fail(f"'roads' must be a file path or null, got {roads!r}", "roads")
        texts = {}
        for k in TEXT_KEYS:
            v = obj.get(k, "")
            if v is None:
                v = ""
            if not isinstance(v, str):
                raise fail(f"'{k}' must be a string, got {type(v).__name__}", k)
            texts[k] = v
        known = set(REQUIRED_KEYS) | set(TEXT_KEYS) | {"roads"}
        extra = {k: v for k, v in obj.items() if k not in known}
        return cls(name=name, kind=obj["kind"], crs=crs, origin=tuple(origin), mesh=tuple(mesh),
                   roads=roads, extra=extra, **texts)


@dataclass(frozen=True)
class Query:
    """One query image: ``name`` is its path relative to ``queries/``."""

    name: str
    camera: Camera
    image_path: Path


# ---------------------------------------------------------------------------- dataset
@dataclass(eq=False)
class Dataset:
    """A loaded dataset folder; queries keep the order of queries.txt."""

    root: Path
    info: DatasetInfo
    queries: list[Query]
    gt: dict[str, Pose] = field(default_factory=dict)
    priors: dict[str, Prior] = field(default_factory=dict)
    allow_outside_paths: bool = False

    @property
    def names(self) -> list[str]:
        return [q.name for q in self.queries]

    def query(self, name: str) -> Query:
        for q in self.queries:
            if q.name == name:
                return q
        raise KeyError(f"no query named {name!r} in {self.root / QUERIES_TXT}")

    @property
    def mesh_paths(self) -> list[Path]:
        return [resolve_inside(self.root, m, "mesh file", self.allow_outside_paths, self.root / DATASET_JSON)
                for m in self.info.mesh]

    @property
    def roads_path(self) -> Path | None:
        if self.info.roads is None:
            return None
        return resolve_inside(self.root, self.info.roads, "roads file", self.allow_outside_paths,
                              self.root / DATASET_JSON)

    @cached_property
    def frame(self) -> GeoFrame:
        """The georeferencing of the local frame (``frame.is_georeferenced`` is False for crs null)."""
        return GeoFrame(self.info.crs, self.info.origin_array)

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, root: str | Path, require_images: bool = True, allow_outside_paths: bool = False) -> "Dataset":
        """``require_images=False`` accepts queries whose image is missing (the localizer then
        reports that query as a no_fix and goes on with the others). ``allow_outside_paths``
        lets mesh, roads and image paths lead outside ``root`` (refused otherwise)."""
        root = Path(root)
        if not root.is_dir():
            raise InputError(root, "dataset folder not found")
        info = read_info(root / DATASET_JSON)
        queries = read_queries(root / QUERIES_TXT, root / QUERIES_DIR, require_images=require_images,
                               allow_outside_paths=allow_outside_paths)
        names = {q.name for q in queries}
        gt_path = root / GT_POSES_TXT
        gt = read_poses(gt_path, names) if gt_path.exists() else {}
        pr_path = root / PRIORS_CSV
        priors = read_priors(pr_path, info, names) if pr_path.exists() else {}
        ds = cls(root, info, queries, gt, priors, allow_outside_paths)
        _ = ds.mesh_paths, ds.roads_path  # refuse an escaping mesh or roads path now, not at first use
        return ds

    # ------------------------------------------------------------------ validation
    def validate(self) -> list[str]:
        """Problems that the text files alone do not show, one line each (empty when valid).

        Every query image is decoded in full (:func:`~meshloc.util.images.read_rgb` refuses a
        truncated one), not only its header read: a half-written JPEG has a valid header. Every
        tile of a tileset must be present and inside the folder.
        """
        from meshloc.meshes.io import mesh_files, mesh_format
        from meshloc.meshes.tiles3d import read_tile_index
        from meshloc.util.images import read_rgb

        problems: list[str] = []
        if not self.queries:
            problems.append(f"{self.root / QUERIES_TXT}: no queries")
        for p in self.mesh_paths:
            if not p.exists():
                problems.append(f"{self.root / DATASET_JSON}: mesh file {p} not found")
                continue
            try:
                for f in mesh_files([p]):  # a folder of tiles, or one file
                    if mesh_format(f) == "3dtiles":  # every tile present, inside the folder
                        read_tile_index(f, root=self.root, allow_outside=self.allow_outside_paths)
            except InputError as e:
                problems.append(str(e))
        if self.roads_path is not None and not self.roads_path.is_file():
            problems.append(f"{self.root / DATASET_JSON}: roads file {self.roads_path} not found")
        for q in self.queries:
            try:
                h, w = read_rgb(q.image_path).shape[:2]  # the stored layout, as the localizer reads it
            except InputError as e:
                problems.append(str(e))
                continue
            size = (w, h)
            if size != q.camera.size:
                problems.append(f"{q.image_path}: image is {size[0]}x{size[1]} but queries.txt says "
                                f"{q.camera.width}x{q.camera.height}")
        return problems


# ---------------------------------------------------------------------------- readers
def read_info(path: str | Path) -> DatasetInfo:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "not found (every dataset folder needs a dataset.json)")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read: {e}") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"invalid JSON: {e.msg} (column {e.colno})", e.lineno) from None
    return DatasetInfo.from_json(obj, path, text)


def read_queries(path: str | Path, image_dir: str | Path | None = None, require_images: bool = True,
                 allow_outside_paths: bool = False) -> list[Query]:
    """Parse queries.txt; every image must exist in ``image_dir`` unless ``require_images`` is False,
    and resolve inside the dataset folder (``path``'s) unless ``allow_outside_paths``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "not found (every dataset folder needs a queries.txt)")
    image_dir = path.parent / QUERIES_DIR if image_dir is None else Path(image_dir)
    out: list[Query] = []
    seen: dict[str, int] = {}
    for lineno, tok in data_lines(path):
        if len(tok) < 4:
            raise InputError(path, f"expected 'name MODEL width height params...', got {len(tok)} columns", lineno)
        name, model = tok[0], tok[1].upper()
        check_name(name, path, lineno)
        if name in seen:
            raise InputError(path, f"duplicate name {name!r} (first on line {seen[name]})", lineno)
        if model not in MODELS:
            raise InputError(path, f"unknown camera model {tok[1]!r}; expected one of {', '.join(MODELS)}", lineno)
        want = MODELS[model]
        if len(tok) - 4 != len(want):
            sig = f" ({' '.join(want)})" if want else ""
            raise InputError(path, f"{model} takes {len(want)} parameters{sig}, got {len(tok) - 4}", lineno)
        w, h = (parse_int(t, what, path, lineno) for t, what in ((tok[2], "width"), (tok[3], "height")))
        params = tuple(parse_number(t, p, path, lineno) for t, p in zip(tok[4:], want))
        try:
            camera = Camera(model, w, h, params)
        except CameraError as e:
            raise InputError(path, str(e), lineno) from None
        if camera.is_panorama and w != 2 * h:
            raise InputError(path, f"EQUIRECTANGULAR covers 360x180 degrees, so width must be twice the height; "
                                   f"got {w}x{h}", lineno)
        image = image_dir / name
        if not allow_outside_paths:  # the name has no '..' (check_name); a symlink may still lead out
            rel = image.relative_to(path.parent) if image.is_relative_to(path.parent) else image
            resolve_inside(path.parent, rel, "query image", source=path, line=lineno)
        if require_images and not image.is_file():
            raise InputError(path, f"query image {name!r} not found in {image_dir}", lineno)
        seen[name] = lineno
        out.append(Query(name, camera, image))
    return out


def read_priors(path: str | Path, info: DatasetInfo, names: set[str] | None = None) -> dict[str, Prior]:
    """Parse priors.csv (header row first; empty fields are None); see :mod:`meshloc.datasets.priors`."""
    return read_priors_csv(path, GeoFrame(info.crs, info.origin_array), names)


# ---------------------------------------------------------------------------- writer
def write_dataset(root: str | Path, info: DatasetInfo, queries: Sequence[Query],
                  gt: Mapping[str, Pose] | None = None, priors: Mapping[str, Prior] | None = None) -> Path:
    """Write dataset.json, queries.txt and (when given) gt_poses.txt and priors.csv atomically.

    Query images are copied into ``queries/`` when ``image_path`` points elsewhere; mesh and
    roads files are the caller's (``info.mesh`` names them relative to ``root``). Optional
    files that are passed as None are left as they are.
    """
    root = Path(root)
    DatasetInfo.from_json(info.to_json(), root / DATASET_JSON)  # same checks as reading
    names = [q.name for q in queries]
    if len(set(names)) != len(names):
        raise ValueError("duplicate query names")
    for n in names:
        check_name(n, root / QUERIES_TXT, None)
    for what, d in (("gt", gt), ("priors", priors)):
        unknown = sorted(set(d or {}) - set(names))
        if unknown:
            raise ValueError(f"{what} names not among the queries: {unknown[:5]}")
    (root / QUERIES_DIR).mkdir(parents=True, exist_ok=True)
    for q in queries:
        dst = root / QUERIES_DIR / q.name
        if q.image_path is not None and Path(q.image_path).is_file() and \
                (not dst.exists() or not dst.samefile(q.image_path)):
            with atomic_path(dst) as tmp:
                shutil.copyfile(q.image_path, tmp)
    write_json_atomic(root / DATASET_JSON, info.to_json())
    write_text_atomic(root / QUERIES_TXT, "".join(f"{q.name} {q.camera.to_colmap()}\n" for q in queries))
    if gt is not None:
        write_poses(root / GT_POSES_TXT, {n: gt[n] for n in names if n in gt})
    if priors is not None:
        write_text_atomic(root / PRIORS_CSV, priors_csv(info.georeferenced, [priors[n] for n in names if n in priors]))
    return root


# ---------------------------------------------------------------------------- helpers
def _json_key_line(text: str | None, key: str | None) -> int | None:
    """Line of the first ``"key":`` in the JSON text (dataset.json is flat), for error messages."""
    if not text or not key:
        return None
    m = re.search(r'"' + re.escape(key) + r'"\s*:', text)
    return None if m is None else text.count("\n", 0, m.start()) + 1


def _crs_problem(crs: str) -> str | None:
    import pyproj

    try:
        GeoFrame(crs)  # parses it and requires a projected CRS
    except GeoError as e:
        return f"'crs': {e}"
    units = {a.unit_name for a in pyproj.CRS.from_user_input(crs).axis_info[:2]}
    if not units <= {"metre", "meter"}:
        return f"'crs' {crs!r} has horizontal units {', '.join(sorted(units))}; metres are required"
    return None
