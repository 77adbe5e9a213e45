"""Command-line interface: a thin layer that parses arguments and calls the library."""

from __future__ import annotations

import json
import sys

import click

from . import __version__
from .errors import InputError


class _Group(click.Group):
    """Turns :class:`InputError` into one line on stderr and exit status 2."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except InputError as e:
            click.echo(f"error: {e}", err=True)
            ctx.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="sparseloc")
def main() -> None:
    """sparseloc: localize a car to ~0.1 m and ~0.5 deg in a sparse HD map (lane borders and
    traffic lights only) from one camera and wheel odometry.

    The main job is `sparseloc localize`: a Lanelet2 map, a camera sequence with calibration and
    odometry in, poses with covariances out. The commands below inspect the inputs.
    """


@main.command("map-info")
@click.argument("map_path", metavar="MAP.osm")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
@click.option("--origin", nargs=2, type=float, metavar="LAT LON", default=None,
              help="Origin of the local metric frame (degrees). Default: centre of the map's extent.")
def map_info(map_path: str, as_json: bool, origin) -> None:
    """Summarise a Lanelet2 map: lanelets, road lanelets, visible lane-border length by kind
    (solid, dashed, double, curb, road_border, barrier), traffic lights and extent.

    Lane borders are the physically visible bounds of road lanelets (virtual lines are left out).
    With --json the keys are: lanelets, road_lanelets, lane_border_km (by kind),
    lane_border_km_total, traffic_lights, extent_m (min/max/size in metres), origin.
    """
    from .maps import GeoOrigin, format_summary, map_summary, read_lanelet2

    hd = read_lanelet2(map_path, GeoOrigin(*origin) if origin else None)
    summary = map_summary(hd)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        click.echo(format_summary(map_path, summary))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
