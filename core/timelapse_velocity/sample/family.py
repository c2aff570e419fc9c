"""A family of synthetic test scenes: other cameras, ranges, views, terrain, light and timing
than the sample scene, each written as a complete project with truth by the sample generator
(:func:`scene.make_scene` with its ``variant`` option).

- :class:`SceneSpec`: every knob of one scene, with units (frozen, JSON-serialisable).
- :func:`family`: ``n`` varied specs drawn deterministically from a seed (stratified so that
  focal length, range, image size and view kind span their ranges).
- :data:`PRESETS` / :func:`preset`: a few named scenes (near and wide, far and narrow, flat
  and grazing, paper-sized, autumn across the end of daylight saving time).
- :func:`make_family_scene`: write a spec's project (images, LAZ cloud, zones, survey,
  project.toml with the default settings, ``truth/`` incl. ``truth/spec.json``).
- :func:`scaled`: a smaller copy of a spec (quick benchmarks, tests).

World coordinates EPSG:2056 (LV95) m, heights m; angles degrees; times Europe/Zurich.
Run ``python -m timelapse_velocity.sample.family OUT --seed 7 --index 0``.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field, replace
from datetime import date, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np

from ..errors import InputError
from ..io_utils import atomic_write_text
from .scene import TZ, make_scene, scene_params, scene_parser
from .terrain import SceneModel

VIEWS = ("oblique", "flat", "narrow")
TEXTURES = ("scree", "fine_debris", "boulders")
#: stone size factor per texture (1 = the sample's scree)
STONE_SCALE = {"scree": 1.0, "fine_debris": 0.4, "boulders": 2.2}
SIZES = ((1024, 768), (2048, 1536))
FOCAL_RANGE_PX = (600.0, 3000.0)
RANGE_M = (100.0, 1500.0)
#: last Sunday of October 2022 (end of daylight saving time in Europe/Zurich)
DST_END = date(2022, 10, 30)


@dataclass(frozen=True)
class SceneSpec:
    """One scene of the family. Lengths m, angles deg, focal and offsets px, times local.

    Camera: ``width`` x ``height``, ``focal_px``, ``principal_offset_px`` (dx, dy) from the
    image centre, ``distortion`` (k1, k2). View: ``range_m`` (camera to the aim point on the
    moving body), ``view`` (``oblique``: from low, looking up the slope; ``flat``: grazing,
    from close to the ground; ``narrow``: from above and far, a narrow depth range),
    ``los_elevation_deg`` (line of sight, + up; the camera stays >= ``clearance_m`` above the
    ground), ``yaw_offset_deg`` (view direction against the fall line), ``roll_deg``.
    Terrain: ``texture`` (``scree``, ``fine_debris``, ``boulders``), ``rock_wall``,
    ``ridge`` (background ridge behind the cirque). Light: local ``hours`` (first, last) the
    images are taken in (sun azimuth and elevation change between frames), ``exposure_sigma``
    (log gain per frame), ``cloud_share`` (share of frames under partial cloud),
    ``shadows`` (cast shadows). Snow: ``snow_line_m`` (snow line above the valley floor on
    the first frame, None: no patches), ``melt_m_per_week`` (its rise), ``dusting_frames``.
    Sequence: ``n_frames`` weekly frames from ``start`` (ISO date), plus
    ``off_schedule_frames`` extra frames at odd times; ``fog_frames`` {index: density},
    ``shake_frames`` {index: rotation deg} (indices into the final, sorted frames; 0 is kept
    clean); ``dst_crossing``: the sequence and survey run across the end of daylight saving
    time (``start`` is then 5 days before it: image times with +02:00 and +01:00, survey
    times too when the sequence is >= 4 weeks).
    Cloud: ``cloud_age_days`` (UAV survey before the first image), ``uav_points`` (target
    size). Approximate camera in project.toml: ``approx_offset_m`` (E, N, H),
    ``approx_angles_deg`` (azimuth, pitch, roll), ``approx_focal_scale``.
    """

    name: str
    seed: int
    width: int = 1024
    height: int = 768
    focal_px: float = 1000.0
    principal_offset_px: tuple[float, float] = (0.0, 0.0)
    distortion: tuple[float, float] = (-0.05, 0.01)
    range_m: float = 400.0
    view: str = "oblique"
    los_elevation_deg: float = 6.0
    yaw_offset_deg: float = 0.0
    roll_deg: float = 0.4
    clearance_m: float = 3.0
    texture: str = "scree"
    rock_wall: bool = False
    ridge: bool = True
    hours: tuple[float, float] = (12.0, 13.0)
    exposure_sigma: float = 0.05
    cloud_share: float = 0.0
    shadows: bool = True
    snow_line_m: float | None = 120.0
    melt_m_per_week: float = 20.0
    dusting_frames: tuple[int, ...] = ()
    n_frames: int = 8
    start: str = "2022-06-20"
    off_schedule_frames: int = 0
    fog_frames: dict = field(default_factory=dict)
    shake_frames: dict = field(default_factory=dict)
    dst_crossing: bool = False
    cloud_age_days: float = 21.0
    uav_points: int = 2_000_000
    approx_offset_m: tuple[float, float, float] = (3.0, -2.0, 1.0)
    approx_angles_deg: tuple[float, float, float] = (2.0, -1.0, 0.5)
    approx_focal_scale: float = 1.05

    def __post_init__(self):
        if self.view not in VIEWS:
            raise InputError(f"scene {self.name}: view must be one of {VIEWS}, got {self.view!r}")
        if self.texture not in TEXTURES:
            raise InputError(
                f"scene {self.name}: texture must be one of {TEXTURES}, got {self.texture!r}"
            )
        if self.n_frames < 2 or self.width < 64 or self.height < 48:
            raise InputError(f"scene {self.name}: expected >= 2 frames and >= 64x48 px")
        bad = [
            k
            for k in list(self.fog_frames) + list(self.shake_frames)
            if not 0 < int(k) < self.n_frames + self.off_schedule_frames
        ]
        if bad:
            raise InputError(
                f"scene {self.name}: fog/shake frame indices {bad} outside "
                f"1..{self.n_frames + self.off_schedule_frames - 1}"
            )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fog_frames"] = {str(k): v for k, v in self.fog_frames.items()}
        d["shake_frames"] = {str(k): v for k, v in self.shake_frames.items()}
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SceneSpec:
        d = dict(d)
        for k in (
            "principal_offset_px",
            "distortion",
            "hours",
            "dusting_frames",
            "approx_offset_m",
            "approx_angles_deg",
        ):
            if k in d and d[k] is not None:
                d[k] = tuple(d[k])
        d["fog_frames"] = {int(k): float(v) for k, v in d.get("fog_frames", {}).items()}
        d["shake_frames"] = {int(k): float(v) for k, v in d.get("shake_frames", {}).items()}
        return cls(**d)


# ---- the family ---------------------------------------------------------------------------
def _log_uniform(rng, lo: float, hi: float, q: float | None = None) -> float:
    u = rng.uniform() if q is None else q
    return float(math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))))


def family(n: int = 10, seed: int = 0, *, dst: bool = True) -> list[SceneSpec]:
    """``n`` varied scene specs, deterministic in ``seed``. Range and focal length are drawn
    in strata (log-uniform), so any ``n`` >= 4 spans 100-1500 m and 600-3000 px; sizes and
    views alternate. ``dst``: every third scene crosses the end of daylight saving time
    (False: none does)."""
    rng = np.random.default_rng([seed, 16])
    strata = rng.permutation(n)
    views = [VIEWS[(i + seed) % 3] for i in range(n)]
    specs = []
    for i in range(n):
        q = (strata[i] + rng.uniform(0.1, 0.9)) / n  # stratified in [0, 1)
        view = views[i]
        w, h = SIZES[(i + seed // 2) % 2] if n > 1 else SIZES[0]
        rng_m = _log_uniform(rng, *RANGE_M, q=q)
        if view == "narrow":
            rng_m = max(rng_m, 350.0)
        # the moving body (~200 m wide) covers 0.3-2.5 image widths
        lo, hi = (float(np.clip(c * rng_m * w / 200.0, *FOCAL_RANGE_PX)) for c in (0.3, 2.5))
        fq = (q + rng.uniform(-0.15, 0.15)) % 1.0
        f = _log_uniform(rng, lo, hi, q=fq) if hi > lo else lo
        los = {
            "oblique": rng.uniform(2.0, 9.0),
            "flat": rng.uniform(14.0, 20.0),
            "narrow": rng.uniform(-22.0, -8.0),
        }[view]
        n_frames = int(rng.integers(6, 9))
        extra = int(rng.integers(0, 3))
        total = n_frames + extra
        later = list(range(1, total))
        fog = {
            int(k): round(float(rng.uniform(0.45, 0.95)), 3)
            for k in rng.choice(later, size=int(rng.integers(0, 3)), replace=False)
        }
        shake = {
            int(k): round(float(rng.uniform(0.05, 0.3)), 3)
            for k in rng.choice(later, size=int(rng.integers(1, 3)), replace=False)
        }
        snow = None if rng.uniform() < 0.3 else round(float(rng.uniform(60.0, 180.0)), 1)
        dusting = (total - 1,) if rng.uniform() < 0.35 else ()
        off = rng.normal(size=3)
        off = off / np.linalg.norm(off) * rng.uniform(2.0, 20.0)
        start = date(2022, 6, 1) + timedelta(days=int(rng.integers(0, 60)))
        specs.append(
            SceneSpec(
                name=f"s{seed}-{i:02d}",
                seed=int(seed * 1000 + i + 101),
                width=w,
                height=h,
                focal_px=round(f, 1),
                principal_offset_px=tuple(
                    round(float(v), 2) for v in rng.uniform(-0.02, 0.02, 2) * w
                ),
                distortion=(
                    round(float(rng.uniform(-0.12, 0.05)), 4),
                    round(float(rng.uniform(-0.02, 0.03)), 4),
                ),
                range_m=round(rng_m, 1),
                view=view,
                los_elevation_deg=round(float(los), 2),
                yaw_offset_deg=round(float(rng.uniform(-25.0, 25.0)), 2),
                roll_deg=round(float(rng.uniform(-1.5, 1.5)), 2),
                clearance_m=round(float(rng.uniform(2.0, 25.0)), 1),
                texture=TEXTURES[int(rng.integers(0, 3))],
                rock_wall=bool(rng.uniform() < 0.5),
                ridge=bool(rng.uniform() < 0.7),
                hours=(
                    round(float(rng.uniform(9.0, 12.0)), 2),
                    round(float(rng.uniform(13.0, 16.0)), 2),
                ),
                exposure_sigma=round(float(rng.uniform(0.04, 0.2)), 3),
                cloud_share=round(float(rng.uniform(0.0, 0.6)), 2),
                shadows=True,
                snow_line_m=snow,
                melt_m_per_week=round(float(rng.uniform(10.0, 40.0)), 1),
                dusting_frames=dusting,
                n_frames=n_frames,
                start=start.isoformat(),
                off_schedule_frames=extra,
                fog_frames=fog,
                shake_frames=shake,
                dst_crossing=bool(dst and i % 3 == 2),
                cloud_age_days=round(float(rng.uniform(7.0, 63.0)), 1),
                uav_points=2_000_000 if w <= 1024 else 4_000_000,
                approx_offset_m=tuple(round(float(v), 2) for v in off),
                approx_angles_deg=tuple(round(float(v), 3) for v in rng.uniform(-3.0, 3.0, 3)),
                approx_focal_scale=round(float(1.0 + rng.uniform(-0.08, 0.08)), 4),
            )
        )
    return specs


PRESETS: dict[str, dict] = {
    # close to the body's edge, a wide lens: moving and stable ground side by side
    "near-wide": dict(
        seed=9101,
        focal_px=620.0,
        range_m=120.0,
        view="oblique",
        los_elevation_deg=8.0,
        texture="boulders",
        rock_wall=True,
        principal_offset_px=(-15.0, 9.0),
        distortion=(-0.11, 0.02),
    ),
    # a telephoto from an opposite slope far away: a narrow depth range
    "far-narrow": dict(
        seed=9102,
        focal_px=2900.0,
        range_m=1400.0,
        view="narrow",
        los_elevation_deg=-12.0,
        texture="fine_debris",
        ridge=False,
        principal_offset_px=(18.0, -12.0),
        distortion=(0.03, 0.0),
    ),
    # grazing view from close to the ground
    "flat-grazing": dict(
        seed=9103,
        focal_px=1100.0,
        range_m=300.0,
        view="flat",
        los_elevation_deg=18.0,
        yaw_offset_deg=12.0,
        hours=(9.5, 15.5),
    ),
    # the paper's camera size
    "paper-like": dict(
        seed=9104,
        width=2048,
        height=1536,
        focal_px=1700.0,
        range_m=500.0,
        view="oblique",
        los_elevation_deg=5.0,
        n_frames=8,
        uav_points=4_000_000,
    ),
    # autumn: low sun, fresh snow, fog, across the end of daylight saving time
    "autumn-dst": dict(
        seed=9105,
        focal_px=1300.0,
        range_m=700.0,
        dst_crossing=True,
        snow_line_m=None,
        dusting_frames=(7,),
        fog_frames={3: 0.8},
        shake_frames={5: 0.25},
        off_schedule_frames=1,
        cloud_share=0.5,
        exposure_sigma=0.15,
        cloud_age_days=56.0,
        approx_offset_m=(14.0, -12.0, 6.0),
        approx_angles_deg=(-2.8, 2.5, 1.0),
        approx_focal_scale=0.93,
    ),
}


def preset(name: str) -> SceneSpec:
    """The named preset (:data:`PRESETS`) as a spec."""
    if name not in PRESETS:
        raise InputError(f"unknown scene preset {name!r}; expected one of {sorted(PRESETS)}")
    return SceneSpec(name=name, **PRESETS[name])


def scaled(
    spec: SceneSpec, width: int, *, n_frames: int | None = None, uav_points: int | None = None
) -> SceneSpec:
    """The spec at another image width (height, focal length and principal-point offset
    scaled alike: the same view) and optionally fewer weekly frames / a smaller cloud; frame
    effects beyond the new sequence are dropped."""
    k = width / spec.width
    nf = spec.n_frames if n_frames is None else int(n_frames)
    total = nf + spec.off_schedule_frames
    keep = lambda d: {i: v for i, v in d.items() if 0 < i < total}  # noqa: E731
    return replace(
        spec,
        width=int(width),
        height=int(round(spec.height * k)),
        focal_px=round(spec.focal_px * k, 2),
        principal_offset_px=tuple(round(v * k, 2) for v in spec.principal_offset_px),
        n_frames=nf,
        fog_frames=keep(spec.fog_frames),
        shake_frames=keep(spec.shake_frames),
        dusting_frames=tuple(i for i in spec.dusting_frames if i < total),
        uav_points=spec.uav_points if uav_points is None else int(uav_points),
    )


# ---- from a spec to make_scene's variant ------------------------------------------------------
def world_params(spec: SceneSpec) -> dict:
    """The world parameters the spec adds to the sample's (texture, wall, ridge)."""
    rng = np.random.default_rng([spec.seed, 5])
    w: dict = {}
    if spec.texture != "scree":
        w["stone_scale"] = STONE_SCALE[spec.texture]
    if spec.rock_wall:
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        w["wall"] = [
            side * float(rng.uniform(170.0, 230.0)),
            float(rng.uniform(5.0, 9.0)),
            float(rng.uniform(40.0, 80.0)),
        ]
    if spec.ridge:
        w["ridge"] = [
            float(rng.uniform(540.0, 600.0)),
            float(rng.uniform(25.0, 45.0)),
            float(rng.uniform(90.0, 180.0)),
        ]
    return w


def place_camera(spec: SceneSpec, model: SceneModel) -> tuple[dict, dict]:
    """(true camera dict, tracer extents) of the spec: ``range_m`` from an aim point on the
    moving body (its edge when closer than 300 m, so stable ground is in view too) along the
    view direction, at least ``clearance_m`` above the ground."""
    rng = np.random.default_rng([spec.seed, 6])
    lb = model.params["lobe"]
    if spec.range_m < 300.0:
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        aim_s, aim_l = lb["front_s"] + 60.0, side * 0.85 * lb["half_width"]
    else:
        aim_s, aim_l = 0.5 * (lb["front_s"] + lb["top_s"]) - 10.0, float(rng.uniform(-20, 20))
    ax, ay = model.from_sl(aim_s, aim_l)
    az_ = float(model.z(np.array([ax]), np.array([ay]))[0])
    view_az = math.radians(model.params["azimuth_deg"] + spec.yaw_offset_deg)
    el = math.radians(spec.los_elevation_deg)
    dx, dy = math.sin(view_az) * math.cos(el), math.cos(view_az) * math.cos(el)
    cx, cy = ax - spec.range_m * dx, ay - spec.range_m * dy
    cz = az_ - spec.range_m * math.sin(el)
    ground = float(model.z(np.array([cx]), np.array([cy]))[0])
    cz = max(cz, ground + spec.clearance_m)
    d = np.array([ax - cx, ay - cy, az_ - cz])
    azimuth = math.degrees(math.atan2(d[0], d[1])) % 360.0
    pitch = math.degrees(math.atan2(d[2], math.hypot(d[0], d[1])))
    W, H = spec.width, spec.height
    cam = {
        "position": [cx + model.E0, cy + model.N0, cz],
        "azimuth_deg": azimuth,
        "pitch_deg": pitch,
        "roll_deg": spec.roll_deg,
        "focal_px": spec.focal_px,
        "principal_point": [
            (W - 1) / 2 + spec.principal_offset_px[0],
            (H - 1) / 2 + spec.principal_offset_px[1],
        ],
        "dist": [spec.distortion[0], spec.distortion[1], 0.0, 0.0, 0.0],
        "pixel_size_um": round(5.6 * 1024.0 / W, 4),
        "range_m": float(np.linalg.norm(d)),
        "los_elevation_deg": pitch,
    }
    s_cam, l_cam = model.to_sl(cx, cy)
    s_hi = 900.0 if spec.ridge else 650.0
    tracer = {
        "s_range": [min(-40.0, float(s_cam) - 60.0), s_hi],
        "l_half": max(520.0, abs(float(l_cam)) + 80.0),
        "t_max": max(1500.0, float(np.linalg.norm(d)) + 1200.0),
    }
    return cam, tracer


def _start_date(spec: SceneSpec) -> date:
    if spec.dst_crossing:  # the first frame and survey epoch before the end of DST, the rest
        return DST_END - timedelta(days=5)  # after (the survey's second epoch ~3 weeks later)
    d = date.fromisoformat(spec.start)
    last_ok = DST_END - timedelta(days=7 * (spec.n_frames - 1) + 12)  # survey ends before
    return min(d, last_ok)


def frame_schedule(spec: SceneSpec, ground_z: float) -> list[dict]:
    """The spec's frames (make_scene's ``variant["frames"]``), sorted by time: weekly ones
    at random local times within ``hours``, off-schedule ones 2-4 days after a weekly frame
    early or late in the day; effects as the spec says (frame 0 clean)."""
    rng = np.random.default_rng([spec.seed, 7])
    tz = ZoneInfo(TZ)
    d0 = _start_date(spec)
    times = []
    for k in range(spec.n_frames):
        hour = rng.uniform(*spec.hours)
        d = d0 + timedelta(days=7 * k)
        times.append(
            (
                datetime(d.year, d.month, d.day, tzinfo=tz)
                + timedelta(hours=float(hour), milliseconds=float(rng.integers(0, 1000))),
                False,
            )
        )
    for _ in range(spec.off_schedule_frames):
        k = int(rng.integers(0, spec.n_frames - 1))
        d = d0 + timedelta(days=7 * k + int(rng.integers(2, 5)))
        hour = rng.choice([rng.uniform(7.5, 9.0), rng.uniform(16.0, 17.5)])
        times.append(
            (
                datetime(d.year, d.month, d.day, tzinfo=tz)
                + timedelta(hours=float(hour), milliseconds=float(rng.integers(0, 1000))),
                True,
            )
        )
    times.sort()
    rows = []
    for k, (t, off) in enumerate(times):
        weeks = (t - times[0][0]).total_seconds() / (7 * 86400.0)
        snow = ""
        if spec.snow_line_m is not None:
            snow = f"line:{ground_z + spec.snow_line_m + spec.melt_m_per_week * weeks:.1f}"
        if k in spec.dusting_frames:
            snow = "dusting"
        rv = [0.0, 0.0, 0.0]
        if k in spec.shake_frames:
            axis = rng.normal(size=3)
            rv = (axis / np.linalg.norm(axis) * math.radians(spec.shake_frames[k])).tolist()
        cloud, shift = 0.0, [0.0, 0.0]
        if rng.uniform() < spec.cloud_share:
            cloud = float(rng.uniform(0.2, 0.6))
            shift = rng.uniform(-600.0, 600.0, 2).tolist()
        rows.append(
            {
                "time": t.isoformat(timespec="milliseconds"),
                "jitter_rvec": rv,
                "fog": float(spec.fog_frames.get(k, 0.0)),
                "snow": snow,
                "gain": float(math.exp(rng.normal(0.0, spec.exposure_sigma))),
                "cloud": cloud,
                "cloud_shift": shift,
                "off_schedule": off,
            }
        )
    return rows


def scene_variant(spec: SceneSpec) -> dict:
    """make_scene's ``variant`` dict of the spec (deterministic in the spec)."""
    params = scene_params(spec.seed, spec.width, spec.height, spec.n_frames, spec.start)
    world = world_params(spec)
    params.update(world)
    model = SceneModel(params)
    cam, tracer = place_camera(spec, model)
    world["tracer"] = tracer
    return {
        "name": spec.name,
        "world": world,
        "camera": cam,
        "frames": frame_schedule(spec, params["ground_z"]),
        "shadows": spec.shadows,
        "uav_days_before": spec.cloud_age_days,
        "approx": {
            "offset_m": list(spec.approx_offset_m),
            "angles_deg": list(spec.approx_angles_deg),
            "focal_scale": spec.approx_focal_scale,
        },
    }


def make_family_scene(spec: SceneSpec, folder, *, progress=None) -> dict:
    """Write the spec's complete project into ``folder`` (see :func:`scene.make_scene`)
    plus ``truth/spec.json``; return make_scene's summary."""
    out = Path(folder)
    variant = scene_variant(spec)
    summary = make_scene(
        out,
        seed=spec.seed,
        width=spec.width,
        height=spec.height,
        uav_points=spec.uav_points,
        progress=progress,
        variant=variant,
    )
    atomic_write_text(
        out / "truth" / "spec.json",
        json.dumps({"spec": spec.to_dict(), "camera": variant["camera"]}, indent=1) + "\n",
    )
    cam = variant["camera"]
    atomic_write_text(
        out / "README.md",
        f"""# Scene-family scene {spec.name} (synthetic)

Written by `timelapse_velocity.sample.family.make_family_scene`; the spec is in
`truth/spec.json`, the truth in `truth/` as for the sample scene. {len(variant["frames"])}
frames {spec.width}x{spec.height}, focal {spec.focal_px:.0f} px, {spec.view} view from
{cam["range_m"]:.0f} m, true median speed of the moving area
{summary["true_median_velocity_m_per_day"]:.3f} m/day. The project.toml uses the default
settings and an approximate camera.
""",
    )
    return summary


def main(argv=None) -> int:
    ap = scene_parser(
        "timelapse_velocity.sample.family", "Write one scene of the synthetic test family."
    )
    ap.add_argument("--seed", type=int, default=0, help="family seed")
    ap.add_argument("--index", type=int, default=0, help="scene of the family")
    ap.add_argument("--n", type=int, default=10, help="family size")
    ap.add_argument("--preset", choices=sorted(PRESETS), help="a named scene instead")
    ap.add_argument("--spec-json", help="a SceneSpec as JSON instead")
    ap.add_argument("--width", type=int, help="scale the scene to this image width")
    a = ap.parse_args(argv)
    if a.spec_json:
        spec = SceneSpec.from_dict(json.loads(a.spec_json))
    elif a.preset:
        spec = preset(a.preset)
    else:
        spec = family(a.n, a.seed)[a.index]
    if a.width:
        spec = scaled(spec, a.width)
    make_family_scene(spec, a.out_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
