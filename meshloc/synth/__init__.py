"""Synthetic benchmark data: a generated, georeferenced city written as a DATASET.md folder.

>>> from meshloc.synth import CityParams, build_city, generate_city_dataset
>>> city = build_city(CityParams(seed=1))            # layout, query scene, map scene (in memory)
>>> generate_city_dataset("out/city", CityParams(seed=1))   # the dataset folder

Modules: :mod:`~meshloc.synth.params` (parameters, seeded streams), :mod:`~meshloc.synth.layout`
(streets, blocks, buildings, furniture), :mod:`~meshloc.synth.textures` (procedural textures),
:mod:`~meshloc.synth.meshes` (textured primitives), :mod:`~meshloc.synth.city` (the two scenes),
:mod:`~meshloc.synth.queries` (poses, rendering, camera effects, priors),
:mod:`~meshloc.synth.osm` (OSM XML writer), :mod:`~meshloc.synth.generate` (the folder).

Holds: Every generated scene: the synthetic city (layout, textures, meshes, queries, OSM), generated
  rooms, the generated street, mesh primitives.
May import: geometry, meshes, datasets, util, errors, renderers.
"""

from meshloc.synth.city import BUILDING_LABELS, CITY_LABELS, City, build_city
from meshloc.synth.generate import GenerateResult, generate_city_dataset
from meshloc.synth.params import CityParams, PriorModel

__all__ = ["BUILDING_LABELS", "CITY_LABELS", "City", "CityParams", "GenerateResult", "PriorModel", "build_city",
           "generate_city_dataset"]
