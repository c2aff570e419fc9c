"""velocity_coherence.incoherent_velocities: injected mismatches in a smooth field."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from timelapse_velocity.errors import InputError
from timelapse_velocity.velocity_coherence import incoherent_velocities

SIGMA_M = 0.035  # m over 7 days: 0.005 m/day 1-sigma per axis


def field(seed=0, n=24, wrong=(), zone="stable"):
    """A weekly interval of an n x n grid (40 px apart, one ``zone``) moving 0.05-0.15 m/day
    east with 0.005 m/day noise per axis (the check itself does not assume the ground
    still); rows ``wrong`` get 0.05 m/day (10 sigma) extra north."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n]
    x, y = xx.ravel() * 40.0, yy.ravel() * 40.0
    v = np.column_stack([0.05 + 0.1 * x / x.max(), np.zeros_like(x), np.zeros_like(x)])
    v += rng.normal(0, SIGMA_M / 7.0, v.shape)
    v[list(wrong), 1] += 0.05
    d = v * 7.0
    return pd.DataFrame(
        {
            "batch": 0,
            "t_start": pd.Timestamp("2022-07-01", tz="UTC"),
            "t_end": pd.Timestamp("2022-07-08", tz="UTC"),
            "zone": zone,
            "x_px": x,
            "y_px": y,
            "dx_m": d[:, 0],
            "dy_m": d[:, 1],
            "dz_m": d[:, 2],
            "dt_days": 7.0,
            "sigma_m": SIGMA_M,
        }
    )


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_injected_mismatches_are_flagged_and_little_else(seed):
    wrong = np.random.default_rng(100 + seed).choice(24 * 24, 12, replace=False)
    v = field(seed, wrong=wrong)
    flag = incoherent_velocities(v)
    assert flag[wrong].all()
    others = np.setdiff1d(np.arange(len(v)), wrong)
    # a 3-sigma limit on 3D noise (chi, 3 dof, the median's spread added): ~1 % by chance
    assert flag[others].mean() < 0.02


def test_only_the_named_zones_are_judged_and_unusable_rows_never_flagged():
    v = field(4, wrong=[100, 200])
    # moving ground is not judged by default (its motion varies over the neighbours' spacing)
    assert not incoherent_velocities(v.assign(zone="moving")).any()
    assert incoherent_velocities(v.assign(zone="moving"), zones=("moving",))[[100, 200]].all()
    # a still 2 x 2 block in a field judged as one zone disagrees with its neighbours; as
    # its own zone it is judged only among its own (too few: never flagged)
    block = (v["x_px"].isin([400.0, 440.0]) & v["y_px"].isin([400.0, 440.0])).to_numpy()
    v.loc[block, ["dx_m", "dy_m", "dz_m"]] = 0.0
    assert incoherent_velocities(v)[block].all()
    v["zone"] = np.where(block, "unassigned", "stable")
    flag = incoherent_velocities(v, zones=("stable", "unassigned"))
    assert not flag[block].any() and flag[[100, 200]].all()
    v.loc[[0, 1], "sigma_m"] = np.nan
    v.loc[[2], "dx_m"] = np.nan
    assert not incoherent_velocities(v)[[0, 1, 2]].any()


def test_off_and_bad_settings():
    v = field(6, wrong=[10])
    assert not incoherent_velocities(v, sigma_factor=0).any()
    assert incoherent_velocities(v.iloc[:8]).sum() == 0  # too few for 8 neighbours
    assert not incoherent_velocities(v.drop(columns="sigma_m")).any()  # nothing to judge by
    with pytest.raises(InputError, match="coherence"):
        incoherent_velocities(v, neighbours=0)
