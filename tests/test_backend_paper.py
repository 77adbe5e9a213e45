"""The paper's back-end configuration (`localize --backend paper`, LocalizerConfig.paper()): the
default pose graph with exactly its additions taken out, and nothing else changed."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from sparseloc.backend import ADDITIONS, BACKENDS, LocalizerConfig
from sparseloc.backend.localizer import point_weight
from sparseloc.cli import main
from sparseloc.costmap import CostMapConfig
from sparseloc.costmap.costmap import COMBINE_MODES
from sparseloc.errors import InputError
from sparseloc.matching import MatcherConfig
from sparseloc.run import LocalizeOptions, localize_job
from sparseloc.sim.city import CityConfig
from sparseloc.sim.pipeline import simulate_drive_dataset


def changed_fields(a, b, prefix: str = "") -> set[str]:
    """Dotted names of the (nested dataclass) fields whose values differ between a and b."""
    out = set()
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x):
            out |= changed_fields(x, y, prefix + f.name + ".")
        elif x != y:
            out.add(prefix + f.name)
    return out


def test_the_default_back_end_is_unchanged():
    d = LocalizerConfig.default()
    assert d == LocalizerConfig() and LocalizerConfig.for_backend("default") == d
    assert (d.window, d.costmap, d.lane_sigma_px, d.lane_cauchy_k, d.effective_points) == (10, "d+", 8.0, 3.0, 2.0)
    assert (d.occlusion_px, d.light_range, d.light_gate_chi2, d.estimate_scale, d.estimate_yaw_bias) == (
        10.0, 80.0, 13.8, True, False)
    assert d.ground_sigma == (np.radians(0.6), np.radians(0.6), 0.05)
    assert d.costmap_config == CostMapConfig() and d.costmap_config.combine == "dist"
    assert d.costmap_config.ridge_width == 0.0
    assert d.matcher == MatcherConfig()
    assert d.additions() == tuple(ADDITIONS)
    assert BACKENDS == ("default", "paper")


def test_the_paper_configuration_turns_off_exactly_the_additions():
    p, d = LocalizerConfig.paper(), LocalizerConfig.default()
    assert changed_fields(d, p) == {
        "ground_sigma",                            # road-surface factor: not in the paper
        "estimate_scale",                          # odometry factors only (§5)
        "occlusion_px",                            # no occlusion filter
        "light_range", "matcher.max_range",        # detections reach ~50 m (§4)
        "light_gate_chi2",                         # no innovation gate
        "effective_points",                        # every border point a full term (§5's sum)
        "lane_cauchy_k", "light_cauchy_k",         # rho(x) = log(1 + x): the Cauchy at 1 sigma
        "costmap_config.combine",                  # distance transform and probability weighting (§3)
        "route_bounds",                            # the visible lane-border map points only (§5)
    }
    assert p.ground_sigma is None and p.estimate_scale is False and not p.estimate_yaw_bias
    assert p.occlusion_px == 0.0 and p.light_gate_chi2 is None and p.effective_points is None
    assert p.light_range == 50.0 and p.matcher.max_range == 50.0
    assert p.lane_cauchy_k == p.light_cauchy_k == 1.0
    assert p.costmap == "d+" and p.costmap_config.combine == "dist_plus_prob" in COMBINE_MODES
    assert p.costmap_config.ridge_width == 0.0                  # Otsu on u itself
    assert p.use_lights and p.window == 10 and not p.route_bounds and d.route_bounds
    assert p.additions() == ()
    assert LocalizerConfig.for_backend("paper") == p


def test_additions_can_be_taken_out_and_put_back_one_at_a_time():
    d, p = LocalizerConfig.default(), LocalizerConfig.paper()
    for name in ADDITIONS:
        assert d.without(name).additions() == tuple(n for n in ADDITIONS if n != name)
        assert p.with_additions(name).additions() == (name,)
    assert p.with_additions(*ADDITIONS) == d and d.without(*ADDITIONS) == p
    assert LocalizerConfig.paper(costmap="d").costmap == "d"       # the paper's D baseline
    with pytest.raises(ValueError, match="unknown back-end addition"):
        d.without("imu")
    with pytest.raises(ValueError, match="unknown back end 'best'"):
        LocalizerConfig.for_backend("best")
    with pytest.raises(ValueError, match="effective_points"):
        LocalizerConfig(effective_points=0.0)


def test_every_border_point_is_a_full_term_in_the_paper_configuration():
    assert point_weight(LocalizerConfig.paper(), 300) == 1.0
    assert point_weight(LocalizerConfig.default(), 200) == pytest.approx(np.sqrt(2 / 200))


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "drive"
    simulate_drive_dataset(out, seed=3, length_km=0.1, city=CityConfig(blocks_x=3, blocks_y=3), progress=False)
    return out


def test_localize_backend_paper_runs_with_the_oracle(drive, tmp_path):
    out = tmp_path / "paper"
    r = CliRunner().invoke(main, ["localize", "--sequence", str(drive), "--oracle", "--backend", "paper",
                                  "--out", str(out), "--threads", "1"])
    assert r.exit_code == 0, r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["backend"] == "paper" and m["frames"] > 20
    assert np.isfinite(m["mae"]["lat"]) and m["mae"]["lat"] < 1.0
    assert "rejected_lights" in m and m["rejected_lights"] == 0        # no gate in the paper


def test_a_bad_back_end_is_refused(drive, tmp_path):
    r = CliRunner().invoke(main, ["localize", "--sequence", str(drive), "--oracle", "--backend", "best",
                                  "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "default" in r.output and "paper" in r.output
    with pytest.raises(InputError, match="--backend must be one of default, paper"):
        localize_job(LocalizeOptions(drive, tmp_path / "y", "oracle", backend="best"))
