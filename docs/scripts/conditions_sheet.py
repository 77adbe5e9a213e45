"""Contact sheet of the simulator's harder worlds: one frame of one short seeded drive per
condition of ``sparseloc.sim.conditions.ROBUSTNESS_CONDITIONS`` (docs/proving-ground.md).

    python docs/scripts/conditions_sheet.py [--out docs/images/conditions.png] [--work DIR]
                                            [--seed 3] [--length-km 0.15]

Every row is a real ``simulate_drive_dataset`` run (kept under ``--work`` and reused when its
manifest matches). Conditions that change what the camera sees show the same frame of the drive
as the clean one. Map faults leave the images as they are: their panel shows the frame where
the changed feature is nearest in view, with the world's truth in green and what ``map.osm``
says in red (a missing feature crossed out). Odometry conditions leave the images as they
are too: their panel plots the dead-reckoned drive against the truth, clean beside faulty.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from sparseloc.datasets import read_lyft_sequence, read_odometry
from sparseloc.datasets.motion import integrate
from sparseloc.geometry import rot_to_ypr
from sparseloc.maps import read_lanelet2
from sparseloc.sim.city import CityConfig
from sparseloc.sim.conditions import ROBUSTNESS_CONDITIONS, parse_conditions
from sparseloc.sim.pipeline import MANIFEST, simulate_drive_dataset

PANEL = (480, 270)        # px of one panel (the frames are 640×360)
LABEL_H = 40              # px of the caption above each panel (two lines)
COLUMNS = 4
CITY = CityConfig(blocks_x=3, blocks_y=3)


def drive(work: Path, name: str, specs: tuple[str, ...], seed: int, length_km: float) -> Path:
    """The drive of one row (simulated unless an earlier one with the same settings is there)."""
    out = work / name
    want = {"seed": seed, "conditions": parse_conditions(specs).to_dict()}
    if (out / MANIFEST).is_file():
        m = json.loads((out / MANIFEST).read_text())
        if m["seed"] == seed and m.get("conditions", {}) == want["conditions"] and \
                abs(m.get("requested_km", m["length_km"]) - length_km) < 0.05:
            return out
        shutil.rmtree(out)
    simulate_drive_dataset(out, seed=seed, length_km=length_km, city=CITY, progress=False,
                           conditions=parse_conditions(specs), overwrite=True)
    return out


def common_frame(clean: Path) -> int:
    """The frame shown for the appearance rows: of the frames still heading within 35° of the
    start (the low sun is ahead-left there), the one with the most labelled traffic lights."""
    seq = read_lyft_sequence(clean)
    yaw = rot_to_ypr(seq.T_world_vehicle[:, :3, :3])[:, 0]
    ahead = np.abs(np.angle(np.exp(1j * (yaw - yaw[0])))) < np.radians(35)
    lights = json.loads((clean / "groundtruth" / "lights.json").read_text())
    score = np.array([sum(1.0 + (lb["box"][3] - lb["box"][1]) / 20.0 for lb in fr["lights"]) for fr in lights])
    score[~ahead] = -1
    score[:5] = -1
    return int(np.argmax(score)) if score.max() > 0 else len(seq) // 3


def image(root: Path, k: int) -> np.ndarray:
    """Frame k of a drive, RGB."""
    return cv2.cvtColor(cv2.imread(str(read_lyft_sequence(root).images[k])), cv2.COLOR_BGR2RGB)


def nearest_frame(seq, camera, points: np.ndarray) -> int:
    """The frame in which the most of ``points`` (N,3) project into the image within 40 m,
    the nearest such frame on a tie (a light is one point: the nearest frame that shows it)."""
    best, k_best = -1.0, len(seq) // 2
    for k in range(len(seq)):
        p = camera.project(points, seq.T_world_vehicle[k], margin=20.0, min_depth=4.0)
        d = np.linalg.norm(points[:, :2] - seq.T_world_vehicle[k][:2, 3], axis=1)
        ok = p.valid & (d < 40.0)
        score = int(ok.sum()) + (1.0 / (1.0 + float(d[ok].mean())) if ok.any() else 0.0)
        if score > best:
            best, k_best = score, k
    return k_best


def draw_points(img: np.ndarray, camera, T, points: np.ndarray, color, cross: bool = False) -> None:
    p = camera.project(points, T, min_depth=1.0)
    uv = np.clip(p.uv[p.depth > 1.0], -2000, 2000)     # OpenCV clips the lines at the image
    for a, b in zip(uv[:-1], uv[1:]):
        cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), color, 3, cv2.LINE_AA)
    if cross and len(uv):
        for q in uv[:: max(1, len(uv) // 6)]:
            x, y = int(q[0]), int(q[1])
            cv2.line(img, (x - 7, y - 7), (x + 7, y + 7), color, 3, cv2.LINE_AA)
            cv2.line(img, (x - 7, y + 7), (x + 7, y - 7), color, 3, cv2.LINE_AA)


def map_fault_panel(root: Path) -> tuple[np.ndarray, str]:
    """Frame with the truth (green) and the map's version (red) of the faulted feature."""
    m = json.loads((root / MANIFEST).read_text())
    seq = read_lyft_sequence(root)
    truth = read_lanelet2(root / "groundtruth" / "map.osm", seq.map_origin)   # in the drive's frame
    faulty = read_lanelet2(root / "map.osm", seq.map_origin)
    cam = seq.camera
    (f,) = m["condition_faults"]
    green, red = (40, 230, 60), (255, 40, 40)
    if f["kind"] in ("moved-light", "missing-light"):
        lid = f["light"] if f["kind"] == "moved-light" else f["lights"][0]
        t = truth.traffic_lights[lid]
        k = nearest_frame(seq, cam, t.center[None])
        img = image(root, k).copy()
        T = seq.T_world_vehicle[k]
        box = np.vstack([t.corners(), t.corners()[:1]])
        draw_points(img, cam, T, box, green)
        if f["kind"] == "moved-light":
            moved = faulty.traffic_lights[lid].corners()
            draw_points(img, cam, T, np.vstack([moved, moved[:1]]), red)
            note = f"light {lid}: map {f['distance_m']:g} m off"
        else:
            draw_points(img, cam, T, t.center[None], red, cross=True)
            p = cam.project(t.center[None], T, min_depth=1.0)
            if p.valid[0]:
                x, y = (int(v) for v in p.uv[0])
                cv2.line(img, (x - 12, y - 12), (x + 12, y + 12), red, 3, cv2.LINE_AA)
                cv2.line(img, (x - 12, y + 12), (x + 12, y - 12), red, 3, cv2.LINE_AA)
            note = f"light {lid}: not in the map"
        return img, note
    lid = f["line"] if f["kind"] == "shifted-border" else f["lines"][0]
    pts = truth.lines[lid].points
    dense = np.concatenate([np.linspace(a, b, 8, endpoint=False) for a, b in zip(pts[:-1], pts[1:])] + [pts[-1:]])
    k = nearest_frame(seq, cam, dense)
    img = image(root, k).copy()
    T = seq.T_world_vehicle[k]
    draw_points(img, cam, T, dense, green)
    if f["kind"] == "shifted-border":
        q = faulty.lines[lid].points
        qd = np.concatenate([np.linspace(a, b, 8, endpoint=False) for a, b in zip(q[:-1], q[1:])] + [q[-1:]])
        draw_points(img, cam, T, qd, red)
        note = f"{f['border_type']} {lid}: map {abs(f['shift_m']):g} m aside"
    else:
        draw_points(img, cam, T, dense, red, cross=True)
        note = f"{f['border_types'][0]} {lid}: not in the map"
    return img, note


def odometry_panel(clean: Path, root: Path, kind: str) -> np.ndarray:
    """Dead reckoning from the first true pose: clean odometry against the faulty one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seq = read_lyft_sequence(clean)
    T = seq.T_world_vehicle
    t = seq.timestamps - seq.timestamps[0]
    fig, ax = plt.subplots(figsize=(PANEL[0] / 100, PANEL[1] / 100), dpi=100)
    for path, label, color in ((clean, "clean", "#1f77b4"), (root, kind, "#d62728")):
        dr = integrate(read_odometry(path / "odometry.txt"), T[0])
        if kind == "weak-imu":
            err = dr[:, 2, 3] - T[:, 2, 3]
            ax.plot(t, err, color=color, label=f"{label}: height error [m]")
            pe = np.degrees(rot_to_ypr(dr[:, :3, :3])[:, 1] - rot_to_ypr(T[:, :3, :3])[:, 1])
            ax.plot(t, pe / 10.0, color=color, ls="--", label=f"{label}: pitch error [0.1 deg]")
        else:
            s_true = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))])
            s_dr = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(dr[:, :3, 3], axis=0), axis=1))])
            ax.plot(t, s_dr - s_true, color=color, label=f"{label}: distance error [m]")
    if kind == "wheel-slip":
        f = json.loads((root / MANIFEST).read_text())["condition_faults"][0]
        ax.axvspan(f["t_start"] - seq.timestamps[0], f["t_end"] - seq.timestamps[0], color="#ffcc80", alpha=0.6,
                   label="slip burst")
    ax.set_xlabel("time [s] (dead reckoning from the true start)", fontsize=7)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout(pad=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    arr = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_COLOR)
    return cv2.resize(cv2.cvtColor(arr, cv2.COLOR_BGR2RGB), PANEL, interpolation=cv2.INTER_AREA)


def captioned(img: np.ndarray, title: str, note: str = "") -> np.ndarray:
    """A panel: the image at PANEL size under a caption bar."""
    panel = cv2.resize(img, PANEL, interpolation=cv2.INTER_AREA) if img.shape[1::-1] != PANEL else img
    bar = np.full((LABEL_H, PANEL[0], 3), 245, np.uint8)
    cv2.putText(bar, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.52, (20, 20, 20), 1, cv2.LINE_AA)
    if note:
        cv2.putText(bar, note, (6, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (80, 80, 80), 1, cv2.LINE_AA)
    return np.vstack([bar, panel])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/images/conditions.png")
    ap.add_argument("--work", default="/tmp/sparseloc-conditions-sheet", help="folder for the drives (reused)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--length-km", type=float, default=0.15)
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    roots = {name: drive(work, name, specs, args.seed, args.length_km) for name, specs in ROBUSTNESS_CONDITIONS.items()}
    k = common_frame(roots["clean"])
    panels = []
    for name, specs in ROBUSTNESS_CONDITIONS.items():
        title = " ".join(f"--condition {s}" for s in specs) or "clean (no condition)"
        cond = parse_conditions(specs)
        if cond.weak_imu or cond.wheel_slip:
            panels.append(captioned(odometry_panel(roots["clean"], roots[name], name), title, "odometry.txt only"))
        elif cond.map_faults:
            img, note = map_fault_panel(roots[name])
            panels.append(captioned(img, title, note + " (green truth, red map.osm)"))
        else:
            panels.append(captioned(image(roots[name], k), title, f"frame {k}"))
    while len(panels) % COLUMNS:
        panels.append(np.full_like(panels[0], 255))
    rows = [np.hstack(panels[i:i + COLUMNS]) for i in range(0, len(panels), COLUMNS)]
    sheet = np.vstack(rows)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from PIL import Image

    # a 256-colour palette keeps the sheet small (the frames are JPEG-quality anyway)
    Image.fromarray(sheet).quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE) \
        .save(out, optimize=True)
    print(f"{out}: {len(ROBUSTNESS_CONDITIONS)} conditions, frame {k} of seed {args.seed}, "
          f"{out.stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
