"""A fast renderer for one camera: textured ground by homography, boxes by painter.

Everything is drawn in the ego frame on flat ground (ego z = 0), the same assumption the
BEV ground truth makes, so what the image shows at a ground pixel is what the BEV holds
at the cell that pixel's ray meets.

- Ground: the map (terrain, sidewalks, kerbs, road, markings, crossings, vehicle
  shadows) is filled into two ground rasters in the camera's BEV frame, a fine one near
  the camera and a coarse one out to 200 m, and each is warped into the image with the
  ground-to-image homography.
- Sky: a vertical gradient; distance haze blends everything towards the horizon colour.
- Boxes: buildings, then vehicles and other objects, far to near; back faces culled,
  faces clipped at the near plane, Lambertian shading from a sun direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from hdmap.data.groundtruth import painted_strokes
from hdmap.data.records import Cuboids, LaneSegment, VectorMap
from hdmap.data.simulate.world import CAR_COLORS, Building, World, place_buildings
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3, yaw_to_matrix

_SHIFT = 4  # sub-pixel bits for OpenCV drawing
_SCALE = 1 << _SHIFT
NEAR_PLANE_M = 0.15


@dataclass(frozen=True)
class Palette:
    """Colours and light of one log (RGB 0..255)."""

    asphalt: tuple[int, int, int]
    sidewalk: tuple[int, int, int]
    kerb: tuple[int, int, int]
    terrain: tuple[int, int, int]
    white_paint: tuple[int, int, int]
    yellow_paint: tuple[int, int, int]
    sky_zenith: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]
    sun_direction: tuple[float, float, float]  # unit vector towards the sun, ego frame
    ambient: float
    haze_m: float
    noise_sigma: float
    texture_gain: float = 1.0  # contrast of the asphalt grain and blotches

    @classmethod
    def random(cls, rng: np.random.Generator) -> Palette:
        light = rng.uniform(0.75, 1.15)

        def grey(lo: float, hi: float, tint: float = 0.04) -> tuple[int, int, int]:
            g = rng.uniform(lo, hi) * light
            return tuple(int(np.clip(g * (1 + rng.uniform(-tint, tint)), 0, 255)) for _ in range(3))

        terrain = rng.choice([(70, 105, 50), (95, 120, 60), (120, 110, 85), (85, 95, 70)])
        elev, azim = rng.uniform(0.3, 1.2), rng.uniform(-np.pi, np.pi)
        sun = (np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev))
        zenith = np.array(rng.choice([(70, 120, 200), (110, 140, 180), (150, 160, 175)]))
        return cls(
            asphalt=grey(55, 100), sidewalk=grey(140, 185), kerb=grey(185, 215),
            terrain=tuple(int(np.clip(c * light, 0, 255)) for c in terrain),
            white_paint=grey(205, 240, 0.01), yellow_paint=(int(215 * light), int(180 * light), 50),
            sky_zenith=tuple(int(np.clip(c * light, 0, 255)) for c in zenith),
            sky_horizon=grey(185, 225, 0.02), sun_direction=sun,
            ambient=float(rng.uniform(0.45, 0.65)), haze_m=float(rng.uniform(180, 450)),
            noise_sigma=float(rng.uniform(1.5, 4.0)))

    @classmethod
    def varied(cls, rng: np.random.Generator) -> Palette:
        """A wider spread than `random`, as a fleet meets it (the "varied" layout): dusk to
        bright sun, clear, overcast, hazy or wet weather, new dark to pale or tinted
        asphalt, worn paint, weak to strong asphalt grain, more sensor noise. Only the
        look changes: the geometry the ground truth labels stays the same."""
        weather = str(rng.choice(["clear", "overcast", "haze", "wet"], p=[0.45, 0.25, 0.15, 0.15]))
        light = float(rng.uniform(0.5, 1.25))

        def tone(rgb, spread: float = 0.04) -> tuple[int, int, int]:
            return tuple(int(np.clip(c * light * (1 + rng.uniform(-spread, spread)), 0, 255)) for c in rgb)

        tint = rng.uniform(-0.08, 0.08)  # brownish (> 0) or bluish (< 0) asphalt
        grey = rng.uniform(40, 130) * (0.7 if weather == "wet" else 1.0)
        asphalt = tone((grey * (1 + tint), grey, grey * (1 - tint)), 0.01)
        # Worn paint keeps part of its contrast against the asphalt.
        keep = float(rng.uniform(0.45, 1.0))

        def paint(rgb) -> tuple[int, int, int]:
            fresh = np.array(tone(rgb, 0.01), dtype=float)
            return tuple(int(v) for v in np.clip(keep * fresh + (1 - keep) * np.asarray(asphalt), 0, 255))

        elev, azim = rng.uniform(0.08, 1.3), rng.uniform(-np.pi, np.pi)
        sun = (np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev))
        zenith = {"clear": (70, 120, 200), "overcast": (150, 155, 165), "haze": (175, 175, 170),
                  "wet": (120, 125, 135)}[weather]
        terrain = rng.choice([(70, 105, 50), (95, 120, 60), (120, 110, 85), (85, 95, 70), (140, 130, 100)])
        return cls(
            asphalt=asphalt, sidewalk=tone((rng.uniform(130, 195),) * 3), kerb=tone((rng.uniform(170, 225),) * 3),
            terrain=tone(terrain, 0.08), white_paint=paint((230, 230, 228)), yellow_paint=paint((220, 180, 50)),
            sky_zenith=tone(zenith, 0.05), sky_horizon=tone((rng.uniform(175, 230),) * 3, 0.02), sun_direction=sun,
            ambient=float(rng.uniform(0.7, 0.9) if weather in ("overcast", "wet") else rng.uniform(0.4, 0.65)),
            haze_m=float(rng.uniform(60, 160) if weather == "haze" else rng.uniform(160, 500)),
            noise_sigma=float(rng.uniform(1.0, 6.0)), texture_gain=float(rng.uniform(0.4, 2.0)))


@dataclass(frozen=True)
class BoxPart:
    """One coloured box of an object, in the object's frame (x along its length)."""

    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]
    color: tuple[int, int, int]


@dataclass(eq=False)
class Scene:
    """Static things to draw, in the city frame.

    Attributes:
        sidewalk_polys, kerb_polys, road_polys, paint_polys: ground layers, drawn in this
            order over the terrain; each polygon is a list of (N, 2) rings, the exterior
            first and then its holes.
        strokes: lane markings as (polyline (N, 2), colour name, width_m).
        buildings: roadside structures.
        track_colors: body colour by track id (others get a colour from the id's hash).
    """

    sidewalk_polys: list[list[np.ndarray]]
    kerb_polys: list[list[np.ndarray]]
    road_polys: list[list[np.ndarray]]
    paint_polys: list[list[np.ndarray]]
    strokes: list[tuple[np.ndarray, str, float]]
    buildings: list[Building]
    track_colors: dict[str, tuple[int, int, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        def boxes(items: list[np.ndarray]) -> np.ndarray:
            if not items:
                return np.zeros((0, 4))
            return np.array([[*a.min(0), *a.max(0)] for a in items])

        self._bounds = {
            "sidewalk": boxes([p[0] for p in self.sidewalk_polys]),
            "kerb": boxes([p[0] for p in self.kerb_polys]),
            "road": boxes([p[0] for p in self.road_polys]),
            "paint": boxes([p[0] for p in self.paint_polys]),
            "strokes": boxes([s[0] for s in self.strokes]),
            "buildings": boxes([b.footprint for b in self.buildings]),
        }

    def near(self, layer: str, center_xy: np.ndarray, radius_m: float) -> np.ndarray:
        """Indices of a layer's items whose bounding box comes within `radius_m`."""
        b = self._bounds[layer]
        if not len(b):
            return np.zeros(0, dtype=np.int64)
        dx = np.maximum(np.maximum(b[:, 0] - center_xy[0], center_xy[0] - b[:, 2]), 0)
        dy = np.maximum(np.maximum(b[:, 1] - center_xy[1], center_xy[1] - b[:, 3]), 0)
        return np.flatnonzero(dx**2 + dy**2 <= radius_m**2)

    @classmethod
    def from_world(cls, world: World, rng: np.random.Generator) -> Scene:
        """The scene of a simulated city: its own sidewalks, kerbs, buildings and colours."""
        scene = cls.from_vector_map(
            world.vector_map(), rng, buildings=world.buildings,
            sidewalk_polys=[r for p in world.sidewalk for r in polygon_rings(p)],
            kerb_polys=[r for p in world.kerbs for r in polygon_rings(p)])
        scene.track_colors.update({a.track_id: a.color for a in world.actors})
        return scene

    @classmethod
    def from_vector_map(cls, vector_map: VectorMap, rng: np.random.Generator,
                        sidewalk_m: float = 2.8, kerb_m: float = 0.25,
                        buildings: list[Building] | None = None,
                        sidewalk_polys: list[list[np.ndarray]] | None = None,
                        kerb_polys: list[list[np.ndarray]] | None = None,
                        around: np.ndarray | None = None) -> Scene:
        """A scene for a map: the map's drivable areas, markings from its lane segments,
        zebra stripes from its crossings; sidewalks, kerbs and buildings are made up
        (around the `around` points, e.g. a trajectory) unless given."""
        roads = [[a[:, :2]] for a in vector_map.drivable_areas]
        if sidewalk_polys is None or kerb_polys is None:
            union = unary_union([Polygon(r[0]).buffer(0) for r in roads])
            sidewalk_polys = polygon_rings(union.buffer(sidewalk_m, join_style="mitre"))
            kerb_polys = polygon_rings(union.buffer(kerb_m, join_style="mitre"))
            if buildings is None:
                buildings = _buildings_along(rng, union.buffer(sidewalk_m + 2.0), around)
        strokes = [s for lane in vector_map.lane_segments for s in lane_strokes(lane)]
        paint = [[p] for e1, e2 in vector_map.pedestrian_crossings
                 for p in zebra_stripes(e1[:, :2], e2[:, :2])]
        return cls(sidewalk_polys, kerb_polys, roads, paint, strokes, buildings or [])


def polygon_rings(geom) -> list[list[np.ndarray]]:
    """A shapely (multi)polygon as a list of polygons, each [exterior, *holes] rings."""
    polys = getattr(geom, "geoms", [geom])
    return [[np.asarray(p.exterior.coords)[:-1], *(np.asarray(r.coords)[:-1] for r in p.interiors)]
            for p in polys if not p.is_empty]


def _buildings_along(rng: np.random.Generator, keep_out, around: np.ndarray | None,
                     count: int = 120) -> list[Building]:
    """Buildings scattered within some 35 m of the `around` points (e.g. a trajectory)."""
    if around is None or not len(around):
        return []
    return place_buildings(
        rng, keep_out, lambda: (around[rng.integers(len(around))] + rng.normal(0, 35, 2), rng.uniform(0, np.pi)),
        count)


def lane_strokes(lane: LaneSegment) -> list[tuple[np.ndarray, str, float]]:
    """Paint strokes of a lane's two boundaries, from their Argoverse 2 mark types: the
    ground truth's own (`hdmap.data.groundtruth.painted_strokes`), so that images and
    labels agree (intersection lanes included, as the map marks them)."""
    return painted_strokes(lane)


def zebra_stripes(edge1: np.ndarray, edge2: np.ndarray, stripe_m: float = 0.5) -> list[np.ndarray]:
    """Stripes of a crossing between its two edges (each edge a 2-point segment), running
    across the crossing like a zebra's."""
    a0, a1 = edge1[0], edge1[-1]
    b0, b1 = edge2[0], edge2[-1]
    length = np.linalg.norm(a1 - a0)
    n = int(length / (2 * stripe_m))
    out = []
    for k in range(n):
        t0, t1 = (2 * k + 0.5) * stripe_m / length, (2 * k + 1.5) * stripe_m / length
        out.append(np.array([a0 + t0 * (a1 - a0), a0 + t1 * (a1 - a0), b0 + t1 * (b1 - b0), b0 + t0 * (b1 - b0)]))
    return out


def vehicle_parts(category: str, size: np.ndarray, color: tuple[int, int, int]) -> list[BoxPart]:
    """Boxes approximating an object of a category, centred on its footprint."""
    length, width, height = (float(v) for v in size)
    hl, hw = length / 2, width / 2
    body = np.array(color, dtype=float)
    glass = tuple(int(v) for v in 0.25 * body + [25, 30, 38])
    dark = (25, 25, 27)
    if category in ("REGULAR_VEHICLE", "LARGE_VEHICLE"):
        belt = 0.55 * height
        return [BoxPart((-hl * 0.92, hl * 0.92), (-hw * 0.95, hw * 0.95), (0.0, 0.35), dark),
                BoxPart((-hl, hl), (-hw, hw), (0.3, belt), color),
                BoxPart((-hl * 0.62, hl * 0.35), (-hw * 0.88, hw * 0.88), (belt, height), glass)]
    if category in ("BOX_TRUCK", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER"):
        cab = min(2.4, 0.35 * length)
        return [BoxPart((-hl, hl), (-hw, hw), (0.0, 0.5), dark),
                BoxPart((hl - cab, hl), (-hw, hw), (0.5, 0.65 * height), color),
                BoxPart((hl - cab, hl), (-hw * 0.95, hw * 0.95), (0.65 * height, 0.8 * height), glass),
                BoxPart((-hl, hl - cab - 0.2), (-hw, hw), (0.5, height), (225, 225, 225))]
    if category in ("BUS", "SCHOOL_BUS", "ARTICULATED_BUS"):
        return [BoxPart((-hl, hl), (-hw, hw), (0.0, 0.45), dark),
                BoxPart((-hl, hl), (-hw, hw), (0.45, 0.5 * height), color),
                BoxPart((-hl, hl), (-hw, hw), (0.5 * height, 0.85 * height), glass),
                BoxPart((-hl, hl), (-hw, hw), (0.85 * height, height), color)]
    if category in ("PEDESTRIAN", "BICYCLIST", "MOTORCYCLIST", "STROLLER", "WHEELED_RIDER"):
        return [BoxPart((-hl, hl), (-hw, hw), (0.0, 0.5 * height), (40, 45, 60)),
                BoxPart((-hl, hl), (-hw, hw), (0.5 * height, 0.88 * height), color),
                BoxPart((-0.4 * hl, 0.4 * hl), (-0.4 * hw, 0.4 * hw), (0.88 * height, height), (200, 160, 130))]
    if category in ("BICYCLE", "MOTORCYCLE"):
        return [BoxPart((-hl, hl), (-hw * 0.5, hw * 0.5), (0.0, height * 0.7), dark),
                BoxPart((-hl * 0.5, hl * 0.5), (-hw * 0.5, hw * 0.5), (height * 0.7, height), color)]
    if category in ("CONSTRUCTION_CONE", "CONSTRUCTION_BARREL"):
        return [BoxPart((-hl, hl), (-hw, hw), (0.0, height), (240, 110, 20))]
    return [BoxPart((-hl, hl), (-hw, hw), (0.0, height), color)]


def color_for_track(track_id: str) -> tuple[int, int, int]:
    """A stable body colour from a track id (for logs that do not carry colours)."""
    h = np.frombuffer(track_id.encode(), dtype=np.uint8).astype(np.uint64)
    seed = int((h * np.arange(1, len(h) + 1, dtype=np.uint64)).sum() % (2**32))
    rng = np.random.default_rng(seed)
    return CAR_COLORS[int(rng.integers(len(CAR_COLORS)))]


@dataclass(frozen=True)
class _GroundRaster:
    """A ground raster in the camera's BEV frame: x in [0, forward_m], y in [-half, half]."""

    forward_m: float
    half_width_m: float
    cell_m: float

    @property
    def shape(self) -> tuple[int, int]:
        return int(round(self.forward_m / self.cell_m)), int(round(2 * self.half_width_m / self.cell_m))

    def pixel_from_bev(self) -> np.ndarray:
        """(3, 3) affine: BEV metres (x, y, 1) -> raster pixel (col, row, 1), centres at integers."""
        rows, _ = self.shape
        return np.array([[0.0, -1.0 / self.cell_m, self.half_width_m / self.cell_m - 0.5],
                         [-1.0 / self.cell_m, 0.0, rows - 0.5], [0.0, 0.0, 1.0]])


class Renderer:
    """Renders frames of one camera for one scene and palette."""

    def __init__(self, camera: PinholeCamera, scene: Scene, palette: Palette, seed: int = 0):
        self.camera = camera
        self.scene = scene
        self.palette = palette
        self.rng = np.random.default_rng(seed)
        self.ego_SE3_bev = BevGrid.ego_SE3_bev(camera)
        # A coarse raster out to 200 m and a fine one near the camera, each as wide as the
        # view at its far edge (at least as wide as ring_front_center's rasters).
        tan_half = max(camera.cx_px + 0.5, camera.width_px - 0.5 - camera.cx_px) / camera.fx_px
        self.rasters = [_GroundRaster(200.0, max(100.0, float(np.ceil(200.0 * tan_half))), 0.25),
                        _GroundRaster(39.0, max(19.5, float(np.ceil(39.0 * tan_half))), 0.06)]
        bev_to_image = camera.ground_homography() @ self.ego_SE3_bev.as_matrix()[[0, 1, 3]][:, [0, 1, 3]]
        self._homographies = [bev_to_image @ np.linalg.inv(r.pixel_from_bev()) for r in self.rasters]
        self._cam_SE3_ego = camera.ego_SE3_cam.inverse()
        self._cam_pos_ego = camera.ego_SE3_cam.translation
        # Horizontal frustum as x/z slopes, with a margin: boxes wholly outside are skipped.
        self._tan_left = -(camera.cx_px + 0.5) / camera.fx_px - 0.05
        self._tan_right = (camera.width_px - 0.5 - camera.cx_px) / camera.fx_px + 0.05
        self._sun = np.asarray(palette.sun_direction)
        self._sky, alpha = self._background()
        # Distance haze on the ground: img * keep + haze_term (keep = 1 in the sky).
        self._keep = (1.0 - alpha).astype(np.float32)
        self._haze_term = (alpha * np.asarray(palette.sky_horizon, np.float32)).astype(np.float32)
        h, w = camera.height_px, camera.width_px
        self._noise = self.rng.normal(0.0, palette.noise_sigma, (h + 64, w + 64, 3)).astype(np.float32)
        self._texture = self._asphalt_texture()

    # --- precomputed per camera --------------------------------------------------------

    def _background(self) -> tuple[np.ndarray, np.ndarray]:
        cam = self.camera
        u, v = np.meshgrid(np.arange(cam.width_px), np.arange(cam.height_px))
        rays = cam.rays_cam(np.column_stack([u.ravel(), v.ravel()])) @ cam.ego_SE3_cam.rotation.T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        elevation = np.arcsin(np.clip(rays[:, 2], -1, 1)).reshape(cam.height_px, cam.width_px)
        pal = self.palette
        t = np.clip(elevation / 0.6, 0, 1)[..., None] ** 0.7
        sky = (1 - t) * np.array(pal.sky_horizon) + t * np.array(pal.sky_zenith)
        ground = elevation < -1e-4
        with np.errstate(divide="ignore"):
            dist = np.where(ground, self._cam_pos_ego[2] / np.maximum(-np.sin(elevation), 1e-6), np.inf)
        alpha = 1.0 - np.exp(-dist / pal.haze_m)
        sky[ground] = pal.terrain  # ground beyond the rasters; hazed with the rest
        return sky.astype(np.float32), alpha.astype(np.float32)[..., None]

    def _asphalt_texture(self) -> np.ndarray:
        """A tileable multiplicative grain for the fine ground raster (world-fixed)."""
        n = 256
        grain = self.rng.normal(0, 1, (n, n)).astype(np.float32)
        # Tile 3x3, blur, keep the centre: a blur that wraps around, so the tile is seamless.
        noise = np.tile(self.rng.normal(0, 1, (n, n)).astype(np.float32), (3, 3))
        blotch = cv2.GaussianBlur(noise, (0, 0), 12)[n:2 * n, n:2 * n]
        tex = 1.0 + 0.05 * grain + 0.35 * blotch / (np.abs(blotch).max() + 1e-6) * 0.3
        if self.palette.texture_gain != 1.0:  # (the default keeps earlier logs' bytes)
            tex = 1.0 + self.palette.texture_gain * (tex - 1.0)
        return np.clip(tex, 0.7, 1.3)

    # --- per frame ---------------------------------------------------------------------

    def render(self, city_SE3_ego: SE3, cuboids_ego: Cuboids | None,  # noqa: N803
               t_index: int = 0) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of the scene from the ego pose."""
        cuboids = cuboids_ego if cuboids_ego is not None else Cuboids.empty()
        img = self._sky.copy()
        for raster, hom in zip(self.rasters, self._homographies, strict=True):
            ground = self._draw_ground(raster, city_SE3_ego, cuboids)
            cv2.warpPerspective(ground, hom, (self.camera.width_px, self.camera.height_px), dst=img,
                                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        img *= self._keep
        img += self._haze_term
        self._draw_boxes(img, city_SE3_ego, cuboids)
        oy, ox = self.rng.integers(0, 64, 2)
        img += self._noise[oy:oy + img.shape[0], ox:ox + img.shape[1]]
        return np.clip(img, 0, 255).astype(np.uint8)

    def _draw_ground(self, raster: _GroundRaster, city_SE3_ego: SE3,  # noqa: N803
                     cuboids: Cuboids) -> np.ndarray:
        pal, scene = self.palette, self.scene
        out = np.empty((*raster.shape, 3), dtype=np.float32)
        out[:] = pal.terrain
        pix_from_bev = raster.pixel_from_bev()
        # city (x, y) -> raster pixel as one 2-D affine. The map is placed with the ego's
        # ground projection (flat ground, yaw only), exactly as the ground truth places it.
        bev_SE3_city = self.ego_SE3_bev.inverse().compose(city_SE3_ego.ground_projection().inverse())
        centre_bev = np.array([[raster.forward_m / 2, 0.0, 0.0]])
        centre = bev_SE3_city.inverse().transform_points(centre_bev)[0, :2]
        reach = np.hypot(raster.forward_m / 2, raster.half_width_m)
        a2 = pix_from_bev[:2, :2] @ bev_SE3_city.rotation[:2, :2]
        b2 = pix_from_bev[:2, :2] @ bev_SE3_city.translation[:2] + pix_from_bev[:2, 2]

        def to_px(rings: list[np.ndarray]) -> list[np.ndarray]:
            """Many rings through the affine in one product (per-ring calls dominate)."""
            if not rings:
                return []
            flat = np.round((np.concatenate(rings) @ a2.T + b2) * _SCALE).astype(np.int32)
            return np.split(flat, np.cumsum([len(r) for r in rings])[:-1])

        def fill(layer: str, polys: list[list[np.ndarray]], color) -> None:
            # One call per polygon: OpenCV's even-odd rule then leaves its holes open
            # (and would cancel the overlap of two polygons drawn in one call).
            chosen = [polys[i] for i in scene.near(layer, centre, reach)]
            px = to_px([ring for poly in chosen for ring in poly])
            k = 0
            for poly in chosen:
                cv2.fillPoly(out, px[k:k + len(poly)], color, lineType=cv2.LINE_8, shift=_SHIFT)
                k += len(poly)

        fill("sidewalk", scene.sidewalk_polys, pal.sidewalk)
        fill("kerb", scene.kerb_polys, pal.kerb)
        fill("road", scene.road_polys, pal.asphalt)
        groups: dict[tuple[str, int], list[np.ndarray]] = {}
        for i in scene.near("strokes", centre, reach):
            line, color, width_m = scene.strokes[i]
            groups.setdefault((color, max(1, int(round(width_m / raster.cell_m)))), []).append(line)
        colors = {"white": pal.white_paint, "yellow": pal.yellow_paint}
        for (color, thickness), lines in groups.items():
            cv2.polylines(out, to_px(lines), False, colors[color], thickness, cv2.LINE_AA, _SHIFT)
        # Crossing stripes never overlap: one call for all.
        stripes = to_px([ring for i in scene.near("paint", centre, reach) for ring in scene.paint_polys[i]])
        if stripes:
            cv2.fillPoly(out, stripes, pal.white_paint, lineType=cv2.LINE_8, shift=_SHIFT)
        if raster is self.rasters[-1]:
            self._apply_texture(out, a2, b2, raster)
        if len(cuboids):
            # Contact shadows under objects: the darkest cue of where a vehicle stands.
            fp = cuboids.footprints_xy() * 1.0
            centres = fp.mean(1, keepdims=True)
            fp = centres + (fp - centres) * 1.06
            ego_to_px = pix_from_bev[:2, :2] @ self.ego_SE3_bev.inverse().rotation[:2, :2]
            ego_to_px_t = pix_from_bev[:2, :2] @ self.ego_SE3_bev.inverse().translation[:2] + pix_from_bev[:2, 2]
            shadow = tuple(0.35 * c for c in pal.asphalt)
            for poly in fp:
                px = np.round((poly @ ego_to_px.T + ego_to_px_t) * _SCALE).astype(np.int32)
                cv2.fillConvexPoly(out, px, shadow, lineType=cv2.LINE_AA, shift=_SHIFT)
        return out

    def _apply_texture(self, out: np.ndarray, a2: np.ndarray, b2: np.ndarray, raster: _GroundRaster) -> None:
        # Texture pixel = city metres / 0.06 m, wrapping: raster pixel -> city -> texture.
        inv = np.linalg.inv(np.vstack([np.column_stack([a2, b2]), [0, 0, 1]]))
        tex_from_px = (np.diag([1 / 0.06, 1 / 0.06, 1.0]) @ inv)[:2]
        rows, cols = raster.shape
        grain = cv2.warpAffine(self._texture, tex_from_px, (cols, rows), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_WRAP)
        out *= grain[..., None]

    def _draw_boxes(self, img: np.ndarray, city_SE3_ego: SE3, cuboids: Cuboids) -> None:  # noqa: N803
        scene = self.scene
        ground = city_SE3_ego.ground_projection()  # buildings are placed like the map
        ego_SE3_city = ground.inverse()
        cam_xy = ground.transform_points(self._cam_pos_ego[None])[0, :2]
        items = []  # (distance, kind, parts as ((8, 3) ego corners, colour), window height)
        near = scene.near("buildings", cam_xy, 220.0)
        footprints_ego = []
        if len(near):
            fps = np.stack([scene.buildings[i].footprint for i in near])
            flat = np.column_stack([fps.reshape(-1, 2), np.zeros(4 * len(near))])
            fps_ego = ego_SE3_city.transform_points(flat)[:, :2].reshape(-1, 4, 2)
            in_view = self._in_view(fps_ego)
            for i, fp_ego in zip(near[in_view], fps_ego[in_view], strict=True):
                height, color = scene.buildings[i].height_m, scene.buildings[i].color
                footprints_ego.append(fp_ego)
                d = float(np.linalg.norm(fp_ego.mean(0) - self._cam_pos_ego[:2]))
                items.append((d, 0, [(_prism(fp_ego, 0.0, height), color)], height))
        blockers = [Polygon(f) for f in footprints_ego if np.linalg.norm(f.mean(0)) < 120]
        visible = self._in_view(cuboids.footprints_xy()) if len(cuboids) else []
        for k in np.flatnonzero(visible):
            c = cuboids.centers_m[k]
            d = float(np.linalg.norm(c[:2] - self._cam_pos_ego[:2]))
            if d > 150.0:
                continue
            if blockers and _hidden(self._cam_pos_ego[:2], c[:2], blockers):
                continue
            rot = cuboids.rotations[k]
            yaw = np.arctan2(rot[1, 0], rot[0, 0])
            color = scene.track_colors.get(cuboids.track_ids[k]) or color_for_track(str(cuboids.track_ids[k]))
            ego_R_box = yaw_to_matrix(yaw)  # boxes stand upright on the flat ground
            parts = []
            for p in vehicle_parts(str(cuboids.categories[k]), cuboids.sizes_m[k], color):
                local = np.array([[x, y, z] for z in p.z for x, y in
                                  ((p.x[1], p.y[1]), (p.x[0], p.y[1]), (p.x[0], p.y[0]), (p.x[1], p.y[0]))])
                parts.append((local @ ego_R_box.T + [c[0], c[1], 0.0], p.color))
            items.append((d, 1, parts, 0.0))
        # Buildings first (they stand behind the kerb), then objects; each far to near.
        items.sort(key=lambda it: (it[1], -it[0]))
        for d, kind, parts, height in items:
            for corners, color in parts:
                self._draw_prism(img, corners, color, d, windows=height if kind == 0 else 0.0)

    def _in_view(self, footprints_ego: np.ndarray) -> np.ndarray:
        """(N,) bool for (N, 4, 2) ego footprints: some part may lie in the horizontal
        frustum (tested on the ground; the camera's pitch is small)."""
        n = len(footprints_ego)
        pts = np.concatenate([footprints_ego.reshape(-1, 2), np.zeros((4 * n, 1))], axis=1)
        cam = self._cam_SE3_ego.transform_points(pts).reshape(n, 4, 3)
        x, z = cam[..., 0], cam[..., 2]
        ahead = z > NEAR_PLANE_M
        slope = x / np.maximum(z, NEAR_PLANE_M)
        all_left = (ahead & (slope < self._tan_left)).all(1)
        all_right = (ahead & (slope > self._tan_right)).all(1)
        return ~(~ahead).all(1) & ~all_left & ~all_right

    def _draw_prism(self, img: np.ndarray, corners: np.ndarray, color, distance: float,
                    windows: float) -> None:
        """Draw a box given as 8 ego-frame corners (bottom ring, then top ring, both
        counter-clockwise seen from above); `windows` > 0 draws window rows up to it."""
        pal = self.palette
        cam = self._cam_SE3_ego.transform_points(corners)
        if (cam[:, 2] < NEAR_PLANE_M).all():
            return
        uv_x = cam[:, 0] / np.maximum(cam[:, 2], 1e-6)
        if (cam[:, 2] > NEAR_PLANE_M).all() and (np.all(uv_x < self._tan_left) or np.all(uv_x > self._tan_right)):
            return
        haze = 1.0 - np.exp(-distance / pal.haze_m)
        base = np.asarray(color, dtype=np.float32)
        horizon = np.asarray(pal.sky_horizon, dtype=np.float32)
        bottom = corners[:4]
        edges = bottom[_NEXT] - bottom
        normals = np.column_stack([edges[:, 1], -edges[:, 0], np.zeros(4)])  # outward for CCW
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
        normals = np.vstack([normals, [0.0, 0.0, 1.0]])
        centres = np.vstack([(bottom + bottom[_NEXT]) / 2, corners[4:].mean(0, keepdims=True)])
        centres[:4, 2] = (corners[0, 2] + corners[4, 2]) / 2
        facing = np.einsum("ij,ij->i", normals, centres - self._cam_pos_ego) < 0
        shade = pal.ambient + (1 - pal.ambient) * np.maximum(normals @ self._sun, 0.0)
        for f in np.flatnonzero(facing):
            fill = base * shade[f] * (1 - haze) + horizon * haze
            self._fill_cam_polygon(img, cam[_FACES[f]], fill)
            if windows and f < 4 and distance < 110.0:
                self._draw_windows(img, corners[f], corners[(f + 1) % 4], windows,
                                   fill * 0.45 + np.float32(20) * (1 - haze))

    def _draw_windows(self, img: np.ndarray, a: np.ndarray, b: np.ndarray, height: float, color) -> None:
        """Rows of windows on the facade whose bottom edge runs from `a` to `b`."""
        width = float(np.linalg.norm(b - a))
        xs = np.arange(1.0, width - 1.8, 2.8)
        zs = np.arange(1.2, height - 1.5, 3.2)
        if not len(xs) or not len(zs):
            return
        along = (b - a) / width
        x0, z0 = np.meshgrid(xs, zs)
        x0, z0 = x0.ravel(), z0.ravel()
        dx = np.array([0.0, 1.6, 1.6, 0.0])
        dz = np.array([0.0, 0.0, 1.6, 1.6])
        xx = x0[:, None] + dx
        zz = z0[:, None] + dz
        quads = a[None, None, :2] + xx[..., None] * along[None, None, :2]
        quads = np.concatenate([quads, zz[..., None]], axis=2).reshape(-1, 3)
        cam = self._cam_SE3_ego.transform_points(quads).reshape(-1, 4, 3)
        ok = (cam[:, :, 2] > NEAR_PLANE_M).all(1)
        cam = cam[ok]
        uv = self._project(cam)
        w, h = self.camera.width_px, self.camera.height_px
        inside = (uv[..., 0].max(1) >= 0) & (uv[..., 0].min(1) < w) & (uv[..., 1].max(1) >= 0) & (uv[..., 1].min(1) < h)
        c = color.tolist()
        for quad in np.round(uv[inside] * _SCALE).astype(np.int32):
            cv2.fillConvexPoly(img, quad, c, cv2.LINE_AA, _SHIFT)

    def _project(self, pts_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points in front of the near plane -> (..., 2) pixels."""
        cam = self.camera
        return pts_cam[..., :2] / pts_cam[..., 2:3] * [cam.fx_px, cam.fy_px] + [cam.cx_px, cam.cy_px]

    def _fill_cam_polygon(self, img: np.ndarray, pts: np.ndarray, color) -> None:
        """Fill a convex polygon given in the camera frame, clipped at the near plane."""
        if (pts[:, 2] < NEAR_PLANE_M).any():
            pts = _clip_near(pts, NEAR_PLANE_M)
            if len(pts) < 3:
                return
        uv = self._project(pts)
        w, h = self.camera.width_px, self.camera.height_px
        if (uv[:, 0] < 0).all() or (uv[:, 0] > w).all() or (uv[:, 1] < 0).all() or (uv[:, 1] > h).all():
            return
        uv = np.clip(uv, -4 * w, 5 * w)
        cv2.fillConvexPoly(img, np.round(uv * _SCALE).astype(np.int32), color.tolist(), cv2.LINE_AA, _SHIFT)


_NEXT = np.array([1, 2, 3, 0])
# Faces of a prism by corner index: four sides (starting on the bottom ring), then the top.
_FACES = [[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]]


def _prism(footprint: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """(8, 3) corners of a vertical prism over a CCW footprint."""
    fp = footprint
    if _signed_area(fp) < 0:
        fp = fp[::-1]
    return np.vstack([np.column_stack([fp, np.full(4, z0)]), np.column_stack([fp, np.full(4, z1)])])


def _signed_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _hidden(eye: np.ndarray, target: np.ndarray, blockers: list[Polygon]) -> bool:
    """True when the sight line to `target` passes through a building footprint."""
    line = LineString([eye, target])
    return any(b.intersects(line) for b in blockers)


def _clip_near(pts: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (camera frame) to z >= near."""
    out = []
    n = len(pts)
    for i in range(n):
        p, q = pts[i], pts[(i + 1) % n]
        p_in, q_in = p[2] >= near, q[2] >= near
        if p_in:
            out.append(p)
        if p_in != q_in:
            t = (near - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.array(out) if out else np.zeros((0, 3))
