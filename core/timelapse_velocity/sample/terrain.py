"""Procedural world of the sample scene: height field, velocity field, albedo, advection.

Everything is a deterministic function of a parameter dict (``SceneModel.params``, stored in
``truth/scene.json``), evaluated at arbitrary local coordinates so that no huge texture
arrays are needed.

Coordinates: *local* ``x = E - E0``, ``y = N - N0`` (m, EPSG:2056 shifted by the origin
``(E0, N0)``), heights ``z`` absolute (m). Internally the terrain is shaped in rotated
coordinates ``s`` (along the camera azimuth, upslope) and ``l`` (to the right).
Velocities are m/day; times are days.
"""

from __future__ import annotations

import math

import numpy as np

_M32 = np.uint64(0xFFFFFFFF)


# ---- hashing / noise ------------------------------------------------------------------
def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice (ix, iy) -> uniform [0, 1) float64 (stateless hash)."""
    h = (
        ix.astype(np.int64).astype(np.uint64) * np.uint64(374761393)
        + iy.astype(np.int64).astype(np.uint64) * np.uint64(668265263)
        + np.uint64((seed * 2246822519) & 0xFFFFFFFF)
    ) & _M32
    h = ((h ^ (h >> np.uint64(13))) * np.uint64(1274126177)) & _M32
    h = ((h ^ (h >> np.uint64(16))) * np.uint64(2246822519)) & _M32
    h = h ^ (h >> np.uint64(15))
    return h.astype(np.float64) / 4294967296.0


_TABLE_BITS = 10
_TABLE = None


def _table() -> np.ndarray:
    global _TABLE
    if _TABLE is None:
        j, i = np.mgrid[0 : 1 << _TABLE_BITS, 0 : 1 << _TABLE_BITS]
        _TABLE = _hash01(i.ravel(), j.ravel(), 12345)
    return _TABLE


def _seed_shift(seed: int) -> tuple[int, int]:
    sx = int(_hash01(np.array([seed]), np.array([1]), 99)[0] * 1024)
    sy = int(_hash01(np.array([seed]), np.array([2]), 99)[0] * 1024)
    return sx, sy


def value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] at lattice spacing 1 (quintic interpolation); lattice
    values from a hashed 1024x1024 table shifted per seed (period 1024 cells)."""
    tab = _table()
    m = (1 << _TABLE_BITS) - 1
    sx, sy = _seed_shift(seed)
    xf = np.floor(x)
    yf = np.floor(y)
    fx = x - xf
    fy = y - yf
    ux = fx * fx * fx * (fx * (fx * 6 - 15) + 10)
    uy = fy * fy * fy * (fy * (fy * 6 - 15) + 10)
    xi = xf.astype(np.int64) + sx
    yi = yf.astype(np.int64) + sy
    c0 = xi & m
    c1 = (xi + 1) & m
    r0 = (yi & m) << _TABLE_BITS
    r1 = ((yi + 1) & m) << _TABLE_BITS
    a = tab[r0 | c0]
    b = tab[r0 | c1]
    c = tab[r1 | c0]
    d = tab[r1 | c1]
    v = a + (b - a) * ux + (c - a + (a - b - c + d) * ux) * uy
    return 2.0 * v - 1.0


def fbm(x, y, seed: int, wavelengths, amplitudes, footprint=None) -> np.ndarray:
    """Sum of rotated value-noise octaves (m); octaves shorter than ~3 footprints fade out.

    footprint: None or array (m per pixel on the surface) for band limiting.
    """
    out = np.zeros(np.shape(x))
    for k, (lam, amp) in enumerate(zip(wavelengths, amplitudes)):
        ang = 0.61 * k + 0.3
        ca, sa = math.cos(ang), math.sin(ang)
        xr = (ca * x - sa * y) / lam + 17.3 * k
        yr = (sa * x + ca * y) / lam - 9.1 * k
        w = amp
        if footprint is not None:
            w = amp * _smooth01((lam / footprint - 2.0) / 2.0)
            if not np.any(w):
                continue
        out = out + w * value_noise(xr, yr, seed + 101 * k)
    return out


def _smooth01(t):
    """C2 smoothstep of t clipped to [0, 1]."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * t * (t * (t * 6 - 15) + 10)


def _ramp(x, w):
    """0 for x <= 0, 1 for x >= w, C2 in between (compact-support taper)."""
    return _smooth01(np.asarray(x) / w)


def _softplus(x):
    return np.logaddexp(0.0, x)


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


# ---- parameters -------------------------------------------------------------------------
def default_params(seed: int = 0) -> dict:
    """Scene parameters (all deterministic in ``seed``); JSON-serialisable."""
    rng = np.random.default_rng(seed + 7)
    spots = []
    base = [(185.0, -35.0), (250.0, 40.0), (300.0, -10.0), (215.0, 20.0)]
    amps = [0.34, 0.30, 0.25, 0.20]
    for (s, l), a in zip(base, amps):
        spots.append(
            [
                s + float(rng.uniform(-10, 10)),
                l + float(rng.uniform(-8, 8)),
                float(rng.uniform(9, 14)),
                a,
            ]
        )
    return {
        "seed": int(seed),
        "origin_EN": [2628620.0, 1104520.0],
        "azimuth_deg": 32.0 + float(rng.uniform(-2, 2)),
        "ground_z": 2797.5,
        "z_offset": 0.0,  # set by SceneModel so that z(0, 0) == ground_z
        "profile": {
            "g0": 0.0,
            "s0": 12.0,
            "w0": 4.0,
            "d0": -0.75,
            "s1": 70.0,
            "w1": 22.0,
            "d1": 1.45,
            "s2": 400.0,
            "w2": 16.0,
            "d2": -0.95,
            "bowl": 0.00032,
        },
        "summit": [430.0, -190.0, 55.0, 80.0],  # s, l, height, sigma
        "gully": [185.0, 14.0, 9.0],  # l, width, depth
        "lobe": {
            "front_s": 135.0,
            "front_curv": 0.0045,
            "top_s": 360.0,
            "half_width": 100.0,
            "thickness": 7.0,
            "front_w": 4.5,
        },
        "rough": {"wavelengths": [60.0, 21.0, 7.0], "amplitudes": [3.0, 0.9, 0.12]},
        "body": {
            "toe": 6.0,
            "front_taper": 10.0,
            "top_taper": 22.0,
            "side_taper": 16.0,
            "v_base": 0.085,
            "v_core": 0.10,
            "core_s": 240.0,
            "core_l": 0.0,
            "core_sigma_s": 95.0,
            "core_sigma_l": 60.0,
            "spots": spots,
        },
        "vgrid_step": 0.5,
        "rk4_step_days": 1.75,
    }


class SceneModel:
    """The synthetic world: ``z(x, y)``, ``velocity(x, y)``, ``albedo(x, y)``, ``flow``.

    All coordinates are local (x = E - E0, y = N - N0, m); z absolute (m).
    """

    def __init__(self, params: dict):
        self.params = params
        self.E0, self.N0 = params["origin_EN"]
        a = math.radians(params["azimuth_deg"])
        self.u = np.array([math.sin(a), math.cos(a)])  # forward (upslope)
        self.w = np.array([math.cos(a), -math.sin(a)])  # right
        if params.get("z_offset", 0.0) == 0.0:
            z00 = float(self._z_raw(np.zeros(1), np.zeros(1))[0])
            params["z_offset"] = params["ground_z"] - z00
        self.z_offset = params["z_offset"]
        self._build_velocity_grid()

    # ---- coordinate frames --------------------------------------------------------
    def to_sl(self, x, y):
        return x * self.u[0] + y * self.u[1], x * self.w[0] + y * self.w[1]

    def from_sl(self, s, l):
        return s * self.u[0] + l * self.w[0], s * self.u[1] + l * self.w[1]

    # ---- height field ---------------------------------------------------------------
    def _smooth_sl(self, s, l):
        p = self.params["profile"]
        s2 = p["s2"] + 25.0 * np.sin(l / 120.0) + 12.0 * np.sin(l / 47.0 + 1.0)
        h = (
            p["g0"] * s
            + p["d0"] * p["w0"] * _softplus((s - p["s0"]) / p["w0"])
            + p["d1"] * p["w1"] * _softplus((s - p["s1"]) / p["w1"])
            + p["d2"] * p["w2"] * _softplus((s - s2) / p["w2"])
            + p["bowl"] * l * l
        )
        ss, sl, sh, sg = self.params["summit"]
        h = h + sh * np.exp(-((s - ss) ** 2 + (l - sl) ** 2) / (2 * sg * sg))
        gl, gw, gd = self.params["gully"]
        h = h - gd * np.exp(-(((l - gl) / gw) ** 2)) * _sigmoid((s - 120.0) / 25.0)
        h = h + self._lobe_sl(s, l)
        if "ridge" in self.params:  # scene-family option: background ridge behind the cirque
            rs, rw, rh = self.params["ridge"]
            crest = rs + 30.0 * np.sin(l / 90.0 + 0.7) + 15.0 * np.sin(l / 31.0)
            h = h + rh * _sigmoid((s - crest) / rw) * (0.75 + 0.25 * np.cos(l / 150.0))
        if "wall" in self.params:  # scene-family option: a rock wall beside the body
            wl, ww, wh = self.params["wall"]
            h = h + wh * _sigmoid((np.sign(wl) * l - abs(wl)) / ww)
        return h

    def wall_weight(self, x, y) -> np.ndarray:
        """(...) in [0, 1]: 1 on the steep face of the optional rock wall (0 without one)."""
        if "wall" not in self.params:
            return np.zeros(np.shape(x))
        wl, ww, _ = self.params["wall"]
        _, l = self.to_sl(x, y)
        q = _sigmoid((np.sign(wl) * l - abs(wl)) / ww)
        return np.clip(6.0 * q * (1.0 - q), 0.0, 1.0)

    def _lobe_sl(self, s, l):
        lb = self.params["lobe"]
        front = lb["front_s"] + lb["front_curv"] * l * l
        q = (l / lb["half_width"]) ** 2
        across = np.exp(-q * q * q)
        return (
            lb["thickness"]
            * _sigmoid((s - front) / lb["front_w"])
            * _sigmoid((lb["top_s"] - s) / 30.0)
            * across
        )

    def _z_raw(self, x, y):
        s, l = self.to_sl(x, y)
        r = self.params["rough"]
        seed = self.params["seed"]
        rough = fbm(x, y, seed + 11, r["wavelengths"], r["amplitudes"])
        # transverse ridges on the lobe (typical rock-glacier surface)
        lobe = self._lobe_sl(s, l) / self.params["lobe"]["thickness"]
        ridges = (
            0.35
            * lobe
            * np.sin(
                2 * np.pi * (s + 0.004 * l * l) / 17.0
                + 1.5 * value_noise(x / 40.0, y / 40.0, seed + 5)
            )
        )
        return self._smooth_sl(s, l) + rough + ridges

    def z(self, x, y) -> np.ndarray:
        """Terrain height (m) at local (x, y) (arrays of equal shape)."""
        return self._z_raw(np.asarray(x, float), np.asarray(y, float)) + self.z_offset

    def grad_z(self, x, y, h: float = 0.05):
        """(dz/dx, dz/dy) by central differences (dimensionless)."""
        gx = (self.z(x + h, y) - self.z(x - h, y)) / (2 * h)
        gy = (self.z(x, y + h) - self.z(x, y - h)) / (2 * h)
        return gx, gy

    def normals(self, x, y, z=None, h: float = 0.02) -> np.ndarray:
        """Unit surface normals (..., 3) (E, N, up); with the heights ``z`` given, forward
        differences (2 evaluations instead of 4, for shading)."""
        if z is None:
            gx, gy = self.grad_z(x, y)
        else:
            gx = (self.z(x + h, y) - z) / h
            gy = (self.z(x, y + h) - z) / h
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    # ---- velocity field ---------------------------------------------------------------
    def body_taper(self, x, y) -> np.ndarray:
        """Compact-support weight in [0, 1] of the moving body (0 on stable ground)."""
        s, l = self.to_sl(x, y)
        return self._taper_sl(s, l)

    def _taper_sl(self, s, l):
        lb, b = self.params["lobe"], self.params["body"]
        front = lb["front_s"] + lb["front_curv"] * l * l - b["toe"]
        return (
            _ramp(s - front, b["front_taper"])
            * _ramp(lb["top_s"] + 10.0 - s, b["top_taper"])
            * _ramp(lb["half_width"] - np.abs(l), b["side_taper"])
        )

    def _speed_sl(self, s, l):
        b = self.params["body"]
        v = b["v_base"] + b["v_core"] * np.exp(
            -(((s - b["core_s"]) / b["core_sigma_s"]) ** 2)
            - ((l - b["core_l"]) / b["core_sigma_l"]) ** 2
        )
        for ss, sl, sg, a in b["spots"]:
            v = v + a * np.exp(-((s - ss) ** 2 + (l - sl) ** 2) / (2 * sg * sg))
        return v * self._taper_sl(s, l)

    def velocity_analytic(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal velocity (vx, vy) m/day, downslope of the smooth surface."""
        s, l = self.to_sl(x, y)
        h = 0.5
        gs = (self._smooth_sl(s + h, l) - self._smooth_sl(s - h, l)) / (2 * h)
        gl = (self._smooth_sl(s, l + h) - self._smooth_sl(s, l - h)) / (2 * h)
        norm = np.hypot(gs, gl) + 1e-9
        sp = self._speed_sl(s, l)
        vs, vl = -sp * gs / norm, -sp * gl / norm
        return vs * self.u[0] + vl * self.w[0], vs * self.u[1] + vl * self.w[1]

    def _build_velocity_grid(self):
        """Tabulate (vx, vy) on a local x/y grid; the tabulated field *is* the true field."""
        lb, b = self.params["lobe"], self.params["body"]
        st = self.params["vgrid_step"]
        s_lo = lb["front_s"] - b["toe"] - 2
        s_hi = lb["top_s"] + 12
        l_hi = lb["half_width"] + 2
        s_front_hi = lb["front_s"] + lb["front_curv"] * l_hi * l_hi
        corners = [self.from_sl(s, l) for s in (s_lo, s_hi) for l in (-l_hi, l_hi)]
        xs = [c[0] for c in corners]
        ys = [c[1] for c in corners]
        del s_front_hi
        self.vg_x0 = math.floor(min(xs) / st) * st - 2 * st
        self.vg_y0 = math.floor(min(ys) / st) * st - 2 * st
        nx = int(math.ceil((max(xs) - self.vg_x0) / st)) + 4
        ny = int(math.ceil((max(ys) - self.vg_y0) / st)) + 4
        gx = self.vg_x0 + st * np.arange(nx)
        gy = self.vg_y0 + st * np.arange(ny)
        X, Y = np.meshgrid(gx, gy)
        vx, vy = self.velocity_analytic(X, Y)
        vx[[0, 1, -2, -1], :] = 0
        vx[:, [0, 1, -2, -1]] = 0
        vy[[0, 1, -2, -1], :] = 0
        vy[:, [0, 1, -2, -1]] = 0
        self.vgrid = np.stack([vx, vy], axis=-1)  # (ny, nx, 2)
        self._vgx = np.ascontiguousarray(vx)
        self._vgy = np.ascontiguousarray(vy)
        self.vg_step = st

    def velocity_h(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """True horizontal velocity (vx, vy) m/day (bilinear in the tabulated field, exact
        float64; 0 outside the grid)."""
        from scipy.ndimage import map_coordinates

        x = np.asarray(x, float)
        st = self.vg_step
        c = np.stack(
            [((np.asarray(y, float) - self.vg_y0) / st).ravel(), ((x - self.vg_x0) / st).ravel()]
        )
        vx = map_coordinates(self._vgx, c, order=1, mode="constant", cval=0.0, prefilter=False)
        vy = map_coordinates(self._vgy, c, order=1, mode="constant", cval=0.0, prefilter=False)
        return vx.reshape(x.shape), vy.reshape(x.shape)

    def velocity3d(self, x, y) -> np.ndarray:
        """(..., 3) true velocity (vE, vN, vH) m/day; vH = grad(z) . v_h (surface-following)."""
        vx, vy = self.velocity_h(x, y)
        gx, gy = self.grad_z(x, y)
        return np.stack([vx, vy, gx * vx + gy * vy], axis=-1)

    def moving_mask(self, x, y) -> np.ndarray:
        """(...) bool: inside the support of the velocity field."""
        return self.body_taper(x, y) > 0

    # ---- advection ----------------------------------------------------------------------
    def flow(self, x, y, days: float) -> tuple[np.ndarray, np.ndarray]:
        """Material positions after ``days`` (negative = backwards) by RK4 (fixed step <=
        ``rk4_step_days``). Points with zero velocity stay exactly where they are."""
        x = np.array(x, dtype=float, copy=True)
        y = np.array(y, dtype=float, copy=True)
        if days == 0 or x.size == 0:
            return x, y
        n = max(1, int(math.ceil(abs(days) / self.params["rk4_step_days"] - 1e-9)))
        h = days / n
        for _ in range(n):
            k1x, k1y = self.velocity_h(x, y)
            k2x, k2y = self.velocity_h(x + 0.5 * h * k1x, y + 0.5 * h * k1y)
            k3x, k3y = self.velocity_h(x + 0.5 * h * k2x, y + 0.5 * h * k2y)
            k4x, k4y = self.velocity_h(x + h * k3x, y + h * k3y)
            x += h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
            y += h / 6.0 * (k1y + 2 * k2y + 2 * k3y + k4y)
        return x, y

    # ---- albedo -------------------------------------------------------------------------
    def albedo(self, x, y, footprint) -> np.ndarray:
        """(..., 3) linear RGB albedo of the material whose reference position is (x, y);
        band-limited for ``footprint`` (m per pixel on the surface)."""
        seed = self.params["seed"]
        fp = np.maximum(np.asarray(footprint, float), 0.02)
        tone = fbm(x, y, seed + 21, [90.0, 32.0, 12.0, 4.5], [0.30, 0.30, 0.18, 0.10], fp)
        # scree: dark interstices covered by stones of three sizes (largest on top)
        # stone sizes: x stone_scale (scene-family option: < 1 fine debris, > 1 boulder field)
        sc = self.params.get("stone_scale")
        c1, c2, c3 = (0.7, 2.0, 6.5) if sc is None else (0.7 * sc, 2.0 * sc, 6.5 * sc)
        lum = 0.10 * np.exp(fbm(x, y, seed + 23, [1.1, 0.45], [0.4, 0.3], fp))
        lum = _stones(lum, x, y, c1, 0.30, 0.55, 0.9, 0.22, seed + 51, fp)
        lum = _stones(lum, x, y, c2, 0.25, 0.50, 0.7, 0.26, seed + 41, fp)
        lum = _stones(lum, x, y, c3, 0.18, 0.45, 0.35, 0.22, seed + 31, fp)
        if "wall" in self.params:  # banded bedrock on the wall face
            w = self.wall_weight(x, y)
            if np.any(w):
                z = self.z(x, y)
                rock = 0.16 * np.exp(
                    0.5 * fbm(x, z * 3.0, seed + 27, [9.0, 2.5, 0.8], [0.6, 0.35, 0.2], fp)
                    + 0.25 * np.sin(z / 1.7 + 2.0 * value_noise(x / 25, y / 25, seed + 29))
                )
                lum = lum * (1 - w) + rock * w
        lum = lum * np.exp(tone)
        tint = fbm(x, y, seed + 61, [120.0, 35.0, 9.0], [0.6, 0.4, 0.3])
        r = lum * (1.0 + 0.12 * tint)
        g = lum * (1.0 + 0.03 * tint)
        b = lum * (0.92 - 0.08 * tint)
        return np.clip(np.stack([r, g, b], axis=-1), 0.01, 0.95)


def _cellrand(ix, iy, seed: int) -> np.ndarray:
    """Per-cell uniform [0, 1) values from the hashed table (cheap)."""
    tab = _table()
    m = (1 << _TABLE_BITS) - 1
    sx, sy = _seed_shift(seed)
    return tab[(((iy + sy) & m) << _TABLE_BITS) | ((ix + sx) & m)]


def _stones(
    base, x, y, cell: float, rmin: float, rmax: float, presence: float, mean: float, seed: int, fp
) -> np.ndarray:
    """Composite one layer of stones over ``base`` luminance: at most one disc per lattice
    cell (radius rmin..rmax * cell, present with probability ``presence``), brightness
    around ``mean`` with a fixed top-left light / bottom-right shade across the disc; the
    edge is soft over the footprint and sub-pixel stones fade to their mean (prefilter)."""
    gx = x / cell
    gy = y / cell
    cx = np.floor(gx).astype(np.int64)
    cy = np.floor(gy).astype(np.int64)
    # disc centres lie in the middle half of their cell and radii <= 0.55 cell, so only the
    # 2 x 2 cells nearest to the point can cover it
    sx = np.where(gx - cx >= 0.5, 1, -1)
    sy = np.where(gy - cy >= 0.5, 1, -1)
    fpc = fp / cell
    out = base
    for dx in (0, 1):
        for dy in (0, 1):
            ix, iy = cx + dx * sx, cy + dy * sy
            h0 = _cellrand(ix, iy, seed)
            if presence < 1.0:
                live = h0 < presence
                if not live.any():
                    continue
            px = ix + 0.25 + 0.5 * _cellrand(ix, iy, seed + 1)
            py = iy + 0.25 + 0.5 * _cellrand(ix, iy, seed + 2)
            rad = rmin + (rmax - rmin) * _cellrand(ix, iy, seed + 3) ** 1.5
            val = mean * np.exp(1.3 * (_cellrand(ix, iy, seed + 4) - 0.5))
            ex = (gx - px) / rad
            ey = (gy - py) / rad
            d = np.hypot(ex, ey)
            soft = np.maximum(fpc / rad, 0.12)
            cov = _smooth01((1.0 - d) / soft + 0.5)
            if presence < 1.0:
                cov = np.where(live, cov, 0.0)
            vis = rad * rad / (rad * rad + fpc * fpc)
            facet = 1.0 + 0.45 * vis * (0.6 * ex - 0.8 * ey - 0.15 * d * d)
            stone = val * np.clip(facet, 0.3, 1.6)
            out = out + (stone - out) * cov
    return out
