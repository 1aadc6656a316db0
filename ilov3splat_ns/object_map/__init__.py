"""The object map: a trained scene exported once as a list of objects (boxes, CLIP embeddings, labels, PLYs) that a
robot loads and queries in milliseconds without the model (docs/object_map.md).

    from ilov3splat_ns.object_map import ObjectMap

    result = ObjectMap.load("MAP/").query("red mug")

Importing this package loads numpy and the text-encoder protocol (which imports torch, as every text encoder
needs it): no nerfstudio, no model code. The exporter (`ilov3splat_ns.object_map.export`) is the one part that
opens a run.
"""

from ilov3splat_ns.object_map.format import MapManifest, MapObject, ObjectMapError
from ilov3splat_ns.object_map.object_map import MapMatch, MapQueryError, MapQueryResult, ObjectMap

__all__ = ["MapManifest", "MapMatch", "MapObject", "MapQueryError", "MapQueryResult", "ObjectMap", "ObjectMapError"]
