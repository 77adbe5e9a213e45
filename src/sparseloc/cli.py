"""Command-line interface: a thin layer that parses arguments and calls the library."""

from __future__ import annotations

import json
import sys

import click

from . import __version__
from .errors import InputError, LocalizationError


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
    from .maps import geo_origin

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
        from .threads import set_threads

        set_threads(threads)
        return f(*args, **kwargs)

    return click.option(
        "--threads", type=click.IntRange(min=1), default=None, metavar="N",
        help="Threads for the network, OpenCV and BLAS. Default: OMP_NUM_THREADS, else the CPUs "
             "this process may use. Give each of two jobs on one machine its share.")(run)


def _parse_conditions(ctx, param, value):
    """``--condition`` values → a :class:`~sparseloc.sim.conditions.WorldConditions` (InputError,
    one line, for an unknown name or a bad value)."""
    from .sim.conditions import parse_conditions

    return parse_conditions(value)


def read_map_for(map_path, origin=None, sequence_origin=None):
    """The map in the frame of :func:`sparseloc.maps.choose_map_frame`; says on stderr when it
    falls back to the centre of the map's extent."""
    from .maps import read_map

    return read_map(map_path, origin, sequence_origin, note=lambda line: click.echo(line, err=True))[0]


def checked_out(out, option: str = "--out", file: bool = False):
    """``--out`` checked (a folder, or with ``file`` a file's folder, that is or can be created
    writable) before any work."""
    from .outdir import check_output_dir, check_output_file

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
    from .maps import format_summary, map_format, map_summary

    hd = read_map_for(map_path, origin)
    summary = map_summary(hd)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    else:
        click.echo(format_summary(map_path, summary, map_format(map_path)))


@main.command("localize")
@click.option("--sequence", "sequence", required=True, metavar="DIR",
              help="A drive in the Lyft Level 5 format (simulated, or real with --map).")
@click.option("--map", "map_path", default=None, metavar="MAP",
              help="The map: Lanelet2 .osm, Lyft semantic_map.pb or Argoverse 2 log_map_archive_*.json "
                   "(default: the sequence's own map.osm).")
@origin_option
@click.option("--oracle", is_flag=True, help="Perception from the simulator's ground truth (degraded like a network).")
@click.option("--checkpoint", default=None, metavar="CKPT",
              help="Perception from this network checkpoint (default: the network shipped with sparseloc).")
@click.option("--costmap", type=click.Choice(["d", "d+"], case_sensitive=False), default="d+", show_default=True,
              help="Lane-border cost map: d+ (from the uncertainty) or d (arg-max borders, Pauls et al.).")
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
@click.option("--seed", default=0, show_default=True, help="Seed of the oracle's errors and of the prior's noise.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder for the results.")
@threads_option
def localize_cmd(sequence, map_path, origin, oracle, checkpoint, costmap, backend, window, no_lights, no_ground,
                 yaw_bias, skip_bad_frames, no_overlap_check, seed, out) -> None:
    """Localize a drive in a sparse HD map: the main job.

    \b
    Writes OUT/trajectory.tum (poses), OUT/estimates.csv (per frame: border points, lights,
    sigmas of the 6x6 covariance, the online estimates of the wheel-odometry scale and, with
    --yaw-bias, of its yaw-rate bias in rad/s), and when
    the sequence has ground truth: OUT/groundtruth.tum,
    OUT/metrics.json (RMSE and MAE of lon, lat, z [m] and yaw, pitch, roll [deg]; frames;
    max_lat; frames_without_map: frames whose perception added no map factor;
    rejected_lights: light associations refused by the innovation gate) and OUT/errors.png.
    A sequence without odometry gets it emulated from its ground-truth poses with the
    simulator's motion model.

    \b
    The map is read about --origin when given, else the sequence's own map_origin (with or
    without --map), else the map's geoReference, else the centre of its extent (said on
    stderr). A drive that does not start on the map's roads stops before the first frame.
    Ctrl-C writes the frames done so far (metrics.json: interrupted).
    """
    from .errors import Interrupted
    from .perception import DEFAULT_CHECKPOINT
    from .run import LocalizeOptions, localize_job

    if oracle and checkpoint is not None:
        raise click.UsageError("choose one perception: --oracle or --checkpoint CKPT")
    checked_out(out)
    if not oracle and checkpoint is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise InputError(DEFAULT_CHECKPOINT, "no network ships with this installation: "
                                                 "pass --checkpoint CKPT or --oracle")
        checkpoint = str(DEFAULT_CHECKPOINT)
    opts = LocalizeOptions(sequence, out, "oracle" if oracle else checkpoint, map_path=map_path, origin=origin,
                           costmap=costmap, window=window, backend=backend.lower(), use_lights=not no_lights,
                           ground=not no_ground,
                           yaw_bias=yaw_bias, skip_bad_frames=skip_bad_frames, seed=seed,
                           check_overlap=not no_overlap_check)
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
    if res.frames_without_map:
        click.echo(f"{res.frames_without_map} of {len(res.timestamps)} frames added no map factor", err=True)
    if res.rejected_lights:
        click.echo(f"{res.rejected_lights} traffic-light association(s) refused by the innovation gate "
                   "(a light the map has elsewhere, or a wrong association)", err=True)
    click.echo(f"results in {out}")


@main.command("train")
@click.option("--data", "data_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="BDD100K-layout folder (real, or from `sparseloc simulate perception`).")
@click.option("--preset", default="cpu", show_default=True, metavar="cpu|paper|FILE.toml",
              help="Network preset (configs/<name>.toml) or a preset TOML file.")
@click.option("--out", required=True, type=click.Path(file_okay=False), metavar="RUN",
              help="Run folder for the checkpoint and metrics.")
@click.option("--epochs", type=int, default=None, help="Total epochs (default: the preset's [train] epochs).")
@click.option("--resume", is_flag=True, help="Continue RUN/checkpoint.pt up to --epochs.")
@click.option("--seed", default=0, show_default=True, help="Seed of initialisation, shuffling and augmentation.")
@click.option("--max-images", type=int, default=None, help="Use only the first N images of each split.")
@threads_option
def train_cmd(data_dir, preset, out, epochs, resume, seed, max_images) -> None:
    """Train the evidential perception network (drivable area + traffic lights).

    \b
    Reads (BDD100K layout):
      DIR/images/100k/{train,val}/<name>.jpg
      DIR/labels/det_20/det_{train,val}.json       'traffic light' boxes (box2d)
      DIR/labels/drivable/masks/{train,val}/*.png  0 direct, 1 alternative, 2 background
    The val split is optional (without it the validation columns are NaN).
    \b
    Writes:
      RUN/checkpoint.pt   after every epoch (model, optimizer, epoch, preset); --resume
                          continues it (with its own preset; --preset is then ignored)
      RUN/metrics.csv     per epoch: mean training losses; val drivable mIoU, traffic-light
                          AP50, ECE, ENCE
      RUN/tb/             TensorBoard events (when tensorboard is installed)
    \b
    Several GPUs or nodes (PyTorch DDP; the [train] batch_size is per process):
      torchrun --nproc_per_node=N -m sparseloc train --data DIR --out RUN ...
    """
    from .perception.train import train

    checked_out(out)
    res = train(data_dir, preset, out, epochs=epochs, resume=resume, seed=seed,
                max_images=max_images, progress=True)
    if res["rank"] != 0:
        return
    m = res["metrics"]
    if m:
        click.echo(f"epoch {m['epoch']}: loss {m['train_loss']:.4f}  mIoU {m['val_miou']:.3f}  "
                   f"AP50 {m['val_ap50']:.3f}  ECE {m['val_ece']:.3f}  ENCE {m['val_ence']:.3f}")
    else:
        click.echo(f"nothing to do: the checkpoint has {res['epoch']} epoch(s)")
    click.echo(f"checkpoint in {res['checkpoint']}")


@main.command("calibration")
@click.option("--data", "data_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="BDD100K-layout folder (real, or from `sparseloc simulate perception`).")
@click.option("--split", default="val", show_default=True, help="Split to evaluate.")
@click.option("--checkpoint", default=None, metavar="CKPT",
              help="Network checkpoint (sparseloc train). Default: the one shipped with sparseloc.")
@click.option("--bins", default=15, show_default=True, type=click.IntRange(min=1),
              help="Equal-width bins of the ECE (probability) and of the ENCE (predicted sigma).")
@click.option("--max-images", type=click.IntRange(min=1), default=None, help="Use only the first N images.")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as one JSON object.")
@click.option("--plot", "plot_path", default=None, type=click.Path(dir_okay=False), metavar="PNG",
              help="Write the calibration plot (accuracy vs probability, RMSE vs RMV).")
@threads_option
def calibration_cmd(data_dir, split, checkpoint, bins, max_images, as_json, plot_path) -> None:
    """Calibration and accuracy of a perception network on a BDD100K-layout split.

    \b
    ECE    semantic: |accuracy - confidence| over probability bins, weighted by pixels
    ENCE   boxes: mean |RMV - RMSE| / RMV over bins of the predicted sigma of the box
           coordinates of detections matched to a ground-truth light (IoU >= 0.5)
    mIoU   drivable area, mean of direct and alternative
    AP50   traffic lights (PASCAL VOC, IoU >= 0.5)
    Images, masks and boxes are taken at the network's input size (as in training).
    ENCE floor: the ENCE a perfectly calibrated predictor with the same sigmas would score
           (errors drawn from them; sparse bins add sampling noise); the ENCE is only
           meaningful well above it.
    With --json the keys are: ece, ence, ence_floor, ece_raw and ence_raw (the network's own
    uncertainties, before the checkpoint's recalibration), miou, ap50 (fractions), iou_direct,
    iou_alternative, iou_background, images, pixels, detections, gt_boxes, matched_boxes,
    bins, reliability and box_calibration (the per-bin values of the plot), checkpoint,
    epoch, data, split; null where a metric is undefined.
    """
    from .perception import DEFAULT_CHECKPOINT

    if plot_path:
        checked_out(plot_path, "--plot", file=True)
    if checkpoint is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise InputError(DEFAULT_CHECKPOINT, "no checkpoint ships with this installation: "
                                                 "pass --checkpoint CKPT (a checkpoint.pt of sparseloc train)")
        checkpoint = DEFAULT_CHECKPOINT

    from .perception.jobs import calibrate

    res, summary = calibrate(checkpoint, data_dir, split, bins=bins, max_images=max_images, plot=plot_path)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return

    def pct(x):
        return "n/a" if x is None else f"{100 * x:6.2f} %"

    click.echo(f"{checkpoint} (epoch {summary['epoch']}) on {data_dir} [{split}]: {res.images} images")
    rows = [
        ("ECE (semantic)", pct(summary["ece"]), f"{bins} probability bins, {res.pixels} pixels; "
                                                f"{pct(summary['ece_raw']).strip()} before the recalibration"),
        ("ENCE (boxes)", pct(summary["ence"]), f"{bins} sigma bins, {res.matched_boxes} matched boxes; "
                                               f"a calibrated predictor would score {pct(summary['ence_floor']).strip()}; "
                                               f"{pct(summary['ence_raw']).strip()} before the recalibration"),
        ("mIoU drivable", pct(summary["miou"]),
         f"direct {pct(summary['iou_direct']).strip()}, alternative {pct(summary['iou_alternative']).strip()}"),
        ("AP50 lights", pct(summary["ap50"]), f"{res.detections} detections, {res.gt_boxes} ground-truth boxes"),
    ]
    for name, value, note in rows:
        click.echo(f"  {name:<15} {value:>9}   {note}")
    if plot_path:
        click.echo(f"plot in {plot_path}")


@main.command("recalibrate")
@click.option("--checkpoint", required=True, type=click.Path(dir_okay=False), metavar="CKPT",
              help="Evidential network checkpoint (sparseloc train).")
@click.option("--data", "data_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="BDD100K-layout folder whose --split is held back from training.")
@click.option("--split", default="val", show_default=True, help="Split to fit on.")
@click.option("--out", default=None, type=click.Path(dir_okay=False), metavar="CKPT",
              help="Checkpoint to write. Default: CKPT itself.")
@click.option("--max-images", type=click.IntRange(min=1), default=None, help="Use only the first N images.")
@click.option("--bins", default=15, show_default=True, type=click.IntRange(min=1), help="ECE / ENCE bins.")
@threads_option
def recalibrate_cmd(checkpoint, data_dir, split, out, max_images, bins) -> None:
    """Fit the size of the network's uncertainties on held-back images and store it in the checkpoint.

    \b
    semantic  evidence e -> c*e, c minimising the ECE (the arg-max, hence mIoU, is unchanged)
    boxes     variance v -> a_c*v^b_c*s^d_c per box coordinate c (x0, y0, x1, y1), s the box's
              width (x) or height (y); (a_c, b_c, d_c) of maximum likelihood of the matched
              boxes' errors in that coordinate
    `sparseloc train` does this on its val split after the last epoch; run it again after
    fine-tuning or to fit on other data. Every command that loads the checkpoint applies it.
    """
    from .perception.jobs import recalibrate_checkpoint

    if out is not None:
        checked_out(out, file=True)
    rc, s = recalibrate_checkpoint(checkpoint, data_dir, split, out, max_images=max_images, bins=bins,
                                   progress=True)

    def pct(x):
        return "n/a" if x is None or x != x else f"{100 * x:.2f} %"

    click.echo(f"fitted on {s['images']} images of {data_dir} [{split}] "
               f"({s['pixels']} pixels, {s['box_coordinates'] // 4} matched boxes)")
    click.echo(f"  evidence x {rc.evidence_scale:.4g}        ECE  {pct(s['ece_before'])} -> {pct(s['ece_after'])}")
    click.echo(f"  variance {rc.describe_variance_maps()}   ENCE {pct(s['ence_before'])} -> {pct(s['ence_after'])}")
    click.echo(f"checkpoint in {s['checkpoint']}")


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
    from .sim.pipeline import simulate_drive_dataset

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
    from .sim.pipeline import simulate_perception_dataset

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

    from .sim.preview import preview_dataset

    checked_out(out, file=True)
    if not Path(dataset).is_dir():
        raise InputError(dataset, "folder not found")
    what = preview_dataset(dataset, out, n=frames)
    click.echo(f"{out}: {what}")



def _reproduce(out, quick, seed, checkpoint) -> None:
    from pathlib import Path

    from .experiments.reproduce import (ReproduceConfig, calibration_markdown, reproduce, table1_markdown,
                                       table2_markdown)

    checked_out(out)
    cfg = (ReproduceConfig.quick_run(seed=seed, checkpoint=checkpoint) if quick
           else ReproduceConfig(seed=seed, checkpoint=checkpoint))
    rep = reproduce(Path(out), cfg, log=lambda s: click.echo(s, err=True))
    click.echo("\nTable I — single-image localization (paper in parentheses)\n")
    click.echo(table1_markdown(rep["table1"]))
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
@threads_option
def reproduce_cmd(out, quick, seed, checkpoint) -> None:
    """Reproduce the paper's experiments: Table I, Table II, calibration, figures.

    \b
    Simulates (or reuses) the drive and a held-out perception set, runs the network, the D+ and
    D pose graphs, odometry alone and the oracle, the single-image trials, and writes
      DIR/report.md    tables beside the paper's, figures embedded
      DIR/report.json  table1, table2, calibration, figures, timings
      DIR/runs/<row>/  trajectory.tum, groundtruth.tum, metrics.json per Table II row
      DIR/table1_trials.csv  every single-image trial (ground truth, start, result)
    A rerun reuses every stage whose inputs did not change (DIR/cache.json).
    The full run takes about 20 min on two CPU cores; --quick about 5.
    """
    _reproduce(out, quick, seed, checkpoint)


@main.command("demo")
@click.option("--out", default="out/demo", show_default=True, type=click.Path(file_okay=False), metavar="DIR",
              help="Folder for the report.")
@click.option("--seed", default=23, show_default=True, help="Seed of the drive and trials.")
@threads_option
def demo_cmd(out, seed) -> None:
    """The quick reproduction on the built-in default (what `make demo` runs)."""
    _reproduce(out, True, seed, None)


@main.command("softmax-twin")
@click.option("--checkpoint", required=True, metavar="CKPT", help="Evidential checkpoint (sparseloc train).")
@click.option("--data", "data_dir", required=True, type=click.Path(file_okay=False), metavar="DIR",
              help="The BDD100K-layout folder it was trained on.")
@click.option("--out", required=True, type=click.Path(dir_okay=False), metavar="FILE.pt", help="Twin checkpoint to write.")
@click.option("--iterations", default=400, show_default=True, type=click.IntRange(min=1), help="Optimizer steps.")
@click.option("--seed", default=0, show_default=True, help="Seed of the head's initialisation and the shuffle.")
@threads_option
def softmax_twin_cmd(checkpoint, data_dir, out, iterations, seed) -> None:
    """Train the softmax twin of an evidential network (for the comparison figure).

    The same backbone, FPN and detector, frozen; the semantic head re-initialised and trained
    with cross-entropy. `reproduce` uses a twin saved beside the checkpoint as
    <name>_softmax.pt.
    """
    from .perception.twin import train_softmax_twin

    checked_out(out, file=True)
    r = train_softmax_twin(checkpoint, data_dir, out, iterations=iterations, seed=seed)
    click.echo(f"softmax twin in {r['checkpoint']} ({r['iterations']} steps, final cross-entropy {r['loss']:.4f})")


@main.command("export-checkpoint")
@click.argument("src", metavar="CKPT")
@click.argument("dst", metavar="OUT.pt")
@click.option("--fp32", is_flag=True, help="Keep float32 weights (default: float16, half the size).")
@click.option("--name", default=None, metavar="PRESET",
              help="Preset name the network ships under (default: the one it was trained with).")
@threads_option
def export_checkpoint_cmd(src, dst, fp32, name) -> None:
    """Strip a training checkpoint to what inference needs (weights, config), float16 by default."""
    from .perception.checkpoint import export_checkpoint

    checked_out(dst, "OUT.pt", file=True)
    r = export_checkpoint(src, dst, half=not fp32, name=name)
    click.echo(f"{r['checkpoint']}: {r['bytes'] / 2**20:.1f} MiB")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
