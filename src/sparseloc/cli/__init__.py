"""Command-line interface: a thin layer that parses arguments and calls the library.

This module holds the group, the shared options and the main job (``localize``, ``map-info``,
``reproduce``, ``demo``); :mod:`.perception_commands` the network's commands, :mod:`.simulate_commands`
the proving ground's."""

from __future__ import annotations

import json
import sys

import click

from .. import __version__
from ..errors import InputError, LocalizationError


class _Group(click.Group):
    """Turns :class:`InputError` into one line on stderr and exit status 2, and a termination
    signal into KeyboardInterrupt (so every command cleans up as after Ctrl-C; exit 130)."""

    def invoke(self, ctx):
        import signal

        def terminate(signum, frame):
            raise KeyboardInterrupt(f"signal {signum}")

        try:
            signal.signal(signal.SIGTERM, terminate)
        except ValueError:   # not the main thread (e.g. under a test runner's thread)
            pass
        try:
            return super().invoke(ctx)
        except (InputError, LocalizationError) as e:
            click.echo(f"error: {e}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            ctx.exit(130)


class _OriginOption(click.Option):
    """``--origin LAT LON [ALT]``: two or three numbers after one flag (click's ``nargs`` is
    fixed, so the parser takes the third only when it is a number)."""

    def add_to_parser(self, parser, ctx) -> None:
        super().add_to_parser(parser, ctx)
        opt = next(o for o in parser._long_opt.values() if o.obj is self)
        process = opt.process

        def greedy(value, state) -> None:
            vals = [value]
            while len(vals) < 3 and state.rargs and _is_number(state.rargs[0]):
                vals.append(state.rargs.pop(0))
            process(" ".join(vals), state)

        opt.process = greedy


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _parse_origin(ctx, param, value):
    """The ``--origin`` value as a checked GeoOrigin (None when not given)."""
    if value is None:
        return None
    from ..maps import geo_origin

    parts = value.replace(",", " ").split()
    try:
        return geo_origin(parts, "--origin")
    except (InputError, ValueError) as e:
        raise click.BadParameter(f"expected LAT LON [ALT] in degrees (and metres): {e}") from None


def origin_option(f):
    return click.option(
        "--origin", cls=_OriginOption, default=None, metavar="LAT LON [ALT]", callback=_parse_origin,
        help="Geographic origin of the local metric frame (degrees, metres). Default: the "
             "sequence's own map_origin, else the map's geoReference, else the centre of the "
             "map's extent (said on stderr).")(f)


def threads_option(f):
    """``--threads N``: size torch's, OpenCV's and BLAS's thread pools before the command runs."""
    import functools

    @functools.wraps(f)
    def run(*args, threads=None, **kwargs):
        from ..threads import set_threads

        set_threads(threads)
        return f(*args, **kwargs)

    return click.option(
        "--threads", type=click.IntRange(min=1), default=None, metavar="N",
        help="Threads for the network, OpenCV and BLAS. Default: OMP_NUM_THREADS, else the CPUs "
             "this process may use. Give each of two jobs on one machine its share.")(run)


def _parse_conditions(ctx, param, value):
    """``--condition`` values → a :class:`~sparseloc.sim.conditions.WorldConditions` (InputError,
    one line, for an unknown name or a bad value)."""
    from ..sim.conditions import parse_conditions

    return parse_conditions(value)


def read_map_for(map_path, origin=None, sequence_origin=None):
    """The map in the frame of :func:`sparseloc.maps.choose_map_frame`; says on stderr when it
    falls back to the centre of the map's extent."""
    from ..maps import read_map

    return read_map(map_path, origin, sequence_origin, note=lambda line: click.echo(line, err=True))[0]


def checked_out(out, option: str = "--out", file: bool = False):
    """``--out`` checked (a folder, or with ``file`` a file's folder, that is or can be created
    writable) before any work."""
    from ..outdir import check_output_dir, check_output_file

    return check_output_file(out, option) if file else check_output_dir(out, option)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="sparseloc")
def main() -> None:
    """sparseloc: localize a car to ~0.1 m and ~0.5 deg in a sparse HD map (lane borders and
    traffic lights only) from one camera and wheel odometry.

    The main job is `sparseloc localize`: a Lanelet2 map, a camera sequence with calibration and
    odometry in, poses with covariances out. `simulate` makes such data (and perception training
    sets) in the real formats; `map-info` inspects a map. Try `make demo`, or:

    \b
      sparseloc simulate drive --out drive --length-km 0.5
      sparseloc localize --sequence drive --oracle --out result
    """


@main.command("map-info")
@click.argument("map_path", metavar="MAP")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
@origin_option
@threads_option
def map_info(map_path: str, as_json: bool, origin) -> None:
    """Summarise a map: lanelets (lanes), road lanelets, visible lane-border length by kind
    (solid, dashed, double, curb, road_border, barrier, unknown), traffic lights and extent.

    MAP is a Lanelet2 .osm, a Lyft Level 5 semantic_map.pb or an Argoverse 2
    log_map_archive_*.json (told apart by content, else extension). Lane borders are the
    physically visible bounds of road lanelets (virtual lines are left out).
    With --json the keys are: lanelets, road_lanelets, lane_border_km (by kind),
    lane_border_km_total, traffic_lights, extent_m (min/max/size in metres), origin.
    """
    from ..maps import format_summary, map_format, map_summary

    hd = read_map_for(map_path, origin)
    summary = map_summary(hd)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        click.echo(format_summary(map_path, summary, map_format(map_path)))


def drive_options(f):
    """--sequence, --map, --origin, --oracle, --checkpoint, --costmap: a drive, its map and the
    perception to run on it (the commands that localize a sequence)."""
    for opt in reversed([
        click.option("--sequence", "sequence", required=True, metavar="DIR",
                     help="A drive in the Lyft Level 5 format (simulated, or real with --map)."),
        click.option("--map", "map_path", default=None, metavar="MAP",
                     help="The map: Lanelet2 .osm, Lyft semantic_map.pb or Argoverse 2 log_map_archive_*.json "
                          "(default: the sequence's own map.osm)."),
        origin_option,
        click.option("--oracle", is_flag=True,
                     help="Perception from the simulator's ground truth (degraded like a network)."),
        click.option("--checkpoint", default=None, metavar="CKPT",
                     help="Perception from this network checkpoint (default: the network shipped with sparseloc)."),
        click.option("--costmap", type=click.Choice(["d", "d+"], case_sensitive=False), default="d+",
                     show_default=True,
                     help="Lane-border cost map: d+ (from the uncertainty) or d (arg-max borders, Pauls et al.)."),
    ]):
        f = opt(f)
    return f


def perception_source(oracle: bool, checkpoint: str | None) -> str:
    """``"oracle"`` or the checkpoint to run (default: the shipped one); a usage error for both."""
    from ..perception import DEFAULT_CHECKPOINT

    if oracle and checkpoint is not None:
        raise click.UsageError("choose one perception: --oracle or --checkpoint CKPT")
    if oracle:
        return "oracle"
    if checkpoint is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise InputError(DEFAULT_CHECKPOINT, "no network ships with this installation: "
                                                 "pass --checkpoint CKPT or --oracle")
        checkpoint = str(DEFAULT_CHECKPOINT)
    return checkpoint


@main.command("localize")
@drive_options
@click.option("--backend", type=click.Choice(["default", "paper"], case_sensitive=False), default="default",
              show_default=True,
              help="default: the pose graph with this implementation's measured additions (road-surface "
                   "factor, odometry scale, occlusion filter, lights to 80 m with an innovation gate, "
                   "border weights, Cauchy at 3 sigma, distance-only D+). paper: the pose graph as the "
                   "paper describes it, nothing else (docs/backend.md, \"The paper configuration\").")
@click.option("--window", default=10, show_default=True, help="Poses in the sliding window.")
@click.option("--no-lights", is_flag=True, help="Do not use traffic lights.")
@click.option("--no-ground", is_flag=True,
              help="Do not hold the body on the road plane of the map (use when the vehicle frame's "
                   "origin is not on the ground, or the map's heights are not surveyed).")
@click.option("--yaw-bias", is_flag=True,
              help="Also estimate the odometry's yaw-rate bias online (a gyro bias, unequal wheel "
                   "radii); written to estimates.csv. Off by default: the simulated 0.02 deg/s "
                   "bias is too small to gain from it.")
@click.option("--skip-bad-frames", is_flag=True,
              help="Localize a frame whose image is unusable (corrupt, missing, another size) by "
                   "odometry alone, with a warning, and list it in metrics.json (skipped_frames). "
                   "Without it the run stops there, after writing the results of the frames before.")
@click.option("--no-overlap-check", is_flag=True,
              help="Start even when the drive does not begin on the map's roads (a start off the "
                   "mapped area, e.g. in a car park); by default such a drive stops before the first frame.")
@click.option("--init-sigma", nargs=2, type=float, default=None, metavar="M DEG",
              help="Start from a GNSS-grade fix: the first pose perturbed by M m (lon, lat) and DEG deg "
                   "(yaw) standard deviations, found again by the global search; that start moved "
                   "-4 ... +4 m along the road (1 m steps) and a lane to either side, each with its "
                   "own pose graph until the images choose one (metrics.json: start_hypotheses; the "
                   "poses before the choice are those of the kept one).")
@click.option("--lane-check", is_flag=True,
              help="Check for a lost lane: every 5 frames a wide single-image search on the lane borders "
                   "and the network's own-lane class; where it finds a pose 2 m or more aside that fits 2x "
                   "better, a second pose graph starts there and races the window's, both scored on every "
                   "image, until one falls behind (metrics.json: reinitialisations, with the frame the "
                   "race began and the one it was decided). Experimental: docs/backend.md.")
@click.option("--inject-jump", nargs=3, type=(int, float, float), default=None, metavar="FRAME DX DY",
              help="Test of the recovery: the odometry step ending at FRAME moves DX m forward and DY m "
                   "left more than measured.")
@click.option("--seed", default=0, show_default=True, help="Seed of the oracle's errors and of the prior's noise.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder for the results.")
@threads_option
def localize_cmd(sequence, map_path, origin, oracle, checkpoint, costmap, backend, window, no_lights, no_ground,
                 yaw_bias, skip_bad_frames, no_overlap_check, init_sigma, lane_check, inject_jump, seed,
                 out) -> None:
    """Localize a drive in a sparse HD map: the main job.

    \b
    Writes OUT/trajectory.tum (poses), OUT/estimates.csv (per frame: border points, lights,
    sigmas of the 6x6 covariance, the online estimates of the wheel-odometry scale and, with
    --yaw-bias, of its yaw-rate bias in rad/s), and when
    the sequence has ground truth: OUT/groundtruth.tum,
    OUT/metrics.json (RMSE and MAE of lon, lat, z [m] and yaw, pitch, roll [deg]; frames;
    max_lat; frames_without_map: frames whose perception added no map factor;
    rejected_lights: light associations refused by the innovation gate; reinitialisations:
    frame, time and reason of each re-initialisation by the lost-lane check; with --init-sigma,
    start_hypotheses: the offsets tried, the one kept, when and why the others were dropped)
    and OUT/errors.png.
    A sequence without odometry gets it emulated from its ground-truth poses with the
    simulator's motion model.

    \b
    The map is read about --origin when given, else the sequence's own map_origin (with or
    without --map), else the map's geoReference, else the centre of its extent (said on
    stderr). A drive that does not start on the map's roads stops before the first frame.
    Ctrl-C writes the frames done so far (metrics.json: interrupted).
    """
    from ..errors import Interrupted
    from ..run import LocalizeOptions, localize_job

    source = perception_source(oracle, checkpoint)
    checked_out(out)
    opts = LocalizeOptions(sequence, out, source, map_path=map_path, origin=origin,
                           costmap=costmap, window=window, backend=backend.lower(), use_lights=not no_lights,
                           ground=not no_ground,
                           yaw_bias=yaw_bias, skip_bad_frames=skip_bad_frames, seed=seed,
                           check_overlap=not no_overlap_check, init_sigma=init_sigma,
                           inject_jump=inject_jump, lane_check=lane_check)
    try:
        res, m = localize_job(opts, note=lambda line: click.echo(line, err=True))
    except Interrupted as e:
        click.echo(f"interrupted at frame {e.frame}: the results of frames 0-{e.frame - 1} are in {out} "
                   "(metrics.json: interrupted)" if e.partial else "interrupted before the first frame: "
                   "nothing written", err=True)
        sys.exit(130)
    if res.odometry_emulated:
        click.echo("the sequence has no odometry: emulated it from the ground-truth poses "
                   "(velocity motion model, default noise)", err=True)
    if "mae" in m:
        mae = m["mae"]
        click.echo(f"{m['frames']} frames  MAE lon {mae['lon']:.3f} m  lat {mae['lat']:.3f} m  "
                   f"z {mae['z']:.3f} m  yaw {mae['yaw']:.3f} deg  pitch {mae['pitch']:.3f} deg  "
                   f"roll {mae['roll']:.3f} deg  (max |lat| {m['max_lat']:.2f} m)")
    if res.skipped_frames:
        ks = ", ".join(str(k) for k in res.skipped_frames[:10]) + (" …" if len(res.skipped_frames) > 10 else "")
        click.echo(f"{len(res.skipped_frames)} frame(s) with unusable input localized by odometry alone: {ks}",
                   err=True)
    if res.start_hypotheses is not None:
        h = res.start_hypotheses
        when = "" if h["decided_frame"] is None else f" (decided at frame {h['decided_frame']})"
        click.echo(f"start: the searched pose moved {h['kept']} fitted the images best{when}",
                   err=True)
    if res.frames_without_map:
        click.echo(f"{res.frames_without_map} of {len(res.timestamps)} frames added no map factor", err=True)
    if res.lane_races:
        kept = sum(r["kept"] == "window" for r in res.lane_races)
        click.echo(f"{len(res.lane_races)} lane race(s), {kept} of them won by the window's pose graph "
                   "(metrics.json: lane_races)", err=True)
    for r in res.reinitialisations:
        click.echo(f"re-initialised at frame {r['frame']} ({r['t']:.1f} s into the drive; decided at frame "
                   f"{r['decided_frame']}): {r['reason']}", err=True)
    if res.rejected_lights:
        click.echo(f"{res.rejected_lights} traffic-light association(s) refused by the innovation gate "
                   "(a light the map has elsewhere, or a wrong association)", err=True)
    click.echo(f"results in {out}")


@main.command("single-frame")
@drive_options
@click.option("--noise", nargs=2, type=float, required=True, metavar="M DEG",
              help="Start error: uniform ±M metres on lon, lat, z and ±DEG degrees on yaw, pitch, roll.")
@click.option("--trials", default=200, show_default=True, help="Trials (cycling through evenly spaced frames).")
@click.option("--frames", type=int, default=None, help="Frames the trials cycle through (default: as many as trials).")
@click.option("--method", type=click.Choice(["search", "local"], case_sensitive=False), default="search",
              show_default=True, help="search: global pose search, then the local solver; local: the paper's "
                                      "solver from the start alone.")
@click.option("--no-ground", is_flag=True, help="Lane borders only, as the paper's Table I (no road-plane factor).")
@click.option("--no-route-bounds", is_flag=True,
              help="The map's visible lane borders only, as the paper's Table I: not also the unpainted bounds "
                   "of the way ahead (a junction's connectors, which the image shows as edges of the direct "
                   "drivable area).")
@click.option("--compare", is_flag=True,
              help="Also run the other cost map (D against D+) from the same starts on the same perception, "
                   "and print D+ − D in points with its paired standard error.")
@click.option("--seed", default=0, show_default=True, help="Seed of the starts and of the oracle's errors.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object.")
@threads_option
def single_frame_cmd(sequence, map_path, origin, oracle, checkpoint, costmap, noise, trials, frames, method,
                     no_ground, no_route_bounds, compare, seed, as_json) -> None:
    """Single-image localization trials (the paper's Table I) on any sequence.

    \b
    Each trial starts from a ground-truth pose perturbed by --noise and localizes that one
    image in the map (lane borders; the road plane unless --no-ground). Prints the success
    rate (final |lat| < 0.5 m and |yaw| < 2.5 deg), the mean errors of the successes per axis,
    and the median time per trial. The paper's protocol: --method local --no-ground
    --no-route-bounds.
    """
    import json

    from ..experiments.single_frame import SingleFrameOptions, single_frame_job

    opts = SingleFrameOptions(sequence, perception_source(oracle, checkpoint), noise[0], noise[1], map_path=map_path,
                              origin=origin, costmap=costmap, trials=trials, seed=seed, method=method.lower(),
                              ground=not no_ground, frames=frames, route_bounds=not no_route_bounds,
                              compare=compare)
    r = single_frame_job(opts, progress=not as_json)
    if as_json:
        click.echo(json.dumps(r))
        return
    for row in [r] + ([r["other"]] if compare else []):
        click.echo(f"±{r['noise_m']:g} m / ±{r['noise_deg']:g} deg  {row['costmap']}  {r['method']}"
                   f"{'' if r['ground'] else ' (no ground)'}: success {100 * row['success_rate']:.1f} % of "
                   f"{r['trials']} trials over {r['frames']} frames")
        click.echo(f"mean error of the successes: lat {row['lat']:.3f} m  z {row['z']:.3f} m  yaw {row['yaw']:.3f} "
                   f"deg  pitch {row['pitch']:.3f} deg  roll {row['roll']:.3f} deg")
    if compare:
        p = r["paired"]
        click.echo(f"D+ − D over the same starts: {100 * p['diff']:+.1f} points ± {100 * p['se']:.1f} (paired "
                   f"standard error; two independent rates: ± {100 * p['se_unpaired']:.1f}); only D+ solved "
                   f"{p['dplus_only']}, only D {p['d_only']}")
    click.echo(f"median time per trial{' (' + r['costmap'] + ')' if compare else ''}: "
               f"{1000 * r['median_seconds']:.0f} ms")


def _reproduce(out, quick, seed, checkpoint, ablation: bool = True) -> None:
    from pathlib import Path

    from ..experiments.reproduce import (
        ReproduceConfig,
        calibration_markdown,
        reproduce,
        table1_markdown,
        table1_paired_markdown,
        table2_markdown,
    )

    checked_out(out)
    cfg = (ReproduceConfig.quick_run(seed=seed, checkpoint=checkpoint) if quick
           else ReproduceConfig(seed=seed, checkpoint=checkpoint, ablation=ablation))
    rep = reproduce(Path(out), cfg, log=lambda s: click.echo(s, err=True))
    click.echo("\nTable I — single-image localization (paper in parentheses)\n")
    click.echo(table1_markdown(rep["table1"]))
    click.echo("\nD+ against D over the same starts\n")
    click.echo(table1_paired_markdown(rep["table1_paired"]))
    click.echo("\nTable II — pose graph over the drive\n")
    click.echo(table2_markdown(rep["table2"]))
    click.echo("\nCalibration (held-out perception set)\n")
    click.echo(calibration_markdown(rep["calibration"]))
    click.echo(f"\nreport: {Path(out) / 'report.md'}")


@main.command("reproduce")
@click.option("--out", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Folder for the data, runs, figures and report (reused by a rerun).")
@click.option("--quick", is_flag=True, help="0.5 km drive, 100 held-out images, 50 trials per row (about 5 min).")
@click.option("--seed", default=23, show_default=True,
              help="Seed of the drive and trials (the held-out perception set uses seed + 1000).")
@click.option("--checkpoint", default=None, metavar="CKPT", help="Network checkpoint (default: the shipped one).")
@click.option("--no-ablation", is_flag=True, help="Leave out the ablation rows (about 7 min of the full run).")
@threads_option
def reproduce_cmd(out, quick, seed, checkpoint, no_ablation) -> None:
    """Reproduce the paper's experiments: Table I, Table II, calibration, figures.

    \b
    Simulates (or reuses) the drive and a held-out perception set, runs the network, the D+ and
    D pose graphs, odometry alone and the oracle, the single-image trials, and writes
      DIR/report.md    tables beside the paper's, figures embedded
      DIR/report.json  table1, table2, calibration, figures, timings
      DIR/runs/<row>/  trajectory.tum, groundtruth.tum, metrics.json per Table II row
      DIR/table1_trials.csv  every single-image trial (ground truth, start, result)
      DIR/ablation.json  the paper's pose graph, then one addition at a time up to the
                       default, D+ and D (not with --quick or --no-ablation)
    A rerun reuses every stage whose inputs did not change (DIR/cache.json).
    The full run takes about 20 min on two CPU cores; --quick about 5.
    """
    _reproduce(out, quick, seed, checkpoint, ablation=not no_ablation)


@main.command("robustness")
@click.option("--out", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Folder for the drives, runs and table (reused by a rerun).")
@click.option("--seed", default=31, show_default=True, help="Seed of the drive every condition repeats.")
@click.option("--length-km", default=1.0, show_default=True, help="Length of that drive.")
@click.option("--condition", "conditions", multiple=True, metavar="ROW",
              help="Only this row (repeatable; default all): clean, night, rain, low-sun, heavy-traffic, "
                   "worn-paint, moved-light, missing-light, missing-border, shifted-border, weak-imu, wheel-slip.")
@click.option("--checkpoint", default=None, metavar="CKPT", help="Network checkpoint (default: the shipped one).")
@click.option("--oracle-only", is_flag=True, help="Leave out the network (about 1 min per row instead of 5).")
@threads_option
def robustness_cmd(out, seed, length_km, conditions, checkpoint, oracle_only) -> None:
    """Where the method breaks: the default pose graph under harder worlds.

    \b
    One drive (the same city and route for every row) under each condition of
    sparseloc.sim.conditions.ROBUSTNESS_CONDITIONS (clean, night, rain, low sun, heavy traffic,
    worn paint, a light moved 5 m, a light missing, a border missing, a border shifted 0.5 m, an
    odometry without IMU, a wheel-slip burst), localized with D+ and D from the shipped network
    and from the oracle. Writes
      DIR/robustness.md    a table per perception source, the drive's command beside each row
      DIR/robustness.json  the same numbers
      DIR/robustness.png   max |lat| per condition
      DIR/drives/<row>/    each condition's drive
      DIR/runs/<row>/<network|oracle>-<dplus|d>/  trajectory.tum, groundtruth.tum, metrics.json,
                           errors.png of each run
    A rerun reuses every drive and run whose inputs did not change (DIR/cache.json).
    """
    from pathlib import Path

    from ..experiments.robustness import RobustnessConfig, robustness, robustness_markdown

    checked_out(out)
    from ..sim.conditions import ROBUSTNESS_CONDITIONS

    cfg = RobustnessConfig(seed=seed, length_km=length_km, conditions=tuple(conditions) or tuple(ROBUSTNESS_CONDITIONS),
                           checkpoint=checkpoint, network=not oracle_only)
    rep = robustness(Path(out), cfg, log=lambda s: click.echo(s, err=True))
    click.echo(robustness_markdown(rep, ("oracle",) if oracle_only else ("network", "oracle")))
    click.echo(f"table: {Path(out) / 'robustness.md'}")


@main.command("demo")
@click.option("--out", default="out/demo", show_default=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Folder for the report.")
@click.option("--seed", default=23, show_default=True, help="Seed of the drive and trials.")
@threads_option
def demo_cmd(out, seed) -> None:
    """The quick reproduction on the built-in default (what `make demo` runs)."""
    _reproduce(out, True, seed, None)


# the commands of the other modules register themselves on ``main``
from . import perception_commands, simulate_commands  # noqa: F401

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
