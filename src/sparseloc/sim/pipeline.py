"""End-to-end simulation jobs behind ``sparseloc simulate``: a drive written as a Lyft Level 5
dataset (plus Lanelet2 map, optionally the same map as a Lyft semantic map, odometry and the
simulator's ground truth), and a BDD100K-layout perception set from many cities.

Both write into a hidden staging folder beside the target and rename it when complete, so an
interrupted run never leaves a half-written dataset under the target name.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..datasets import OdometryModel, emulate_odometry
from ..errors import InputError
from ..geometry import PinholeCamera, forward_camera_extrinsic
from ..maps import MapIndex, read_map, write_lanelet2
from ..outdir import INCOMPLETE_MARKER
from .city import CityConfig, generate_city
from .conditions import (
    WorldConditions,
    condition_look,
    condition_map,
    condition_odometry,
    condition_odometry_model,
    condition_world,
    renderer_sun,
    traffic_options,
)
from .dress import dress_map
from .drive import DriveConfig, simulate_drive
from .lanegraph import LaneGraph
from .lyft_map import LYFT_MAP_FILE
from .oracle import GROUNDTRUTH
from .signals import SignalPlan
from .traffic import Traffic
from .world import World

MANIFEST = "sparseloc_sim.json"


@dataclass(frozen=True)
class CameraConfig:
    """The simulated CAM_FRONT: image size, horizontal field of view, mounting."""

    width: int = 640
    height: int = 360
    hfov_deg: float = 70.0
    x: float = 1.6          # m ahead of the rear axle
    z: float = 1.5          # m above the ground
    pitch_down_deg: float = 2.0
    jpeg_quality: int = 90

    def camera(self) -> PinholeCamera:
        return PinholeCamera.from_fov(self.width, self.height, self.hfov_deg,
                                      forward_camera_extrinsic(self.x, 0.0, self.z,
                                                               np.radians(self.pitch_down_deg)))


def prepare_output(out: Path, overwrite: bool) -> Path:
    """Check the target folder; return the staging folder to write into.

    Raises:
        InputError: ``out`` is a file, or a non-empty folder that is not an earlier output of
            this command (or is one and ``overwrite`` is not set).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        ours = (out / MANIFEST).is_file()
        if not ours:
            raise InputError(out, "folder holds something else (not an earlier sparseloc simulation); "
                                  "choose an empty or new folder")
        if not overwrite:
            raise InputError(out, "holds an earlier simulation; pass --overwrite to replace it")
    stage = out.parent / f".{out.name}.partial"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    (stage / INCOMPLETE_MARKER).write_text("written by sparseloc; removed when the folder is complete\n")
    return stage


def commit_output(stage: Path, out: Path, manifest: dict) -> None:
    """Write the manifest last and move the staging folder onto ``out``."""
    tmp = stage / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, stage / MANIFEST)
    (stage / INCOMPLETE_MARKER).unlink()
    if out.exists():
        shutil.rmtree(out)
    os.replace(stage, out)


MAP_FORMATS = ("lanelet2", "lyft")


def build_world(seed: int, map_path: str | Path | None = None, city: CityConfig | None = None,
                origin=None, note=None) -> World:
    """A generated city, or a dressed real map of any format :func:`sparseloc.maps.read_map`
    reads (about ``origin``, else by its frame rule; ``note`` gets its line about the frame)."""
    if map_path is None:
        return generate_city(seed, city)
    hd, _ = read_map(map_path, origin, note=note)
    return dress_map(hd, seed=seed, name=Path(map_path).stem)


def simulate_drive_dataset(out: str | Path, *, seed: int = 0, length_km: float = 2.6,
                           map_path: str | Path | None = None, fps: float = 5.0,
                           camera: CameraConfig = CameraConfig(),
                           odometry: OdometryModel = OdometryModel(),
                           city: CityConfig | None = None, overwrite: bool = False,
                           progress: bool = True, origin=None, note=None,
                           map_format: str = "lanelet2",
                           conditions: WorldConditions = WorldConditions()) -> dict:
    """Simulate a drive and write it as a Lyft Level 5 dataset; returns the manifest.

    ``origin`` (a GeoOrigin): the frame a real ``map_path`` is read about; it is stored as the
    drive's ``map_origin``, so that ``localize`` reads the map the same way. ``note`` receives
    what the user should be told (the map's frame when it is the extent centre).
    ``map_format="lyft"`` also writes ``semantic_map.pb`` (+ ``meta.json``) and drives the map as
    read back from it (:func:`lyft_world`), so that ``map.osm`` and it are the same map.
    ``conditions``: a harder world (:mod:`sparseloc.sim.conditions`), recorded in the manifest;
    map faults go into ``map.osm`` only (the true map into ``groundtruth/map.osm``)."""
    from .lyft_writer import LyftWriter
    from .render import Appearance, Renderer, encode_jpeg

    if not (np.isfinite(length_km) and length_km > 0):
        raise InputError(None, f"--length-km must be positive, got {length_km}")
    if not (0 < fps <= 30):
        raise InputError(None, f"--fps must be in (0, 30], got {fps}")
    if map_format not in MAP_FORMATS:
        raise InputError(None, f"--map-format must be one of {', '.join(MAP_FORMATS)}, got {map_format!r}")
    if map_path is not None and not Path(map_path).exists():
        raise InputError(map_path, "map file not found")
    if conditions.map_faults and map_format == "lyft":
        raise InputError(None, "map-fault conditions are written to map.osm only; use --map-format lanelet2")
    out = Path(out)
    stage = prepare_output(out, overwrite)
    try:
        world = build_world(seed, map_path, city, origin, note)
        if map_format == "lyft":
            world = lyft_world(world, stage / LYFT_MAP_FILE)
        graph = LaneGraph(world.map)
        signals = SignalPlan(world.map, seed=world.seed)
        try:
            drive = simulate_drive(world, seed=seed + 1, config=DriveConfig(length_m=length_km * 1000.0, fps=fps),
                                   graph=graph, signals=signals)
        except ValueError as e:
            raise InputError(map_path, str(e)) from None
        odometry = condition_odometry_model(odometry, conditions)
        odo = emulate_odometry(drive.poses, drive.timestamps, odometry, seed=seed + 2)
        odo, faults = condition_odometry(odo, drive, conditions, seed)
        cam = camera.camera()
        written, map_faults = condition_map(world.map, conditions, drive, cam, seed)
        write_lanelet2(written, stage / "map.osm")
        seen, paint = condition_world(world, conditions, seed)
        renderer = Renderer(seen, cam, seed=seed, sun=renderer_sun(conditions, drive))
        traffic = Traffic(graph, drive, seed=seed + 3, **traffic_options(conditions))
        writer = LyftWriter(stage, cam, map_origin=world.map.origin, log_name=f"sim-{world.name}-{seed}",
                            location=world.name)
        gt_dir = stage / GROUNDTRUTH / "drivable"
        gt_dir.mkdir(parents=True)
        if map_faults:   # what the world is, beside the outdated map
            write_lanelet2(world.map, stage / GROUNDTRUTH / "map.osm")
        rng = np.random.default_rng(seed + 4)
        look = Appearance.random(rng)
        lights = []
        for k in tqdm(range(len(drive)), desc="rendering drive", unit="frame", disable=not progress):
            if k % int(max(1, round(30 * fps))) == 0:   # the light changes slowly (every ~30 s)
                look = Appearance.random(rng)
            frame = renderer.render(drive.poses[k], direct_lanelets=drive.direct[k],
                                    movers=traffic.boxes(k), appearance=condition_look(look, conditions, drive),
                                    light_states=signals.light_states(drive.timestamps[k]),
                                    rng=np.random.default_rng([seed, k]))
            writer.add_frame(float(drive.timestamps[k]), drive.poses[k],
                             encode_jpeg(frame.image, camera.jpeg_quality))
            cv2.imwrite(str(gt_dir / f"{k:06d}.png"), frame.drivable)
            lights.append({"frame": k, "timestamp": float(drive.timestamps[k]),
                           "lights": [{"id": int(lb.light_id), "box": [float(v) for v in lb.box],
                                       "occluded": float(lb.occluded), "truncated": bool(lb.truncated),
                                       "color": lb.color} for lb in frame.lights]})
        (stage / GROUNDTRUTH / "lights.json").write_text(json.dumps(lights))
        writer.close(odo, odometry_model=odometry.to_dict())
        steps = np.linalg.norm(np.diff(drive.poses[:, :3, 3], axis=0), axis=1)
        manifest = {
            "kind": "drive", "seed": seed, "world": world.name, "map": "map.osm",
            **({"lyft_map": LYFT_MAP_FILE} if map_format == "lyft" else {}),
            "length_km": float(steps.sum() / 1000.0), "frames": len(drive), "fps": fps,
            "duration_s": float(drive.timestamps[-1] - drive.timestamps[0]),
            "camera": asdict(camera), "odometry_model": odometry.to_dict(),
            "source_map": str(map_path) if map_path else None,
        }
        if not conditions.clean:   # a clean drive's manifest stays as it was
            manifest["conditions"] = conditions.to_dict()
            manifest["condition_faults"] = paint + map_faults + faults
        commit_output(stage, out, manifest)
        return manifest
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def lyft_world(world: World, path: Path) -> World:
    """Write the world's map as a Lyft semantic map at ``path`` (+ ``meta.json``) and return the
    world with the map as read back from it (about the same origin): centimetre grid, Lyft's
    divider types, its lanes' shared boundaries. Writing that map as Lanelet2 gives the same map
    again, so a drive localized in either file sees the same borders and lights."""
    from ..maps import read_map
    from .lyft_map import write_lyft_semantic_map

    try:
        write_lyft_semantic_map(world.map, path)
    except ValueError as e:
        raise InputError(path, f"cannot write the map as a Lyft semantic map: {e}") from None
    hd, _ = read_map(path, world.map.origin, format="lyft")
    return replace(world, map=hd)


# Cities of the perception sets: every intersection signalised, every approach with a second
# (mast-arm) head, so that the few, small traffic lights are seen often enough to learn.
PERCEPTION_CITY = CityConfig(blocks_x=4, blocks_y=4, light_prob_x=1.0, light_prob_t=1.0, mast_arm_prob=1.0)


def simulate_perception_dataset(out: str | Path, *, images: int = 2000, seed: int = 0,
                                val_fraction: float = 0.2, images_per_city: int = 200,
                                light_weight: float = 3.0,
                                camera: CameraConfig = CameraConfig(), overwrite: bool = False,
                                progress: bool = True) -> dict:
    """Render a BDD100K-layout perception set; train and val come from different cities.

    ``val_fraction=1`` makes a test set: every image in ``val`` (no train split).
    ``light_weight``: frames are drawn from a drive three times longer than needed, each with
    probability ∝ ``1 + light_weight · (traffic lights in view within the label range)``
    (0 = uniform), so that the set holds more lights than driving alone shows (they are few
    and small).
    """
    from .bdd_writer import Bdd100kWriter
    from .render import Appearance, Renderer, encode_jpeg

    if images < (1 if val_fraction == 1 else 2):
        raise InputError(None, f"--images must be at least 2 (one train, one val), got {images}")
    if not (0 < val_fraction <= 1):
        raise InputError(None, f"validation fraction must be in (0, 1], got {val_fraction}")
    out = Path(out)
    stage = prepare_output(out, overwrite)
    try:
        n_cities = max(1 if val_fraction == 1 else 2, int(np.ceil(images / images_per_city)))
        n_val_cities = n_cities if val_fraction == 1 else min(n_cities - 1, max(1, int(round(n_cities * val_fraction))))
        n_val = images if val_fraction == 1 else max(1, int(round(images * val_fraction)))
        plan = []   # (city index, split, count)
        train_cities = n_cities - n_val_cities
        for c in range(n_cities):
            if c < train_cities:
                cnt = (images - n_val) // train_cities + (1 if c < (images - n_val) % train_cities else 0)
                plan.append((c, "train", cnt))
            else:
                v = c - train_cities
                cnt = n_val // n_val_cities + (1 if v < n_val % n_val_cities else 0)
                plan.append((c, "val", cnt))
        writer = Bdd100kWriter(stage)
        bar = tqdm(total=images, desc="rendering perception set", unit="img", disable=not progress)
        counts = {"train": 0, "val": 0}
        for c, split, cnt in plan:
            if cnt == 0:
                continue
            city_seed = seed * 1000 + c
            rng = np.random.default_rng(city_seed)
            world = generate_city(city_seed, PERCEPTION_CITY)
            graph = LaneGraph(world.map)
            signals = SignalPlan(world.map, seed=city_seed)
            jitter = CameraConfig(camera.width, camera.height, camera.hfov_deg + rng.uniform(-3, 3),
                                  camera.x, camera.z + rng.uniform(-0.15, 0.15),
                                  camera.pitch_down_deg + rng.uniform(-1.5, 1.5), camera.jpeg_quality)
            renderer = Renderer(world, jitter.camera(), seed=city_seed)
            stretch = 3.0 if light_weight > 0 else 1.0
            drive = simulate_drive(world, seed=city_seed + 1,
                                   config=DriveConfig(length_m=max(300.0, cnt * 9.0 * stretch), fps=1.0),
                                   graph=graph, signals=signals)
            traffic = Traffic(graph, drive, seed=city_seed + 2)
            frames = sample_frames(drive, world.map, jitter.camera(), cnt, light_weight, rng)
            for k in frames:
                look = Appearance.random(rng)
                frame = renderer.render(drive.poses[k], direct_lanelets=drive.direct[k],
                                        movers=traffic.boxes(int(k)), appearance=look,
                                        light_states=signals.light_states(drive.timestamps[k]),
                                        rng=np.random.default_rng([city_seed, int(k)]))
                boxes = np.array([lb.box for lb in frame.lights], dtype=float).reshape(-1, 4)
                writer.add(split, f"sim{seed:03d}-{c:03d}-{int(k):05d}",
                           encode_jpeg(frame.image, camera.jpeg_quality), frame.drivable, boxes,
                           occluded=np.array([lb.occluded > 0.3 for lb in frame.lights], dtype=bool),
                           truncated=np.array([lb.truncated for lb in frame.lights], dtype=bool),
                           colors=[lb.color for lb in frame.lights],
                           attributes=bdd_attributes(look))
                counts[split] += 1
                bar.update(1)
        bar.close()
        writer.close()
        manifest = {"kind": "perception", "seed": seed, "images": counts, "cities": n_cities,
                    "val_cities": [c for c, s, _ in plan if s == "val"], "camera": asdict(camera)}
        commit_output(stage, out, manifest)
        return manifest
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def lights_in_view(drive, hd, camera: PinholeCamera, max_range: float | None = None) -> np.ndarray:
    """Number (N,) of the map's traffic lights facing the camera inside its view, per frame,
    within ``max_range`` m (default: the renderer's label range, ``render.LIGHT_RANGE``)."""
    from .render import LIGHT_RANGE

    max_range = LIGHT_RANGE if max_range is None else max_range
    index = MapIndex(hd)
    return np.array([len(index.visible(T, camera, max_range=max_range).lights)
                     for T in drive.poses], dtype=int)


def sample_frames(drive, hd, camera: PinholeCamera, count: int, light_weight: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Sorted frame indices (min(count, N),) drawn without replacement, light-rich frames favoured."""
    n = len(drive)
    if light_weight > 0:
        p = 1.0 + light_weight * lights_in_view(drive, hd, camera)
        p = p / p.sum()
    else:
        p = None
    return np.sort(rng.choice(n, size=min(count, n), replace=False, p=p))


def bdd_attributes(look) -> dict:
    """BDD100K frame attributes of a rendered look (``Appearance.name``: day, dusk, overcast)."""
    return {"weather": "overcast" if look.name == "overcast" else "clear",
            "timeofday": "dawn/dusk" if look.name == "dusk" else "daytime",
            "scene": "city street"}
