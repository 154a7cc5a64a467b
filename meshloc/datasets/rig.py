"""Multi-camera rig queries: ``rigs.txt`` in the dataset folder.

A rig query is several images taken at the same instant by cameras fixed to one body (a
car's camera ring, a helmet rig). The rig is localized as a whole: one world -> rig pose,
whose ground truth (``gt_poses.txt``) and prior (``priors.csv``) use the *rig name*.

``rigs.txt`` — one line per camera of a rig, COLMAP camera syntax then the camera's fixed
pose in the rig frame::

    # rig image MODEL width height params... qw qx qy qz tx ty tz
    car/0001 car/0001_front.jpg PINHOLE 640 480 500 500 320 240 1 0 0 0 0 0 0
    car/0001 car/0001_left.jpg  PINHOLE 640 480 500 500 320 240 0.7071068 0 0.7071068 0 0 0 0

- ``rig``: the rig query's name (no whitespace); its lines need not be consecutive, the
  cameras keep their file order.
- ``image``: path relative to ``queries/``, unique over the file; the image is not also
  listed in ``queries.txt`` (the rig is one query, not several).
- ``MODEL width height params...``: as in ``queries.txt`` (``EQUIRECTANGULAR`` allowed).
- ``qw qx qy qz tx ty tz``: ``cam_from_rig``, rig -> camera (``X_cam = R(q) X_rig + t``,
  the pose convention of every pose file; unit quaternion). The rig frame is the user's
  choice, e.g. the first camera's (identity) or the vehicle's.

Errors name the file and the line: ``rigs.txt:7: rig 'car/0001' repeats image 'a.jpg'
(first on line 3)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

from meshloc.geometry.camera import MODELS, Camera, CameraError
from meshloc.datasets.dataset import QUERIES_DIR
from meshloc.errors import InputError
from meshloc.util.files import write_text_atomic
from meshloc.geometry.pose import Pose
from meshloc.datasets.poses import check_name, data_lines, parse_int, parse_number, parse_pose

RIGS_TXT = "rigs.txt"


@dataclass(frozen=True)
class RigCamera:
    image: str  # relative to queries/
    camera: Camera
    cam_from_rig: Pose
    path: Path | None = None  # the image file, when known


@dataclass(frozen=True)
class Rig:
    name: str
    cameras: tuple[RigCamera, ...]

    def __len__(self) -> int:
        return len(self.cameras)

    def camera_pose(self, rig_pose: Pose, k: int) -> Pose:
        """World -> camera k for a rig at world -> rig pose ``rig_pose``."""
        return self.cameras[k].cam_from_rig @ rig_pose


def read_rigs(path: str | Path, image_dir: str | Path | None = None, require_images: bool = True,
              query_names: Sequence[str] = ()) -> dict[str, Rig]:
    """Parse ``rigs.txt`` into rigs by name (file order). Images must exist in ``image_dir``
    (default ``queries/`` next to the file) unless ``require_images`` is False; an image that
    is also a single query (``query_names``) is refused."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "not found")
    image_dir = path.parent / QUERIES_DIR if image_dir is None else Path(image_dir)
    singles = set(query_names)
    rigs: dict[str, list[RigCamera]] = {}
    seen: dict[str, int] = {}
    for lineno, tok in data_lines(path):
        if len(tok) < 5:
            raise InputError(path, "expected 'rig image MODEL width height params... qw qx qy qz tx ty tz', "
                                   f"got {len(tok)} columns", lineno)
        rig, image, model = tok[0], tok[1], tok[2].upper()
        if any(c.isspace() for c in rig) or not rig:
            raise InputError(path, f"rig name {rig!r} may not be empty or contain whitespace", lineno)
        check_name(image, path, lineno)
        if model not in MODELS:
            raise InputError(path, f"unknown camera model {tok[2]!r}; expected one of {', '.join(MODELS)}", lineno)
        want = MODELS[model]
        if len(tok) != 5 + len(want) + 7:
            raise InputError(path, f"{model} takes {len(want)} parameters and then 7 pose values "
                                   f"(qw qx qy qz tx ty tz): expected {5 + len(want) + 7} columns, got {len(tok)}",
                             lineno)
        if image in seen:
            raise InputError(path, f"rig {rig!r} repeats image {image!r} (first on line {seen[image]})", lineno)
        if image in singles:
            raise InputError(path, f"image {image!r} is also a single query in queries.txt", lineno)
        w, h = (parse_int(t, what, path, lineno) for t, what in ((tok[3], "width"), (tok[4], "height")))
        params = tuple(parse_number(t, p, path, lineno) for t, p in zip(tok[5:5 + len(want)], want))
        try:
            camera = Camera(model, w, h, params)
        except CameraError as e:
            raise InputError(path, str(e), lineno) from None
        cam_from_rig = parse_pose(tok[5 + len(want):], path, lineno)
        file = image_dir / image
        if require_images and not file.is_file():
            raise InputError(path, f"rig image {image!r} not found in {image_dir}", lineno)
        seen[image] = lineno
        rigs.setdefault(rig, []).append(RigCamera(image, camera, cam_from_rig, file))
    return {name: Rig(name, tuple(cams)) for name, cams in rigs.items()}


def format_rigs(rigs: Mapping[str, Rig] | Sequence[Rig]) -> str:
    items = rigs.values() if isinstance(rigs, Mapping) else rigs
    lines = ["# rig image MODEL width height params... qw qx qy qz tx ty tz (cam_from_rig)"]
    for rig in items:
        for c in rig.cameras:
            pose = c.cam_from_rig.to_line("x").split()[1:]
            lines.append(" ".join([rig.name, c.image, c.camera.to_colmap(), *pose]))
    return "\n".join(lines) + "\n"


def write_rigs(path: str | Path, rigs: Mapping[str, Rig] | Sequence[Rig]) -> None:
    """Write ``rigs.txt`` atomically (round-trips through :func:`read_rigs`)."""
    write_text_atomic(path, format_rigs(rigs))
