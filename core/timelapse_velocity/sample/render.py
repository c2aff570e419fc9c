"""Rendering of the sample scene: height-field ray casting, sun position, webcam effects.

Ray casting marches each ray over a tabulated copy of the height field (1 m grid, cheap
bilinear look-ups with a slope-bounded safe step) and refines the first crossing on the
analytic surface (``SceneModel.z``) by the Illinois method, so hits are exact to < 1 mm.
Local coordinates as in :mod:`terrain` (x = E - E0, y = N - N0, z absolute).
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

import cv2
import numpy as np

from .terrain import SceneModel, _smooth01, fbm

LAT_DEG, LON_DEG = 46.16, 7.80  # Grabengufer / Randa (for the sun position)


class TerrainTracer:
    """First intersection of rays with the terrain of a :class:`SceneModel`."""

    def __init__(
        self,
        model: SceneModel,
        step: float = 1.0,
        s_range=(-40.0, 650.0),
        l_half: float = 520.0,
        slope_bound: float = 1.2,
        t_max: float = 1500.0,
    ):
        self.model = model
        self.step = step
        self.t_max = t_max
        self.s0, s1 = s_range
        self.l0 = -l_half
        ns = int((s1 - self.s0) / step) + 1
        nl = int(2 * l_half / step) + 1
        S, Lg = np.meshgrid(
            self.s0 + step * np.arange(ns), self.l0 + step * np.arange(nl), indexing="ij"
        )
        x, y = model.from_sl(S, Lg)
        self.grid = model.z(x, y).astype(np.float32)  # (ns, nl)
        gs = np.diff(self.grid, axis=0)[:, :-1] / step
        gl = np.diff(self.grid, axis=1)[:-1] / step
        self.L = max(slope_bound, 1.3 * float(np.hypot(gs, gl).max()))

    def _grid_z(self, x, y):
        s, l = self.model.to_sl(x, y)
        fs = (s - self.s0) / self.step
        fl = (l - self.l0) / self.step
        ns, nl = self.grid.shape
        inside = (fs >= 0) & (fs < ns - 1) & (fl >= 0) & (fl < nl - 1)
        fs = np.where(inside, fs, 0.0)
        fl = np.where(inside, fl, 0.0)
        i = fs.astype(np.int64)
        j = fl.astype(np.int64)
        a = fs - i
        b = fl - j
        g = self.grid
        z = (g[i, j] * (1 - b) + g[i, j + 1] * b) * (1 - a) + (
            g[i + 1, j] * (1 - b) + g[i + 1, j + 1] * b
        ) * a
        return z, inside

    def trace(self, C, D, t_max: float | None = None, t_start=None) -> np.ndarray:
        """Ray parameter t (m) of the first hit for rays ``C + t * D`` (D (N, 3) unit, C (3,)
        local); NaN where the ray leaves the terrain (sky). ``t_start`` (N,): optional safe
        lower bounds of t (e.g. from neighbouring rays) to skip the empty part of the ray."""
        D = np.asarray(D, float)
        C = np.asarray(C, float)
        t_max = self.t_max if t_max is None else t_max
        n = len(D)
        t_hit = np.full(n, np.nan)
        lo = np.full(n, np.nan)
        hi = np.full(n, np.nan)
        denom_all = self.L * np.hypot(D[:, 0], D[:, 1]) - D[:, 2]
        idx = np.nonzero(denom_all > 1e-6)[0]
        t = np.full(idx.size, 0.3)
        if t_start is not None:
            t = np.maximum(np.asarray(t_start, float)[idx], 0.3)
        t_prev = t - 0.25
        g_prev = np.full(idx.size, np.nan)
        ga = np.full(n, np.nan)
        gb = np.full(n, np.nan)
        zmax = float(self.grid.max()) + 1.0
        cs, cl = self.model.to_sl(C[0], C[1])
        ds_all, dl_all = self.model.to_sl(D[:, 0], D[:, 1])
        ns, nl = self.grid.shape
        gflat = self.grid.ravel()
        inv = 1.0 / self.step
        for _ in range(4000):
            if idx.size == 0:
                break
            dz = D[idx, 2]
            pz = C[2] + t * dz
            fs = (cs + t * ds_all[idx] - self.s0) * inv
            fl = (cl + t * dl_all[idx] - self.l0) * inv
            inside = (fs >= 0) & (fs < ns - 1) & (fl >= 0) & (fl < nl - 1)
            i = np.clip(fs, 0, ns - 2).astype(np.int64)
            j = np.clip(fl, 0, nl - 2).astype(np.int64)
            a_ = np.clip(fs - i, 0.0, 1.0)
            b_ = np.clip(fl - j, 0.0, 1.0)
            k = i * nl + j
            z0 = gflat[k] + (gflat[k + 1] - gflat[k]) * b_
            z1 = gflat[k + nl] + (gflat[k + nl + 1] - gflat[k + nl]) * b_
            gap = pz - (z0 + (z1 - z0) * a_)
            below = inside & (gap <= 0)
            bi = idx[below]
            lo[bi], hi[bi] = t_prev[below], t[below]
            ga[bi], gb[bi] = g_prev[below], gap[below]
            escaped = (pz > zmax) & (dz >= 0)
            keep = ~below & ~escaped & (t < t_max) & (inside | (t < 1.0))
            step = np.clip(gap / denom_all[idx], 0.15 + 0.002 * t, 40.0)
            step = np.where(inside, step, 0.5)
            idx, t, step, g_prev = idx[keep], t[keep], step[keep], gap[keep]
            t_prev = t
            t = t + step
        ok = np.nonzero(np.isfinite(hi))[0]
        if ok.size:
            t_hit[ok] = self._refine(C, D[ok], lo[ok], hi[ok], ga[ok], gb[ok])
        return t_hit

    def _f(self, C, d, t):
        p = C + t[:, None] * d
        return p[:, 2] - self.model.z(p[:, 0], p[:, 1])

    def _refine(self, C, d, a, b, ga, gb, tol: float = 2e-5) -> np.ndarray:
        """Secant iterations on the analytic surface from the grid crossing; the rare rays
        that do not converge to ``tol`` (m) go through the bracketed Illinois method."""
        ga = np.where(np.isfinite(ga), ga, 1.0)
        w = ga / np.maximum(ga - gb, 1e-12)
        t0 = a + (b - a) * np.clip(w, 0.0, 1.0)
        f0 = self._f(C, d, t0)
        slope = np.minimum((gb - ga) / np.maximum(b - a, 1e-9), -1e-3)
        t1 = t0 - f0 / slope
        f1 = self._f(C, d, t1)
        for _ in range(2):
            den = f1 - f0
            t2 = np.where(np.abs(den) > 1e-15, t1 - f1 * (t1 - t0) / np.where(den == 0, 1, den), t1)
            t0, f0 = t1, f1
            t1 = t2
            f1 = self._f(C, d, t1)
        bad = ~(np.abs(f1) < tol) | (t1 < a - 3.0) | (t1 > b + 3.0)
        if bad.any():
            t1[bad] = self._illinois(C, d[bad], a[bad], b[bad])
            # rays grazing a silhouette where grid and surface disagree: treat as misses
            still = np.abs(self._f(C, d[bad], t1[bad])) > 1e-3
            t1[np.nonzero(bad)[0][still]] = np.nan
        return t1

    def _illinois(self, C, d, a, b, iters: int = 40) -> np.ndarray:
        """Illinois regula falsi on the analytic surface inside [a, b] (widened if needed)."""
        a = np.maximum(a, 0.05)
        fa = self._f(C, d, a)
        fb = self._f(C, d, b)
        for _ in range(6):  # the grid crossing may be a few cm off the analytic one
            bad_a = fa <= 0
            bad_b = fb > 0
            if not (bad_a.any() or bad_b.any()):
                break
            a = np.where(bad_a, np.maximum(a - 0.5 * (1 + _), 0.05), a)
            b = np.where(bad_b, b + 0.5 * (1 + _), b)
            fa = np.where(bad_a, self._f(C, d, a), fa)
            fb = np.where(bad_b, self._f(C, d, b), fb)
        side = np.zeros(len(a))
        for _ in range(iters):
            t = (a * fb - b * fa) / (fb - fa)
            t = np.where(np.isfinite(t), t, 0.5 * (a + b))
            ft = self._f(C, d, t)
            pos = ft > 0
            a = np.where(pos, t, a)
            fa_new = np.where(pos, ft, fa)
            b = np.where(pos, b, t)
            fb_new = np.where(pos, fb, ft)
            # Illinois: halve the stale end value when the same side is kept twice
            fb_new = np.where(pos & (side == 1), 0.5 * fb_new, fb_new)
            fa_new = np.where(~pos & (side == -1), 0.5 * fa_new, fa_new)
            side = np.where(pos, 1, -1)
            fa, fb = fa_new, fb_new
        t = (a * fb - b * fa) / (fb - fa)
        return np.where(np.isfinite(t), t, 0.5 * (a + b))


# ---- sun ----------------------------------------------------------------------------------
def sun_position(when: datetime, lat_deg: float = LAT_DEG, lon_deg: float = LON_DEG):
    """(azimuth_deg clockwise from north, elevation_deg) of the sun (NOAA approximation)."""
    u = when.astimezone(UTC)
    doy = u.timetuple().tm_yday
    hour = u.hour + u.minute / 60 + u.second / 3600
    g = 2 * math.pi / 365 * (doy - 1 + (hour - 12) / 24)
    eqt = 229.18 * (
        0.000075
        + 0.001868 * math.cos(g)
        - 0.032077 * math.sin(g)
        - 0.014615 * math.cos(2 * g)
        - 0.040849 * math.sin(2 * g)
    )
    decl = (
        0.006918
        - 0.399912 * math.cos(g)
        + 0.070257 * math.sin(g)
        - 0.006758 * math.cos(2 * g)
        + 0.000907 * math.sin(2 * g)
        - 0.002697 * math.cos(3 * g)
        + 0.00148 * math.sin(3 * g)
    )
    tst = hour * 60 + eqt + 4 * lon_deg
    ha = math.radians(tst / 4 - 180)
    lat = math.radians(lat_deg)
    cz = math.sin(lat) * math.sin(decl) + math.cos(lat) * math.cos(decl) * math.cos(ha)
    zen = math.acos(max(-1.0, min(1.0, cz)))
    az = (
        math.degrees(
            math.atan2(math.sin(ha), math.cos(ha) * math.sin(lat) - math.tan(decl) * math.cos(lat))
        )
        + 180.0
    )
    return az % 360.0, 90.0 - math.degrees(zen)


def sun_vector(az_deg: float, el_deg: float) -> np.ndarray:
    """Unit vector (E, N, up) towards the sun."""
    a, e = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.sin(a) * math.cos(e), math.cos(a) * math.cos(e), math.sin(e)])


# ---- shading and effects --------------------------------------------------------------------
def shade(albedo, normals, sun, ambient: float = 0.36, direct: float = 0.85, sunlit=None):
    """Linear radiance (..., 3): albedo * (sky ambient + direct sun * max(0, n . s)), the
    direct term times ``sunlit`` (..., in [0, 1]: cast and cloud shadows) when given."""
    ndl = np.clip(normals @ sun, 0.0, None)
    if sunlit is not None:
        ndl = ndl * sunlit
    sky = ambient * (0.55 + 0.45 * normals[..., 2])
    return albedo * (sky + direct * ndl)[..., None]


def sky_colour(dirs) -> np.ndarray:
    """(..., 3) linear sky radiance: bright, blown out near the horizon, bluish higher up."""
    el = np.degrees(np.arcsin(np.clip(dirs[..., 2], -1, 1)))
    t = _smooth01((el - 5.0) / 45.0)[..., None]
    horizon = np.array([1.4, 1.4, 1.4])
    zenith = np.array([0.88, 0.92, 0.99])
    return horizon * (1 - t) + zenith * t


def snow_cover(model: SceneModel, x, y, z, kind: str) -> np.ndarray:
    """Snow fraction in [0, 1] at local (x, y, z): ``remaining`` (patches above ~2880 m,
    early summer) or ``dusting`` (fresh thin snow, partial everywhere, more higher up)."""
    seed = model.params["seed"]
    n = fbm(x, y, seed + 71, [35.0, 12.0, 4.0], [1.0, 0.5, 0.25])
    if kind == "remaining":
        return _smooth01((z - 2915.0 + 35.0 * n) / 5.0)
    if kind == "remaining_less":
        return _smooth01((z - 2945.0 + 35.0 * n) / 5.0)
    if kind.startswith("line:"):  # patches above a snow line (m), e.g. "line:2900" (melt)
        return _smooth01((z - float(kind[5:]) + 35.0 * n) / 5.0)
    fine = fbm(x, y, seed + 81, [3.0, 1.2], [1.0, 0.6])
    return np.clip(0.35 + 0.35 * fine + 0.25 * n + (z - 2850.0) / 200.0, 0.0, 0.9)


def vignette(width: int, height: int, strength: float = 0.42) -> np.ndarray:
    """(H, W) multiplicative vignetting (1 in the centre)."""
    yy, xx = np.mgrid[0:height, 0:width]
    r = np.hypot((xx - (width - 1) / 2) / (width / 2), (yy - (height - 1) / 2) / (width / 2))
    return 1.0 - strength * np.clip(r / math.hypot(1, height / width), 0, 1) ** 3


def to_uint8(lin, rng, noise_sigma: float = 0.010, gain: float = 1.0) -> np.ndarray:
    """Linear RGB (H, W, 3) -> gamma-encoded uint8 with sensor noise (deterministic rng)."""
    v = np.clip(lin * gain, 0.0, 1.0) ** (1 / 2.1)
    v = (
        v
        + rng.normal(0.0, noise_sigma, v.shape[:2])[..., None]
        + rng.normal(0.0, noise_sigma * 0.6, v.shape)
    )
    return np.clip(np.round(v * 255.0), 0, 255).astype(np.uint8)


def burn_banner(img_bgr: np.ndarray, text: str) -> int:
    """Black banner over the top rows with a white text line (like the real webcam);
    returns its height in rows."""
    h, w = img_bgr.shape[:2]
    bh = max(6, int(round(14 * h / 768)))
    img_bgr[:bh] = 0
    scale = 0.8 * bh / 14
    cv2.putText(
        img_bgr,
        text,
        (3, bh - max(2, bh // 5)),
        cv2.FONT_HERSHEY_PLAIN,
        scale,
        (255, 255, 255),
        1,
        cv2.LINE_AA,
    )
    return bh


def sun_visibility(tracer: TerrainTracer, x, y, z, sun, max_m: float = 800.0) -> np.ndarray:
    """(N,) 1.0 where the sun is visible from the surface points (local x, y, z), 0.0 in a cast
    shadow: march from each point towards the sun over the tracer's height grid."""
    sun = np.asarray(sun, float)
    if sun[2] <= 0:
        return np.zeros(len(x))
    lit = np.ones(len(x))
    idx = np.arange(len(x))
    t = np.full(len(x), 1.0)
    horiz = math.hypot(sun[0], sun[1])
    denom = max(tracer.L * horiz - sun[2], 1e-3)
    zmax = float(tracer.grid.max()) + 1.0
    for _ in range(2000):
        if idx.size == 0:
            break
        px, py, pz = x[idx] + t * sun[0], y[idx] + t * sun[1], z[idx] + 0.05 + t * sun[2]
        gz, inside = tracer._grid_z(px, py)
        gap = pz - gz
        hit = inside & (gap < 0)
        lit[idx[hit]] = 0.0
        keep = ~hit & inside & (pz < zmax) & (t < max_m)
        step = np.clip(gap / denom, 0.5, 50.0)
        idx, t = idx[keep], t[keep] + step[keep]
    return lit


def cloud_shadow(model: SceneModel, x, y, cover: float, shift) -> np.ndarray:
    """(N,) direct-sun factor in [0.15, 1] under partial cloud covering about ``cover`` of the
    ground, the cloud field shifted by ``shift`` (m, local x/y) between frames."""
    if cover <= 0:
        return np.ones(np.shape(x))
    c = fbm(
        np.asarray(x) + shift[0],
        np.asarray(y) + shift[1],
        model.params["seed"] + 91,
        [260.0, 90.0, 30.0],
        [1.0, 0.45, 0.2],
    )
    thr = 0.9 - 1.8 * float(cover)
    return 1.0 - 0.85 * _smooth01((c - thr) / 0.2)
