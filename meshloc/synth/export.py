"""The synthetic city's map mesh in each format ``meshloc synth city --format`` writes.

``glb`` is the one file the generator always wrote; ``3dtiles`` a tileset of GLB tiles
under an earth-centred root (:func:`meshloc.meshes.tiles3d_write.save_tileset`); ``cityjson``
a CityJSON 2.0 model (:func:`meshloc.meshes.cityjson.save_cityjson`): buildings with roof /
wall semantics, the ground as a TIN relief, trees as vegetation and street lights as city
furniture, so the file reads back with the city's own label ids (``CITY_LABELS``).

The map scene is unlabelled; the building labels come from the query scene's part of the
same name, which has the same vertices and faces (the map only degrades the textures). A
map with artefacts (``CityParams.artefacts``: holes, blob trees) carries its own labels.
"""

from __future__ import annotations

from pathlib import Path

from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.synth.city import City

MESH_NAMES = {"glb": "mesh/city.glb", "3dtiles": "mesh/tiles/tileset.json", "cityjson": "mesh/city.city.json"}
FORMATS = tuple(MESH_NAMES)
TILE_SIZE_M = 64.0


def city_object_type(part: MeshPart) -> str:
    """The CityJSON type of a map part, by the generator's part names."""
    name = part.name
    if name.startswith("building_"):
        return "Building"
    if name.startswith(("ground", "field")):
        return "TINRelief"
    if name.split("@")[0] == "trees":  # "trees@3_4": a district's trees, cut to tiles
        return "SolitaryVegetationObject"
    return "CityFurniture"  # street lights (and any other street object)


def export_city_mesh(city: City, root: Path, fmt: str) -> str:
    """Write the map mesh under ``root`` in ``fmt``; returns its path relative to ``root``."""
    from meshloc.meshes.cityjson import save_cityjson
    from meshloc.meshes.io import save_scene
    from meshloc.meshes.tiles3d_write import save_tileset

    if fmt not in MESH_NAMES:
        raise ValueError(f"unknown mesh format {fmt!r} (one of {', '.join(FORMATS)})")
    rel = MESH_NAMES[fmt]
    out = root / rel
    out.parent.mkdir(parents=True, exist_ok=True)
    scene = city.map_scene
    if fmt == "glb":
        save_scene(scene, out)
    elif fmt == "3dtiles":
        save_tileset(scene, out.parent, tile_size_m=TILE_SIZE_M)
    else:
        labels = {p.name: p.face_labels for p in city.query_scene.parts}  # a map with artefacts has its own
        parts = [MeshPart(p.name, p.vertices, p.faces,
                          face_labels=p.face_labels if p.face_labels is not None else labels.get(p.name))
                 for p in scene.parts]
        labelled = MeshScene(parts, origin=scene.origin, crs=scene.crs, label_names=scene.label_names)
        # 0.1 mm steps: at 1 mm, grazing views of the ground would differ from the GLB by ~1 cm in depth
        save_cityjson(labelled, out, city_object_type, scale=1e-4, title=f"meshloc synth city seed {city.params.seed}")
    return rel
