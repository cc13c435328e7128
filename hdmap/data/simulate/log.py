"""Write complete Argoverse 2 sensor logs: a simulated city, or images for a real log.

A log is written into a temporary folder beside its destination and renamed into place
when complete, so an interrupted run leaves no half-written log behind.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from hdmap.data import argoverse2
from hdmap.data.annotations import Annotations
from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
from hdmap.data.records import Cuboids
from hdmap.data.simulate.cameras import AV2_RING, FRONT, RING, heading_deg, select_cameras, trigger_offset_ns
from hdmap.data.simulate.features import DetailedConfig, generate_detailed_world
from hdmap.data.simulate.motion import add_traffic, drive, ego_trajectory, random_route
from hdmap.data.simulate.render import Palette, Renderer, Scene
from hdmap.data.simulate.world import (
    LAYOUTS,
    VariedConfig,
    World,
    WorldConfig,
    generate_varied_world,
    generate_world,
    simulated_city,
)
from hdmap.errors import ConfigError, FormatError, HdmapError, MissingFileError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3, yaw_to_matrix
from hdmap.visualize import bev_to_rgb

log = logging.getLogger(__name__)

# The Argoverse 2 ring_front_center calibration (log 7fab2350 of the val split): portrait
# 1550 x 2048, mounted 1.40 m high, 1.64 m ahead of the rear axle. The jitter ranges below
# are about its mount; the other ring cameras' ranges move with theirs.
AV2_RING_FRONT_CENTER = AV2_RING[FRONT]

START_NS = 315_970_000_000_000_000  # simulated logs start in the Argoverse 2 epoch range
# Drive K of a world starts K hours after drive 0: its traffic is of another time, and the
# later drive wins where vehicle layers are fused latest-wins.
DRIVE_INTERVAL_NS = 3600 * 1_000_000_000
POSE_RATE_HZ = 100.0
SWEEP_RATE_HZ = 10.0
ANNOTATION_RANGE_M = 100.0
# Per-log camera jitter of the "varied" layout, around the calibration above. Argoverse 2
# ring_front_center cameras sit about 1.40 m high and 1.64 m ahead of the rear axle, look
# level to within a few tenths of a degree (the ring cameras of the same log are pitched
# by up to 3 degrees) with fx about 1776 px at full size; a fleet differs a little in
# mounting and the vehicle's load tilts it.
CAMERA_HEIGHT_M = (1.30, 1.55)
CAMERA_FORWARD_M = (1.50, 1.75)
CAMERA_PITCH_DEG = 3.0   # +- about the ego's y axis
CAMERA_ROLL_DEG = 1.5    # +- about the optical axis
CAMERA_YAW_DEG = 1.0     # +-
CAMERA_FOCAL_SCALE = (0.95, 1.05)


@dataclass(frozen=True)
class SimulationConfig:
    """What `hdmap simulate` makes.

    Attributes:
        seed: the world derives from it; with `drive` 0 also the route, traffic, palette
            and sensor noise (the logs of earlier versions, unchanged).
        drive: which drive through the seed's world: K > 0 takes its route, traffic,
            lighting, sensor noise and start time (`START_NS + K * DRIVE_INTERVAL_NS`)
            from (seed, K), so drives of one world overlap on the same roads.
        frames: camera frames to render (moments: each camera fires once in each).
        fps: camera frame rate (the rate of the lidar sweeps that trigger the cameras).
        camera_scale: image size relative to the real 1550 x 2048 camera (intrinsics
            scale with it). 0.25 gives 388 x 512 images, about 40 KB each as JPEG.
        speed_mps: cruise speed of the ego.
        traffic: moving vehicles.
        jpeg_quality: 0..100.
        layout: "grid" (the world of `world`, the logs of earlier versions), "varied"
            (the world of `varied`: junctions at any angle, divided roads, 1-4 lanes; with
            per-log camera jitter and a wider palette) or "detailed" (the varied world
            plus the road features of `detailed`, camera and palette as "varied").
        world: the grid city.
        varied: the varied city.
        detailed: the features of a detailed city.
        cameras: "front" (ring_front_center), "ring" (the seven ring cameras) or a
            comma-separated list of ring camera names (`hdmap.data.simulate.cameras`).
    """

    seed: int = 0
    drive: int = 0
    frames: int = 200
    fps: float = 10.0
    camera_scale: float = 0.25
    speed_mps: float = 10.0
    traffic: int = 25
    jpeg_quality: int = 90
    world: WorldConfig = field(default_factory=WorldConfig)
    layout: str = "grid"
    varied: VariedConfig = field(default_factory=VariedConfig)
    detailed: DetailedConfig = field(default_factory=DetailedConfig)
    cameras: str = "front"

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ConfigError(f"frames must be >= 1, got {self.frames}")
        if not isinstance(self.drive, int) or isinstance(self.drive, bool) or self.drive < 0:
            raise ConfigError(f"drive must be a whole number >= 0, got {self.drive!r}")
        if not 0 < self.fps <= 100:
            raise ConfigError(f"fps must be in (0, 100], got {self.fps}")
        if not 0.05 <= self.camera_scale <= 1.0:
            raise ConfigError(f"camera scale must be in [0.05, 1], got {self.camera_scale}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ConfigError(f"JPEG quality must be in 0..100, got {self.jpeg_quality}")
        if self.layout not in LAYOUTS:
            raise ConfigError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        select_cameras(self.cameras)


@dataclass(frozen=True)
class LogSummary:
    """What a written log holds: `frames` moments of `cameras` (one image each), the
    first camera's `image_size`; `render_fps` counts moments rendered per second."""

    path: str
    frames: int
    duration_s: float
    path_length_m: float
    image_size: tuple[int, int]
    size_bytes: int
    render_fps: float
    preview: str | None
    cameras: tuple[str, ...] = (FRONT,)


def _actor_cuboids(world: World, t_s: float, city_SE3_ego: SE3, range_m: float) -> Cuboids:  # noqa: N803
    """The world's vehicles at time `t_s`, in the ego frame, within `range_m`."""
    if not world.actors:
        return Cuboids.empty()
    poses = [a.pose_at(t_s) for a in world.actors]
    xy = np.array([p[0] for p in poses])
    keep = np.flatnonzero(np.linalg.norm(xy - city_SE3_ego.translation[:2], axis=1) <= range_m)
    ego_SE3_city = city_SE3_ego.inverse()
    sizes = np.array([world.actors[i].size_m for i in keep]).reshape(-1, 3)
    centers = np.column_stack([xy[keep], sizes[:, 2] / 2]) if len(keep) else np.zeros((0, 3))
    rotations = np.array([yaw_to_matrix(poses[i][1]) for i in keep]).reshape(-1, 3, 3)
    city = Cuboids(np.array([world.actors[i].category for i in keep], dtype=object),
                   np.array([world.actors[i].track_id for i in keep], dtype=object),
                   sizes, centers, rotations)
    return city.transformed(ego_SE3_city)


def _frame_times_ns(start_ns: int, frames: int, fps: float) -> np.ndarray:
    return start_ns + np.round(np.arange(frames) * 1e9 / fps).astype(np.int64)


@contextmanager
def _staged(out: Path) -> Iterator[Path]:
    """A hidden folder beside `out` to write into; renamed to `out` when the block
    completes, removed when it fails. `out` must be new or empty."""
    if out.exists() and any(out.iterdir()):
        raise HdmapError(f"{out}: already exists and is not empty; choose a new folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        out.rmdir()  # empty, checked above
    tmp.rename(out)


def _finish(tmp: Path, metadata: dict, preview: bool) -> tuple[int, bool]:
    """Write the log's metadata and preview; returns (bytes written, preview made)."""
    (tmp / "simulation.json").write_text(json.dumps(metadata, indent=2, default=str))
    if preview:
        write_preview(tmp)
    return _folder_bytes(tmp), preview


@dataclass(frozen=True)
class _Shot:
    """One camera of a log: its renderer (which holds the camera) and when it fires after
    each sweep starts."""

    renderer: Renderer
    offset_ns: int

    @property
    def camera(self) -> PinholeCamera:
        return self.renderer.camera


def _write_images(root: Path, shots: list[_Shot], sweeps_ns: np.ndarray, pose_at, cuboids_at,
                  quality: int, desc: str) -> float:
    """Render and write one JPEG per camera and sweep, each at the sweep's time plus the
    camera's offset (`sensors/cameras/<name>/<timestamp_ns>.jpg`); returns the rendering
    rate in sweeps (moments of all cameras) per second."""
    folders = []
    for shot in shots:
        folders.append(root / argoverse2.CAMERAS_DIR / shot.camera.name)
        folders[-1].mkdir(parents=True, exist_ok=True)
    render_s = 0.0
    for k, sweep in enumerate(tqdm(sweeps_ns, desc=desc, unit="frame", leave=False)):
        for shot, folder in zip(shots, folders, strict=True):
            t = int(sweep) + shot.offset_ns
            pose = pose_at(t)
            t0 = time.perf_counter()
            rgb = shot.renderer.render(pose, cuboids_at(t, pose))
            render_s += time.perf_counter() - t0
            ok, data = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
            if not ok:
                raise HdmapError(f"JPEG encoding failed for frame {k} of {shot.camera.name}")
            (folder / f"{t}.jpg").write_bytes(data.tobytes())
    return len(sweeps_ns) / max(render_s, 1e-9)


def _folder_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def simulate_log(out: Path, config: SimulationConfig | None = None, preview: bool = True) -> LogSummary:
    """Generate a city from the seed, drive through it and write an Argoverse 2 log at `out`."""
    cfg = config or SimulationConfig()
    out = Path(out)
    rng = np.random.default_rng(cfg.seed)
    # The city is named from the log's seed (the one a user gives), not the derived world seed.
    world_seed = int(rng.integers(2**31))
    if cfg.layout == "varied":
        world = generate_varied_world(world_seed, cfg.varied, city=simulated_city(cfg.seed))
    elif cfg.layout == "detailed":
        world = generate_detailed_world(world_seed, cfg.varied, cfg.detailed, city=simulated_city(cfg.seed))
    else:
        world = generate_world(world_seed, cfg.world, city=simulated_city(cfg.seed))
    start_ns = START_NS + cfg.drive * DRIVE_INTERVAL_NS
    # Drive 0 draws everything from the seed's one stream, as logs always have; drive K > 0
    # draws what belongs to the drive from (seed, K) and the look of the city from a
    # stream of the seed alone, shared by all its drives.
    drive_rng = rng if cfg.drive == 0 else np.random.default_rng([cfg.seed, cfg.drive])
    look_rng = rng if cfg.drive == 0 else np.random.default_rng([cfg.seed, 0])
    duration_s = (cfg.frames - 1) / cfg.fps
    ego_drive = drive(random_route(world, drive_rng, cfg.speed_mps * duration_s + 50.0), cfg.speed_mps)
    # Poses run a little past the last frame so that every frame has a pose to both sides.
    pose_span_s = duration_s + 0.2
    add_traffic(world, drive_rng, ego_drive, duration_s + 0.2, cfg.traffic)
    scene = Scene.from_world(world, look_rng)
    jitter = cfg.layout in ("varied", "detailed")
    palette = (Palette.varied if jitter else Palette.random)(drive_rng)
    # ring_front_center keeps the draws logs always had; another camera k of the ring draws
    # its mount and noise from (seed, drive, k), whichever others are rendered with it.
    front_seed = int(drive_rng.integers(2**31))
    period_ns = 1e9 / cfg.fps
    shots = []
    for name in select_cameras(cfg.cameras):
        k = RING.index(name)
        camera = AV2_RING[name]
        offset = trigger_offset_ns(camera, period_ns)
        if jitter:
            mount = [cfg.seed, cfg.drive, 1] + ([k] if k else [])
            camera = jittered_camera(camera, np.random.default_rng(mount))
        seed = front_seed if k == 0 else int(np.random.default_rng([cfg.seed, cfg.drive, 2, k]).integers(2**31))
        shots.append(_Shot(Renderer(camera.scaled(cfg.camera_scale), scene, palette, seed=seed), offset))
    # The last camera of the last frame fires up to one period after the frame's sweep.
    pose_span_s += max(s.offset_ns for s in shots) / 1e9
    trajectory = ego_trajectory(ego_drive, start_ns, pose_span_s, POSE_RATE_HZ)

    with _staged(out) as tmp:
        argoverse2.write_trajectory(tmp, trajectory)
        argoverse2.write_calibration(tmp, [s.camera for s in shots])
        argoverse2.write_vector_map(tmp, out.name, world.city, world.vector_map())
        sweeps = _frame_times_ns(start_ns, int(np.floor(pose_span_s * SWEEP_RATE_HZ)) + 1, SWEEP_RATE_HZ)
        stamps, rows = [], []
        for t in sweeps:
            c = _actor_cuboids(world, (t - start_ns) / 1e9, trajectory.at(int(t)), ANNOTATION_RANGE_M)
            stamps.append(np.full(len(c), t, dtype=np.int64))
            rows.append(c)
        argoverse2.write_annotations(tmp, np.concatenate(stamps), Cuboids.concat(rows))
        stamps_cam = _frame_times_ns(start_ns, cfg.frames, cfg.fps)
        fps = _write_images(
            tmp, shots, stamps_cam, trajectory.at,
            lambda t, pose: _actor_cuboids(world, (t - start_ns) / 1e9, pose, 160.0),
            cfg.jpeg_quality, f"rendering {out.name}")
        settings = asdict(cfg)
        if cfg.cameras == "front":
            del settings["cameras"]  # front-camera logs stay byte for byte what they were
        if cfg.drive == 0:
            del settings["drive"]  # drive 0 logs stay byte for byte what they were
        if cfg.layout != "detailed":
            del settings["detailed"]  # grid and varied logs stay what they were
        if cfg.layout == "grid":
            del settings["layout"], settings["varied"]  # so do grid logs
        size, previewed = _finish(tmp, {"simulator": settings}, preview)
    span = trajectory.path_length_m(int(stamps_cam[0]), int(stamps_cam[-1]))
    return LogSummary(str(out), cfg.frames, duration_s, span, shots[0].camera.size, size, fps,
                      str(out / "preview.png") if previewed else None, tuple(s.camera.name for s in shots))


def jittered_camera(camera: PinholeCamera, rng: np.random.Generator) -> PinholeCamera:
    """`camera` remounted within what Argoverse 2 vehicles show (`CAMERA_*` ranges):
    height and forward position, pitch, roll and yaw, and focal length (fx and fy
    together); deterministic for a given `rng` state. The height and forward ranges are
    those of ring_front_center, moved by the camera's offset from its mount (another ring
    camera sits a little lower or further back)."""
    height = float(rng.uniform(*CAMERA_HEIGHT_M))
    forward = float(rng.uniform(*CAMERA_FORWARD_M))
    yaw, pitch, roll = np.radians(rng.uniform(-1, 1, 3) * [CAMERA_YAW_DEG, CAMERA_PITCH_DEG, CAMERA_ROLL_DEG])
    focal = float(rng.uniform(*CAMERA_FOCAL_SCALE))
    r = camera.ego_SE3_cam.rotation
    # Roll turns about the optical axis (camera z); yaw about the ego's z; pitch about the
    # ground axis across the camera's heading (the ego's y for ring_front_center, whose
    # heading is 0: its matrices stay exactly those of logs before the ring).
    tilt = Rotation.from_euler("ZY", [yaw, pitch]).as_matrix()
    heading = Rotation.from_euler("z", np.radians(heading_deg(camera))).as_matrix()
    ego_R_cam = heading @ tilt @ heading.T @ r @ Rotation.from_euler("z", roll).as_matrix()
    t = camera.ego_SE3_cam.translation
    dx, dz = t[[0, 2]] - AV2_RING_FRONT_CENTER.ego_SE3_cam.translation[[0, 2]]
    return replace(camera, fx_px=camera.fx_px * focal, fy_px=camera.fy_px * focal,
                   ego_SE3_cam=SE3(ego_R_cam, np.array([forward + dx, t[1], height + dz])))


def render_real_log(log_dir: Path, out: Path, camera_scale: float = 0.25, fps: float = 20.0,
                    seed: int = 0, jpeg_quality: int = 90, max_frames: int | None = None,
                    preview: bool = True, cameras: str = "front") -> LogSummary:
    """Render camera images for a real Argoverse 2 log that has poses, calibration, a map
    and cuboids but no images, keeping its poses, map and annotations. Each camera of
    `cameras` ("front", "ring" or a comma-separated list of the log's camera names) keeps
    its real intrinsics and extrinsics, scaled by `camera_scale`, and is written without
    lens distortion (the images are rendered as ideal pinhole ones); it fires at its own
    offset after each frame's sweep (`hdmap.data.simulate.cameras`)."""
    log_dir, out = Path(log_dir), Path(out)
    if not log_dir.is_dir():
        raise MissingFileError(f"{log_dir}: no such log folder")
    trajectory = argoverse2.read_trajectory(log_dir)
    calibrated = argoverse2.read_cameras(log_dir)
    names = select_cameras(cameras, sorted(set(RING) | set(calibrated)))
    missing = [n for n in names if n not in calibrated]
    if missing:
        raise MissingFileError(f"{log_dir / argoverse2.INTRINSICS_FILE}: no {', '.join(missing)} calibration")
    map_file = argoverse2.find_map_file(log_dir)
    if map_file is None:
        raise MissingFileError(f"{log_dir / 'map'}: no log_map_archive_*.json; a map is needed to render")
    vector_map = argoverse2.read_vector_map(map_file)
    ann_file = log_dir / argoverse2.ANNOTATIONS_FILE
    annotations = None
    if ann_file.is_file():
        annotations = Annotations.from_rows(*argoverse2.read_cuboid_rows(ann_file), trajectory.at)
    offsets = [trigger_offset_ns(calibrated[n], 1e9 / fps) for n in names]
    first = trajectory.start_ns
    # Every camera of the last frame fires within the poses.
    count = int(np.floor((trajectory.end_ns - first - max(offsets)) / 1e9 * fps)) + 1
    if count < 1:
        raise FormatError(f"{log_dir / argoverse2.POSES_FILE}: the poses span less than one frame at {fps} fps")
    stamps = _frame_times_ns(first, min(count, max_frames or count), fps)
    rng = np.random.default_rng(seed)
    scene = Scene.from_vector_map(vector_map, rng, around=trajectory.translations_m[::20, :2])
    palette = Palette.random(rng)
    shots = []
    for name, offset in zip(names, offsets, strict=True):
        # ring_front_center keeps the noise of logs before the ring; the others draw theirs from (seed, k).
        k = RING.index(name) if name in RING else len(RING) + sorted(calibrated).index(name)
        noise = seed if k == 0 else int(np.random.default_rng([seed, 2, k]).integers(2**31))
        camera = calibrated[name].undistorted().scaled(camera_scale)
        shots.append(_Shot(Renderer(camera, scene, palette, seed=noise), offset))

    with _staged(out) as tmp:
        shutil.copy2(log_dir / argoverse2.POSES_FILE, tmp / argoverse2.POSES_FILE)
        if ann_file.is_file():
            shutil.copy2(ann_file, tmp / argoverse2.ANNOTATIONS_FILE)
        shutil.copytree(log_dir / "map", tmp / "map")
        others = [c for name, c in sorted(calibrated.items()) if name not in names]
        argoverse2.write_calibration(tmp, [s.camera for s in shots] + others)
        empty = Cuboids.empty()
        rate = _write_images(
            tmp, shots, stamps, trajectory.at,
            lambda t, pose: annotations.ego_cuboids_at(t, pose) if annotations else empty,
            jpeg_quality, f"rendering {log_dir.name}")
        metadata = {"rendered_from": str(log_dir), "seed": seed, "camera_scale": camera_scale, "fps": fps}
        if cameras != "front":  # front-camera renders stay byte for byte what they were
            metadata["cameras"] = list(names)
        size, previewed = _finish(tmp, metadata, preview)
    duration = (stamps[-1] - stamps[0]) / 1e9
    return LogSummary(str(out), len(stamps), float(duration),
                      trajectory.path_length_m(int(stamps[0]), int(stamps[-1])), shots[0].camera.size, size, rate,
                      str(out / "preview.png") if previewed else None, names)


def write_preview(root: Path, count: int = 4) -> Path:
    """`preview.png` in `root`, read back through the Argoverse 2 reader (so it also shows
    the log round-trips): for a log of one camera, a few frames above their ground-truth
    BEVs; for several, the ring at the middle frame, each camera above its own BEV (with
    its own view mask), ordered around the car from left to right as a panorama."""
    folders = sorted(p.name for p in (root / argoverse2.CAMERAS_DIR).iterdir() if p.is_dir())
    grid = BevGrid()
    columns = []
    if len(folders) == 1:
        seq = argoverse2.load(root, folders[0])
        gt = GroundTruthRasterizer(grid, seq.camera, class_set("default"))
        picks = np.unique(np.linspace(0, len(seq) - 1, min(count, len(seq))).round().astype(int))
        columns = [_preview_column(seq, gt, int(i)) for i in picks]
    else:
        sequences = sorted((argoverse2.load(root, name) for name in folders),
                           key=lambda seq: -heading_deg(seq.camera))
        for seq in sequences:
            gt = GroundTruthRasterizer(grid, seq.camera, class_set("default"))
            columns.append(_preview_column(seq, gt, len(seq) // 2, top_px=max(
                s.camera.height_px * grid.cols // s.camera.width_px for s in sequences)))
    sheet = np.hstack([np.pad(c, ((4, 4), (4, 4), (0, 0)), constant_values=255) for c in columns])
    path = root / "preview.png"
    cv2.imwrite(str(path), sheet[:, :, ::-1])
    return path


def _preview_column(seq, gt: GroundTruthRasterizer, i: int, top_px: int = 0) -> np.ndarray:
    """Frame `i` of `seq` scaled to the BEV's width above its ground truth; with `top_px`,
    the image is padded above to that height so that the BEVs of several columns align."""
    frame = seq.frame(i)
    labels = gt(frame.city_SE3_ego, seq.vector_map, seq.cuboids_at(frame.timestamp_ns, frame.city_SE3_ego))
    bev = bev_to_rgb(labels.masks, labels.classes, labels.visible)
    h = frame.image.shape[0] * bev.shape[1] // frame.image.shape[1]
    image = cv2.resize(frame.image, (bev.shape[1], h), interpolation=cv2.INTER_AREA)
    image = np.pad(image, ((max(top_px - h, 0), 0), (0, 0), (0, 0)), constant_values=255)
    return np.vstack([image, bev])
