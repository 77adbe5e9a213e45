"""The proving ground's commands: simulate drive, simulate perception, simulate preview."""

from __future__ import annotations

import click

from . import _parse_conditions, checked_out, main, origin_option, threads_option
from ..errors import InputError


@main.group()
def simulate() -> None:
    """The proving ground: simulated cities (or a real map), drives, odometry and
    camera frames, written in the real formats a user brings (Lanelet2, Lyft Level 5,
    BDD100K)."""


@simulate.command("drive")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder to write (new or empty).")
@click.option("--seed", default=0, show_default=True, help="Seed of the city, route, odometry noise and rendering.")
@click.option("--length-km", default=2.6, show_default=True, help="Length of the drive.")
@click.option("--map", "map_path", default=None, metavar="MAP",
              help="Drive a real map (Lanelet2 .osm, Lyft semantic_map.pb or Argoverse 2 log_map_archive_*.json; "
                   "dressed with buildings, trees, lights) instead of a generated city.")
@click.option("--map-format", type=click.Choice(["lanelet2", "lyft"], case_sensitive=False), default="lanelet2",
              show_default=True, help="lyft: also write the map as OUT/semantic_map.pb (+ OUT/meta.json), and "
                                      "drive the map as that file holds it (centimetre grid).")
@origin_option
@click.option("--fps", default=5.0, show_default=True, help="Camera frames per second (at most 30).")
@click.option("--condition", "conditions", multiple=True, metavar="NAME[=VALUE]", callback=_parse_conditions,
              help="A harder world (repeatable; see the list below). Recorded in OUT/sparseloc_sim.json.")
@click.option("--overwrite", is_flag=True, help="Replace an earlier simulation in --out.")
@threads_option
def simulate_drive_cmd(out, seed, length_km, map_path, map_format, origin, fps, conditions, overwrite) -> None:
    """Simulate a drive and write it as a Lyft Level 5 perception-format dataset.

    \b
    OUT/map.osm              the Lanelet2 map (what is painted is what is mapped)
    OUT/semantic_map.pb      with --map-format lyft: the same map as a Lyft Level 5 semantic map,
    OUT/meta.json              and its world_to_ecef (l5kit's dataset meta)
    OUT/data/*.json          Lyft tables: scenes of ~25 s, samples, CAM_FRONT, ego poses, calibration
    OUT/images/*.jpeg        the camera frames
    OUT/odometry.txt         wheel odometry (velocity motion model, 1.5 % scale drift by default)
    OUT/groundtruth/         drivable-area labels and traffic-light boxes of every frame
    OUT/sparseloc_sim.json   what was simulated (written last: its presence means complete)

    \b
    Harder worlds, --condition NAME[=VALUE] (any number; none: the clean default world):
      night               dark sky and scene; lit traffic lamps, car lamps and windows glow;
                          the car's low beams light the road ahead
      rain                darker grey light, lower contrast, rain streaks, drops on the
                          windscreen, a wet road mirroring lamps and sky
      low-sun             the sun 6 deg high ahead-left of the start: long shadows, glare
      traffic=heavy       six times the cars and a queue of cars ahead hiding the borders
      worn-paint=SHARE    that share (0-1, default 0.3) of the painted lines worn to traces
                          (half) or gone (half); the map keeps them
      moved-light=M       one light the drive sees lies M m off in map.osm (0-10, default 4)
      missing-light[=N]   N lights the drive sees are missing from map.osm (default 1)
      missing-border[=N]  N lane borders of the route are missing from map.osm (default 1)
      shifted-border=M    one lane border of the route lies M m aside in map.osm (0-3, default 0.5)
      weak-imu            odometry without an IMU: z, pitch, roll noise x10, a 0.1 deg/s
                          pitch-rate bias (x, y, yaw unchanged)
      wheel-slip=SLIP     a 2 s burst mid-drive measuring SLIP (0-2, default 0.3) too much distance
    Map faults change only map.osm (the true map goes to OUT/groundtruth/map.osm), odometry
    conditions only odometry.txt, the others only what the camera sees. night and rain do not
    go with low-sun.
    """
    from ..sim.pipeline import simulate_drive_dataset

    checked_out(out)
    m = simulate_drive_dataset(out, seed=seed, length_km=length_km, map_path=map_path, fps=fps,
                               overwrite=overwrite, origin=origin, map_format=map_format.lower(),
                               conditions=conditions, note=lambda line: click.echo(line, err=True))
    click.echo(f"wrote {m['frames']} frames, {m['length_km']:.2f} km, {m['duration_s']:.0f} s of "
               f"driving in {m['world']} to {out}"
               + (f" under {', '.join(sorted(m['conditions']))}" if m.get("conditions") else ""))


@simulate.command("perception")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder to write (new or empty).")
@click.option("--images", default=2000, show_default=True, help="Number of images (train + val).")
@click.option("--seed", default=0, show_default=True, help="Seed of the cities and drives.")
@click.option("--images-per-city", default=200, show_default=True, type=click.IntRange(min=1),
              help="Images drawn from each city's drive (fewer per city: more cities).")
@click.option("--light-weight", default=3.0, show_default=True,
              help="Favour frames with traffic lights in view: probability ∝ 1 + W·lights (0 = uniform).")
@click.option("--overwrite", is_flag=True, help="Replace an earlier simulation in --out.")
@threads_option
def simulate_perception_cmd(out, images, seed, images_per_city, light_weight, overwrite) -> None:
    """Render a BDD100K-layout perception set from many cities and random drives.

    \b
    OUT/images/100k/{train,val}/*.jpg
    OUT/labels/det_20/det_{train,val}.json      traffic-light boxes
    OUT/labels/drivable/masks/{train,val}/*.png 0 direct, 1 alternative, 2 background
    Train and val come from different cities (20 % of the images are val).
    """
    from ..sim.pipeline import simulate_perception_dataset

    checked_out(out)
    if not light_weight >= 0:
        raise click.BadParameter(f"must be ≥ 0, got {light_weight}", param_hint="--light-weight")
    m = simulate_perception_dataset(out, images=images, seed=seed, images_per_city=images_per_city,
                                    light_weight=light_weight, overwrite=overwrite)
    click.echo(f"wrote {m['images']['train']} train and {m['images']['val']} val images from "
               f"{m['cities']} cities to {out}")


@simulate.command("preview")
@click.argument("dataset", metavar="DIR")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="PNG file to write.")
@click.option("--frames", default=9, show_default=True, help="How many frames to show.")
@threads_option
def simulate_preview_cmd(dataset, out, frames) -> None:
    """Contact sheet of a simulated (or real) dataset: frames with their labels (direct
    drivable blue, alternative red, traffic-light boxes yellow) and, for a drive, a top-down map
    with the route."""
    from pathlib import Path

    from ..sim.preview import preview_dataset

    checked_out(out, file=True)
    if not Path(dataset).is_dir():
        raise InputError(dataset, "folder not found")
    what = preview_dataset(dataset, out, n=frames)
    click.echo(f"{out}: {what}")
