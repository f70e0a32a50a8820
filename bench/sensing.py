"""Error budget of the OpenMV sensing path (issue 13): pose error against range and view
angle for each message the camera can send, and the cost of each effect alone.

Images: one flat tag36h11 tag (56 mm, the rig's side tag) on a grey surround rendered
into the camera (``tpods_vision.testing.planar_tags.render_planar_tags``: exact corners
by construction, the lens distortion included) at range r straight ahead of the camera,
turned by the view angle a about its vertical axis, with a small random lateral offset
and roll per sample. This is a tag-level budget (no module geometry, occlusion or
motion): the rolling shutter and the link's latency and clock offsets cost nothing on a
static tag and are measured in the closed loop (``tpods eval``) instead.

Configurations (each row of the second table switches exactly one effect on over the
"bare" path: the on-camera detector at QQVGA, float corners, true focal length, no
noise, no blur):

- ``ideal``: the project's original path: QVGA, the [pose] detector (edge and whole-tag
  model fit), IPPE + LM;
- ``openmv (a) corners-int``, ``(b) pose``, ``(c) corners-subpix``: the shipped
  ``openmv-h7`` profile with each message (sensor noise from its [render.sensor]
  overrides, approximated here as Gaussian pixel noise of the same level at mid grey);
- effects alone: integer rounding, firmware focal length (on the pose message),
  sensor noise, lens blur (Gaussian PSF sigma 0.7 px, applied to the image).

Errors: position = |t_est - t_true| of the tag in the camera frame; yaw = the error of
the tag normal's heading in the camera's horizontal plane (the planar yaw the filter
uses). Median and 95th percentile over the detected samples; det = detection rate.

Usage::

    .venv/bin/python bench/sensing.py [--samples 8] [--plot sensing_error.png] [--json]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from tpods_vision.report import emit_json, fmt, machine_info, table
from tpods_vision.testing.planar_tags import render_planar_tags
from tpods_vision.vision.camera import openmv_h7
from tpods_vision.vision.detection import DetectorConfig, make_detector
from tpods_vision.vision.pnp import PnpConfig, TagObservation, solve_single
from tpods_vision.vision.rig import TagSpec
from tpods_vision.vision.sensing.camera import onboard_intrinsics
from tpods_vision.vision.sensing.onboard import OnboardCamera, TeensyCamera, TeensyReader
from tpods_vision.vision.sensing.profile import SensingProfile, load_profile

RANGES = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
ANGLES = (0.0, 15.0, 30.0, 45.0, 60.0)
EDGE = 0.056
FACING = np.diag([1.0, -1.0, -1.0])
TAG_ID = 5
BLUR_SIGMA_PX = 0.7


def noise_std_dn(profile: SensingProfile, level: float = 0.5) -> float:
    """Pixel noise std [DN] of the profile's sensor at signal ``level`` (fraction of full
    scale): shot noise sqrt(e) and read noise in quadrature, over the full well."""
    rs = profile.render_sensor
    fw = float(rs.get("full_well_e", 4000.0))
    rd = float(rs.get("read_noise_e", 8.0))
    return 255.0 * math.sqrt(level * fw + rd ** 2) / fw


def samples(n: int, seed: int = 0):
    """(range, angle, T_c_tag) per cell and sample."""
    ss = np.random.SeedSequence(seed)
    for r in RANGES:
        for a in ANGLES:
            rng = np.random.default_rng(ss.spawn(1)[0])
            for _ in range(n):
                T = np.eye(4)
                rot = Rotation.from_euler("yz", [a + rng.uniform(-2, 2), rng.uniform(-10, 10)],
                                          degrees=True).as_matrix()
                T[:3, :3] = rot @ FACING
                T[:3, 3] = [rng.uniform(-0.03, 0.03) * r, rng.uniform(-0.03, 0.03) * r, r]
                yield r, a, T


def heading(T: np.ndarray) -> float:
    """Heading of the tag normal (tag +z) in the camera's x-z plane [rad]."""
    n = T[:3, 2]
    return math.atan2(n[0], -n[2])


class Config:
    """One sensing configuration of the budget."""

    def __init__(self, name: str, profile: SensingProfile | None, noise: float = 0.0,
                 blur: float = 0.0):
        self.name, self.profile, self.noise, self.blur = name, profile, noise, blur
        spec = TagSpec(TAG_ID, "+x", EDGE, np.eye(4))
        self.tag_map = {TAG_ID: (1, spec)}
        if profile is None:                       # the ideal path
            self.cam = openmv_h7("QVGA")
            self.detector = make_detector(DetectorConfig())
            self.pnp = PnpConfig()
        else:
            self.cam = onboard_intrinsics(profile, openmv_h7("QVGA"))
            self.onboard = OnboardCamera(profile)
            self.reader = TeensyReader(profile, self.tag_map, observer=0)

    def measure(self, img: np.ndarray) -> np.ndarray | None:
        """T_c_tag estimate, or None if the tag was not detected."""
        if self.profile is None:
            dets = [d for d in self.detector.detect(img, "c", None, self.cam)
                    if d.tag_id == TAG_ID]
            if not dets:
                return None
            o = TagObservation(TAG_ID, "c", dets[0].corners_px, self.cam, np.eye(4),
                               np.eye(4), EDGE)
            return solve_single(o, self.pnp).best.T_o_t
        res = self.onboard.process(img, self.cam)
        obs, poses, _ = self.reader.observations(res.payload, TeensyCamera("c", self.cam,
                                                                           np.eye(4)))
        if poses:
            return poses[0].best.T_o_t
        if 1 in obs:
            return self.reader.solve(obs, 0.0, solver="single")[0].best.T_o_t
        return None


_IMAGES: dict[tuple, list] = {}


def images(cfg: Config, n: int, seed: int) -> list[tuple[float, float, np.ndarray, np.ndarray]]:
    """(range, angle, T_c_tag, image) of every sample; rendered once per camera, noise
    and blur (configurations that differ only in processing share the same images)."""
    key = (cfg.cam.width, cfg.cam.height, cfg.noise, cfg.blur, n, seed)
    if key not in _IMAGES:
        rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        out = []
        for r, a, T in samples(n, seed):
            img = render_planar_tags(cfg.cam, [(TAG_ID, EDGE, T)], supersample=4)
            if cfg.blur > 0 or cfg.noise > 0:
                f = img.astype(np.float64)
                if cfg.blur > 0:
                    f = cv2.GaussianBlur(f, (0, 0), cfg.blur)
                if cfg.noise > 0:
                    f = f + cfg.noise * rng.standard_normal(f.shape)
                img = np.clip(np.round(f), 0, 255).astype(np.uint8)
            out.append((r, a, T, img))
        _IMAGES[key] = out
    return _IMAGES[key]


def run_config(cfg: Config, n: int, seed: int) -> list[dict]:
    out = []
    for r, a, T, img in images(cfg, n, seed):
        Te = cfg.measure(img)
        row = {"range_m": r, "angle_deg": a, "found": Te is not None}
        if Te is not None:
            row["pos_mm"] = 1e3 * float(np.linalg.norm(Te[:3, 3] - T[:3, 3]))
            d = heading(Te) - heading(T)
            row["yaw_deg"] = abs(math.degrees(math.atan2(math.sin(d), math.cos(d))))
        out.append(row)
    return out


def summarise(rows: list[dict], key: str | None, value=None) -> dict:
    sel = [r for r in rows if key is None or r[key] == value]
    ok = [r for r in sel if r["found"]]
    s = {"n": len(sel), "det": len(ok) / len(sel) if sel else float("nan")}
    for m in ("pos_mm", "yaw_deg"):
        v = np.array([r[m] for r in ok])
        s[f"{m}_med"] = float(np.median(v)) if v.size else float("nan")
        s[f"{m}_p95"] = float(np.percentile(v, 95)) if v.size else float("nan")
    return s


def configs() -> tuple[list[Config], list[Config]]:
    omv = load_profile("openmv-h7")
    # a free tag in front of the camera, no table plane: the Teensy's six-dof solve
    omv = replace(omv, camera=replace(omv.camera, solver="6dof"))
    noise = noise_std_dn(omv)
    # the shipped profile processes a 240 x 240 window of QVGA; the QQVGA frame (the
    # firmware examples' mode) for comparison and as the effects' bare path
    qq = replace(omv, sensor=replace(omv.sensor, resolution="QQVGA", window=(0, 0)))
    msg = [Config("ideal (QVGA, host)", None)]
    for m, label in (("corners-int", "(a) corners-int"), ("pose", "(b) pose"),
                     ("corners-subpix", "(c) corners-subpix")):
        msg.append(Config(f"openmv {label}", replace(omv, camera=replace(omv.camera,
                                                                           message=m)),
                          noise=noise))
    msg.append(Config("openmv (a) corners-int, QQVGA", qq, noise=noise))
    bare = replace(qq, camera=replace(qq.camera, message="corners-int",
                                      integer_corners=False))
    eff = [Config("bare (QQVGA, float corners)", bare),
           Config("+ integer rounding", replace(bare, camera=replace(bare.camera,
                                                                     integer_corners=True))),
           Config("+ firmware pose, true fx", replace(bare, camera=replace(
               bare.camera, message="pose", firmware_focal=False))),
           Config("+ firmware pose, firmware fx", replace(bare, camera=replace(
               bare.camera, message="pose", firmware_focal=True))),
           Config(f"+ sensor noise ({noise:.1f} DN)", bare, noise=noise),
           Config(f"+ lens blur (PSF {BLUR_SIGMA_PX} px)", bare, blur=BLUR_SIGMA_PX)]
    return msg, eff


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=8, help="samples per (range, angle)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", default="sensing_error.png", help="PNG of error vs range")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not 1 <= args.samples <= 1000:
        print("bench/sensing.py: --samples: expected 1..1000", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    msg, eff = configs()
    results = {c.name: run_config(c, args.samples, args.seed) for c in msg + eff}
    wall = time.perf_counter() - t0
    cols = ["det", "pos_mm_med", "pos_mm_p95", "yaw_deg_med", "yaw_deg_p95"]
    by_range, by_angle, eff_rows = [], [], []
    for c in msg:
        rows = results[c.name]
        for r in RANGES:
            s = summarise(rows, "range_m", r)
            by_range.append([c.name, r] + [s[k] for k in cols])
        for a in ANGLES:
            s = summarise(rows, "angle_deg", a)
            by_angle.append([c.name, a] + [s[k] for k in cols])
    for c in eff:
        rows = results[c.name]
        for r in (0.25, 0.5, 1.0):
            s = summarise(rows, "range_m", r)
            eff_rows.append([c.name, r] + [s[k] for k in cols])
    hdr = ["config", "range m", "det", "pos med mm", "pos p95 mm", "yaw med deg",
           "yaw p95 deg"]
    mi = machine_info()
    if args.json:
        emit_json({"machine": mi, "samples": args.samples, "wall_s": wall,
                   "by_range": [dict(zip(hdr, r, strict=True)) for r in by_range],
                   "by_angle": [dict(zip(["config", "angle deg"] + hdr[2:], r, strict=True))
                                for r in by_angle],
                   "effects": [dict(zip(hdr, r, strict=True)) for r in eff_rows]})
    else:
        print(f"machine: {mi['cpu']} x{mi['cpus']}, {mi['platform']}, python {mi['python']}, "
              f"numpy {mi['numpy']}, load {fmt(mi['load_avg_1min'])}")
        print(table(hdr, by_range, title="pose error vs range (all view angles 0-60 deg; "
                    f"{args.samples} samples per cell)"))
        print()
        print(table(["config", "angle deg"] + hdr[2:], by_angle,
                    title="pose error vs view angle (all ranges 0.25-1.5 m)"))
        print()
        print(table(hdr, eff_rows, title="each effect alone over the bare QQVGA path "
                    "(all view angles)"))
        print(f"wall time {wall:.1f} s")
    if args.plot:
        _plot(args.plot, msg, results)
    return 0


def _plot(path: str, msg: list[Config], results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tpods_vision.io import atomic_path

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for c in msg:
        rows = results[c.name]
        for ax, m in zip(axes, ("pos_mm", "yaw_deg"), strict=True):
            med = [summarise(rows, "range_m", r)[f"{m}_med"] for r in RANGES]
            p95 = [summarise(rows, "range_m", r)[f"{m}_p95"] for r in RANGES]
            line, = ax.plot(RANGES, med, "o-", label=c.name)
            ax.plot(RANGES, p95, "--", color=line.get_color(), alpha=0.6)
    axes[0].set_ylabel("position error [mm] (solid: median, dashed: p95)")
    axes[1].set_ylabel("yaw error [deg]")
    for ax in axes:
        ax.set_xlabel("range [m]")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("single-tag pose error vs range, per sensing profile / message")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
