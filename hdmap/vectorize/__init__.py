"""Vector HD-map elements from the fused raster: lane lines (with colour and style),
pedestrian crossings and road edges; the log's map as the same elements; Chamfer AP."""

from hdmap.vectorize.elements import Crossing, LaneLine, MapVectors, RoadEdge

__all__ = ["Crossing", "LaneLine", "MapVectors", "RoadEdge"]
