"""Frames and transforms: SE3/Sim2, trajectories, the pinhole camera, the BEV grid, geo."""

from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3, Sim2
from hdmap.geometry.trajectory import Trajectory

__all__ = ["SE3", "BevGrid", "GeoReference", "PinholeCamera", "Sim2", "Trajectory"]
